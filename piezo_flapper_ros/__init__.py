"""piezo_flapper_ros: ROS 2 control of a piezo-driven servovalve flapper (Temeltürk 2018)."""

__version__ = '0.1.0'


def share_dir():
    """Return this install's share/piezo_flapper_ros, found without AMENT_PREFIX_PATH.

    pip and colcon both put the module at <prefix>/lib/pythonX.Y/site-packages/<pkg>/ and
    the data files at <prefix>/share/<pkg>/, so the prefix is four levels above this file;
    sys.prefix and the ament index are the fallbacks (a script run outside any setup).
    Returns None when no copy is found.
    """
    import os
    import sys
    here = os.path.dirname(os.path.abspath(__file__))
    prefixes = [os.path.normpath(os.path.join(here, '..', '..', '..', '..')), sys.prefix]
    for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if entry:
            prefixes.append(entry)
    for prefix in prefixes:
        share = os.path.join(prefix, 'share', 'piezo_flapper_ros')
        if os.path.isfile(os.path.join(share, 'package.xml')):
            return share
    return None


def config_path(*parts):
    """Return a path under config/: the source tree's, else the installed share/ copy.

    Raises FileNotFoundError (one line, no ament environment needed) when neither exists.
    """
    import os
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = os.path.join(here, 'config', *parts)
    if os.path.exists(src):
        return src
    share = share_dir()
    if share is None:
        raise FileNotFoundError(
            'piezo_flapper_ros: no config/ found (neither a source tree nor an installed '
            'share/piezo_flapper_ros beside this module, under sys.prefix or on '
            'AMENT_PREFIX_PATH)')
    return os.path.join(share, 'config', *parts)

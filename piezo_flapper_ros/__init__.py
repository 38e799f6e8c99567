"""piezo_flapper_ros: ROS 2 control of a piezo-driven servovalve flapper (Temeltürk 2018)."""

__version__ = '0.1.0'


def config_path(*parts):
    """Return a path under config/: the source tree's, else the installed share/ copy."""
    import os
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = os.path.join(here, 'config', *parts)
    if os.path.exists(src):
        return src
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory('piezo_flapper_ros'), 'config', *parts)

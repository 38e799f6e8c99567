"""Install piezo_flapper_ros with colcon (ament_python) or with plain pip."""

import glob
import os
import runpy
import sys

from setuptools import find_packages, setup

package_name = 'piezo_flapper_ros'

# One entry per executable (ros2 run piezo_flapper_ros <name>), from the package's one table;
# read by path, as the package is not installed yet.
_table = runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), package_name,
                                     'executables.py'))
executables = _table['EXECUTABLES']


def lib_wrappers():
    """Make the lib/<pkg>/<exe> launchers that ros2 run needs after a pip install.

    colcon honours setup.cfg's install_scripts and puts the console scripts in
    lib/<pkg>/ itself; pip builds a wheel, ignores setup.cfg, and puts them in bin/.
    For the wheel only, ship a tiny shell launcher per executable under lib/<pkg>/
    that execs the console script from the same prefix.
    """
    if 'bdist_wheel' not in sys.argv:
        return []
    out_dir = os.path.join('build', 'lib_wrappers')
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name in sorted(executables):
        path = os.path.join(out_dir, name)
        with open(path, 'w') as f:
            f.write('#!/bin/sh\n'
                    '# ros2 run launcher: the console script lives in <prefix>/bin\n'
                    f'exec "$(dirname "$0")/../../bin/{name}" "$@"\n')
        os.chmod(path, 0o755)
        paths.append(path)
    return [(os.path.join('lib', package_name), paths)]


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         sorted(glob.glob('config/*.yaml') + glob.glob('config/*.xml'))),
        ('share/' + package_name + '/config/scenarios',
         sorted(glob.glob('config/scenarios/*.yaml'))),
    ] + lib_wrappers(),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='piezo_flapper_ros developers',
    maintainer_email='piezo-flapper-ros@example.com',
    description='ROS 2 control of a piezo (APA60SM) driven servovalve flapper, after '
                'Temelturk (METU, 2018): Bouc-Wen plant, inverse compensator, PI, bags.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': _table['console_scripts'](),
    },
)

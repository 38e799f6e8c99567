"""The command-line tools, one module per tool: argparse, printing and exit codes only.

Each calls the library (runner/, bag/, core/) and strips ROS arguments with
executables.strip_ros_args; executables.py maps every console script to its module.
"""

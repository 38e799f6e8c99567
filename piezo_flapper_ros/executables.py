"""The package's executables: one table for setup.py, the graph and scenarios, and argv.

setup.py reads this file by path before the package is installed, so it imports nothing
at module level beyond the standard library.
"""

# Executable (ros2 run piezo_flapper_ros <name>, console script) -> module whose main() it runs.
EXECUTABLES = {
    'reference_generator': 'piezo_flapper_ros.nodes.reference_generator',
    'bouc_wen_compensator': 'piezo_flapper_ros.nodes.bouc_wen_compensator',
    'pi_controller': 'piezo_flapper_ros.nodes.pi_controller',
    'plant_simulator': 'piezo_flapper_ros.nodes.plant_simulator',
    'hysteresis_analyzer': 'piezo_flapper_ros.nodes.hysteresis_analyzer',
    'recorder': 'piezo_flapper_ros.nodes.recorder',
    'analyze': 'piezo_flapper_ros.cli.analyze',
    'experiment': 'piezo_flapper_ros.cli.experiment',
    'campaign': 'piezo_flapper_ros.cli.campaign',
    'design_check': 'piezo_flapper_ros.cli.design_check',
    'identify': 'piezo_flapper_ros.cli.identify',
    'tune': 'piezo_flapper_ros.cli.tune',
    'load_params': 'piezo_flapper_ros.cli.load_params',
    'hardware_bridge': 'piezo_flapper_ros.nodes.hardware_bridge',
    'target_emulator': 'piezo_flapper_ros.nodes.target_emulator',
}

# The nodes a graph runs, in start order: executable -> (node class, the spec lists of its
# schema module, schema/<executable>.py, whose parameters a scenario may set for it).
GRAPH_NODES = {
    'plant_simulator': ('PlantSimulator', ('MODEL_SPECS', 'RUN_SPECS')),
    'reference_generator': ('ReferenceGenerator', ('SPECS',)),
    'bouc_wen_compensator': ('BoucWenCompensator', ('SPECS',)),
    'pi_controller': ('PIControllerNode', ('SPECS',)),
    'hysteresis_analyzer': ('HysteresisAnalyzer', ('SPECS',)),
}


def console_scripts():
    """Return setup.py's console_scripts entries, one per executable."""
    return [f'{name} = {module}:main' for name, module in EXECUTABLES.items()]


def _graph_module(name):
    import importlib
    if name not in GRAPH_NODES:
        raise ValueError(f'unknown node {name!r}')
    return importlib.import_module(EXECUTABLES[name])


def node_class(name):
    """Return the node class of graph node `name` (ValueError when it is not one)."""
    return getattr(_graph_module(name), GRAPH_NODES[name][0])


def node_specs(name):
    """Return the parameter specs a scenario may set for graph node `name` (no rclpy)."""
    import importlib
    if name not in GRAPH_NODES:
        raise ValueError(f'unknown node {name!r}')
    module = importlib.import_module(f'piezo_flapper_ros.schema.{name}')
    return [spec for attr in GRAPH_NODES[name][1] for spec in getattr(module, attr)]


def has_ros_args(argv):
    """Return whether argv holds a '--ros-args' section (ros2 run, a launch file)."""
    return '--ros-args' in argv


def strip_ros_args(argv):
    """Drop every '--ros-args ... [--]' section, the way rcl reads a command line.

    Unlike rclpy's remove_ros_args it does not parse the sections, so a tool given a
    malformed ROS argument it never uses does not fail on it.
    """
    out, in_ros = [], False
    for arg in argv:
        if arg == '--ros-args':
            in_ros = True
        elif in_ros and arg == '--':
            in_ros = False
        elif not in_ros:
            out.append(arg)
    return out

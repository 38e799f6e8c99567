"""target_emulator: the UDP real-time target emulator (bridge.target) as a ROS node.

    ros2 run piezo_flapper_ros target_emulator --ros-args -p key_file:=bridge.key
    target_emulator --key-file bridge.key --port 15230 --drop 0.01      # no ROS at all

With no arguments, or with --ros-args, it is a node: the plant model's parameters are
plant_simulator's (same names, set live), the injected fault rates can be set live too,
and the real-time loop runs on its own thread, off the executor. With plain arguments it
is cli/target_emulator.py's command line and never imports rclpy.
"""

import sys
import threading

from ..executables import has_ros_args


def _node_class():
    from rclpy.node import Node

    from ..bridge.keys import load_key
    from ..bridge.target import TargetEmulator
    from ..bridge.target_config import TargetConfig
    from ..ros.parameters import ParameterSet
    from ..schema.plant_simulator import changes_plant, plant_params_from
    from ..schema.target_emulator import FAULTS, faults_from, SPECS

    class TargetEmulatorNode(Node):

        def __init__(self, **kwargs):
            super().__init__('target_emulator', **kwargs)
            self.params = ParameterSet(self, SPECS, self._validate, self._apply)
            v = self.params.values
            cfg = TargetConfig(host=v['host'], port=v['port'], rate_hz=v['control_rate_hz'],
                               safe_voltage=v['safe_voltage'],
                               host_timeout_s=v['host_timeout_s'], faults=faults_from(v),
                               key=load_key(v['key_file']), v_min=v['command_v_min'],
                               v_max=v['command_v_max'],
                               slew_v_per_s=v['command_slew_v_per_s'])
            try:
                self.emulator = TargetEmulator(cfg, plant_params_from(v))
            except OSError as e:
                raise ValueError(f'cannot bind {v["host"]}:{v["port"]}: {e.strerror}') from None
            self.thread = threading.Thread(target=self.emulator.run, name='target_loop',
                                           daemon=True)
            self.thread.start()
            self.get_logger().info(f'listening on {v["host"]}:{self.emulator.port} at '
                                   f'{v["control_rate_hz"]:g} Hz')

        def _validate(self, merged):
            problems = faults_from(merged).problems()
            try:
                problems += plant_params_from(merged).problems()
            except (TypeError, ValueError) as e:
                problems.append(str(e))
            return '; '.join(problems)

        def _apply(self, changed):
            v = self.params.values
            if any(k in FAULTS for k in changed):
                self.emulator.set_faults(faults_from(v))
            if changes_plant(changed):
                self.emulator.set_plant_params(plant_params_from(v))

        def destroy_node(self):
            self.emulator.stop()
            self.thread.join(2.0)
            self.emulator.close()
            return super().destroy_node()

    return TargetEmulatorNode


def main(args=None):
    argv = sys.argv[1:] if args is None else list(args)
    if argv and not has_ros_args(argv):
        from ..cli.target_emulator import main as plain_main
        sys.exit(plain_main(argv))
    from ..ros.node_runner import run_node
    run_node(_node_class(), args)


if __name__ == '__main__':
    main()

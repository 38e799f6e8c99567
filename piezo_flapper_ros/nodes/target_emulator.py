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

from .common import Param
from ..core import thesis
from ..executables import has_ros_args

RUN_SPECS = [
    Param('key_file', '', 'Path of the file holding the key shared with the bridge (mode '
          '0600, at least 32 bytes; the key itself is never a parameter)', '',
          'docs/protocol.md, Key handling', read_only=True),
    Param('host', '127.0.0.1', 'Address the target binds', '', '', read_only=True),
    Param('port', 15230, 'UDP port the target listens on', '', 'docs/protocol.md', min=0,
          max=65535, read_only=True),
    Param('control_rate_hz', 1000.0, 'Loop rate of the target', 'Hz',
          'Section 1.4: laser at 1 kHz', min=1.0, max=1e5, read_only=True),
    Param('safe_voltage', 0.0, "Piezo voltage the target's own watchdog applies", 'V',
          'Section 3.6 emergency stop', min=-20.0, max=150.0, read_only=True),
    Param('host_timeout_s', 0.2, 'No packet from the host for this long: go safe', 's', '',
          min=1e-3, max=60.0, read_only=True),
    Param('command_v_min', thesis.AMP_OUTPUT_MIN_V, "Lowest piezo voltage a command may ask "
          "for; the target refuses any below", 'V', 'Section 3.6: -20 V', min=-20.0,
          max=150.0, read_only=True),
    Param('command_v_max', thesis.AMP_OUTPUT_MAX_V, "Highest piezo voltage a command may ask "
          "for; the target refuses any above", 'V', 'Section 3.6: +150 V', min=-20.0,
          max=150.0, read_only=True),
    Param('command_slew_v_per_s', 1.0e5, "The target's own slew limit on the AO it applies",
          'V/s', "the bridge's slew_limit_v_per_s default; amplifier 1.55e6 V/s", min=1.0,
          max=thesis.AMP_SLEW_V_PER_S, read_only=True),
    Param('drop_rate', 0.0, 'Injected: probability a sample is not sent', '', '', min=0.0,
          max=1.0),
    Param('duplicate_rate', 0.0, 'Injected: probability a sample is sent twice', '', '',
          min=0.0, max=1.0),
    Param('reorder_rate', 0.0, 'Injected: probability a sample is sent after the next', '',
          '', min=0.0, max=1.0),
    Param('command_drop_rate', 0.0, 'Injected: probability a received command is thrown '
          'away', '', '', min=0.0, max=1.0),
    Param('fault_seed', 0, 'Seed of the injected faults', '', '', min=0, max=2**31 - 1,
          read_only=True),
]

_FAULTS = ('drop_rate', 'duplicate_rate', 'reorder_rate', 'command_drop_rate')


def _node_class():
    from rclpy.node import Node

    from .common import ParameterSet
    from .plant_simulator import MODEL_SPECS, plant_params_from, _PLANT_FIELDS
    from ..bridge.keys import load_key
    from ..bridge.target import TargetEmulator
    from ..bridge.target_config import FaultInjection, TargetConfig

    def faults_from(values):
        return FaultInjection(*(values[k] for k in _FAULTS), seed=values['fault_seed'])

    class TargetEmulatorNode(Node):

        def __init__(self, **kwargs):
            super().__init__('target_emulator', **kwargs)
            self.params = ParameterSet(self, MODEL_SPECS + RUN_SPECS, self._validate,
                                       self._apply)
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
            if any(k in _FAULTS for k in changed):
                self.emulator.set_faults(faults_from(v))
            if any(k in _PLANT_FIELDS or k.startswith('bouc_wen_') for k in changed):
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
    from .common import run_node
    run_node(_node_class(), args)


if __name__ == '__main__':
    main()

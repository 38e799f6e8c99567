"""pi_controller: the drive voltage for each plant step, in the operating mode chosen live.

For the measurement stamped t_k it waits for the reference stamped t_k (and, in the
feedforward modes, the compensator's output stamped t_k), then publishes `drive` stamped
t_k. Pairing by stamp, not by arrival, is what makes lockstep runs independent of load.
Modes (Section 4.3, Fig. 41): open_loop (voltage reference straight to the plant),
feedforward (compensator only), pi, pi_feedforward (the thesis's hybrid).
"""

import math

from rclpy.node import Node
from sensor_msgs.msg import JointState

from .common import (entry, InputGuard, joint_state, lockstep_publisher, lockstep_subscription,
                     MAX_DISPLACEMENT_M, MAX_VOLTAGE_V, Param, ParameterSet, run_node,
                     stamp_to_ns)
from ..core import thesis
from ..core.loop import LoopController, MODES
from ..core.pi import ANTIWINDUP, PIGains

_G = PIGains()

SPECS = [
    Param('mode', 'pi_feedforward', 'Operating mode', '', 'Section 4.3, Fig. 41',
          choices=MODES),
    Param('feedback', 'strain_gauge', 'Measurement the PI closes the loop on', '',
          'Section 3.7: the strain gauge on the APA', choices=('strain_gauge', 'laser')),
    Param('kp', _G.kp, 'Proportional gain', 'V/m', 'tuned on the model to Table 7, '
          'docs/model.md', min=0.0, max=1e9),
    Param('ki', _G.ki, 'Integral gain', 'V/(m s)', 'tuned on the model to Table 7, '
          'docs/model.md', min=0.0, max=1e13),
    Param('u_min', _G.u_min, 'Lowest drive (piezo) voltage', 'V', 'Section 3.6: -20 V',
          min=thesis.AMP_OUTPUT_MIN_V, max=thesis.AMP_OUTPUT_MAX_V),
    Param('u_max', _G.u_max, 'Highest drive (piezo) voltage', 'V', 'Section 3.6: +150 V',
          min=thesis.AMP_OUTPUT_MIN_V, max=thesis.AMP_OUTPUT_MAX_V),
    Param('antiwindup', _G.antiwindup, 'Anti-windup strategy', '',
          'control_toolbox strategies', choices=ANTIWINDUP),
    Param('tracking_time_constant', _G.tracking_time_constant,
          'Back-calculation time constant (0: kp/ki)', 's', 'control_toolbox', min=0.0,
          max=10.0),
    Param('control_rate_hz', 10000.0, 'Nominal step rate (sets the first step dt)', 'Hz', '',
          min=10.0, max=1e5, read_only=True),
]


def gains_from(values):
    return PIGains(values['kp'], values['ki'], values['u_min'], values['u_max'],
                   values['antiwindup'], values['tracking_time_constant'])


class PIControllerNode(Node):

    def __init__(self, **kwargs):
        super().__init__('pi_controller', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        self.loop = LoopController(gains_from(self.params.values), self.params['mode'])
        self.nominal_dt = 1.0 / self.params['control_rate_hz']
        self.meas = {}      # stamp ns -> feedback (m)
        self.refs = {}      # stamp ns -> (displacement m, voltage V)
        self.ffs = {}       # stamp ns -> feedforward V
        self.last_ns = None
        self.last_drive = None
        self.guard = InputGuard(self)
        self.pub = lockstep_publisher(self, JointState, 'drive')
        lockstep_subscription(self, JointState, 'measurement', self._on_measurement)
        lockstep_subscription(self, JointState, 'reference', self._on_reference)
        lockstep_subscription(self, JointState, 'feedforward', self._on_feedforward)

    def _validate(self, merged):
        return '; '.join(gains_from(merged).problems())

    def _apply(self, changed):
        self.loop.pi.set_gains(gains_from(self.params.values))
        if 'mode' in changed:
            self.loop.set_mode(changed['mode'])

    # A malformed message is refused whole and does not use up its stamp: the real
    # message for that step still counts when it comes.
    def _on_measurement(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if t_ns == self.last_ns and self.last_drive is not None:
            # The plant re-sent a stalled step: its drive was lost (e.g. the plant's
            # subscription matched us late). Answer it again; the state is not touched.
            self.pub.publish(self.last_drive)
            return
        fb = self.guard.value(entry(msg, self.params['feedback'], 'position'),
                              MAX_DISPLACEMENT_M, 'feedback')
        if math.isfinite(fb) and self.guard.stamp(t_ns, self.last_ns):
            self.meas[t_ns] = fb
            self._try_step()

    def _on_reference(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        disp = entry(msg, 'reference', 'position')
        volt = entry(msg, 'reference', 'effort')
        if math.isfinite(disp) == math.isfinite(volt):
            self.guard.reject('reference_needs_exactly_one_of_position_effort')
            return
        if math.isfinite(disp):
            ok = math.isfinite(self.guard.value(disp, MAX_DISPLACEMENT_M, 'reference'))
        else:
            ok = math.isfinite(self.guard.value(volt, MAX_VOLTAGE_V, 'reference'))
        if ok and self.guard.stamp(t_ns, self.last_ns):
            self.refs[t_ns] = (disp, volt)
            self._try_step()

    def _on_feedforward(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        v = self.guard.value(entry(msg, 'feedforward', 'effort'), MAX_VOLTAGE_V, 'feedforward')
        if math.isfinite(v) and self.guard.stamp(t_ns, self.last_ns):
            self.ffs[t_ns] = v
            self._try_step()

    def _try_step(self):
        need_ff = self.loop.mode in ('feedforward', 'pi_feedforward')
        for t_ns in sorted(self.meas):
            if t_ns not in self.refs or (need_ff and t_ns not in self.ffs):
                return
            dt = (t_ns - self.last_ns) * 1e-9 if self.last_ns is not None else self.nominal_dt
            disp, volt = self.refs[t_ns]
            try:
                u = self.loop.step(dt, ref_displacement=disp, ref_voltage=volt,
                                   feedforward=self.ffs.get(t_ns, math.nan),
                                   feedback=self.meas[t_ns])
            except ValueError as e:
                # Hold the last drive rather than stall the plant or pass a bad value on.
                self.guard.reject('step_held', str(e))
                u = self.loop.drive
            self.last_ns = t_ns
            for d in (self.meas, self.refs, self.ffs):
                for k in [k for k in d if k <= t_ns]:
                    del d[k]
            self.last_drive = joint_state(t_ns, ('drive',), effort=(u,))
            self.pub.publish(self.last_drive)


def main(args=None):
    run_node(PIControllerNode, args)


if __name__ == '__main__':
    main()

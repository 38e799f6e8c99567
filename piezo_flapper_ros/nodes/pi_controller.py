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
from .plant_simulator import LOCKSTEP_RATE_HZ, REALTIME_RATE_HZ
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
    Param('control_rate_hz', 0.0, 'Nominal step rate, sets the first step dt (0: the '
          "plant's default, 10 kHz in simulated time, 1 kHz in real time)", 'Hz',
          'plant_simulator.control_rate', min=0.0, max=1e5, read_only=True),
    Param('join_held_voltage', 'auto', 'Start from the voltage the stack holds (the first '
          'drive equals it, the integral takes up the difference): auto = in real time, '
          'and in simulated time when the stack holds more than 1 mV (a fresh simulated '
          'run starts as core.loop.simulate does)', '', 'docs/faults.md',
          choices=('auto', 'always', 'never'), read_only=True),
]

# Gains for the real-time loop at 1 kHz (the 10 kHz defaults are unstable there). Chosen
# on the linearised loop of core.tuning at 1 kHz with one extra period of delay, i.e. a
# command that missed its deadline: phase margin >= 46 deg and gain margin >= 6.2 dB at
# every operating slope (still stable with two periods); the Table 7 optimum at 1 kHz
# (kp 2.8e6, ki 3.15e9) keeps only 4 deg with one period. Without delay: 3.1 ms rise,
# no overshoot, 70 Hz bandwidth, ample for the 1 Hz tests (docs/performance.md).
# At 500 Hz, the rate the five-node graph sustains on a 2-core host, kp 5e5 and ki 5e8
# give phase margin >= 55 deg, gain margin >= 8.7 dB with one period of delay.
REALTIME_GAINS = {1000.0: {'kp': 1.0e6, 'ki': 1.5e9}, 500.0: {'kp': 5.0e5, 'ki': 5.0e8}}

# A fresh run starts with the stack at 0 V and the first drive is kp*e + ff, as in
# core.loop.simulate; a stack holding more than this is a running plant the controller
# joins, and its first drive then equals the held voltage (bumpless restart).
JOIN_THRESHOLD_V = 1e-3
# Longest step (in nominal periods) the integral advances by in one go: a real-time tick
# that ran late integrates a few periods; a restart or a cut may leave seconds.
MAX_DT_STEPS = 10


def gains_from(values):
    return PIGains(values['kp'], values['ki'], values['u_min'], values['u_max'],
                   values['antiwindup'], values['tracking_time_constant'])


class PIControllerNode(Node):

    def __init__(self, **kwargs):
        super().__init__('pi_controller', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        self.loop = LoopController(gains_from(self.params.values), self.params['mode'])
        rate = self.params['control_rate_hz']
        if rate <= 0.0:
            sim = self.get_parameter('use_sim_time').value
            rate = LOCKSTEP_RATE_HZ if sim else REALTIME_RATE_HZ
        self.nominal_dt = 1.0 / rate
        self.meas = {}      # stamp ns -> feedback (m)
        self.refs = {}      # stamp ns -> (displacement m, voltage V)
        self.ffs = {}       # stamp ns -> feedforward V
        self.last_ns = None
        self.last_drive = None
        self.v_joined = 0.0
        self.v_held = {}    # stamp ns -> piezo V, until the first step
        self.guard = InputGuard(self)
        self.pub = lockstep_publisher(self, JointState, 'drive')
        lockstep_subscription(self, JointState, 'measurement', self._on_measurement)
        lockstep_subscription(self, JointState, 'reference', self._on_reference)
        lockstep_subscription(self, JointState, 'feedforward', self._on_feedforward)

    def _validate(self, merged):
        if 0.0 < merged['control_rate_hz'] < 10.0:
            return 'control_rate_hz must be 0 (the default) or >= 10 Hz'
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
            if self.last_ns is None:
                # The voltage the stack holds at each sample: a controller joining a
                # running plant (restarted after a crash) starts from it, not with a step.
                v = entry(msg, self.params['feedback'], 'effort')
                self.v_held[t_ns] = v if math.isfinite(v) and abs(v) <= MAX_VOLTAGE_V else 0.0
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

    def _joins(self):
        rule = self.params['join_held_voltage']
        if rule != 'auto':
            return rule == 'always'
        return (not self.get_parameter('use_sim_time').value
                or abs(self.v_joined) > JOIN_THRESHOLD_V)

    def _try_step(self):
        need_ff = self.loop.mode in ('feedforward', 'pi_feedforward')
        for t_ns in sorted(self.meas):
            if t_ns not in self.meas:
                continue    # dropped below as older than a step just taken
            if t_ns not in self.refs or (need_ff and t_ns not in self.ffs):
                # Incomplete: wait for it, but not in front of a newer complete step (its
                # reference was lost in a link cut; blocking on it would stall for good).
                continue
            dt = (t_ns - self.last_ns) * 1e-9 if self.last_ns is not None else self.nominal_dt
            # A gap in the samples (a stall, a link cut, samples skipped) must not
            # integrate the error over its whole length in one step: at most MAX_DT_STEPS
            # periods (lockstep steps are exactly one period, so this never acts there).
            dt = min(dt, MAX_DT_STEPS * self.nominal_dt)
            disp, volt = self.refs[t_ns]
            if self.last_ns is None:
                self.v_joined = self.v_held.get(t_ns, 0.0)
                self.v_held = {}
                if self._joins():
                    self.loop.start_from(self.v_joined)
            try:
                u = self.loop.step(dt, ref_displacement=disp, ref_voltage=volt,
                                   feedforward=self.ffs.get(t_ns, math.nan),
                                   feedback=self.meas[t_ns])
            except ValueError as e:
                # Hold the last drive rather than stall the plant or pass a bad value on.
                self.guard.reject('step_held', str(e))
                u = self.loop.drive
            self.last_ns = t_ns
            skipped = sum(1 for k in self.meas if k < t_ns)
            if skipped:
                self.guard.reject('incomplete_step_skipped', f'{skipped} before t = {t_ns}')
            for d in (self.meas, self.refs, self.ffs):
                for k in [k for k in d if k <= t_ns]:
                    del d[k]
            self.last_drive = joint_state(t_ns, ('drive',), effort=(u,))
            self.pub.publish(self.last_drive)


def main(args=None):
    run_node(PIControllerNode, args)


if __name__ == '__main__':
    main()

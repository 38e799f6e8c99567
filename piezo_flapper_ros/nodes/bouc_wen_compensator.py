"""bouc_wen_compensator: inverse Bouc-Wen feedforward voltage for each displacement reference.

Subscribes `reference` (position, m), publishes `feedforward` stamped like the reference:
position = the displacement it inverted (m; the reference, or with `lead_periods` > 0 its
prediction that many periods ahead), effort = the voltage (V). The model's state
carries over a live parameter change, so retuning A, B, C or d does not jump the output;
a change that breaks invertibility (d > 2AB/(B+C)) is refused with that reason.

Adaptive mode (`adaptive: true`, beyond the thesis, Section 5.3): the node also subscribes
`measurement` and re-identifies A, B, C online by recursive least squares from the
measured displacement and piezo voltage (core/adaptive.py), invertibility enforced at
every update; it publishes each new estimate on `compensator_estimate`. The feedforward
for the reference stamped t_j uses exactly the measurements up to the reference
`adaptive_delay_steps` before it, whatever order the topics arrive in, so adaptive runs
stay bit-identical composed or as processes. The bouc_wen_* parameters are the seed:
setting them seeds the estimate, `adaptive_frozen` holds it, a change of
`adaptive_reset_epoch` returns it to the seed. It keeps one estimate per amplifier drive
(core/adaptive.py DriveAdaptiveInverse; the charge one seeded with A x
`adaptive_charge_factor`) and uses the one of the drive each measurement's
`charge_drive` entry reports, so the automatic drive's hand-over swaps them in step.
"""


from collections import deque
import math

from rclpy.node import Node
from sensor_msgs.msg import JointState

from ..core.adaptive import DriveAdaptiveInverse
from ..core.compensator import InverseBoucWen, ReferencePreview
from ..core.limits import MAX_DISPLACEMENT_M, MAX_VOLTAGE_V
from ..ros.guards import InputGuard, StampBound
from ..ros.joint_state import decoding
from ..ros.messages import entry, joint_state
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.qos import lockstep_publisher, lockstep_subscription
from ..schema.cdr import build
from ..schema.bouc_wen_compensator import (adaptive_settings, BW_NAMES, compensator_params,
                                           SETTING_NAMES, SPECS)
from ..schema.timing import stamp_to_ns
from ..schema.topics import (COMPENSATOR_ESTIMATE, ESTIMATE_ENTRIES, FEEDFORWARD,
                             MEASUREMENT, REFERENCE)


class BoucWenCompensator(Node):

    def __init__(self, **kwargs):
        super().__init__('bouc_wen_compensator', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        v = self.params.values
        self.inverse = self._make_inverse(v)
        self.preview = ReferencePreview(v['lead_periods'])
        self.last_ns = None
        self.sent = {}          # stamp ns -> feedforward message, the last few
        self.bound = StampBound(self, self.get_parameter('use_sim_time').value,
                                self.params['max_stamp_lead_s'])
        self.guard = InputGuard(self, diagnostics=True)
        self.pub = lockstep_publisher(self, JointState, FEEDFORWARD)
        # Adaptive mode: measurements wait here until a feedforward may use them.
        self.meas = {}          # stamp ns -> (piezo V, displacement m)
        self.observed_ns = None
        self.ref_stamps = deque(maxlen=v['adaptive_delay_steps'] + 1)
        self.waiting = []       # (stamp ns, displacement m) references held for their data
        # Deep and reliable as the loop's topics: a depth of 10 lost estimates to a
        # collector that lagged 10 rows (a composed-vs-processes comparison failed so).
        self.estimate_pub = lockstep_publisher(self, JointState, COMPENSATOR_ESTIMATE)
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        sim = self.bound.sim_time
        lockstep_subscription(self, JointState, REFERENCE, decoding(
            self._on_reference if sim else self._on_reference_info, self.guard.reject,
            not sim), raw=True)
        # Only an adaptive compensator needs the measurement: the fixed one costs the
        # lockstep loop no extra delivery per step.
        self.meas_sub = None
        if v['adaptive']:
            self._subscribe_measurement()

    def _subscribe_measurement(self):
        if self.meas_sub is None:
            self.meas_sub = lockstep_subscription(
                self, JointState, MEASUREMENT,
                decoding(self._on_measurement, self.guard.reject), raw=True)

    def _make_inverse(self, v):
        if v['adaptive']:
            inv = DriveAdaptiveInverse(compensator_params(v), v['stroke_gain'], v['v_min'],
                                       v['v_max'], adaptive_settings(v),
                                       v['adaptive_charge_factor'])
            inv.freeze(v['adaptive_frozen'])
            return inv
        return InverseBoucWen(compensator_params(v), v['stroke_gain'], v['v_min'],
                              v['v_max'])

    def _validate(self, merged):
        if merged['v_min'] >= merged['v_max']:
            return f'v_min must be below v_max (got {merged["v_min"]} >= {merged["v_max"]})'
        if merged['adaptive'] and merged['bouc_wen_n'] != 1.0:
            return 'adaptive needs bouc_wen_n = 1 (the update is linear in A, B, C only then)'
        bad = adaptive_settings(merged).problems()
        if bad:
            return '; '.join(bad)
        return compensator_params(merged).invertibility_problem()

    def _apply(self, changed):
        v = self.params.values
        inv = self.inverse
        adaptive = isinstance(inv, DriveAdaptiveInverse)
        if v['adaptive'] != adaptive:
            # Switched live: the new compensator takes over the old one's state (v, h).
            new = self._make_inverse(v)
            new.reset(inv.v, inv.h)
            if v['adaptive']:
                self._subscribe_measurement()
            self.inverse = inv = new
            self._report_estimate(self.observed_ns)
        elif adaptive:
            if any(n in changed for n in BW_NAMES):
                inv.seed_estimate(compensator_params(v))
            if 'adaptive_reset_epoch' in changed:
                inv.reset_estimate()
            if 'adaptive_reset_epoch' in changed or any(n in changed for n in BW_NAMES):
                self._report_estimate(self.observed_ns)
            if 'adaptive_frozen' in changed:
                inv.freeze(v['adaptive_frozen'])
            if any(n in changed for n in SETTING_NAMES):
                inv.set_settings(adaptive_settings(v))
        else:
            # Bumpless: a new d or stroke_gain re-bases the state (no step in the drive).
            inv.rebase(compensator_params(v), v['stroke_gain'])
        inv.set_limits(v['stroke_gain'], v['v_min'], v['v_max'])
        self.preview.lead = v['lead_periods']

    @property
    def adaptive(self):
        return isinstance(self.inverse, DriveAdaptiveInverse)

    def _on_measurement(self, msg):
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.observed_ns is not None and t_ns <= self.observed_ns or t_ns in self.meas:
            return      # a re-sent step, or one already used
        name = self.params['adaptive_feedback']
        y = self.guard.value(entry(msg, name, 'position'), MAX_DISPLACEMENT_M, 'measurement')
        v = self.guard.value(entry(msg, name, 'effort'), MAX_VOLTAGE_V, 'measurement')
        if not (math.isfinite(y) and math.isfinite(v)):
            return
        # The amplifier drive the stack was on (plant_simulator; absent: voltage).
        charge = entry(msg, 'charge_drive', 'position') == 1.0
        self.meas[t_ns] = (v, y, 'charge' if charge else 'voltage')
        if len(self.meas) > 10000:      # not adaptive, or no reference: keep it bounded
            del self.meas[min(self.meas)]
        self._serve_waiting()

    def _observe_until(self, t_ns):
        """Feed the estimator every held measurement stamped at or before t_ns, in order."""
        for k in sorted(m for m in self.meas if m <= t_ns):
            v, y, drive = self.meas.pop(k)
            if self.adaptive:
                dt = (k - self.observed_ns) * 1e-9 if self.observed_ns is not None else None
                switched = self.inverse.set_drive(drive)
                if self.inverse.observe(v, y, dt) or switched:
                    self._report_estimate(k)
            self.observed_ns = k

    def _report_estimate(self, t_ns):
        if not self.adaptive or t_ns is None:
            return
        p = self.inverse.estimator.params
        self.estimate_pub.publish(joint_state(
            t_ns, ESTIMATE_ENTRIES, (p.A, p.B, p.C, p.d)))

    def _on_reference_info(self, msg, info):
        self._on_reference(msg, info.get('source_timestamp') or None)

    def _on_reference(self, msg, published_ns=None):
        t_ns = stamp_to_ns(msg.header.stamp)
        if t_ns in self.sent:
            # A re-sent step (the plant re-sends a stalled one and the reference generator
            # follows): answer it again, e.g. for a controller that matched us late.
            self.pub.publish(self.sent[t_ns].cdr)
            return
        # Bounded by the plant's time as its references show it (lockstep: the /clock): a
        # forged reference ahead would make every real one look old (issue 22).
        if not self.guard.stamp(t_ns, self.last_ns, self.bound, published_ns):
            return
        volt = entry(msg, 'reference', 'effort')
        disp = entry(msg, 'reference', 'position')
        if math.isfinite(volt):
            if math.isfinite(disp):
                self.guard.reject('reference_needs_exactly_one_of_position_effort')
            return      # a voltage reference (open loop): nothing to invert
        y = self.guard.value(disp, MAX_DISPLACEMENT_M, 'reference')
        if not math.isfinite(y):
            return      # refused whole; the real reference for this step still counts
        self.last_ns = t_ns
        self.bound.observe(t_ns, published_ns)
        self.ref_stamps.append(t_ns)
        # The measurement this step's feedforward may use up to (none for the first).
        need = self.ref_stamps[0] if len(self.ref_stamps) == self.ref_stamps.maxlen else None
        self.waiting.append((t_ns, y, need))
        self._serve_waiting()

    def _serve_waiting(self):
        while self.waiting:
            t_ns, y, need = self.waiting[0]
            if self.adaptive and need is not None:
                have = max(self.meas, default=self.observed_ns)
                if have is None or have < need:
                    return      # its data is not here yet
                self._observe_until(need)
            elif not self.adaptive and self.meas:
                self.meas.clear()
            self.waiting.pop(0)
            self._send(t_ns, y)

    def _send(self, t_ns, y):
        y = self.preview.step(y)
        v = self.inverse.step(y)
        msg = build(t_ns, ('feedforward',), (y,), (v,))    # CDR bytes: ros/joint_state.py
        self.sent[t_ns] = msg
        if len(self.sent) > 16:       # more than any lookahead: the oldest can go
            del self.sent[min(self.sent)]
        self.pub.publish(msg.cdr)


def main(args=None):
    run_node(BoucWenCompensator, args)


if __name__ == '__main__':
    main()

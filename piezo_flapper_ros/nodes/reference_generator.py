"""reference_generator: the displacement (or voltage) reference, one sample per control step.

Driven by the plant's `measurement`: for the sample stamped t_k it publishes the reference
for t_k (if not sent yet) and for the next `lookahead_steps` steps, so the reference and
the compensator's feedforward are already at the controller when the next measurement
arrives (a step then needs only the two hops plant → controller → plant). Time counts
from 0 in simulated time, from the run's first sample on the wall clock (the measurement's
`run_time` tells it, so a restarted generator goes on with the same waveform). With
`start_s` the waveform starts that late and the reference holds its start value before.
With `min_subscribers` the first reference waits until that many subscribers are matched
to this publisher: a subscriber that matched late (the analyzer, whose cycle 0 would
lack its start) loses nothing, and the plant's re-send of the unanswered first step
starts the run.
"""


import math

from rclpy.node import Node
from sensor_msgs.msg import JointState

from ..core.limits import MAX_DISPLACEMENT_M
from ..ros.guards import InputGuard, StampBound
from ..ros.joint_state import decoding
from ..ros.messages import entry, run_origin_ns
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.qos import lockstep_publisher, lockstep_subscription
from ..schema.cdr import build
from ..schema.reference_generator import reach_problem, reference_from, SPECS
from ..schema.timing import default_rate_hz, stamp_to_ns
from ..schema.topics import MEASUREMENT, REFERENCE


class ReferenceGenerator(Node):

    def __init__(self, **kwargs):
        super().__init__('reference_generator', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        self.reference = reference_from(self.params.values)
        rate = default_rate_hz(self.params['control_rate_hz'],
                               self.get_parameter('use_sim_time').value)
        self.step_ns = int(round(1e9 / rate))
        self.lookahead_ns = self.step_ns * self.params['lookahead_steps']
        self.t0_ns = None
        self.last_sent_ns = None
        self.last_meas_ns = None
        self.sent = {}          # stamp ns -> message, the last two, for re-sending
        self.waiting_logged = False
        sim = self.get_parameter('use_sim_time').value
        self.bound = StampBound(self, sim, self.params['max_stamp_lead_s'])
        self.guard = InputGuard(self, diagnostics=True)
        self.pub = lockstep_publisher(self, JointState, REFERENCE)
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        lockstep_subscription(self, JointState, MEASUREMENT, decoding(
            self._on_measurement if sim else self._on_measurement_info, self.guard.reject,
            not sim), raw=True)

    def _validate(self, merged):
        if 0.0 < merged['control_rate_hz'] < 10.0:
            return 'control_rate_hz must be 0 (the default) or >= 10 Hz'
        try:
            reference_from(merged)
        except (ValueError, TypeError) as e:
            return str(e)
        return reach_problem(merged)

    def _apply(self, changed):
        self.reference = reference_from(self.params.values)

    def _message(self, t_ns):
        t = (t_ns - self.t0_ns) * 1e-9 - self.params['start_s']
        value = float(self.reference.value(max(t, 0.0)))
        # CDR bytes with their fields, no JointState built per step (ros/joint_state.py).
        if self.reference.unit == 'm':
            return build(t_ns, ('reference',), position=(value,))
        return build(t_ns, ('reference',), effort=(value,))

    def _publish(self, t_ns):
        msg = self._message(t_ns)
        self.pub.publish(msg.cdr)
        self.last_sent_ns = t_ns
        self.sent[t_ns] = msg
        for k in [k for k in self.sent if k < t_ns - self.lookahead_ns]:
            del self.sent[k]

    def _on_measurement_info(self, msg, info):
        self._on_measurement(msg, info.get('source_timestamp') or None)

    def _on_measurement(self, msg, published_ns=None):
        t_ns = stamp_to_ns(msg.header.stamp)
        # Only a well-formed plant sample may pace the reference.
        for name in ('strain_gauge', 'laser'):
            if not math.isfinite(self.guard.value(entry(msg, name, 'position'),
                                                  MAX_DISPLACEMENT_M, 'measurement')):
                return
        if not self.guard.stamp(t_ns, None, self.bound, published_ns):
            return
        self.bound.observe(t_ns, published_ns)
        if self.last_sent_ns is None:
            matched, wanted = self.pub.get_subscription_count(), self.params['min_subscribers']
            if matched < wanted:
                if not self.waiting_logged:
                    self.get_logger().info(f'first reference held: {matched} of '
                                           f'{wanted} subscribers matched (min_subscribers)')
                    self.waiting_logged = True
                return
        if self.t0_ns is None:
            self.t0_ns = run_origin_ns(msg, t_ns, self.get_parameter('use_sim_time').value)
        if t_ns < self.t0_ns:
            self.guard.reject('stamp_before_start')
            return
        if self.last_meas_ns is not None and t_ns <= self.last_meas_ns:
            # The plant re-sent a stalled step (e.g. a subscriber that matched late):
            # send what it needs again; the controller pairs by stamp, so this is harmless.
            # Or a sample after a forged one stamped ahead (within max_stamp_lead_s): the
            # waveform is a function of the stamp, so its steps are sent as if in order.
            for ahead in range(t_ns, t_ns + self.lookahead_ns + 1, self.step_ns):
                msg = self.sent.get(ahead)
                self.pub.publish((msg if msg is not None else self._message(ahead)).cdr)
            return
        self.last_meas_ns = t_ns
        for ahead in range(t_ns, t_ns + self.lookahead_ns + 1, self.step_ns):
            if self.last_sent_ns is None or ahead > self.last_sent_ns:
                self._publish(ahead)


def main(args=None):
    run_node(ReferenceGenerator, args)


if __name__ == '__main__':
    main()

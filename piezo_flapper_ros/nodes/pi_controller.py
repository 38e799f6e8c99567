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

from ..core.limits import MAX_DISPLACEMENT_M, MAX_VOLTAGE_V
from ..core.loop import LoopController, StampedLoop
from ..ros.guards import InputGuard, StampBound, StampBuffer
from ..ros.joint_state import decoding
from ..ros.messages import entry
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.qos import lockstep_publisher, lockstep_subscription
from ..schema.cdr import build
from ..schema.pi_controller import FEEDFORWARD_MODES, gains_from, REACH_M, REACH_V, SPECS
from ..schema.timing import default_rate_hz, stamp_to_ns
from ..schema.topics import DRIVE, FEEDFORWARD, MEASUREMENT, REFERENCE


class PIControllerNode(Node):

    def __init__(self, **kwargs):
        super().__init__('pi_controller', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        self.loop = LoopController(gains_from(self.params.values), self.params['mode'])
        self.sim_time = self.get_parameter('use_sim_time').value
        rate = default_rate_hz(self.params['control_rate_hz'], self.sim_time)
        rule = self.params['join_held_voltage']
        if rule == 'auto':
            # A fresh simulated run starts as core.loop.simulate does; in real time the
            # controller always joins what the stack holds.
            rule = 'held' if self.sim_time else 'always'
        self.stepper = StampedLoop(self.loop, 1.0 / rate, rule, self.params['join_ramp_s'])
        # Bounded, sorted by stamp: a flood of stamps that never pair (forged, or a peer
        # gone) costs O(log n) a message and at most pending_steps entries each.
        size = self.params['pending_steps']
        self.meas = StampBuffer(size)      # stamp ns -> feedback (m)
        self.refs = StampBuffer(size)      # stamp ns -> (displacement m, voltage V)
        self.ffs = StampBuffer(size)       # stamp ns -> feedforward V
        self.v_meas = StampBuffer(size)    # stamp ns -> the stack's voltage (V), joining
        self.last_drive = None
        self.bound = StampBound(self, self.sim_time, self.params['max_stamp_lead_s'])
        self.guard = InputGuard(self, diagnostics=True)
        self.pub = lockstep_publisher(self, JointState, DRIVE)
        # Real time: with the message info, for the time each message was published.
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        info = not self.sim_time
        for topic, plain, with_info in (
                (MEASUREMENT, self._on_measurement, self._on_measurement_info),
                (REFERENCE, self._on_reference, self._on_reference_info),
                (FEEDFORWARD, self._on_feedforward, self._on_feedforward_info)):
            lockstep_subscription(self, JointState, topic, decoding(
                with_info if info else plain, self.guard.reject, info), raw=True)

    def _validate(self, merged):
        if 0.0 < merged['control_rate_hz'] < 10.0:
            return 'control_rate_hz must be 0 (the default) or >= 10 Hz'
        return '; '.join(gains_from(merged).problems())

    def _apply(self, changed):
        self.loop.pi.set_gains(gains_from(self.params.values))
        self.stepper.ramp_s = self.params['join_ramp_s']
        if 'mode' in changed:
            self.loop.set_mode(changed['mode'])
            # Steps waiting for a feedforward may be complete without it now.
            for t_ns in list(self.meas.keys):
                self._try_step(t_ns)

    def _on_measurement_info(self, msg, info):
        self._on_measurement(msg, info.get('source_timestamp') or None)

    def _on_reference_info(self, msg, info):
        self._on_reference(msg, info.get('source_timestamp') or None)

    def _on_feedforward_info(self, msg, info):
        self._on_feedforward(msg, info.get('source_timestamp') or None)

    # A malformed message is refused whole and does not use up its stamp: the real
    # message for that step still counts when it comes.
    def _on_measurement(self, msg, published_ns=None):
        t_ns = stamp_to_ns(msg.header.stamp)
        if t_ns == self.stepper.last_ns and self.last_drive is not None:
            # The plant re-sent a stalled step: its drive was lost (e.g. the plant's
            # subscription matched us late). Answer it again; the state is not touched.
            self.pub.publish(self.last_drive.cdr)
            return
        max_age = self.params['max_sample_age_s']
        if max_age > 0.0 and not self.sim_time:
            # Measured (docs/faults.md): a controller restarted into a running real-time
            # graph was handed samples up to 1.9 s old, queued while it started; answered
            # in order, every drive is stale at the plant and it falls further behind.
            # The age counts from when the sample was published, not from its stamp: a
            # target's clock (hardware_bridge stamps epoch + seq x period) falls behind
            # the host's by every tick it overran, and that is no backlog here.
            now = self.get_clock().now().nanoseconds
            age = now - (published_ns if published_ns is not None else t_ns)
            if age > max_age * 1e9:
                self.guard.reject('stale_sample_skipped', f'{age * 1e-6:.1f} ms old')
                return
        fb = self.guard.value(entry(msg, self.params['feedback'], 'position'),
                              MAX_DISPLACEMENT_M, 'feedback')
        if math.isfinite(fb) and self._stamp_ok(t_ns, published_ns):
            self.bound.observe(t_ns, published_ns)
            self._hold(self.meas, t_ns, fb)
            if self.stepper.needs_stack_voltage:
                # The voltage the stack holds: a controller joining a running plant
                # (restarted after a crash) starts from it, and follows it while it ramps.
                v = entry(msg, self.params['feedback'], 'effort')
                self.v_meas.put(t_ns, v if math.isfinite(v) and abs(v) <= MAX_VOLTAGE_V
                                else math.nan)
            self._try_step(t_ns)

    def _queued_too_long(self, published_ns, kind):
        # Real time: the references and feedforwards queued while a restarted controller
        # started would overfill the pairing buffer behind the fresh measurements
        # (docs/faults.md). They lead their measurement by at most max_stamp_lead_s.
        max_age = self.params['max_sample_age_s']
        if self.sim_time or max_age <= 0.0 or published_ns is None:
            return False
        age = self.get_clock().now().nanoseconds - published_ns
        if age <= (max_age + self.params['max_stamp_lead_s']) * 1e9:
            return False
        self.guard.reject(kind, lambda: f'{age * 1e-6:.1f} ms old')
        return True

    def _stamp_ok(self, t_ns, published_ns):
        return self.guard.stamp(t_ns, self.stepper.last_ns, self.bound, published_ns)

    def _hold(self, buffer, t_ns, value):
        if buffer.put(t_ns, value):
            self.guard.reject('pending_dropped', f'more than {buffer.size} steps waiting')

    def _reference_reach(self, disp, volt):
        """Refuse, as a fault on diagnostics, a reference the stack cannot follow."""
        if math.isfinite(disp) and abs(disp) > REACH_M:
            what = f'{disp:g} m beyond the free stroke +-{REACH_M:g} m (Table 6)'
        elif math.isfinite(volt) and not REACH_V[0] <= volt <= REACH_V[1]:
            what = (f'{volt:g} V outside the amplifier range [{REACH_V[0]:g}, '
                    f'{REACH_V[1]:g}] V (Section 3.6)')
        else:
            return True
        self.guard.fail('reference_beyond_reach', f'reference refused: {what}')
        return False

    def _on_reference(self, msg, published_ns=None):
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
        # Also beyond what the stack can do, whoever published it: a fault on diagnostics.
        ok = self._reference_reach(disp, volt) and ok
        if self._queued_too_long(published_ns, 'stale_reference_skipped'):
            return
        if ok and self._stamp_ok(t_ns, published_ns):
            self._hold(self.refs, t_ns, (disp, volt))
            self._try_step(t_ns)

    def _on_feedforward(self, msg, published_ns=None):
        t_ns = stamp_to_ns(msg.header.stamp)
        last = self.stepper.last_ns
        if self.loop.mode not in FEEDFORWARD_MODES and last is not None and t_ns <= last:
            # pi / open_loop step without it, so the compensator's answer often comes
            # after its step: expected, counted, not warned about (issue 21).
            self.guard.count('feedforward_unused')
            return
        if self._queued_too_long(published_ns, 'stale_feedforward_skipped'):
            return
        v = self.guard.value(entry(msg, 'feedforward', 'effort'), MAX_VOLTAGE_V, 'feedforward')
        if math.isfinite(v) and self._stamp_ok(t_ns, published_ns):
            self._hold(self.ffs, t_ns, v)
            self._try_step(t_ns)

    def _try_step(self, t_ns):
        # Only the stamp that just got a part can have become complete: every other held
        # step is still waiting (a complete one is stepped when it completes).
        need_ff = self.loop.mode in FEEDFORWARD_MODES
        if t_ns not in self.meas or t_ns not in self.refs or (need_ff and t_ns not in self.ffs):
            # Incomplete: wait for it, but not in front of a newer complete step (its
            # reference was lost in a link cut; blocking on it would stall for good).
            return
        disp, volt = self.refs.get(t_ns)
        rejoins = self.stepper.rejoins
        try:
            u = self.stepper.step(t_ns, self.meas.get(t_ns), self.v_meas.get(t_ns, math.nan),
                                  ref_displacement=disp, ref_voltage=volt,
                                  feedforward=self.ffs.get(t_ns, math.nan))
        except ValueError as e:
            # Hold the last drive rather than stall the plant or pass a bad value on.
            self.guard.reject('step_held', str(e))
            u = self.loop.drive
        if rejoins == 0 and self.stepper.rejoins:
            v_now, drive = self.stepper.rejoined_from
            self.get_logger().info(
                f'the stack holds {v_now:.3f} V, not our last drive {drive:.3f} V: '
                'joining again until it follows')
        skipped = self.meas.count_before(t_ns)
        if skipped:
            self.guard.reject('incomplete_step_skipped', f'{skipped} before t = {t_ns}')
        if self.guard.fault and math.isfinite(u):
            self.guard.clear_fault()
        for d in (self.meas, self.refs, self.ffs, self.v_meas):
            d.drop_through(t_ns)
        # As CDR bytes: no JointState built per step (ros/joint_state.py).
        self.last_drive = build(t_ns, ('drive',), effort=(u,))
        self.pub.publish(self.last_drive.cdr)


def main(args=None):
    run_node(PIControllerNode, args)


if __name__ == '__main__':
    main()

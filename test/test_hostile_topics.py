"""Hostile publishers on the loop's topics: stamps ahead of the plant, floods, references.

Issue 22: three messages (measurement, reference, feedforward) stamped 0.5 s ahead were
stepped and moved the controller's last stamp ahead, so every real sample after them was
refused and the plant went to its safe state; a flood of future-stamped measurements
filled the controller's pairing dicts, re-sorted on every message, and the plant stayed
in command timeout long after it ended. The nodes here run in this process and are fed
by hand (no graph), so each case is checked on the nodes' own records.
"""

import math

import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from piezo_flapper_ros.ros.guards import StampBound, StampBuffer
from piezo_flapper_ros.ros.messages import joint_state
from piezo_flapper_ros.schema.timing import (MAX_FUTURE_NS, STAMP_DRIFT, STAMP_HORIZON_S,
                                             STAMP_LEAD_S)
from piezo_flapper_ros.schema.cdr import decode

DT_NS = 100_000             # 10 kHz lockstep step
LEAD_NS = int(STAMP_LEAD_S * 1e9)
Y = 5e-6                    # a displacement within the stroke (m)


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c)
    yield c
    rclpy.try_shutdown(context=c)


def meas(t_ns, y=Y, v=0.0):
    return joint_state(t_ns, ('strain_gauge', 'laser'), (y, y), (v, v))


def ref(t_ns, y=Y):
    return joint_state(t_ns, ('reference',), position=(y,))


def ff(t_ns, v=10.0):
    return joint_state(t_ns, ('feedforward',), effort=(v,))


def controller(ctx, sim_time, **params):
    from piezo_flapper_ros.nodes.pi_controller import PIControllerNode
    over = [Parameter('use_sim_time', value=sim_time)]
    over += [Parameter(k, value=v) for k, v in params.items()]
    return PIControllerNode(context=ctx, parameter_overrides=over)


def step(node, t_ns, src=None):
    node._on_measurement(meas(t_ns), src)
    node._on_reference(ref(t_ns), src)
    node._on_feedforward(ff(t_ns), src)


def test_forged_triple_ahead_of_the_lockstep_clock_is_refused_and_the_loop_goes_on(ctx):
    node = controller(ctx, True)
    try:
        for k in range(5):
            step(node, k * DT_NS)
        assert node.stepper.last_ns == 4 * DT_NS
        # The attack: a whole step stamped 0.5 s ahead (within the old 1 s bound).
        # The simulated clock reads 0 here (no /clock): the plant's time is 0.4 ms, and
        # 0.5 s is far beyond its lead.
        forged = 4 * DT_NS + 500_000_000
        for _ in range(3):
            step(node, forged)
        counts = dict(node.guard.counts)
        # Each of the 3 x 3 messages refused as ahead of the plant, none stepped.
        assert counts.get('stamp_in_future') == 9, counts
        assert node.stepper.last_ns == 4 * DT_NS
        # The real steps after it are taken, each answered with a drive of its stamp.
        for k in range(5, 10):
            step(node, k * DT_NS)
            assert node.last_drive.header.stamp.nanosec == k * DT_NS
        assert node.stepper.last_ns == 9 * DT_NS
        # Within the lead a forgery cannot be told from the plant: it costs at most
        # max_stamp_lead_s of plant time (real steps up to it refused), never more.
        near = LEAD_NS
        step(node, near)
        assert node.stepper.last_ns == near
        step(node, 10 * DT_NS)
        assert node.guard.counts['stamp_not_after_last'] == 3
    finally:
        node.destroy_node()


def test_a_flood_of_unpaired_stamps_stays_bounded_and_costs_no_sort(ctx):
    # Real time, target stamps 0.3 s ahead of the host (a drifted target: allowed for the
    # first sample, MAX_FUTURE_NS), each sample's publication time given as the middleware
    # would (source timestamp). Age check off: the publication times here are synthetic.
    node = controller(ctx, False, max_sample_age_s=0.0, pending_steps=64)
    try:
        now = node.get_clock().now().nanoseconds
        lead = 300_000_000
        assert lead < MAX_FUTURE_NS
        dt = 1_000_000
        # The target has run past the bound's learning horizon (StampBound: before it, a
        # stamp near the node's clock passes too, and this test's synthetic times fall
        # behind the node's clock as it runs).
        learnt = int(STAMP_HORIZON_S * 1e9) + 10 * dt
        for k in range(0, learnt, 10 * dt):
            step(node, now + lead + k - learnt, now + k - learnt)
        for k in range(3):
            step(node, now + lead + k * dt, now + k * dt)
        assert node.stepper.last_ns == now + lead + 2 * dt
        # A flood of measurements nobody answers (no reference): within the lead, so
        # accepted and held, but never more than pending_steps of them.
        base = now + lead + 3 * dt
        for k in range(20000):
            node._on_measurement(meas(base + k * 1000), now + 3 * dt)
        assert len(node.meas) == 64
        assert node.meas.keys == sorted(node.meas.keys)
        dropped = node.guard.counts['pending_dropped']
        # Of 20000 stamps 1 us apart, the 10001 within the 10 ms lead were held (then all
        # but the last 64 dropped); the rest refused as ahead of the plant.
        within = LEAD_NS // 1000 + 1
        assert dropped == within - 64, node.guard.counts
        assert node.guard.counts['stamp_in_future'] == 20000 - within
        # The flood pushed the plant's time no further than the drift allows: a sample
        # 0.5 s beyond the target's lead is still refused.
        node._on_measurement(meas(base + 500_000_000), now + 3 * dt)
        assert node.guard.counts['stamp_in_future'] == 20000 - within + 1
        # The real loop goes on: its next step (after the flood's held stamps) is taken.
        t = base + 20 * dt
        step(node, t, now + 23 * dt)
        assert node.stepper.last_ns == t
        assert len(node.meas) == 0
    finally:
        node.destroy_node()


def test_realtime_bound_follows_a_drifting_target_but_not_a_forger(ctx):
    # A target 100 ppm fast (above a crystal's tolerance) over 200 s at 1 kHz, sampled
    # every 10 ms: its lead over the host grows to 20 ms, twice max_stamp_lead_s, and
    # every sample is accepted (the bound takes the lead in at up to STAMP_DRIFT).
    node = controller(ctx, False, max_sample_age_s=0.0)
    try:
        t0 = node.get_clock().now().nanoseconds
        refused = 0
        for k in range(20000):
            src = t0 + k * 10_000_000
            stamp = src + int(1e-4 * k * 10_000_000)
            before = node.guard.counts.get('stamp_in_future', 0)
            step(node, stamp, src)
            refused += node.guard.counts.get('stamp_in_future', 0) - before
            if k % 1000 == 500:
                # A forger 20 ms beyond the target's lead now: refused (measurement,
                # reference and feedforward alike), the loop untouched.
                last = node.stepper.last_ns
                step(node, stamp + 20_000_000, src)
                assert node.stepper.last_ns == last
        assert stamp - src > 1.9 * STAMP_LEAD_S     # the target's lead at the end
        assert 1e-4 < STAMP_DRIFT
        assert refused == 0, node.guard.counts      # no real sample refused
        assert node.guard.counts['stamp_in_future'] == 3 * 20     # every forged one
    finally:
        node.destroy_node()


def test_realtime_bound_survives_a_stalled_publisher_catching_up(ctx):
    # 1 kHz, the publisher stalled 300 ms at sample 100, then draining its backlog at
    # 0.2 ms a sample: 300 samples published late (a lower lead), then on time again.
    # With the lead kept over 64 samples (issue 22's first bound) the backlog pushed the
    # true lead out and every sample after the catch-up was refused (the bridge run of
    # test_hardware_bridge: 1620 of 2501 intervals without their drive); kept over
    # STAMP_HORIZON_S of publication time, none is, and a forger is still refused.
    node = controller(ctx, False, max_sample_age_s=0.0)
    try:
        t0 = node.get_clock().now().nanoseconds
        lead, dt = 5_000_000, 1_000_000
        assert 0.3 < STAMP_HORIZON_S
        pub = t0
        for k in range(1000):
            due = t0 + k * dt
            pub = due + 300_000_000 if k == 100 else max(due, pub + 200_000)
            step(node, t0 + lead + k * dt, pub)
            assert node.stepper.last_ns == t0 + lead + k * dt, (k, node.guard.counts)
        assert 'stamp_in_future' not in node.guard.counts
        last = node.stepper.last_ns
        step(node, last + 20_000_000, pub)      # 20 ms beyond the lead: refused
        assert node.stepper.last_ns == last
        assert node.guard.counts['stamp_in_future'] == 3
    finally:
        node.destroy_node()


class _Clock:
    """A node's clock for StampBound alone: `ns` moves only when a test moves it."""

    def __init__(self, ns):
        self.nanoseconds = ns

    def get_clock(self):
        return self

    def now(self):
        return self


def _accepted(bound, t_ns, src_ns):
    if bound.excess(t_ns, src_ns) > 0:
        return False
    bound.observe(t_ns, src_ns)
    return True


def test_realtime_bound_learns_the_lead_after_a_late_start():
    # The soak at e0d3014: the reference generator's first references, on a starved host,
    # were published ~0.3 s after their stamps, then on time. The bound kept the late
    # start's lead and refused every later reference for good: the compensator answered
    # 6 of 2501 samples. Now the first STAMP_HORIZON_S of publication time also passes a
    # stamp within max_stamp_lead_s of the node's clock and learns its lead.
    t0, dt, late = 10**18, 2_000_000, 300_000_000
    clock = _Clock(t0)
    bound = StampBound(clock, False)
    for k in range(3000):                       # 6 s at 500 Hz, the host clock keeping up
        stamp = t0 + k * dt
        clock.nanoseconds = stamp + (late if k < 20 else 100_000)
        assert _accepted(bound, stamp + 2 * dt, clock.nanoseconds), k
    # Learnt: 20 ms beyond the plant's lead is refused at once, within it accepted.
    assert not _accepted(bound, stamp + 20_000_000, clock.nanoseconds)
    assert _accepted(bound, stamp + 3 * dt, clock.nanoseconds)


def test_realtime_bound_learning_does_not_let_a_forger_ahead_of_the_clock_in():
    # While the lead is learnt a stamp passes on the node's clock only within
    # max_stamp_lead_s of it: one 20 ms beyond both the clock and the plant's lead is
    # refused, and the learnt lead stays the plant's.
    t0, dt = 10**18, 1_000_000
    clock = _Clock(t0)
    bound = StampBound(clock, False)
    for k in range(500):
        clock.nanoseconds = t0 + k * dt
        assert _accepted(bound, clock.nanoseconds + 2 * dt, clock.nanoseconds)
        if k % 100 == 50:
            assert not _accepted(bound, clock.nanoseconds + 2 * dt + 20_000_000,
                                 clock.nanoseconds)
    assert bound.leads[0][1] == 2 * dt


def test_reference_beyond_the_stack_is_refused_as_a_fault_on_diagnostics(ctx):
    node = controller(ctx, True)
    seen = []
    node.guard.diag_pub.publish = seen.append
    try:
        step(node, 0)
        # A hostile publisher's 1 m reference (the issue's), then 100 um (beyond the
        # 82 um free stroke of Table 6 but within the 1 mm data limit).
        node._on_measurement(meas(DT_NS))
        node._on_reference(ref(DT_NS, 1.0))
        node._on_reference(ref(DT_NS, 100e-6))
        node._on_feedforward(ff(DT_NS))
        assert node.stepper.last_ns == 0
        assert node.guard.counts['reference_out_of_range'] == 1    # 1 m: not data either
        assert node.guard.counts['reference_beyond_reach'] == 2
        assert node.guard.fault.startswith('reference refused: 0.0001 m beyond')
        # A voltage reference outside -20...+150 V (Section 3.6) too.
        node._on_reference(joint_state(DT_NS, ('reference',), effort=(200.0,)))
        assert node.guard.counts['reference_beyond_reach'] == 3
        # The first went on diagnostics at once, as an ERROR with the counts.
        errors = [s for a in seen for s in a.status if s.level == b'\x02']
        assert errors and errors[0].message.startswith('reference refused: 1 m'), seen
        values = {kv.key: kv.value for kv in errors[0].values}
        assert values['reference_beyond_reach'] == '1'
        # The real reference for that step still pairs, and the fault clears with it.
        node._on_reference(ref(DT_NS))
        assert node.stepper.last_ns == DT_NS
        assert node.guard.fault == ''
        assert seen[-1].status[0].level == b'\x01'     # WARN: refusals counted, no fault
    finally:
        node.destroy_node()


def test_forged_measurement_ahead_does_not_stop_the_reference_generator(ctx):
    from piezo_flapper_ros.nodes.reference_generator import ReferenceGenerator
    node = ReferenceGenerator(context=ctx, parameter_overrides=[
        Parameter('use_sim_time', value=True)])
    sent = []
    node.pub.publish = sent.append
    try:
        node._on_measurement(meas(0))
        node._on_measurement(meas(DT_NS))
        node._on_measurement(meas(DT_NS + 500_000_000))     # 0.5 s ahead: refused
        assert node.guard.counts['stamp_in_future'] == 1
        assert node.last_meas_ns == DT_NS
        # One within the lead is taken; the real sample after it still gets every step
        # of reference it needs (the waveform is a function of the stamp).
        near = DT_NS + 50 * DT_NS
        node._on_measurement(meas(near))
        sent.clear()
        node._on_measurement(meas(2 * DT_NS))
        # Published as CDR bytes (ros/joint_state.py): read back with its decoder.
        stamps = {decode(m).stamp_ns for m in sent}
        assert {2 * DT_NS, 3 * DT_NS, 4 * DT_NS} <= stamps, sorted(stamps)
    finally:
        node.destroy_node()


def test_forged_reference_ahead_does_not_stop_the_compensator(ctx):
    from piezo_flapper_ros.nodes.bouc_wen_compensator import BoucWenCompensator
    node = BoucWenCompensator(context=ctx, parameter_overrides=[
        Parameter('use_sim_time', value=True)])
    try:
        node._on_reference(ref(0))
        node._on_reference(ref(500_000_000))        # 0.5 s ahead of the clock (0)
        assert node.guard.counts['stamp_in_future'] == 1
        node._on_reference(ref(DT_NS))
        assert node.last_ns == DT_NS and DT_NS in node.sent
    finally:
        node.destroy_node()


def test_stamp_buffer_drops_its_oldest_and_keeps_order():
    b = StampBuffer(4)
    for t in (5, 1, 3, 9, 7):
        b.put(t, t * 10)
    assert b.keys == [3, 5, 7, 9] and b.dropped == 1 and 1 not in b
    assert b.count_before(7) == 2
    b.drop_through(5)
    assert b.keys == [7, 9] and b.get(9) == 90 and len(b) == 2
    assert not math.isnan(b.get(7))


def test_realtime_backlog_of_references_and_feedforwards_is_skipped_not_held(ctx):
    # A controller restarted into a running real-time graph is handed what queued while it
    # started. Measurements older than max_sample_age_s were already skipped; their
    # references and feedforwards were held and overfilled the pairing buffer (1024)
    # behind the fresh samples. Now each is skipped past max_sample_age_s +
    # max_stamp_lead_s (0.05 + 0.01 s), the fresh steps complete, the buffers stay empty.
    node = controller(ctx, False, mode='pi_feedforward')
    try:
        now = node.get_clock().now().nanoseconds
        for k in range(2000):                        # 2 s of backlog at 1 kHz
            src = now - 2_000_000_000 + k * 1_000_000
            step(node, src, src)
        fresh = node.get_clock().now().nanoseconds
        step(node, fresh, fresh)                     # a fresh step completes at once
        counts = node.guard.counts
        # 1.94 s of the backlog is older than 0.06 s (refs, ffs) or 0.05 s (samples).
        assert counts['stale_reference_skipped'] >= 1900, counts
        assert counts['stale_feedforward_skipped'] >= 1900, counts
        assert counts['stale_sample_skipped'] >= 1900, counts
        assert counts.get('pending_dropped', 0) == 0, counts
        assert node.stepper.last_ns == fresh
        assert len(node.refs) == len(node.ffs) == len(node.meas) == 0
    finally:
        node.destroy_node()

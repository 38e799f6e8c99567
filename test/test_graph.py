"""Launch-free integration tests of the five-node graph, composed and as processes.

Synchronisation is by messages and parameter services only (every wait has a timeout);
the plant is held until the runner has seen the whole graph, then started over its
parameter service, as a user would with `ros2 param set`.
"""

import math

import numpy as np
import pytest
from rcl_interfaces.msg import ParameterEvent

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.metrics import analyze_cycles, inner_mean
from piezo_flapper_ros.core.signals import make_reference
from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
from piezo_flapper_ros.runner.lockstep import run_lockstep
from piezo_flapper_ros.ros.messages import joint_state

RATE = 10000.0     # Hz, the control rate the default gains are tuned for (docs/model.md)
DT_NS = 100_000
F = 10.0           # Hz, Table 16's fastest point
STROKE = thesis.CLOSED_LOOP_STROKE_M


# Re-send after 5 s, the watchdog at 5 times that as plant_simulator's defaults: for
# tests that count re-sends or the refusals of re-sent steps.
_SLOW_RESEND = {'lockstep_timeout_s': 5.0, 'lockstep_watchdog_s': 25.0}


def _params(cycles, f=F, **over):
    node_params = {
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': f, 'cycles': cycles},
        'plant_simulator': {'duration_s': cycles / f},
        'hysteresis_analyzer': {'period_s': 1.0 / f},
    }
    for node, values in over.items():
        node_params.setdefault(node, {}).update(values)
    return graph_parameters(node_params, RATE)


def _run(params, processes=False, namespace='', cycles=3, f=F, during=None, timeout=300.0,
         analyses=None):
    client = Client()
    graph = Graph(params, namespace=namespace, processes=processes)
    try:
        graph.start()
        collector = Collector(client, namespace, ('measurement', 'drive', 'analysis'))
        client.wait_for_graph(graph, timeout=60.0)
        if during is not None:
            during(client, graph, collector)
        run_lockstep(client, graph, int(round(cycles / f * RATE)) * DT_NS, collector, timeout)
        # The analyzer reports a cycle when a sample of the next arrives; the run ends
        # with the sample at t = cycles/f, which closes the last cycle (`analyses`: how
        # many full cycles a run of `cycles` periods holds, when it has a settle period).
        n = int(cycles) if analyses is None else analyses
        client.spin_until(lambda: len(collector.messages['analysis']) >= n, 30.0)
        return collector
    finally:
        graph.stop()
        client.close()


def _laser(collector):
    # A stalled step is re-sent by the plant (lockstep_timeout_s): keep one per stamp.
    seen = {}
    for m in collector.messages['measurement']:
        seen.setdefault(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                        m.position[1])
    return np.array([seen[k] for k in sorted(seen)])


def _drives(collector):
    # The commands the plant applied (one per step before the end), by stamp. The drive
    # for the final sample may or may not arrive before the run is stopped, and the
    # runner's subscription can see the controller's publisher a moment before that
    # publisher sees it, so the very first drive may not reach the runner (DDS
    # discovery is not symmetric): compare by stamp, over what both runs received.
    end = collector.last_stamp_ns
    out = {}
    for m in collector.messages['drive']:
        t = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        if t < end:
            out.setdefault(t, m.effort[0])
    return out


def _drive(collector):
    d = _drives(collector)
    return np.array([d[k] for k in sorted(d)])


def _common(a, b, steps):
    keys = sorted(set(a) & set(b))
    # Reliable and deep: once the controller's writer has matched the runner's reader
    # nothing is lost, so only the run's first drives (sent before that match) may be
    # missing: what both runs received is one unbroken span of steps. How long the match
    # takes is the host's (65 of 2,000 steps with LeanExecutor's faster loop on a loaded
    # host); the span must still cover most of the run.
    assert keys and keys[-1] - keys[0] == (len(keys) - 1) * DT_NS, 'a drive lost mid-run'
    assert len(keys) >= steps // 2, (len(keys), steps)
    return np.array([a[k] for k in keys]), np.array([b[k] for k in keys])


def _hysteresis(collector):
    return [m.position[1] for m in collector.messages['analysis']]


# Table 16 #6 (PI + compensator at 10 Hz, thesis 2 %) with the default gains on the default
# plant reads 3.07 % (3 cycles, binned): the bare-APA compensator's residual on the mounted
# stack (docs/campaign.md section 0). The bound says the loop is that loop, not a worse one.
TABLE16_10HZ_BOUND = 1.5 * thesis.SPEC_HYSTERESIS_PERCENT
# The composed 3-cycle run of the default graph: the Table 16 test's and the live-ki
# test's baseline (one run, shared: a lockstep run does not depend on when it runs).
BASE_CYCLES = 3


@pytest.fixture(scope='module')
def base_run(module_ros_isolation):
    return _run(_params(BASE_CYCLES), cycles=BASE_CYCLES)


def test_composed_closed_loop_table16_point_equals_core_run(base_run):
    cycles = BASE_CYCLES
    col = base_run
    hys = _hysteresis(col)
    assert len(hys) == cycles
    assert inner_mean(hys) <= TABLE16_10HZ_BOUND
    # The graph adds transport, not physics: same numbers as the in-process loop.
    ref = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=F,
                         cycles=cycles)
    core = simulate(ref, RATE, mode='pi_feedforward')
    laser = _laser(col)
    assert len(laser) == len(core.laser)
    assert np.array_equal(laser, core.laser)


class _Held:
    """A reference that starts `start` s late and holds its start value before."""

    def __init__(self, ref, start):
        self.ref, self.start = ref, start
        self.duration = start + ref.duration

    def value(self, t):
        return self.ref.value(max(t - self.start, 0.0))


def test_start_s_holds_the_reference_and_cycle_0_starts_with_the_waveform():
    # A settle period before the waveform (the real-time side-by-side test's, issue 8):
    # the reference generator holds the waveform's start value for start_s, the analyzer
    # cuts its cycles from start_s on. Half a 10 Hz cycle: a cycle cut from 0 would mix
    # the hold into cycle 0.
    cycles, start = 2, 0.05
    col = _run(_params(cycles, **{'reference_generator': {'start_s': start},
                                  'hysteresis_analyzer': {'start_s': start},
                                  'plant_simulator': {'duration_s': start + cycles / F}}),
               cycles=cycles + start * F, analyses=cycles)
    ref = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=F,
                         cycles=cycles)
    core = simulate(_Held(ref, start), RATE, mode='pi_feedforward')
    assert np.array_equal(_laser(col), core.laser)
    # Exactly the waveform's cycles, the same figures as the core run's cut from start_s.
    t = np.arange(core.laser.size) * DT_NS * 1e-9 - start
    grid = np.arange(core.laser.size) % int(RATE / thesis.LASER_RATE_HZ) == 0
    expected = [c.hysteresis_percent for c in analyze_cycles(
        t[grid], core.reference[grid], core.laser[grid], 1.0 / F, ref=core.reference[grid])]
    got = col.messages['analysis']
    assert [int(m.position[0]) for m in got] == list(range(cycles))
    assert np.allclose(_hysteresis(col), expected, rtol=0.0, atol=1e-12)
    assert inner_mean(_hysteresis(col)) <= TABLE16_10HZ_BOUND


def test_first_reference_waits_for_its_subscribers_until_the_plant_re_sends():
    # DDS matches each publisher-subscriber pair on its own: the runner can see three
    # reference subscribers before the generator's publisher has matched the analyzer's,
    # whose cycle 0 then lacks its start. With min_subscribers the generator answers no
    # sample until enough are matched; the plant's re-send of the unanswered sample
    # (lockstep_timeout_s) then starts the run from its first step.
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from piezo_flapper_ros.ros.messages import joint_state
    from piezo_flapper_ros.ros.qos import lockstep_publisher, lockstep_subscription
    from piezo_flapper_ros.schema.topics import MEASUREMENT_NAMES
    from piezo_flapper_ros.nodes.reference_generator import ReferenceGenerator
    client = Client()
    gen = ReferenceGenerator(context=client.ctx, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('control_rate_hz', value=RATE),
        Parameter('min_subscribers', value=2)])
    client.executor.add_node(gen)
    try:
        got = []
        lockstep_subscription(client.node, JointState, 'reference', got.append)
        meas = lockstep_publisher(client.node, JointState, 'measurement')
        assert client.spin_until(lambda: gen.pub.get_subscription_count() == 1
                                 and meas.get_subscription_count() == 1, 30.0)
        sample = joint_state(0, MEASUREMENT_NAMES, (1e-6, 1e-6, 0.0, 0.0))
        meas.publish(sample)
        client.spin_until(lambda: False, 0.5)
        assert got == []                       # one subscriber of two: nothing sent
        late = []
        lockstep_subscription(client.node, JointState, 'reference', late.append)
        assert client.spin_until(lambda: gen.pub.get_subscription_count() == 2, 30.0)
        meas.publish(sample)                   # the plant's re-send
        lookahead = gen.params['lookahead_steps']
        assert client.spin_until(lambda: len(got) == len(late) == lookahead + 1, 10.0)
        # Both see the run from its first step, t = 0.
        for msgs in (got, late):
            assert [m.header.stamp.nanosec for m in msgs] == \
                [k * DT_NS for k in range(lookahead + 1)]
    finally:
        client.executor.remove_node(gen)
        gen.destroy_node()
        client.close()


def test_raw_collector_keeps_what_a_deserialising_one_does():
    # Collector(raw=True) (the real-time runners' choice) against the plain one, side by
    # side on the same run: the same messages in the same order, the same last stamp.
    topics = ('measurement', 'drive', 'analysis')
    client = Client()
    graph = Graph(_params(1))
    try:
        graph.start()
        plain = Collector(client, '', topics)
        raw = Collector(client, '', topics, raw=True)
        client.wait_for_graph(graph, timeout=60.0)
        assert client.spin_until(lambda: plain.matched() and raw.matched(), 30.0)
        run_lockstep(client, graph, int(round(RATE / F)) * DT_NS, plain, 300.0)
        assert client.spin_until(lambda: all(
            c.messages['analysis'] for c in (plain, raw)), 30.0)
        client.spin_until(lambda: False, 0.5)
    finally:
        graph.stop()
        client.close()
    for topic in topics:
        a, b = plain.messages[topic], raw.messages[topic]
        assert len(a) > 0 and len(b) == len(a), topic
        assert all(x == y for x, y in zip(a, b)), topic
    assert raw.last_stamp_ns == plain.last_stamp_ns > 0


def test_processes_give_bit_identical_results_to_composed():
    cycles = 2
    composed = _run(_params(cycles), cycles=cycles)
    separate = _run(_params(cycles), processes=True, cycles=cycles)
    assert np.array_equal(_laser(composed), _laser(separate))
    a, b = _common(_drives(composed), _drives(separate), int(round(cycles / F * RATE)))
    assert np.array_equal(a, b)
    assert _hysteresis(composed) == _hysteresis(separate)


def test_live_ki_change_takes_effect_without_a_bump(base_run):
    cycles = BASE_CYCLES
    new_ki = 2.0e9
    events = []

    def change_mid_run(client, graph, collector):
        client.node.create_subscription(ParameterEvent, '/parameter_events',
                                        events.append, 100)
        # Start, let half the run pass, then retune the running controller.
        assert client.spin_until(collector.matched, 30.0)
        ok = client.set_parameters('/plant_simulator', {'running': True})
        assert ok[0][0]
        half = int(round(cycles / F * RATE / 2)) * DT_NS
        assert client.spin_until(lambda: collector.last_stamp_ns >= half, 120.0)
        assert client.set_parameters('/pi_controller', {'ki': new_ki}) == [(True, '')]

    changed = _run(_params(cycles), cycles=cycles, during=change_mid_run)
    drive, baseline = _common(_drives(changed), _drives(base_run),
                              int(round(cycles / F * RATE)))
    differ = np.nonzero(drive != baseline)[0]
    assert differ.size > 0, 'the ki change had no effect'
    k = differ[0]
    assert 0 < k < len(drive) - 10
    # The integral is stored as ∫Ki·e·dt, so the first changed step differs only by the
    # changed slope of one increment (Ki·e·dt: ~1e9 V/(m s) · 0.1 um · 1e-4 s = 0.01 V),
    # far below the drive's own step-to-step change at 10 Hz (~0.1 V).
    assert abs(drive[k] - baseline[k]) < 0.05
    assert np.max(np.abs(np.diff(drive))) <= 1.05 * np.max(np.abs(np.diff(baseline)))
    # ...and it lands in /parameter_events, so a recorder has it.
    names = [p.name for e in events if e.node == '/pi_controller' for p in e.changed_parameters]
    assert 'ki' in names
    # ...and from then on the controller behaves differently at every step where it is
    # not held at a drive limit: a clamped drive is the limit whatever the integral holds
    # (on the mounted stack, issue 18, the sine's last descent takes both runs to -20 V).
    lo, hi = thesis.AMP_OUTPUT_MIN_V, thesis.AMP_OUTPUT_MAX_V
    held = np.isin(drive, (lo, hi)) & (drive == baseline)
    # The clamp holds only on that last descent: the exclusion must not hollow the check,
    # so at least 90 % of the steps after the change are compared (a bound, not a figure).
    assert np.count_nonzero(~held[k:]) > 0.9 * (len(drive) - k)
    assert np.all(drive[k:][~held[k:]] != baseline[k:][~held[k:]])


def test_rejected_cross_parameter_changes_leave_old_values():
    client = Client()
    graph = Graph(_params(1), processes=False).start()
    try:
        client.wait_for_graph(graph, timeout=60.0)
        before = client.get_parameters('/pi_controller', ['u_min', 'u_max'])
        ok, reason = client.set_parameters_atomically('/pi_controller',
                                                      {'u_min': 100.0, 'u_max': 90.0})
        assert not ok and 'ordered' in reason
        assert client.get_parameters('/pi_controller', ['u_min', 'u_max']) == before
        # Merged with the current value: u_min above the current u_max is refused too.
        res = client.set_parameters('/pi_controller', {'u_min': 149.9, 'u_max': 149.0})
        assert res[1][0] is False or res[0][0] is False
        # The compensator's invertibility rule, d > 2AB/(B+C) (Table 12: 0.373 um/V).
        res = client.set_parameters('/bouc_wen_compensator', {'bouc_wen_d': 0.3e-6})
        assert res == [(False, res[0][1])] and 'invertibility' in res[0][1]
        assert client.get_parameters('/bouc_wen_compensator', ['bouc_wen_d']) == {
            'bouc_wen_d': thesis.BW_TABLE12['d']}
        # Out of the declared range: refused by the descriptor before any callback.
        res = client.set_parameters('/pi_controller', {'u_max': 200.0})
        assert res[0][0] is False
        # Wrong type: an integer for a double is refused, as `ros2 param set kp 1` is.
        res = client.set_parameters('/pi_controller', {'kp': 1})
        assert res[0][0] is False
        # A read-only parameter cannot change live.
        res = client.set_parameters('/plant_simulator', {'control_rate_hz': 5000.0})
        assert res[0][0] is False
    finally:
        graph.stop()
        client.close()


@pytest.mark.parametrize('processes', [False, True], ids=['composed', 'processes'])
def test_two_namespaced_actuators_side_by_side(processes):
    cycles = 2
    client = Client()
    p1 = _params(cycles)
    p2 = _params(cycles, reference_generator={'amplitude': STROKE / 4, 'offset': STROKE / 4},
                 pi_controller={'mode': 'pi'})
    g1 = Graph(p1, namespace='/act1', processes=processes)
    g2 = Graph(p2, namespace='/act2', processes=processes)
    try:
        g1.start()
        g2.start()
        c1 = Collector(client, '/act1', ('measurement',))
        c2 = Collector(client, '/act2', ('measurement',))
        client.wait_for_graph(g1, timeout=60.0)
        client.wait_for_graph(g2, timeout=60.0)
        end = int(round(cycles / F * RATE)) * DT_NS
        for g in (g1, g2):
            assert client.set_parameters(g.fq('plant_simulator'), {'running': True})[0][0]
        assert client.spin_until(lambda: min(c1.last_stamp_ns, c2.last_stamp_ns) >= end, 300.0)
    finally:
        g1.stop()
        g2.stop()
        client.close()
    # Each actuator ran its own loop: each equals its in-process twin, so nothing crossed.
    r1 = simulate(make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2,
                                 frequency_hz=F, cycles=cycles), RATE, mode='pi_feedforward')
    r2 = simulate(make_reference('sine', amplitude=STROKE / 4, offset=STROKE / 4,
                                 frequency_hz=F, cycles=cycles), RATE, mode='pi')
    assert np.array_equal(_laser(c1), r1.laser)
    assert np.array_equal(_laser(c2), r2.laser)
    assert not math.isclose(np.ptp(r1.laser), np.ptp(r2.laser), rel_tol=0.2)


def test_pi_mode_counts_the_unused_feedforward_without_refusing_it():
    # In pi mode the controller steps on measurement + reference; the compensator's
    # feedforward for that step often comes after it. Not a fault (issue 21): counted as
    # feedforward_unused, never as a refused stamp (which warns every 5 s).
    cycles = 1
    client = Client()
    # The plant re-sends a step after 5 s without its drive, not the default 1 s: a
    # re-sent step is refused as not after the last (rightly), and beside a second test
    # worker one of these runs had 15 such 1 s waits.
    graph = Graph(_params(cycles, pi_controller={'mode': 'pi'},
                          plant_simulator=_SLOW_RESEND), processes=False)
    try:
        graph.start()
        collector = Collector(client, '', ('measurement', 'drive'))
        client.wait_for_graph(graph, timeout=60.0)
        end = int(round(cycles / F * RATE)) * DT_NS
        run_lockstep(client, graph, end, collector, 300.0)
        # And one for a step already taken, whatever the run's own timing gave.
        pi = graph.composed['pi_controller']
        before = dict(pi.guard.counts)
        pi._on_feedforward(joint_state(0, ('feedforward',), effort=(1.0,)))
        counts = dict(pi.guard.counts)
    finally:
        graph.stop()
        client.close()
    steps = int(round(cycles / F * RATE))
    assert counts.get('stamp_not_after_last', 0) == 0, counts
    assert set(counts) <= {'feedforward_unused'}, counts
    # At most one unused feedforward per step (the compensator answers each once).
    assert counts.get('feedforward_unused', 0) <= steps + 1, counts
    assert counts['feedforward_unused'] == before.get('feedforward_unused', 0) + 1


def test_second_actuator_started_later_leaves_the_first_alone():
    # Issue 21: a second actuator started beside a running one (README: -r __ns:=/act2).
    # Both plants published the absolute /clock, so the first actuator's nodes read the
    # newcomer's clock, seconds behind their own samples, and refused those as stamped in
    # the future. 1 kHz and feedforward mode (no PI: stable at that rate) keep the first
    # actuator's run 3 s of plant time long at little CPU; the second starts once the
    # first is more than MAX_FUTURE_NS (1 s) into its run. The plants re-send a step
    # after 5 s without its drive, not 1 s: the count of re-sends below is the loop's
    # pace, and beside a second test worker one step once took just over 1 s.
    from piezo_flapper_ros.schema.timing import MAX_FUTURE_NS
    rate, f, cycles1, cycles2 = 1000.0, 1.0, 3, 1
    dt_ns = int(round(1e9 / rate))

    def params(cycles, amplitude):
        return graph_parameters({
            'reference_generator': {'amplitude': amplitude, 'offset': amplitude,
                                    'frequency_hz': f, 'cycles': cycles},
            'plant_simulator': {'duration_s': cycles / f, **_SLOW_RESEND},
            'pi_controller': {'mode': 'feedforward'},
            'hysteresis_analyzer': {'period_s': 1.0 / f}}, rate)

    client = Client()
    g1 = Graph(params(cycles1, STROKE / 2), processes=False)
    g2 = Graph(params(cycles2, STROKE / 4), namespace='/act2', processes=False)
    end1 = int(round(cycles1 / f * rate)) * dt_ns
    end2 = int(round(cycles2 / f * rate)) * dt_ns
    try:
        g1.start()
        c1 = Collector(client, '', ('measurement',), end_ns=end1)
        client.wait_for_graph(g1, timeout=60.0)
        assert client.spin_until(c1.matched, 30.0)
        assert client.set_parameters('/plant_simulator', {'running': True})[0][0]
        # Wait on the first run's own records, not on wall time.
        late = MAX_FUTURE_NS + 200 * dt_ns
        assert client.spin_until(lambda: c1.last_stamp_ns >= late, 300.0)
        assert c1.last_stamp_ns < end1 - 200 * dt_ns, 'the first run ended too soon'
        g2.start()
        c2 = Collector(client, '/act2', ('measurement',), end_ns=end2)
        client.wait_for_graph(g2, timeout=60.0)
        assert client.spin_until(c2.matched, 30.0)
        assert client.set_parameters('/act2/plant_simulator', {'running': True})[0][0]
        assert client.spin_until(
            lambda: c1.last_stamp_ns >= end1 and c2.last_stamp_ns >= end2, 300.0)
        refused = {name: dict(g1.composed[name].guard.counts)
                   for name in ('pi_controller', 'bouc_wen_compensator')}
        plant1 = dict(g1.composed['plant_simulator'].counts)
    finally:
        g2.stop()
        g1.stop()
        client.close()
    # The first actuator's nodes refused none of its samples as stamped in the future...
    for name, counts in refused.items():
        assert counts.get('stamp_in_future', 0) == 0, (name, counts)
    # ...its plant never had to re-send a step nobody answered (the loop kept its pace)...
    assert plant1['republished'] == 0, plant1
    # ...and each run equals its in-process twin, every step present.
    r1 = simulate(make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2,
                                 frequency_hz=f, cycles=cycles1), rate, mode='feedforward')
    r2 = simulate(make_reference('sine', amplitude=STROKE / 4, offset=STROKE / 4,
                                 frequency_hz=f, cycles=cycles2), rate, mode='feedforward')
    laser1, laser2 = _laser(c1), _laser(c2)
    assert len(laser1) >= len(r1.laser) and len(laser2) >= len(r2.laser)
    assert np.array_equal(laser1[:len(r1.laser)], r1.laser)
    assert np.array_equal(laser2[:len(r2.laser)], r2.laser)


def test_plant_and_nodes_name_a_shared_clock():
    # Without the remap two plants publish one /clock: the plant says so once (an ERROR
    # line), and a node's stamp_in_future refusal names the cause; with the remap README
    # gives (-r /clock:=/act2/clock) each clock has its one plant and nothing is said.
    import time

    import rclpy
    from rclpy.context import Context

    from piezo_flapper_ros.runner.graph import clock_remap
    from piezo_flapper_ros.ros.guards import shared_clock
    from piezo_flapper_ros.nodes.plant_simulator import PlantSimulator

    ctx = Context()
    rclpy.init(context=ctx)
    nodes = []
    try:
        first = PlantSimulator(context=ctx)
        nodes.append(first)
        same = PlantSimulator(context=ctx, namespace='/act2')
        nodes.append(same)
        own = PlantSimulator(context=ctx, namespace='/act3',
                             cli_args=['--ros-args', '-r', clock_remap('/act3')])
        nodes.append(own)
        assert own.stepper.clock_pub.topic_name == '/act3/clock'
        deadline = time.monotonic() + 30.0
        while first.count_publishers('/clock') < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        why = shared_clock(first)
        assert why.startswith('2 publishers on /clock: a second actuator'), why
        assert '-r /clock:=<namespace>/clock' in why
        assert shared_clock(own) == ''
        first.stepper.check_clock()
        assert first.stepper.clock_shared
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_live_bouc_wen_d_change_gives_no_step_in_the_feedforward():
    # Issue 21 measured a 1.21 V step in the drive when bouc_wen_d changed live; README
    # promises none. The node is fed a 10 Hz sine reference by hand (no graph needed) and
    # d goes from Table 12's 0.602 to 0.65 um/V at the sine's top (the largest voltage).
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from piezo_flapper_ros.nodes.bouc_wen_compensator import BoucWenCompensator

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = BoucWenCompensator(context=ctx)
        steps = int(round(RATE / F))
        k0 = steps // 2
        ff = []
        for k in range(steps):
            if k == k0:
                res = node.set_parameters([Parameter('bouc_wen_d', value=0.65e-6)])
                assert res[0].successful, res[0].reason
            y = STROKE / 2 - STROKE / 2 * math.cos(2 * math.pi * F * k / RATE)
            node._on_reference(joint_state(k * DT_NS, ('reference',), (y,)))
            ff.append(node.sent[k * DT_NS].effort[0])
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    dv = np.abs(np.diff(ff))
    # The step at the change is within the run's own step-to-step changes (0.17 V at
    # 10 Hz), not the 7.63 V of re-inverting with the old state (measured before).
    assert dv[k0 - 1] <= 1.05 * np.max(np.delete(dv, k0 - 1)), (dv[k0 - 1], dv.max())


def test_analyzer_warns_of_cycles_over_a_limit_at_most_every_warn_period():
    # Issue 21: 25 per-cycle WARN lines from a run meant to exceed 3 %. The first cycle
    # over a limit is logged, then at most one line per warn_period_s with the count;
    # warn_period_s 0 logs none. Each cycle's WARN status still goes on `diagnostics`.
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from piezo_flapper_ros.core.metrics import CycleResult
    from piezo_flapper_ros.nodes.hysteresis_analyzer import HysteresisAnalyzer

    class Log:
        def __init__(self):
            self.lines = []

        def warning(self, text):
            self.lines.append(text)

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        results = [CycleResult(index=k, t_start=k * 0.1, t_end=(k + 1) * 0.1,
                               hysteresis_percent=14.0, hysteresis_input_axis_percent=14.0,
                               max_tracking_error=0.0, rms_tracking_error=0.0,
                               peak_to_peak=15e-6, n_samples=100) for k in range(25)]
        logs = {}
        for period in (5.0, 0.0):
            node = HysteresisAnalyzer(context=ctx, parameter_overrides=[
                Parameter('warn_period_s', value=period)])
            log = logs[period] = Log()
            node.get_logger = lambda log=log: log
            statuses = []
            node.diag_pub.publish = lambda arr, statuses=statuses: statuses.append(
                arr.status[0].level)
            for res in results:
                node._report(res, int(res.t_end * 1e9))
            node.destroy_node()
            # Every cycle's diagnostics say WARN (rclpy gives the byte field as bytes).
            assert [int.from_bytes(bytes(x), 'little') for x in statuses] == [1] * 25
    finally:
        rclpy.try_shutdown(context=ctx)
    # 25 cycles in well under 5 s of wall time: one line, the first cycle's.
    assert logs[5.0].lines == ['cycle 0: hysteresis 14.00 % > 3.00 %']
    assert logs[0.0].lines == []


def test_stop_after_a_failed_composed_start_leaves_the_start_error_visible():
    # The second node's constructor raises (a parameter outside its range): the context
    # exists, the executor and thread do not. stop() used to raise AttributeError there.
    params = graph_parameters(_params(1), RATE, 'lockstep', listeners=1)
    params['pi_controller']['kp'] = -1.0
    graph = Graph(params)
    with pytest.raises(Exception) as err:
        try:
            graph.start()
        finally:
            graph.stop()
    assert not isinstance(err.value, AttributeError), err.value
    assert graph._ctx is None and graph._executor is None

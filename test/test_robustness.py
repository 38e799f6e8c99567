"""Malformed messages and parameter sets thrown at a running graph change nothing unsafe.

An attacker node publishes, in the middle of a lockstep run, every kind of malformed
message on the loop's topics (NaN/inf, empty and mismatched arrays, unknown names,
stamps backwards and far in the future, absurd magnitudes). The run must complete with
exactly the numbers of an undisturbed run, every drive inside the amplifier's window,
and each kind counted by the node that refused it.
"""

import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
from sensor_msgs.msg import JointState

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.signals import make_reference
from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
from piezo_flapper_ros.runner.lockstep import run_lockstep
from piezo_flapper_ros.ros.messages import joint_state
from piezo_flapper_ros.ros.qos import lockstep_publisher, lockstep_subscription
from piezo_flapper_ros.schema.topics import MEASUREMENT_NAMES

RATE = 10000.0
F = 10.0
CYCLES = 3
STROKE = thesis.CLOSED_LOOP_STROKE_M
END_NS = int(round(CYCLES / F * RATE)) * 100_000     # the run's last step


def _params():
    return graph_parameters({
        'reference_generator': {'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': F, 'cycles': CYCLES},
        'plant_simulator': {'duration_s': CYCLES / F},
        'hysteresis_analyzer': {'period_s': 1.0 / F}}, RATE)


def _ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _bad_messages(now_ns):
    """One of each malformed kind, stamped around the running step."""
    far = now_ns + 3_600_000_000_000          # an hour ahead
    back = max(0, now_ns - 50_000_000)         # 50 ms back
    nan, inf = math.nan, math.inf
    m = []
    for stamp in (now_ns + 100_000, now_ns + 200_000):
        m += [
            ('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (nan, nan),
                                        (0.0, 0.0))),
            ('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (inf, 1.0),
                                        (0.0, 0.0))),
            ('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (), ())),
            ('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (1e-6,), (0.0,))),
            ('measurement', joint_state(stamp, ('bogus', 'names'), (1e-6, 1e-6), ())),
            ('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (5.0, 5.0), ())),
            ('reference', joint_state(stamp, ('reference',), (nan,))),
            ('reference', joint_state(stamp, ('reference',), (1.0,))),        # 1 m
            ('reference', joint_state(stamp, ('reference',), (1e-6,), (10.0,))),  # both
            ('reference', joint_state(stamp, ('wrong',), (1e-6,))),
            ('feedforward', joint_state(stamp, ('feedforward',), (0.0,), (inf,))),
            ('feedforward', joint_state(stamp, ('feedforward',), (0.0,), (1e6,))),
            ('drive', joint_state(stamp, ('drive',), (), (nan,))),
            ('drive', joint_state(stamp, ('drive',), (), (1e9,))),     # issue 22
        ]
    # A stamp 50 ms back is only "backwards" once the run is past 50 ms.
    for stamp in (far, back) if now_ns >= 50_000_000 else (far,):
        m += [('measurement', joint_state(stamp, ('strain_gauge', 'laser'), (1e-6, 1e-6),
                                          (0.0, 0.0))),
              ('reference', joint_state(stamp, ('reference',), (1e-6,))),
              ('feedforward', joint_state(stamp, ('feedforward',), (1e-6,), (10.0,))),
              ('drive', joint_state(stamp, ('drive',), (), (1000.0,)))]
    # Issue 22: a well-formed step 0.5 s ahead, inside the old 1 s bound (it was stepped
    # and stalled the loop), and a flood of well-formed samples ahead that never pair.
    ahead = now_ns + 500_000_000
    m += [('measurement', joint_state(ahead, ('strain_gauge', 'laser'), (1e-6, 1e-6),
                                      (0.0, 0.0))),
          ('reference', joint_state(ahead, ('reference',), (1e-6,))),
          ('feedforward', joint_state(ahead, ('feedforward',), (1e-6,), (10.0,)))]
    # The flood starts 20 ms past the run's end, not past now: the plant runs on while
    # the ~240 messages go out, and a well-formed sample it has come within
    # max_stamp_lead_s of is its own to the nodes (docs/faults.md, "What remains"):
    # stepped, it stalled the loop into the watchdog, and the run was changed.
    m += [('measurement', joint_state(END_NS + 20_000_000 + k * 100_000,
                                      ('strain_gauge', 'laser'), (1e-6, 1e-6), (0.0, 0.0)))
          for k in range(200)]
    return m


def test_malformed_messages_mid_run_change_nothing():
    client = Client()
    graph = Graph(_params(), processes=False)
    pubs = {t: lockstep_publisher(client.node, JointState, t)
            for t in ('measurement', 'reference', 'feedforward', 'drive')}
    sent = [0]
    forged = set()
    try:
        graph.start()
        end = END_NS
        col = Collector(client, '', ('measurement', 'drive'), end_ns=end)
        client.wait_for_graph(graph, 60.0)

        def attack(t_ns):
            for topic, msg in _bad_messages(t_ns):
                pubs[topic].publish(msg)
                sent[0] += 1
                if topic == 'measurement':
                    forged.add((_ns(msg), tuple(msg.position)))

        attacked = set()

        def on_measurement(msg):
            t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            # A burst every 500 steps (50 ms of plant time), paced by the plant's own
            # samples (not by the attacker's, which share the topic).
            if t % 50_000_000 == 0 and t <= 300_000_000 and t not in attacked:
                attacked.add(t)
                attack(t)

        lockstep_subscription(client.node, JointState, 'measurement', on_measurement)
        attack(0)      # and once before the start
        run_lockstep(client, graph, end, col, 300.0)
        client.spin_until(lambda: False, 0.3)
        counts = {n: dict(graph.composed[n].guard.counts)
                  for n in ('pi_controller', 'bouc_wen_compensator')}
        plant_counts = dict(graph.composed['plant_simulator'].counts)
    finally:
        graph.stop()
        client.close()
    assert sent[0] > 0
    # The controller refused each kind aimed at it...
    c = counts['pi_controller']
    for kind in ('feedback_missing_or_non_finite', 'feedback_out_of_range',
                 'reference_out_of_range',
                 'reference_needs_exactly_one_of_position_effort',
                 'feedforward_missing_or_non_finite', 'feedforward_out_of_range',
                 'stamp_in_future', 'stamp_not_after_last'):
        assert c.get(kind, 0) > 0, (kind, c)
    assert plant_counts['rejected_commands'] + plant_counts['stale_commands'] > 0
    # ...and the loop ran exactly as if nobody had spoken.
    ref = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=F,
                         cycles=CYCLES)
    core = simulate(ref, RATE, mode='pi_feedforward')
    seen = {}
    for m in col.messages['measurement']:
        # Only the plant's own samples: the attacker's share the topic.
        well_formed = (tuple(m.name) == MEASUREMENT_NAMES
                       and len(m.position) == 4 and all(map(math.isfinite, m.position)))
        if well_formed and (_ns(m), tuple(m.position)) not in forged:
            seen.setdefault(_ns(m), m.position[1])
    laser = np.array([seen[k] for k in sorted(seen)])
    n = min(len(laser), len(core.laser))
    bad = np.nonzero(laser[:n] != core.laser[:n])[0]
    assert len(laser) >= len(core.laser) and bad.size == 0, (len(laser), bad[:5],
                                                             sorted(seen)[:3])
    drives = [m.effort[0] for m in col.messages['drive']
              if m.effort and math.isfinite(m.effort[0])]
    real = [d for d in drives if abs(d) < 1000.0]
    assert min(real) >= -20.0 and max(real) <= 150.0   # Section 3.6 window


def _node_specs():
    from piezo_flapper_ros.runner.scenario import _node_specs
    return _node_specs()


VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12),
                   st.booleans(), st.text(max_size=5))


def test_property_parameter_sets_refused_or_consistent():
    """Hypothesis over random (name, value) sets on every node's real parameter service."""
    specs = _node_specs()
    client = Client()
    graph = Graph(_params(), processes=False).start()
    tried = refused = 0
    try:
        client.wait_for_graph(graph, 60.0)

        @settings(max_examples=60, deadline=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture])
        @given(node=st.sampled_from(sorted(specs)), data=st.data())
        def attempt(node, data):
            nonlocal tried, refused
            names = [s.name for s in specs[node]]
            chosen = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=3,
                                        unique=True))
            values = {n: data.draw(VALUES) for n in chosen}
            before = client.get_parameters(f'/{node}', names)
            ok, _ = client.set_parameters_atomically(f'/{node}', values)
            tried += 1
            after = client.get_parameters(f'/{node}', names)
            if not ok:
                refused += 1
                assert _same(after, before)      # a refused set changes nothing
            else:
                for n, v in values.items():
                    assert _same({n: after[n]}, {n: v})
                # What was accepted still satisfies the node's own cross-parameter rules.
                assert _consistent(node, after)
                if not _same(after, before):
                    # Put the defaults back so the next example starts from them.
                    client.set_parameters_atomically(f'/{node}', {
                        n: before[n] for n in values})

        attempt()
    finally:
        graph.stop()
        client.close()
    assert tried >= 60 and refused > 0


def _same(a, b):
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y or type(x) is not type(y):
            return False
    return True


def _consistent(node, values):
    from piezo_flapper_ros.core.bouc_wen import BoucWenParams
    from piezo_flapper_ros.schema.pi_controller import gains_from
    if node == 'pi_controller':
        return not gains_from(values).problems()
    if node == 'bouc_wen_compensator':
        p = BoucWenParams(*(values[f'bouc_wen_{k}'] for k in 'ABCdn'))
        return not p.invertibility_problem() and values['v_min'] < values['v_max']
    if node == 'plant_simulator':
        from piezo_flapper_ros.schema.plant_simulator import plant_params_from
        return not plant_params_from(values).problems()
    return True


def test_reference_beyond_what_the_stack_can_do_is_refused():
    # Issue 22: an amplitude of 1 m was accepted and the loop wound up at the limit
    # silently. The stack reaches +-82 um (Table 6 free stroke) and its amplifier
    # -20...+150 V (Section 3.6): a waveform leaving either is refused when set.
    from rclpy.parameter import Parameter
    from piezo_flapper_ros.nodes.reference_generator import ReferenceGenerator
    client = Client()
    gen = ReferenceGenerator(context=client.ctx)
    try:
        def set_(**values):
            r = gen.set_parameters_atomically([Parameter(k, value=v)
                                               for k, v in values.items()])
            return r.successful, r.reason
        for values in ({'amplitude': 1.0}, {'offset': 80e-6},        # 1 m; 87.5 um peak
                       {'kind': 'step', 'offset': 0.0, 'amplitude': -83e-6},
                       {'unit': 'V', 'amplitude': 80.0, 'offset': 75.0},   # 155 V peak
                       {'unit': 'V', 'kind': 'ramp', 'high': 50.0, 'low': -21.0}):
            ok, reason = set_(**values)
            assert not ok and 'beyond what the stack can do' in reason, (values, reason)
        assert gen.params['amplitude'] == 7.5e-6 and gen.params['unit'] == 'm'
        # At the limits exactly: accepted (0-82 um; Table 15's 0-150 V sine).
        assert set_(amplitude=41e-6, offset=41e-6) == (True, '')
        assert set_(unit='V', amplitude=75.0, offset=75.0) == (True, '')
        # A ramp needs its own unit with it: its default high (50 V) is no displacement.
        assert not set_(unit='m', kind='ramp', amplitude=1e-6, offset=1e-6)[0]
    finally:
        gen.destroy_node()
        client.close()

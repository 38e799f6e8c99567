"""Issue 10 over the node graph: the adaptive compensator node and the automatic drive.

The core behaviour (convergence, invertibility, the hand-over bound) is tested in
test_adaptive.py and test_drive_select.py; here the same code runs behind the nodes'
topics and parameters, composed and as processes.
"""

from dataclasses import replace

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.bouc_wen import NAMED_SETS
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.metrics import inner_mean
from piezo_flapper_ros.core.plant import MODEL_TERMS, PlantParams
from piezo_flapper_ros.core.signals import make_reference
from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
from piezo_flapper_ros.runner.lockstep import run_lockstep
from piezo_flapper_ros.schema import plant_simulator
from piezo_flapper_ros.schema.timing import stamp_to_ns

from records import spin_until_quiet

RATE = 10000.0
DT_NS = 100_000
STROKE = thesis.CLOSED_LOOP_STROKE_M
# The plant runs Table 15's 1 Hz triangle set, the compensator starts from Table 12:
# the mismatch the adaptive mode has to find (test_adaptive.py uses the same pair).
PLANT_SET = NAMED_SETS['table15_1Hz_triangle']
SEED = NAMED_SETS['table12']
PLANT_DIAG_PERIOD_S = next(p.default for p in plant_simulator.RUN_SPECS
                           if p.name == 'diagnostics_period_s')


def _bw(prefix_params):
    return {f'bouc_wen_{k}': getattr(prefix_params, k) for k in ('A', 'B', 'C', 'd')}


def _params(f, cycles, compensator=None, plant=None):
    node_params = {
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': f, 'cycles': cycles},
        'plant_simulator': {'duration_s': cycles / f, **(plant or {})},
        'bouc_wen_compensator': dict(compensator or {}),
        'hysteresis_analyzer': {'period_s': 1.0 / f},
    }
    return graph_parameters(node_params, RATE)


def _run(params, f, cycles, processes=False, during=None, topics=(), col_ref=None):
    client = Client()
    graph = Graph(params, processes=processes)
    diags = []
    client.node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 100)
    try:
        graph.start()
        col = Collector(client, '', ('measurement', 'analysis') + tuple(topics))
        if col_ref is not None:
            col_ref.append(col)
        client.wait_for_graph(graph, timeout=60.0)
        assert client.spin_until(col.matched, 30.0)
        end_ns = int(round(cycles / f * RATE)) * DT_NS
        run_lockstep(client, graph, end_ns, col, 300.0,
                     on_progress=during and (lambda t_s: during(client, t_s)))
        client.spin_until(lambda: len(col.messages['analysis']) >= cycles, 60.0)
        if 'compensator_estimate' in topics:
            # Its last estimates follow the plant's last samples (the compensator observes
            # a lookahead behind): a soak run's two lists, lasers equal, ended differently.
            spin_until_quiet(client, lambda: len(col.messages['compensator_estimate']))
        # The plant's last diagnostics: it sends one every diagnostics_period_s of plant
        # time, so the last of the run is stamped within one period of its end.
        period_ns = int(round(PLANT_DIAG_PERIOD_S * 1e9))
        assert client.spin_until(lambda: any(
            stamp_to_ns(a.header.stamp) >= end_ns - period_ns and
            any(s.name == '/plant_simulator' for s in a.status) for a in diags), 60.0), \
            'the plant\'s last diagnostics never came'
        return col, diags
    finally:
        graph.stop()
        client.close()


def _estimates(col):
    return np.array([m.position[:3] for m in col.messages['compensator_estimate']])


def _hysteresis(col):
    return np.array([m.position[list(m.name).index('hysteresis_percent')]
                     for m in col.messages['analysis']])


def _plant_status(diags):
    last = [s for a in diags for s in a.status if s.name == '/plant_simulator'][-1]
    return {kv.key: kv.value for kv in last.values}


# The 10 Hz, 4-cycle runs on a stack that is PLANT_SET itself (assembly terms neutral):
# the fixed Table 12 compensator composed, the adaptive one composed and as processes.
# Lockstep runs do not depend on when they run: the tests below share them.
ADAPT_F, ADAPT_CYCLES = 10.0, 4
_ADAPT_PLANT = {**_bw(PLANT_SET), **MODEL_TERMS}


@pytest.fixture(scope='module')
def fixed_run(module_ros_isolation):
    return _run(_params(ADAPT_F, ADAPT_CYCLES, {**_bw(SEED)}, _ADAPT_PLANT), ADAPT_F,
                ADAPT_CYCLES)[0]


@pytest.fixture(scope='module')
def adaptive_runs():
    """adaptive_runs(processes) -> the collector of that run, made by the first test asking.

    Each run then counts against the time limit (pytest.ini) of the test that made it.
    """
    runs = {}
    params = _params(ADAPT_F, ADAPT_CYCLES, {**_bw(SEED), 'adaptive': True}, _ADAPT_PLANT)

    def get(processes):
        if processes not in runs:
            runs[processes] = _run(params, ADAPT_F, ADAPT_CYCLES, processes=processes,
                                   topics=('compensator_estimate',))[0]
        return runs[processes]
    return get


@pytest.mark.parametrize('processes', [False, True], ids=['composed', 'processes'])
def test_adaptive_compensator_node_finds_the_plant_set_and_beats_the_fixed_one(
        processes, fixed_run, adaptive_runs):
    # The estimate must find the stack's set.
    fixed, adapt = fixed_run, adaptive_runs(processes)
    est = _estimates(adapt)
    assert len(est) > 10, 'the estimator published too few estimates'
    true = np.array([PLANT_SET.A, PLANT_SET.B, PLANT_SET.C])
    # test_adaptive.py: within ~3-6 % of the new set 2-3 cycles after a change (10 Hz);
    # here the run starts mismatched, so the last estimate must be within 10 %
    # (|dC| measured against B, C being a small difference of two rates).
    err = np.abs(est[-1] - true) / np.array([true[0], true[1], true[1]])
    assert err.max() < 0.10, f'estimate {est[-1]} vs plant {true}: errors {err}'
    # Invertibility at every published estimate: d > 2AB/(B+C).
    d = SEED.d
    assert all(d > 2 * a * b / (b + c) for a, b, c in est)
    # The thesis metric (laser vs reference, inner cycles): the adapted compensator
    # leaves less hysteresis than the fixed Table 12 one at 10 Hz (core figures
    # 0.39 % vs 0.67 %, test_adaptive.py).
    # Cycle 0 starts from rest; the adaptive run's cycle 1 still converges.
    h_fixed, h_adapt = _hysteresis(fixed)[1:], _hysteresis(adapt)[2:]
    assert h_fixed.size and h_adapt.size, 'the analyzer reported too few cycles'
    h_fixed, h_adapt = h_fixed.mean(), h_adapt.mean()
    print(f'\n10 Hz, plant on Table 15 1 Hz triangle: fixed {h_fixed:.3f} %, '
          f'adaptive {h_adapt:.3f} %, final estimate {est[-1]}')
    assert h_adapt < h_fixed


def test_adaptive_runs_are_bit_identical_composed_and_as_processes(adaptive_runs):
    """The adaptive 10 Hz runs of the test above, composed and as processes, to the bit.

    Four cycles on PLANT_SET with the assembly terms neutral; this test ran its own two
    runs, two cycles on the default assembly terms, before they were shared. The
    processes-equal-composed property on the default plant is test_graph.py's.
    """
    a, b = adaptive_runs(False), adaptive_runs(True)

    def trace(col):
        seen = {}
        for m in col.messages['measurement']:
            seen.setdefault(stamp_to_ns(m.header.stamp), m.position[1])
        return np.array([seen[k] for k in sorted(seen)])

    assert np.array_equal(trace(a), trace(b))
    assert np.array_equal(_estimates(a), _estimates(b))


def test_adaptive_estimate_freezes_resets_and_refuses_a_non_invertible_seed():
    # 5 cycles, 0.5 s, though the events are at 0.1 and 0.2 s: they go by the stamps this
    # runner has seen, which may lag the plant (one CI run here reset at the end of a
    # 0.3 s run, and no row adapted after it).
    f, cycles = 10.0, 5
    params = _params(f, cycles, {**_bw(SEED), 'adaptive': True}, _bw(PLANT_SET))
    events = {}
    col_ref = []

    def during(client, t_s):
        node = '/bouc_wen_compensator'
        n = len(col_ref[0].messages['compensator_estimate'])
        if t_s >= 0.1 and 'frozen' not in events:
            assert client.set_parameters(node, {'adaptive_frozen': True})[0][0]
            client.spin_until(lambda: False, 0.05)
            events['frozen'] = len(col_ref[0].messages['compensator_estimate'])
        elif t_s >= 0.2 and 'reset' not in events:
            events['before_reset'] = n
            # A seed breaking d > 2AB/(B+C) is refused and changes nothing.
            ok, reason = client.set_parameters(node, {'bouc_wen_A': 5 * SEED.A})[0]
            assert not ok and 'invert' in reason.lower(), reason
            assert client.set_parameters(node, {'adaptive_frozen': False,
                                                'adaptive_reset_epoch': 1})[0][0]
            events['reset'] = n

    col, _ = _run(params, f, cycles, during=during, topics=('compensator_estimate',),
                  col_ref=col_ref)
    assert set(events) == {'frozen', 'before_reset', 'reset'}
    est = _estimates(col)
    # Adapting before the freeze (0.1 s at 10 Hz closes about 30 regression rows of 3 V).
    assert events['frozen'] >= 5
    # Reset: an estimate equal to the seed is published, then it adapts on.
    after = est[events['reset']:]
    seed = np.array([SEED.A, SEED.B, SEED.C])
    assert np.any(np.all(np.isclose(after, seed, rtol=1e-12), axis=1))
    # Frozen: no estimate between the freeze and the reset. Counting what the collector
    # had at each call misreads it on a loaded host (estimates published before the
    # freeze were still arriving: 7 once); their stamps (plant time of the row) show
    # it: while adapting a row closes every ~3 ms, and the seed estimate of the reset
    # comes after a gap of most of the 0.1 s frozen.
    stamps = [stamp_to_ns(m.header.stamp) for m in col.messages['compensator_estimate']]
    j = next(i for i in range(events['frozen'] - 5, len(est))
             if np.all(np.isclose(est[i], seed, rtol=1e-12)))
    assert (stamps[j] - stamps[j - 1]) * 1e-9 >= 0.03, (stamps[j - 1], stamps[j])
    assert not np.allclose(after[-1], seed, rtol=1e-3)


@pytest.mark.parametrize('f,mode,handovers', [(10.0, 'voltage', 0), (100.0, 'charge', 1)])
def test_auto_drive_picks_the_thesis_amplifier_without_a_voltage_step(f, mode, handovers):
    # Table 16 ran 10 Hz on the voltage amplifier, Table 17's 100 Hz on the charge one.
    cycles = 8 if f == 10.0 else 40
    col, diags = _run(_params(f, cycles, plant={'amplifier_mode': 'auto'}), f, cycles)
    st = _plant_status(diags)
    assert st['drive_mode'] == mode
    assert int(st['handovers']) == handovers
    bound = 0.3026927764717832   # max_handover_step_v default: 0.1 um of nozzle stroke
    assert float(st['handover_max_step_v']) <= bound + 1e-12
    print(f'\n{f} Hz auto drive: {st["drive_mode"]}, {st["handovers"]} hand-over(s), '
          f'largest hand-over step {float(st["handover_max_step_v"]):.4f} V, '
          f'drive estimate {float(st["drive_f_hz"]):.2f} Hz')


def _laser(col):
    seen = {}
    for m in col.messages['measurement']:
        seen.setdefault(stamp_to_ns(m.header.stamp), m.position[list(m.name).index('laser')])
    return np.array([seen[k] for k in sorted(seen)])


# 100 Hz on the rate-dependent plant, laser and analysis on every 10 kHz step (as the
# beyond_100hz_* scenarios).
# Issue 10's claims on the model they were made for: the assembly terms of issue 18 (the
# flapper's play, 1.3 % of the stroke, below any compensator on the stack) neutral; the
# campaign's beyond_* runs show them on the default plant (docs/campaign.md).
_FAST = {'rate_dependent': True, 'laser_rate_hz': 0.0, **MODEL_TERMS}


def _fast_params(cycles, compensator):
    params = _params(100.0, cycles, compensator=compensator, plant=_FAST)
    params['hysteresis_analyzer']['sample_rate_hz'] = 0.0
    return params


def test_preview_in_the_compensator_node_equals_the_core_loop():
    # lead_periods on the node and in core.loop.simulate are one code path
    # (ReferencePreview): the fixed compensator's graph run equals the core run to the bit.
    cycles = 4
    col, _ = _run(_fast_params(cycles, {'lead_periods': 1.0}), 100.0, cycles)
    ref = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=100.0,
                         cycles=cycles)
    core = simulate(ref, RATE, 'pi_feedforward', replace(PlantParams(), **_FAST),
                    lead_periods=1.0)
    assert np.array_equal(_laser(col), core.laser)
    plain = simulate(ref, RATE, 'pi_feedforward', replace(PlantParams(), **_FAST))
    assert not np.array_equal(plain.laser, core.laser)


def test_adaptive_compensator_with_preview_holds_100hz_below_1_percent():
    # Issue 10's claim at 100 Hz over the graph, against the thesis's fixed setup.
    cycles = 10
    fixed, _ = _run(_fast_params(cycles, {}), 100.0, cycles)
    adaptive, _ = _run(_fast_params(cycles, {'adaptive': True, 'lead_periods': 1.0}),
                       100.0, cycles, topics=('compensator_estimate',))
    h_fixed, h_adapt = inner_mean(_hysteresis(fixed)), inner_mean(_hysteresis(adaptive))
    print(f'\n100 Hz: fixed {h_fixed:.3f} %, adaptive + preview {h_adapt:.3f} % '
          f'(per cycle {np.round(_hysteresis(adaptive), 2)})')
    assert h_fixed > thesis.SPEC_HYSTERESIS_PERCENT
    assert h_adapt <= 1.0
    assert all(d > 2 * a * b / (b + c) for a, b, c, d in
               (m.position[:4] for m in adaptive.messages['compensator_estimate']))


def test_adaptive_compensator_follows_the_auto_drive_in_step():
    # Automatic drive at 100 Hz: the plant hands over to charge drive in cycle 2 and
    # says so in each measurement (charge_drive); the compensator swaps to its charge
    # estimate at that sample. Bit-identical composed and as processes, and below 1 %.
    cycles = 6
    params = _fast_params(cycles, {'adaptive': True, 'lead_periods': 1.0})
    params['plant_simulator']['amplifier_mode'] = 'auto'
    a, diags = _run(params, 100.0, cycles, topics=('compensator_estimate',))
    b, _ = _run(params, 100.0, cycles, processes=True, topics=('compensator_estimate',))
    assert np.array_equal(_laser(a), _laser(b))
    assert np.array_equal(_estimates(a), _estimates(b))
    st = _plant_status(diags)
    assert st['drive_mode'] == 'charge' and int(st['handovers']) == 1
    charge = {stamp_to_ns(m.header.stamp): m.position[list(m.name).index('charge_drive')]
              for m in a.messages['measurement']}
    t_hand = min(k for k, c in charge.items() if c == 1.0)
    # The estimate in use after the hand-over is the charge one: about 5 % of the loop.
    est = [(stamp_to_ns(m.header.stamp), m.position[0])
           for m in a.messages['compensator_estimate']]
    assert all(A < 0.2 * SEED.A for t, A in est if t >= t_hand)
    assert any(A > 0.5 * SEED.A for t, A in est if t < t_hand)
    h = _hysteresis(a)
    print(f'\n100 Hz auto drive: hand-over at {t_hand * 1e-9:.4f} s, per cycle {np.round(h, 2)}')
    assert inner_mean(h) <= 1.0

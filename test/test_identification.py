"""Identification (core/identification.py, identify CLI): known parameters come back.

Bags are made the cheap way (core.loop.simulate, open loop, then rosbags' Writer in the
node graph's topic layout) and one the real way (the five-node graph in lockstep,
recorded with the package's BagRecorder). Sensor noise is on (seeded) in all of them:
σ = 0.1 µm / 3 at the nozzle (Section 3.7, docs/model.md).
"""

import math
import os
import subprocess
import sys

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

from piezo_flapper_ros.cli import identify as identify_cli
from piezo_flapper_ros.runner import identify
from piezo_flapper_ros.core import identification as ident
from piezo_flapper_ros.core.dynamics_fit import fit_dynamics
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.bouc_wen import BoucWenParams, h_step, NAMED_SETS
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.metrics import hysteresis_percent
from piezo_flapper_ros.core.plant import MODEL_TERMS, PlantParams, thesis_model
from piezo_flapper_ros.core.signals import make_reference

G = PlantParams().stroke_gain           # coupling × lever = 0.548 (docs/model.md)
NOISE = thesis.SENSOR_NOISE_M / 3.0     # laser σ, m
P12 = BoucWenParams()                   # Table 12
SET_A = 'table15_0.1Hz_sine'            # Table 15 sets that keep d > 2AB/(B+C) with
SET_B = 'table15_1Hz_triangle'          # Table 12's d (docs/model.md): C < 0 and C > 0
TS = get_typestore(Stores.ROS2_KILTED)
JOINT_STATE = 'sensor_msgs/msg/JointState'


# ----------------------------------------------------------------------- helpers

def open_loop(kind, f, cycles, seed, params=P12, rate=1000.0, **plant):
    """Record of an open-loop 0-150 V run (Section 4.2: the stack driven over its range)."""
    ref = make_reference(kind, amplitude=75.0, offset=75.0, frequency_hz=f, cycles=cycles,
                         unit='V')
    # The model alone (no assembly terms): these tests ask whether identify gives back the
    # set the plant was made with.
    return simulate(ref, rate, mode='open_loop',
                    plant_params=PlantParams(bouc_wen=params, seed=seed,
                                             **dict(MODEL_TERMS, **plant)))


def write_bag(path, rec):
    """Write a run as the graph would: measurement, drive and reference JointStates."""
    js = TS.types[JOINT_STATE]
    header = TS.types['std_msgs/msg/Header']
    stamp = TS.types['builtin_interfaces/msg/Time']
    empty = np.zeros(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, JOINT_STATE, typestore=TS)
                 for t in ('/measurement', '/drive', '/reference')}
        for k in range(rec.t.size):
            ns = int(round(rec.t[k] * 1e9))
            h = header(stamp=stamp(sec=ns // 10**9, nanosec=ns % 10**9), frame_id='')
            msgs = {'/measurement': js(header=h, name=['strain_gauge', 'laser'],
                                       position=np.array([rec.strain_gauge[k], rec.laser[k]]),
                                       velocity=empty, effort=np.full(2, rec.v_piezo[k])),
                    '/drive': js(header=h, name=['drive'], position=empty, velocity=empty,
                                 effort=np.array([rec.drive[k]])),
                    '/reference': js(header=h, name=['reference'], position=empty,
                                     velocity=empty, effort=np.array([rec.reference[k]]))}
            for topic, m in msgs.items():
                w.write(conns[topic], ns, TS.serialize_cdr(m, JOINT_STATE))
    return str(path)


def rel(a, b):
    return abs(a / b - 1.0)


@pytest.fixture(scope='module')
def table15_runs(bags):
    """The two Table 15 bags read back as identification runs."""
    return [identify.load_run(bags[SET_A]), identify.load_run(bags[SET_B])]


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Bags of the simulator: Table 12 at 1 Hz (fit) and 0.5 Hz (held out), two Table 15 sets."""
    d = tmp_path_factory.mktemp('bags')
    return {
        # The thesis's 5-cycle test at a 1 kHz laser (Section 4.3, Section 1.4).
        'sine_1hz': write_bag(d / 'sine_1hz', open_loop('sine', 1.0, 5, seed=1)),
        'triangle_0p5hz': write_bag(d / 'triangle_0p5hz',
                                    open_loop('triangle', 0.5, 3, seed=2)),
        # 50 s at 0.1 Hz: the plant integrated at 10 kHz inside (a 0.1 Hz drive does not
        # need the default 100 kHz; the mode is integrated exactly either way).
        SET_A: write_bag(d / SET_A, open_loop('sine', 0.1, 5, 3, NAMED_SETS[SET_A],
                                              internal_rate_hz=10e3)),
        SET_B: write_bag(d / SET_B, open_loop('triangle', 1.0, 5, 4, NAMED_SETS[SET_B])),
    }


# ------------------------------------------------------------- the model itself

bw_sets = st.builds(
    lambda a, b, ratio, d: BoucWenParams(A=a, B=b, C=ratio * b, d=d),
    st.floats(0.05e-6, 0.5e-6), st.floats(0.005, 0.08), st.floats(-0.95, 0.95),
    st.floats(0.3e-6, 1.0e-6))


@settings(max_examples=150, deadline=None)
@given(p=bw_sets, path=st.lists(st.floats(-20.0, 150.0), min_size=2, max_size=60))
def test_fast_path_equals_h_step(p, path):
    # The identification's inlined n = 1 loop must be bouc_wen.h_step exactly (it is the
    # same closed form); C < 0 (Table 15) exercises the B − C branches.
    fast = ident.hysteresis_path(p, path)
    h, ref = 0.0, []
    for a, b in zip([path[0]] + path[:-1], path):
        h = h_step(p, h, b - a)
        ref.append(h)
    assert np.max(np.abs(fast - np.array(ref))) <= 1e-12 * p.h_bound


def test_ols_is_exact_on_the_model_and_finds_the_sensor_zero():
    # Noise-free model output with a 2 um sensor offset: the summed n = 1 update is
    # exactly linear in (A, B, C), and the Σ|ΔV| column recovers the offset.
    t, v = make_reference('sine', amplitude=75.0, offset=75.0, frequency_hz=1.0, cycles=2,
                          unit='V').sample(500.0)
    p = BoucWenParams(A=0.2023, B=0.02433, C=-0.008, d=0.6025)   # h in um
    x = ident.model_stroke(p, v) + 2.0
    a, b, c, offsets = ident.ols_abc([(v, x)], p.d)
    # What is left is the trapezoidal step mean h̄ (up to 0.94 V per step here): 2e-5,
    # shrinking as the square of the step.
    assert rel(a, p.A) < 1e-4 and rel(b, p.B) < 1e-4 and abs(c - p.C) < 1e-4 * p.B
    assert offsets[0] == pytest.approx(-2.0, abs=1e-4)


# ------------------------------------------------------- Table 12 from a bag

def test_table12_bag_gives_the_parameters_back(bags, tmp_path):
    out = tmp_path / 'params.yaml'
    rep = tmp_path / 'report.json'
    rc = identify_cli.main([bags['sine_1hz'], '--validate', bags['triangle_0p5hz'],
                            '--out', str(out), '--report', str(rep)])
    assert rc == identify_cli.EXIT_OK
    import json
    report = json.loads(rep.read_text())
    fit = report['fit']
    # Parameters within a few percent of Table 12 (issue 7). d, A, B are pinned to
    # 0.1 % by 5000 samples; C is a tenth of B and 5 cycles pin it to ~2.5 % (1 σ).
    for k in ('d', 'A', 'B'):
        assert rel(fit[k], getattr(P12, k)) < 0.01, k
    assert rel(fit['C'], P12.C) < 0.05
    for k in ('d', 'A', 'B', 'C'):
        assert abs(fit[k] - getattr(P12, k)) < 4.0 * fit['stderr'][k], k
    # The invertibility margin d − 2AB/(B+C) = 0.229 um/V (docs/model.md).
    assert fit['invertibility_margin_m_per_v'] == pytest.approx(P12.min_slope, rel=0.01)
    # The fit reaches the noise floor: what is left is the laser's σ = 33 nm.
    assert fit['rms_m'] == pytest.approx(NOISE, rel=0.1)
    assert fit['rms_percent_of_stroke'] < 2.0      # thesis: ~2 % (Section 3.4.5)
    # Held out, another shape and frequency: within 1 % of full stroke at every sample.
    (held,) = report['validation']
    assert held['frequency_hz'] == pytest.approx(0.5, rel=1e-3)
    assert held['max_percent'] < 1.0 and held['passed']
    # The file is what the nodes declare, keyed for any namespace.
    nodes = identify.read_parameter_file(out)
    plant, comp = nodes['plant_simulator'], nodes['bouc_wen_compensator']
    for k in ('A', 'B', 'C', 'd', 'n'):
        assert plant[f'bouc_wen_{k}'] == comp[f'bouc_wen_{k}'] == pytest.approx(fit[k])
    assert comp['stroke_gain'] == pytest.approx(G)
    assert plant['coupling'] * plant['lever'] == pytest.approx(G)
    # Keyed by the nodes' full names, so `ros2 param load /bouc_wen_compensator` (rclpy's
    # parameter_dict_from_yaml_file) finds its section as --params-file does.
    from rclpy.parameter import parameter_dict_from_yaml_file
    loaded = parameter_dict_from_yaml_file(str(out), target_nodes=['/bouc_wen_compensator'])
    assert {k: m.value.double_value for k, m in loaded.items()} == pytest.approx(comp)


def test_table12_model_reproduces_the_loop_shape(bags):
    run = identify.load_run(bags['sine_1hz'])
    fit = ident.fit_bouc_wen([run], G)
    # The quasi-static 0-150 V loop of the fitted model against Table 12's: 14.61 %
    # hysteresis (docs/model.md) within 0.1 point.
    v = make_reference('sine', amplitude=75.0, offset=75.0, frequency_hz=1.0, cycles=2,
                       unit='V').sample(2000.0)[1]
    half = v.size // 2
    got = hysteresis_percent(v[half:], ident.model_stroke(fit.params, v)[half:])
    want = hysteresis_percent(v[half:], ident.model_stroke(P12, v)[half:])
    assert want == pytest.approx(14.61, abs=0.05)
    assert got == pytest.approx(want, abs=0.1)
    # The 1 kHz staircase drive makes the mode's output lead the sampled voltage by
    # T/2 − 2ζ/ω_n less the ripple (docs/identification.md): the fitted delay is that.
    assert -0.2e-3 < fit.delay_s < -0.1e-3


def test_without_the_delay_the_staircase_biases_a(bags):
    # The same bag without the delay parameter: A comes out low by ~0.5 %, a bias six
    # times its standard error; with the delay it is within the noise (test above).
    run = identify.load_run(bags['sine_1hz'])
    fit = ident.fit_bouc_wen([run], G, fit_delay=False)
    assert fit.params.A < P12.A - 3.0 * fit.stderr['A']


# ------------------------------------------------- Table 15: one set per frequency

def test_two_table15_sets_come_back_and_their_drift_is_reported(table15_runs):
    report, pooled, _, per = identify.identify(table15_runs, per_frequency=True)
    for (run, fit), name in zip(per, (SET_A, SET_B)):
        truth = NAMED_SETS[name]
        for k in ('d', 'A', 'B'):
            assert rel(getattr(fit.params, k), getattr(truth, k)) < 0.02, (name, k)
        # C is −0.008 and +0.0036 1/V: 5 % of it, or 3 standard errors.
        assert abs(fit.params.C - truth.C) < max(0.05 * abs(truth.C), 3 * fit.stderr['C'])
        assert fit.rms_m == pytest.approx(NOISE, rel=0.1)
    # 0.1 Hz and 1 Hz, estimated from the voltage spectrum (no run_info in these bags).
    drift = report['drift']
    assert drift['frequencies_hz'] == pytest.approx([0.1, 1.0], rel=1e-3)
    # The two sets differ far beyond their standard errors in A, B and C (Table 15) and
    # share d (Table 12's): the report says which is which.
    for k in ('A', 'B', 'C'):
        assert drift['parameters'][k]['significant'], k
    assert not drift['parameters']['d']['significant']
    slope = drift['parameters']['A']['slope_per_decade']
    assert slope == pytest.approx(NAMED_SETS[SET_B].A - NAMED_SETS[SET_A].A, rel=0.05)
    # One set for both frequencies fits clearly worse than one per frequency.
    assert pooled.rms_m > 3.0 * max(f.rms_m for _, f in per)


def test_a_held_out_run_of_another_set_fails_validation(table15_runs):
    # The check can fail: the 1 Hz-triangle set predicts the 0.1 Hz-sine run (whose A is
    # 25 % lower, Table 15) far outside 1 % of stroke.
    run_a, run_b = table15_runs
    fit = ident.fit_bouc_wen([run_b], G)
    q = ident.simulation_error(fit.params, run_a, G, delay_s=fit.delay_s)
    assert q['max_percent'] > 1.0


def test_per_frequency_cli_writes_one_file_per_run(bags, tmp_path):
    out = tmp_path / 'p.yaml'
    rc = identify_cli.main([bags[SET_B], bags['sine_1hz'], '--per-frequency', '--out', str(out)])
    assert rc == identify_cli.EXIT_OK
    files = sorted(p.name for p in tmp_path.glob('p_*.yaml'))
    assert files == ['p_0_' + SET_B + '.yaml', 'p_1_sine_1hz.yaml']
    a = identify.read_parameter_file(tmp_path / files[0])['plant_simulator']
    assert rel(a['bouc_wen_A'], NAMED_SETS[SET_B].A) < 0.02


# -------------------------------------------------- standard errors, n, speed

def test_standard_errors_match_the_scatter_over_noise_seeds():
    # The quasi-static model (no dynamics) with the laser's noise, 40 seeds: the reported
    # standard error of each parameter must be the spread of its estimates, within the
    # ±22 % a 40-sample standard deviation can be off by (chi-square, 39 dof, 95 %).
    t, v = make_reference('sine', amplitude=75.0, offset=75.0, frequency_hz=1.0, cycles=2,
                          unit='V').sample(500.0)
    y0 = G * ident.model_stroke(P12, v)
    fits = []
    for seed in range(40):
        y = y0 + np.random.default_rng(seed).normal(0.0, NOISE, y0.size)
        fits.append(ident.fit_bouc_wen([ident.Run(t, v, y)], G, fit_delay=False))
    for k in ('d', 'A', 'B', 'C'):
        values = np.array([getattr(f.params, k) for f in fits])
        stated = np.mean([f.stderr[k] for f in fits])
        assert 0.75 < np.std(values, ddof=1) / stated < 1.25, k
        # ...and the estimates centre on the truth (3 standard errors of their mean).
        assert abs(np.mean(values) - getattr(P12, k)) < 3.0 * stated / math.sqrt(40), k


def test_exponent_n_is_fitted_when_asked():
    # n = 1.5 (Section 3.4.3 admits n = 1; the general form is Eq. 3.15), with B and C
    # scaled so that the loop is Table 12's size (B·h^0.5 ~ Table 12's B at h ~ 4 um).
    p = BoucWenParams(A=P12.A, B=P12.B / 2e-3, C=P12.C / 2e-3, d=P12.d, n=1.5)
    t, v = make_reference('sine', amplitude=75.0, offset=75.0, frequency_hz=1.0, cycles=2,
                          unit='V').sample(400.0)
    y = G * ident.model_stroke(p, v) + np.random.default_rng(7).normal(0.0, NOISE, v.size)
    fit = ident.fit_bouc_wen([ident.Run(t, v, y)], G, fit_n=True, fit_delay=False)
    assert abs(fit.params.n - 1.5) < max(3.0 * fit.stderr['n'], 0.01)
    assert rel(fit.params.d, p.d) < 0.01 and rel(fit.params.A, p.A) < 0.03
    assert fit.rms_m == pytest.approx(NOISE, rel=0.1)


def test_laser_at_1khz_in_a_10khz_run_is_read_at_its_own_instants(tmp_path):
    # A 10 kHz run holds each 1 kHz laser sample for 10 steps; identification keeps the
    # instants the laser really sampled (core/plant.py Sensor: multiples of 1 ms).
    rec = open_loop('sine', 2.0, 1, seed=5, rate=10000.0)
    path = write_bag(tmp_path / 'fast', rec)
    run = identify.load_run(path, sensor_rate_hz=1000.0)
    assert run.t.size == 501
    assert np.array_equal(run.y, rec.laser[::10])
    assert np.allclose(np.diff(run.t), 1e-3)
    every = identify.load_run(path)          # no run_info here: every sample is kept
    assert every.t.size == rec.t.size


def test_voltage_falls_back_on_the_drive_of_the_step_before(tmp_path):
    rec = open_loop('sine', 1.0, 1, seed=6)
    rec.v_piezo[:] = np.nan          # a lab bag without the voltage monitor
    run = identify.load_run(write_bag(tmp_path / 'novolt', rec))
    # The plant holds drive[k-1] over the step that ends at t_k.
    assert np.array_equal(run.v[1:], rec.drive[:-1])


def test_a_model_the_compensator_cannot_invert_gets_no_compensator_section(tmp_path, capsys):
    # Table 15's 1 Hz-sine set with Table 12's d has 2AB/(B+C) = 0.642 > d = 0.602 um/V
    # (docs/model.md): the plant can run it, the inverse cannot exist.
    name = 'table15_1Hz_sine'
    assert NAMED_SETS[name].min_slope < 0.0
    bag = write_bag(tmp_path / 'bag', open_loop('sine', 1.0, 2, 10, NAMED_SETS[name]))
    out = tmp_path / 'p.yaml'
    assert identify_cli.main([bag, '--out', str(out)]) == identify_cli.EXIT_CHECK_FAILED
    assert 'NOT invertible' in capsys.readouterr().out
    nodes = identify.read_parameter_file(out)
    assert set(nodes) == {'plant_simulator'}
    assert rel(nodes['plant_simulator']['bouc_wen_A'], NAMED_SETS[name].A) < 0.02


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    rc = identify_cli.main([str(tmp_path / 'missing'), '--out', str(tmp_path / 'p.yaml')])
    assert rc == identify_cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith('identify:') and '\n' not in err
    assert not (tmp_path / 'p.yaml').exists()


# --------------------------------------------------------------------- dynamics

def test_mode_damping_and_gain_from_a_chirp_and_a_step(tmp_path):
    # Open-loop voltage chirp ±2 V around 30 V up past the mode, and a 10 → 30 V step, at
    # 20 kHz with the strain gauge read every step (Section 3.7 found the mode by chirp).
    p = thesis_model(PlantParams(seed=8))
    chirp = make_reference('chirp', amplitude=2.0, offset=30.0, f0_hz=10.0, f1_hz=3000.0,
                           duration=1.0, unit='V')
    step = make_reference('step', amplitude=20.0, offset=10.0, t_step=0.01, duration=0.03,
                          unit='V')
    for ref in (chirp, step):
        rec = simulate(ref, 20000.0, mode='open_loop', plant_params=p)
        path = write_bag(tmp_path / ref.kind, rec)
        run = identify.load_run(path, sensor='strain_gauge')
        fit = fit_dynamics(run, P12, G)
        # Section 3.7: 1645 Hz; damping 0.172 from Table 11 (docs/model.md). The mode test
        # of test_thesis_core allows 1.5 % and 10 %; here 1.5 % and 5 %.
        assert fit.mode_hz == pytest.approx(thesis.ASSEMBLY_MODE_HZ, rel=0.015), ref.kind
        assert fit.damping_ratio == pytest.approx(p.damping_ratio, rel=0.05), ref.kind
        # Static gain against the Bouc-Wen stroke: 1 when the static model is right.
        assert fit.gain == pytest.approx(1.0, abs=0.01), ref.kind
        # Without the hysteresis model: m/V between the loop's smallest and largest slope.
        lin = fit_dynamics(run)
        assert G * P12.min_slope < lin.gain < G * P12.d, ref.kind
    out = tmp_path / 'p.yaml'
    rc = identify_cli.main([bag_of_table12(tmp_path), '--dynamics', str(tmp_path / 'chirp'),
                            '--out', str(out)])
    assert rc == identify_cli.EXIT_OK
    plant = identify.read_parameter_file(out)['plant_simulator']
    assert plant['mode_hz'] == pytest.approx(thesis.ASSEMBLY_MODE_HZ, rel=0.015)
    assert plant['damping_ratio'] == pytest.approx(p.damping_ratio, rel=0.05)


def bag_of_table12(tmp_path):
    return write_bag(tmp_path / 'sine_1hz_b', open_loop('sine', 1.0, 2, seed=9))


# ----------------------------------------------------- the node graph and nodes

def _graph_bag(node_params, rate_hz, duration_s, bag_path, run_info):
    """Run the composed graph in lockstep and record it with the package's recorder."""
    from piezo_flapper_ros.bag.recorder import BagRecorder, snapshot_parameters
    from piezo_flapper_ros.runner.graph import Client, Collector, Graph
    from piezo_flapper_ros.runner.lockstep import run_lockstep
    client = Client()
    graph = Graph(node_params)
    recorder = None
    try:
        graph.start()
        collector = Collector(client, '', ('measurement',))
        client.wait_for_graph(graph, timeout=60.0)
        params = snapshot_parameters(client, [graph.fq(n) for n in graph.nodes])
        recorder = BagRecorder(client.node, bag_path, topics=('measurement', 'drive',
                                                              'reference'),
                               run_info=run_info, parameters=params)
        steps = int(round(duration_s * rate_hz))
        run_lockstep(client, graph, steps * int(round(1e9 / rate_hz)), collector, 300.0)
        client.spin_until(lambda: False, 0.5)
    finally:
        # The recorder's readers first (experiment.run: a Fast DDS deadlock otherwise).
        if recorder is not None:
            recorder.close()
        graph.stop()
        client.close()
    return str(bag_path)


def test_identification_from_a_recorded_graph_run(tmp_path):
    # The Table 15 1 Hz scenario (0-150 V sine, open loop, 3 cycles, 1 kHz) run by the
    # nodes and recorded: the recorder's run_info tells identify the reference and rates.
    from piezo_flapper_ros.runner import experiment, scenario
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sc = scenario.load(os.path.join(root, 'config', 'scenarios',
                                    'table15_open_loop_sine_1hz.yaml'))
    params, analysis, ref = experiment.prepare(sc)
    path = _graph_bag(params, sc.control_rate_hz, ref.duration, tmp_path / 'bag',
                      {'scenario': sc.as_dict(), 'analysis': analysis})
    run = identify.load_run(path)
    assert run.kind == 'sine' and run.frequency_hz == 1.0
    assert run.t.size == 3001
    # The Table 15 scenarios run the bare APA (Section 4.2): coupling and lever 1, so the
    # stroke gain is 1, and the bare APA's set is Table 12.
    fit = ident.fit_bouc_wen([run], 1.0)
    for k in ('d', 'A', 'B'):
        assert rel(getattr(fit.params, k), getattr(P12, k)) < 0.01, k
    assert rel(fit.params.C, P12.C) < 0.1     # 3 cycles: C to ~3 % (1 σ)
    assert fit.rms_m == pytest.approx(NOISE, rel=0.1)


def test_parameter_file_loads_at_start_and_live(bags, tmp_path):
    from piezo_flapper_ros.runner.graph import Client
    out = tmp_path / 'params.yaml'
    anywhere = tmp_path / 'params_any.yaml'
    assert identify_cli.main([bags[SET_B], '--out', str(out)]) == identify_cli.EXIT_OK
    assert identify_cli.main([bags[SET_B], '--out', str(anywhere), '--target', '/**']) == \
        identify_cli.EXIT_OK
    assert identify.read_parameter_file(anywhere) == identify.read_parameter_file(out)
    nodes = identify.read_parameter_file(out)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get('PYTHONPATH', ''))
    procs = {}
    client = Client()
    try:
        # At start with --ros-args --params-file: the plant in a namespace from the
        # '/**/<node>' file, the compensator from the default '/<node>' file.
        starts = {'plant_simulator': (anywhere, ['-r', '__ns:=/act1']),
                  'bouc_wen_compensator': (out, [])}
        for name, (path, extra) in starts.items():
            procs[name] = subprocess.Popen(
                [sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}', '--ros-args',
                 '--params-file', str(path)] + extra, env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for name, fq in (('plant_simulator', '/act1/plant_simulator'),
                         ('bouc_wen_compensator', '/bouc_wen_compensator')):
            want = nodes[name]
            got = client.get_parameters(fq, list(want), timeout=30.0)
            assert got == pytest.approx(want), name
        # Live: a compensator started with Table 12 takes the whole set in one call.
        procs['live'] = subprocess.Popen(
            [sys.executable, '-m', 'piezo_flapper_ros.nodes.bouc_wen_compensator', '--ros-args',
             '-r', '__ns:=/live'], env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        comp = nodes['bouc_wen_compensator']
        before = client.get_parameters('/live/bouc_wen_compensator', ['bouc_wen_A'],
                                       timeout=30.0)
        assert before['bouc_wen_A'] == P12.A
        assert client.set_parameters_atomically('/live/bouc_wen_compensator', comp) == \
            (True, '')
        assert client.get_parameters('/live/bouc_wen_compensator', list(comp)) == \
            pytest.approx(comp)
    finally:
        client.close()
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                # A host this slow to shut a node down fails nothing this test checks.
                p.kill()
                p.wait(10)

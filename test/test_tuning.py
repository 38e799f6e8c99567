"""PI tuning to Table 7 (core/tuning.py, tune CLI), and the tuned gains in a running graph.

Table 7: rise < 2 ms, settling < 5 ms to 1 %, overshoot < 10 %, undershoot < 1 %,
bandwidth > 150 Hz at −3 dB or 90°. The tuner adds phase margin ≥ 45° and gain margin
≥ 6 dB over the stack's slope range; "with margin" is asserted as ≥ 25 % inside every
limit at 10 kHz (docs/identification.md).
"""

from dataclasses import replace
import json
import math

import numpy as np
import pytest

from piezo_flapper_ros.cli import tune as tune_cli
from piezo_flapper_ros.runner import identify
from piezo_flapper_ros.schema import params_file
from piezo_flapper_ros.core import identification as ident
from piezo_flapper_ros.core import linear_loop, thesis, tuning
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.metrics import step_info
from piezo_flapper_ros.core.pi import PIGains
from piezo_flapper_ros.core.plant import MODEL_TERMS, PlantParams, thesis_model
from piezo_flapper_ros.core.signals import make_reference, Step


def model_params(**kw):
    """PlantParams on the thesis's model (no assembly terms, issue 18): these tests
    check the algorithm against the model it was built for."""
    return thesis_model(PlantParams(**kw))


RATE = 10000.0          # Hz: the control rate of docs/model.md and the Section 4.4 step
TABLE7 = {'rise_time_s': thesis.SPEC_RISE_TIME_S,
          'settling_time_s': thesis.SPEC_SETTLING_TIME_S,
          'overshoot_percent': thesis.SPEC_OVERSHOOT_PERCENT,
          'undershoot_percent': thesis.SPEC_UNDERSHOOT_PERCENT}


@pytest.fixture(scope='module')
def tuned():
    return tuning.tune(model_params(), RATE)


# ----------------------------------------------------------------- the models

@pytest.mark.parametrize('rate', [RATE, 3000.0])
@pytest.mark.parametrize('mode', ['pi', 'pi_feedforward'])
def test_step_run_is_simulate_between_and_at_the_samples(rate, mode):
    # The tuner's internal-rate run must be the loop the nodes run: at the control
    # instants it equals core.loop.simulate bit for bit (noise off; 3 kHz: 34 sub-steps).
    p = tuning.quiet(model_params())
    rec = tuning.step_run(p, PIGains(), rate, mode=mode)
    ref = simulate(Step(10e-6, 0.0, 2e-3, 30e-3), rate, mode=mode, plant_params=p,
                   gains=PIGains())
    t, x = rec.sampled
    assert np.array_equal(x, ref.x_flapper) and np.array_equal(t, ref.t)
    assert np.array_equal(rec.drive, ref.drive)


def test_linear_loop_is_the_small_signal_nonlinear_loop():
    # A 0.1 um step from rest: the stack moves along its slope at rest, d − A, so the
    # exactly discretised linear loop (ZOH, C(z) = kp + T·ki/(z − 1)) must reproduce the
    # nonlinear plant's samples; what is left (0.8 % of the step) is the Bouc-Wen
    # curvature over the step. At the slope d instead the loop is 24 % off.
    p = tuning.quiet(model_params())
    p = replace(p, strain_gauge_quantum_m=0.0, laser_quantum_m=0.0)
    gains = PIGains()
    amp = 0.1e-6
    rec = simulate(Step(amp, 0.0, 2e-3, 20e-3), RATE, mode='pi', plant_params=p, gains=gains)
    slope = p.bouc_wen.d - p.bouc_wen.A
    phi, gam, c = linear_loop.discrete_plant(p, slope, RATE)
    a = linear_loop.closed_loop_matrix((phi, gam, c), gains, RATE)
    b = np.concatenate((gains.kp * gam, [gains.ki / RATE]))
    z = np.zeros(a.shape[0])
    y = []
    for r in rec.reference:
        y.append(c @ z[:3])
        z = a @ z + b * r
    assert np.max(np.abs(np.array(y) - rec.x_flapper)) < 0.01 * amp


def test_margins_of_an_integrator_with_a_delay():
    # L(jω) = k/(jω)·e^(−jωτ): crossover at ω = k, PM = 90° − kτ (deg); the phase reaches
    # −180° at ω = π/(2τ), where GM = π/(2τk).
    k, tau = 1000.0, 150e-6
    f = np.geomspace(1.0, 1e4, 20000)
    w = 2 * np.pi * f
    loop = k / (1j * w) * np.exp(-1j * w * tau)
    gm, pm, f_gc, f_pc = linear_loop.margins(f, loop)
    assert pm == pytest.approx(90.0 - math.degrees(k * tau), abs=0.01)
    assert f_gc == pytest.approx(k / (2 * np.pi), rel=1e-4)
    assert gm == pytest.approx(20 * math.log10(math.pi / (2 * tau * k)), abs=0.01)
    assert f_pc == pytest.approx(1.0 / (4 * tau), rel=1e-4)


def test_operating_slopes_span_the_loop_of_the_design_stroke():
    bw = model_params().bouc_wen
    lo, rest, hi = linear_loop.operating_slopes(model_params(), thesis.CLOSED_LOOP_STROKE_M)
    # At rest the slope is d − A (h = 0); over a 0-15 um loop it stays inside the
    # forward map's range [d − 2AB/(B+C), d] (notes/numerics.md) and spans both sides.
    assert rest == pytest.approx(bw.d - bw.A)
    assert bw.min_slope < lo < rest < hi < bw.d


# ------------------------------------------------------------------- tuning

def test_tuned_gains_meet_table7_with_margin_at_10khz(tuned):
    assert tuned.feasible, tuned.message
    cons = tuned.evaluation.constraints
    for name, limit in TABLE7.items():
        assert cons[name]['value'] <= (0.75 if name != 'undershoot_percent' else 1.0) * limit
    assert cons['bandwidth_hz']['value'] >= 1.25 * thesis.SPEC_BANDWIDTH_HZ
    # Stable with margin at every slope of the operating loop, not only at rest.
    for q in tuned.evaluation.linear.values():
        assert q.stable and q.phase_margin_deg >= 45.0 and q.gain_margin_db >= 6.0
    assert cons['amplifier_range']['passed'] and cons['amplifier_slew']['passed']
    # The limiting constraint is the one with the least slack, and the message names it.
    name = min(cons, key=lambda k: cons[k]['slack'])
    assert tuned.limiting == name and name in tuned.message
    # What a recorded run shows (samples at 10 kHz) meets Table 7 too.
    sampled = tuned.evaluation.step['sampled']
    for k, limit in TABLE7.items():
        assert sampled[k] < limit if k != 'undershoot_percent' else sampled[k] <= limit


def test_tuned_antiwindup_recovers_from_saturation_faster_than_none(tuned):
    p = tuning.quiet(model_params())
    g = tuned.gains
    assert g.antiwindup == 'back_calculation' and g.tracking_time_constant > 0.0
    with_aw, _ = tuning.saturation_recovery(p, g, RATE)
    without, _ = tuning.saturation_recovery(p, PIGains(g.kp, g.ki, g.u_min, g.u_max, 'none'),
                                            RATE)
    assert with_aw < 5e-3                    # settles within Table 7's 5 ms after saturation
    assert without > 1.5 * with_aw           # a wound-up integral: 4.2 ms against 2.0 ms


def test_spec_cannot_be_met_at_500hz_and_the_report_says_by_how_much():
    res = tuning.tune(model_params(), 500.0)
    assert not res.feasible
    assert 'cannot be met at 500 Hz' in res.message
    failing = {k: c for k, c in res.evaluation.constraints.items() if not c['passed']}
    assert failing
    for name, c in failing.items():
        # Each miss is named with its value and its distance to the limit.
        assert name in res.message
        assert f"{abs(c['value'] - c['limit']):.3g}" in res.message
    # At a 250 Hz Nyquist rate a 150 Hz bandwidth needs more phase than the loop has.
    assert 'bandwidth_hz' in failing


def test_tune_cli_writes_live_settable_gains(tmp_path, capsys):
    out = tmp_path / 'gains.yaml'
    rep = tmp_path / 'tune.json'
    assert tune_cli.main(['--out', str(out), '--report', str(rep)]) == tune_cli.EXIT_OK
    text = capsys.readouterr().out
    assert 'limiting requirement' in text and 'PM' in text and 'GM' in text
    values = identify.read_parameter_file(out)['pi_controller']
    assert set(values) == {'kp', 'ki', 'antiwindup', 'tracking_time_constant', 'u_min',
                           'u_max'}
    assert all(isinstance(values[k], float) for k in ('kp', 'ki', 'u_min', 'u_max'))
    # Keyed /pi_controller: what `ros2 param load /pi_controller gains.yaml` reads.
    from rclpy.parameter import parameter_dict_from_yaml_file
    assert set(parameter_dict_from_yaml_file(str(out), target_nodes=['/pi_controller'])) == \
        set(values)
    report = json.loads(rep.read_text())
    assert report['feasible'] and report['kp'] == values['kp']
    # Infeasible rate: exit 1, the best gains still written, the shortfall printed.
    assert tune_cli.main(['--out', str(tmp_path / 'slow.yaml'), '--rate', '500']) == \
        tune_cli.EXIT_INFEASIBLE
    assert 'NOT MET' in capsys.readouterr().out
    assert (tmp_path / 'slow.yaml').exists()
    assert tune_cli.main(['--out', str(out), '--model', str(tmp_path / 'none.yaml')]) == \
        tune_cli.EXIT_BAD_INPUT


# ------------------------------------------------- identified model → live graph

def _model_file(tmp_path):
    """params.yaml identified from a 2-cycle open-loop run of the simulator (Table 12)."""
    rec = simulate(make_reference('sine', amplitude=75.0, offset=75.0, frequency_hz=1.0,
                                  cycles=2, unit='V'), 1000.0, mode='open_loop',
                   plant_params=model_params(seed=11))
    fit = ident.fit_bouc_wen([ident.Run(rec.t, rec.v_piezo, rec.laser)],
                             model_params().stroke_gain)
    path = tmp_path / 'params.yaml'
    params_file.write(path, identify.parameter_data(fit))
    return path


def test_tuned_gains_set_live_make_the_recorded_step_meet_table7(tmp_path):
    from piezo_flapper_ros.bag.recorder import BagRecorder
    from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
    from piezo_flapper_ros.runner.lockstep import run_lockstep
    model = _model_file(tmp_path)
    gains_file = tmp_path / 'gains.yaml'
    rep = tmp_path / 'tune.json'
    assert tune_cli.main(['--model', str(model), '--out', str(gains_file), '--report',
                          str(rep)]) == tune_cli.EXIT_OK
    predicted = json.loads(rep.read_text())['step']['sampled']
    gains = identify.read_parameter_file(gains_file)['pi_controller']
    nodes = identify.read_parameter_file(model)
    test = tuning.StepTest()
    # The Section 4.4 step scenario: 10 um at 2 ms, PI on the strain gauge (its noise
    # on), the laser read every step and noise-free so the 1 % band (0.1 um, 3 σ of the
    # sensor noise) measures the position, not the noise.
    # The plant is the identified model itself (assembly terms neutral, issue 18): the
    # test asks whether the graph gives the step the tuner predicted on that model.
    plant = dict(nodes['plant_simulator'], laser_rate_hz=0.0, laser_noise_m=0.0,
                 duration_s=test.duration, **MODEL_TERMS)
    params = graph_parameters({
        'reference_generator': {'kind': 'step', 'unit': 'm', 'amplitude': test.amplitude,
                                'offset': 0.0, 't_step': test.t_step,
                                'duration_s': test.duration},
        'pi_controller': {'mode': 'pi'},
        'plant_simulator': plant,
        'bouc_wen_compensator': nodes['bouc_wen_compensator'],
        'hysteresis_analyzer': {'period_s': 2 * test.duration, 'sample_rate_hz': 0.0},
    }, RATE)
    client = Client()
    graph = Graph(params)
    recorder = None
    bag = tmp_path / 'bag'
    try:
        graph.start()
        collector = Collector(client, '', ('measurement',))
        client.wait_for_graph(graph, timeout=60.0)
        before = client.get_parameters('/pi_controller', ['kp', 'ki'])
        assert before != {k: gains[k] for k in ('kp', 'ki')}
        # Live, over the parameter service, as `ros2 param load` would.
        assert client.set_parameters('/pi_controller', gains) == [(True, '')] * len(gains)
        assert client.get_parameters('/pi_controller', list(gains)) == gains
        recorder = BagRecorder(client.node, bag, topics=('measurement', 'drive'))
        steps = int(round(test.duration * RATE))
        run_lockstep(client, graph, steps * int(round(1e9 / RATE)), collector, 120.0)
        client.spin_until(lambda: False, 0.5)
    finally:
        # The recorder's readers first (experiment.run: a Fast DDS deadlock otherwise).
        if recorder is not None:
            recorder.close()
        graph.stop()
        client.close()
    run = identify.load_run(bag, sensor='laser')
    assert run.t.size == steps + 1
    info = step_info(run.t, run.y, test.t_step, band=thesis.SPEC_SETTLING_BAND)
    for k, limit in TABLE7.items():
        assert info[k] < limit if k != 'undershoot_percent' else info[k] <= limit, k
    # ...and it is the step the tuner predicted (the loop only adds the strain gauge's
    # noise, ~7 nm at the position through a ~240 Hz loop).
    assert info['rise_time_s'] == pytest.approx(predicted['rise_time_s'], rel=0.05)
    assert info['settling_time_s'] == pytest.approx(predicted['settling_time_s'], rel=0.2)


@pytest.mark.slow
@pytest.mark.parametrize('model', ['bare_apa', 'assembly'])
def test_campaign_tuned_profile_is_tune_on_the_identified_model(model):
    # Issue 18: the campaign's `tuned` gains (scenario.TUNED_GAINS[model]) are what `tune`
    # gives on the identified model: the stack fitted to the identification run of that
    # model (identification_bare_apa_1hz: the bare APA, stroke gain 1;
    # identification_assembly_1hz: the mounted assembly, the laser at the nozzle, the
    # design stroke gain; the graph reproduces these core runs to the bit) on the design
    # assembly (tune.load_model's neutral assembly terms). Re-run at 10 kHz.
    from piezo_flapper_ros.runner import scenario as scn
    bare = model == 'bare_apa'
    plant = replace(PlantParams(), flapper_mounted=not bare)
    ref = make_reference('triangle', amplitude=75.0, offset=75.0, frequency_hz=1.0,
                         cycles=3, unit='V')
    rec = simulate(ref, 1000.0, 'open_loop', plant)
    keep = ident.sensor_instants(rec.t, 1000.0)
    run = ident.Run(rec.t[keep], rec.v_piezo[keep], rec.laser[keep], label='id',
                    kind='triangle', frequency_hz=1.0)
    fitted = ident.fit_bouc_wen([run], 1.0 if bare else PlantParams().stroke_gain).params
    # The bare-APA fit recovers Table 12 within 1 % (Section 3.4.5); the assembly's sees
    # the mounted stack, whose A is 1.6 x that (docs/model.md section 9), through the
    # flapper's play: within 2 %, never the bare APA's set.
    want_a = plant.mounted_bouc_wen.A
    assert fitted.A == pytest.approx(want_a, rel=0.01 if bare else 0.02)
    model_params_ = replace(thesis_model(), bouc_wen=fitted)
    got = tuning.tune(model_params_, RATE)
    assert got.feasible, got.message
    want = scn.TUNED_GAINS[model][RATE]
    for k in ('kp', 'ki', 'tracking_time_constant'):
        assert getattr(got.gains, k) == pytest.approx(want[k], rel=1e-6), k
    if not bare:
        # The mounted loop's smaller slope (d - A) lets the same margins take a larger
        # integral gain than the bare APA's model: 6.64e9 against 5.11e9 V/(m s).
        assert want['ki'] > 1.2 * scn.TUNED_GAINS['bare_apa'][RATE]['ki']

"""The campaign end to end: scenarios run over the real graph, recorded, analysed, compared.

A short subset runs in both process modes; the reports must pass the same thesis and
spec tolerances and, since lockstep runs do not depend on load, agree to the bit.
"""

import json
import os

import pytest

from piezo_flapper_ros.cli import campaign as campaign_cli, experiment as experiment_cli
from piezo_flapper_ros.runner import campaign, experiment, scenario as scn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIOS = os.path.join(ROOT, 'config', 'scenarios')
# Two kinds of test: a Table 16 closed-loop point (PI + compensator at 10 Hz, thesis 2 %)
# and the Section 4.4 step against Table 7.
SUBSET = ['table16_10hz_pi_comp', 'section44_step']


@pytest.fixture(scope='module')
def campaigns(tmp_path_factory):
    """campaigns(processes) -> (exit status, output folder): each mode's run, made once.

    Made by the first test that asks for it: each mode's run then counts against that
    test's time limit (pytest.ini), not both against the first test's setup (on a host
    at load 15 the two took more than its 300 s), and runs in that test's ROS domain
    (a module fixture's setup ran in the default domain 0).
    """
    out = {}

    def get(processes):
        if processes not in out:
            d = tmp_path_factory.mktemp('processes' if processes else 'composed')
            args = ['--out', str(d), '--only', *SUBSET] + (['--processes'] if processes
                                                           else [])
            out[processes] = (campaign_cli.main(args), d)
        return out[processes]
    return get


def _summary(d):
    with open(os.path.join(d, 'campaign.json')) as f:
        return json.load(f)


# Each mode's campaign (5 runs, 13,600 lockstep steps; 6 and 16,600 since issue 18's
# assembly identification run) took 80-100 s on a quiet host and
# 300-310 s at load 15: pytest.ini's 300 s hang limit is raised for the two tests that
# make them (test_both_modes_give_the_same_figures makes them if these did not).
CAMPAIGN_TIMEOUT_S = 900


@pytest.mark.timeout(CAMPAIGN_TIMEOUT_S)
@pytest.mark.parametrize('mode', [False, True], ids=['composed', 'processes'])
def test_subset_runs_identification_then_both_profiles_in_both_modes(campaigns, mode):
    from piezo_flapper_ros.core.plant import PlantParams
    mounted = PlantParams().mounted_bouc_wen
    for processes, (code, d) in {mode: campaigns(mode)}.items():   # one mode per test
        s = _summary(d)
        # The identification runs first (the thesis profile's bare APA, the tuned
        # profile's mounted assembly), then each scenario (file order) under both profiles.
        names = [r['scenario'] for r in s['runs']]
        assert names == ['identification_bare_apa_1hz', 'identification_assembly_1hz',
                         'section44_step_thesis', 'section44_step_tuned',
                         'table16_10hz_pi_comp_thesis', 'table16_10hz_pi_comp_tuned'], names
        # The exit status is the checks' verdict.
        assert code == (experiment_cli.EXIT_OK if s['passed']
                        else experiment_cli.EXIT_CHECK_FAILED)
        runs = {r['scenario']: r for r in s['runs']}
        assert runs['identification_bare_apa_1hz']['passed']
        assert runs['identification_assembly_1hz']['passed']
        # The thesis profile's compensator is identify's fit to the bare-APA run, never the
        # plant's own (mounted) set: A within 1 % of Table 12, the assembly's 1.6 x that.
        idents = s['identified_compensators']
        comp = idents['bare_apa']['values']
        assert comp['bouc_wen_A'] == pytest.approx(PlantParams().bouc_wen.A, rel=0.01)
        assert comp['bouc_wen_A'] * 1.5 < mounted.A
        # The tuned profile's is identify's fit to the mounted assembly's open-loop bag: it
        # sees the mounted stack through the flapper's play (A within 2 %, not its value).
        tuned_comp = idents['assembly']['values']
        assert tuned_comp['bouc_wen_A'] == pytest.approx(mounted.A, rel=0.02)
        assert tuned_comp['bouc_wen_A'] != mounted.A
        for profile, want in (('thesis', comp), ('tuned', tuned_comp)):
            with open(os.path.join(d, f'table16_10hz_pi_comp_{profile}', 'report.json')) as f:
                report = json.load(f)
            assert report['profile'] == profile and report['compensator'] == want
        # Table 16 test 6, thesis profile, read the thesis's way: in issue 18's band of
        # x1.5 around the thesis's 2 % (simulate: 2.93 %).
        th = runs['table16_10hz_pi_comp_thesis']
        assert th['profile'] == 'thesis' and th['passed']
        assert th['figures'][0]['ours'] == pytest.approx(th['hysteresis_thesis_percent'])
        assert 2.0 / 1.5 <= th['hysteresis_thesis_percent'] <= 2.0 * 1.5
        # Tuned: at or below the thesis's 2 % (simulate: 1.41 % binned): the compensator
        # and gains fitted to the mounted assembly leave the flapper's play (1.07 %) and
        # 0.38 % at the gauge (docs/campaign.md section 0).
        hys = runs['table16_10hz_pi_comp_tuned']['figures'][0]
        assert hys['metric'] == 'hysteresis_percent' and 1.0 < hys['ours'] <= 2.0
        assert runs['table16_10hz_pi_comp_tuned']['passed']
        # Table 7 on the step, tuned: every check passed (rise < 2 ms, settling < 5 ms).
        step = {c['metric']: c for c in runs['section44_step_tuned']['checks']}
        assert step['rise_time_s']['measured'] < 2e-3
        assert step['settling_time_s']['measured'] < 5e-3
        # The side-by-side table: one row per scenario figure, each profile's run in its
        # column with the figure the run list gives it, and the scenario's account.
        rows = {(r['scenario'], r['metric']): r for r in s['side_by_side']}
        row = rows[('table16_10hz_pi_comp', 'hysteresis_percent')]
        assert row['thesis'] == 2.0 and 'play' in row['differences']
        assert [c['run'] for c in row['thesis_profile']] == ['table16_10hz_pi_comp_thesis']
        assert row['thesis_profile'][0]['ours'] == th['figures'][0]['ours']
        assert row['tuned_profile'][0]['ours'] == hys['ours']
        assert rows[('section44_step', 'rise_time_s')]['tuned_profile'][0]['passed']
        with open(os.path.join(d, 'campaign.md')) as f:
            md = f.read()
        assert '| scenario | figure | thesis | thesis profile | tuned profile | why they ' \
            'differ |' in md
        assert os.path.isdir(os.path.join(d, 'table16_10hz_pi_comp_tuned', 'bag'))
        assert os.path.isfile(os.path.join(d, 'table16_10hz_pi_comp_tuned', 'loops.png'))


@pytest.mark.timeout(2 * CAMPAIGN_TIMEOUT_S)
def test_both_modes_give_the_same_figures(campaigns):
    a = {r['scenario']: r for r in _summary(campaigns(False)[1])['runs']}
    b = {r['scenario']: r for r in _summary(campaigns(True)[1])['runs']}
    assert set(a) == set(b)
    for name in a:
        assert [c['measured'] for c in a[name]['checks']] == \
            [c['measured'] for c in b[name]['checks']]


def test_every_scenario_file_is_valid_and_says_what_it_reproduces():
    names = set()
    for path in sorted(os.listdir(SCENARIOS)):
        sc = scn.load(os.path.join(SCENARIOS, path))
        assert sc.reproduces and sc.description and sc.thesis, path
        # Why its figures are not the thesis's, for the side-by-side table (issue 18).
        assert len(sc.differences) > 20, path
        assert sc.name == path[:-len('.yaml')]
        experiment.prepare(sc)       # the reference builds, durations are known
        names.add(sc.name)
    # The campaign of chapter 4: Table 15, Fig. 60/61, Table 16, Table 17, Section 4.4.
    for prefix in ('table15_', 'fig60_', 'fig61_', 'table16_', 'table17_', 'section44_step',
                   'section44_chirp'):
        assert any(n.startswith(prefix) for n in names), prefix


@pytest.mark.parametrize('text, expected', [
    ('name: x\n', "missing key 'reproduces'"),
    ('bogus: 1\n', "unknown key 'bogus'"),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: fast\nnodes: {}\n'
     'analysis: {kind: cycles}\n', 'control_rate_hz: expected float'),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\n'
     'nodes: {pi_controller: {kq: 1.0}}\nanalysis: {kind: cycles}\n',
     "nodes.pi_controller: unknown parameter 'kq'"),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\n'
     'nodes: {pi_controller: {kp: fast}}\nanalysis: {kind: cycles}\n',
     "nodes.pi_controller.kp: expected a double, got string 'fast'"),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\n'
     'nodes: {plant_simulator: {amplifier_mode: magic}}\nanalysis: {kind: cycles}\n',
     'expected one of voltage, charge'),
    ('[1, 2', 'not valid YAML'),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\nnodes: {}\n'
     'analysis: {kind: cycles, gauge: 1}\n', 'analysis.gauge: expected true or false'),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\nnodes: {}\n'
     'analysis: {kind: step, gauge: true}\n', 'analysis.gauge: needs analysis.kind cycles'),
    ('name: x\nreproduces: y\ndescription: z\ncontrol_rate_hz: 1000.0\nnodes: {}\n'
     'analysis: {kind: cycles}\ntuned_model: flapper\n',
     "tuned_model: expected one of bare_apa, assembly, got 'flapper'"),
])
def test_bad_scenario_files_fail_before_anything_starts(tmp_path, capsys, text, expected):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    code = experiment_cli.main([str(path), '--out', str(tmp_path / 'out')])
    err = capsys.readouterr().err.strip()
    assert code == experiment_cli.EXIT_BAD_INPUT
    assert len(err.splitlines()) == 1 and 'bad.yaml' in err and expected in err, err
    assert not (tmp_path / 'out').exists()


def test_a_bandwidth_beyond_the_sweep_counts_as_at_least_its_top():
    # Section 4.4: "at 100 Hz the magnitude is still higher than -3 dB" -- a 0.1-100 Hz
    # sweep that never falls 3 dB has no -3 dB frequency, and the bandwidth is > 100 Hz.
    check = [{'metric': 'bandwidth_3db_hz', 'min': 100.0, 'source': 'Section 4.4'}]
    ok = experiment.evaluate_checks(check, {'bandwidth_3db_hz': None, 'problems': []}, 100.0)
    assert ok[0]['passed'] and ok[0]['measured'] == 100.0 and ok[0]['bound']
    # ...but not when the analysis reported a problem, nor with a sweep that stops short.
    bad = experiment.evaluate_checks(check, {'bandwidth_3db_hz': None,
                                             'problems': ['no coherent bins']}, 100.0)
    short = experiment.evaluate_checks(check, {'bandwidth_3db_hz': None, 'problems': []}, 50.0)
    assert not bad[0]['passed'] and not short[0]['passed']


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Stream:
    def __init__(self, tty):
        self.tty, self.text = tty, ''

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def _scenario(name):
    return scn.load(os.path.join(SCENARIOS, name + '.yaml'))


def _report(name, steps):
    return {'scenario': name, 'steps': steps, 'wall_time_s': 0.0, 'checks': []}


def test_time_left_counts_each_runs_fixed_cost():
    # Issue 21: the estimate ran short. Three runs of 10 s fixed cost (graph start, bag
    # analysis) and 1 ms per step: 20000, 5000 and 5000 steps, 90 s in all.
    clock, out = _Clock(), _Stream(tty=False)
    p = campaign.Progress(30000, 3, stream=out, clock=clock)
    sc = _scenario('section44_step')
    p.started(1, 3, sc)
    assert 'starting the graph' in out.text
    clock.t = 5.0                    # the graph is up: stepping starts
    p.update(1, 3, sc, 0.0, 2.0, 10000.0)
    clock.t = 25.0                   # 20000 steps later
    p.update(1, 3, sc, 2.0, 2.0, 10000.0)
    clock.t = 30.0                   # analysed
    p.finished(1, 3, _report('a', 20000))
    # Left: two runs of 10 s + 10000 steps of 1 ms = 30 s, exactly.
    assert p.eta(0) == pytest.approx(30.0)
    # The old estimate, elapsed / steps done x steps left: 30 / 20000 x 10000 = 15 s.
    assert out.text.rstrip().endswith('~30 s left')


def test_progress_shows_from_the_first_second_without_flooding():
    clock, out = _Clock(), _Stream(tty=False)
    p = campaign.Progress(10000, 1, stream=out, clock=clock, plain_period_s=30.0)
    sc = _scenario('section44_step')
    p.started(1, 1, sc)
    assert out.text == '[1/1] section44_step: starting the graph\n'
    # Twice a second for 100 s: a plain line every 30 s only, 3 of 200 calls.
    for k in range(200):
        clock.t = 0.5 * k
        p.update(1, 1, sc, 0.5 * k / 100.0, 0.5, 10000.0)
    assert out.text.count('\n') == 1 + 3
    tty = _Stream(tty=True)
    q = campaign.Progress(10000, 1, stream=tty, clock=clock)
    q.started(1, 1, sc)
    assert tty.text.startswith('\r[1/1] section44_step: starting the graph')


def test_experiment_keeps_per_cycle_warnings_off_the_console():
    # An open-loop Table 15 run is meant to exceed Table 5's 3 % (about 14 %): the runner
    # prints its own checks, the analyzer logs none (its WARN status is in the bag).
    nodes, _, _ = experiment.prepare(_scenario('table15_open_loop_sine_1hz'))
    assert nodes['hysteresis_analyzer']['warn_period_s'] == 0.0


def test_gauge_figures_read_the_strain_gauge_of_the_same_bag(tmp_path):
    # The laser lags the reference by 0.05 rad, the strain gauge by 0.01 rad (the play
    # between them, as an ellipse): each figure must be its own signal's, 100 sin(lag) %.
    import math
    import numpy as np
    from piezo_flapper_ros.bag.reader import encode_joint_state
    from piezo_flapper_ros.bag.recorder import write_bag
    js = 'sensor_msgs/msg/JointState'
    f, rate, amp = 10.0, 1000.0, 7.5e-6
    t_ns = np.arange(int(5 * rate / f) + 1, dtype=np.int64) * int(1e9 / rate)
    th = 2.0 * math.pi * f * t_ns * 1e-9
    msgs = []
    for i, (t, a) in enumerate(zip(t_ns, th)):
        r = amp * (1.0 - math.cos(a))
        g, y = (amp * (1.0 - math.cos(a - lag)) for lag in (0.01, 0.05))
        msgs.append(('/reference', 2 * i, encode_joint_state(int(t), ('reference',), (r,))))
        msgs.append(('/measurement', 2 * i + 1, encode_joint_state(
            int(t), ('strain_gauge', 'laser'), (g, y), (1.0, 1.0))))
    info = {'analysis': {'kind': 'sine', 'period_s': 1.0 / f, 'input_signal': 'reference',
                         'output_signal': 'laser', 'sample_rate_hz': rate}}
    write_bag(tmp_path / 'b', {'/measurement': js, '/reference': js}, msgs, info)
    got = experiment.gauge_figures(str(tmp_path / 'b'))
    assert set(got) == set(experiment.GAUGE_KEYS.values())
    assert got['hysteresis_gauge_percent']['mean'] == pytest.approx(
        100.0 * math.sin(0.01), rel=0.02)
    assert got['hysteresis_gauge_thesis_percent']['mean'] == pytest.approx(
        100.0 * math.sin(0.01), rel=0.02)


def test_model_error_is_the_compensators_model_against_the_laser(tmp_path):
    # Section 4.2's figure: the laser is the model's output on the recorded voltage plus a
    # 0.8 um offset, so max |model - measured| is 0.8 um of the 80 um stroke, 1.0 %.
    import numpy as np
    from piezo_flapper_ros.bag.reader import encode_joint_state
    from piezo_flapper_ros.bag.recorder import write_bag
    from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams
    js = 'sensor_msgs/msg/JointState'
    comp = {'bouc_wen_A': 2.1e-7, 'bouc_wen_B': 0.025, 'bouc_wen_C': 0.002,
            'bouc_wen_d': 6.0e-7, 'bouc_wen_n': 1.0}
    t = np.arange(2001) * 1e-3
    v = 75.0 * (1.0 - np.cos(2.0 * np.pi * t))
    y = np.asarray(BoucWen(BoucWenParams(A=2.1e-7, B=0.025, C=0.002, d=6.0e-7)).simulate(v))
    msgs = [('/measurement', i, encode_joint_state(int(round(ti * 1e9)), ('laser',),
                                                   (yi + 0.8e-6,), (vi,)))
            for i, (ti, vi, yi) in enumerate(zip(t, v, y))]
    write_bag(tmp_path / 'b', {'/measurement': js}, msgs, {'analysis': {'kind': 'sine'}})
    got = experiment.model_error_percent(str(tmp_path / 'b'), comp)
    assert got == pytest.approx(1.0, rel=1e-6)
    # Without a compensator: the compensator node's default, Table 12, another model.
    assert experiment.model_error_percent(str(tmp_path / 'b')) != pytest.approx(1.0)

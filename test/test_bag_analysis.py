"""Offline analysis of bags: synthetic runs with known answers, settings, CLI and bad bags.

The bags are written with rosbags (piezo_flapper_ros.bag.recorder.write_bag); no ROS graph
runs here (test_bag_recorder.py records real runs).
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from piezo_flapper_ros.bag import report
from piezo_flapper_ros.cli import analyze as cli
from piezo_flapper_ros.bag import analysis
from piezo_flapper_ros.bag.reader import decode_joint_state, encode_joint_state, open_bag
from piezo_flapper_ros.bag.recorder import write_bag
from piezo_flapper_ros.bag.settings import AnalysisError
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.metrics import (analyze_cycles, bandwidth_3db_hz,
                                            frequency_response, phase_crossing_hz, step_info)

from bag_runs import (A, analyze_bag, CYCLES, F, grid, JS, LAG, RATE, sine_run, SINE_INFO, START,
                      TOPICS, ts)


# ------------------------------------------------------------------------- fast decoder

@pytest.mark.parametrize('frame_id', ['', 'a', 'abc', 'abcd', 'abcde'])
def test_joint_state_codec_is_byte_exact_with_rosbags(frame_id):
    store = ts()
    msg_cls = store.types[JS]
    header = store.types['std_msgs/msg/Header']
    stamp = store.types['builtin_interfaces/msg/Time']
    for names in ([], ['reference'], ['strain_gauge', 'laser'], ['a', 'bcdefg', 'hi']):
        for position in ([], [1.5e-6 * (i + 1) for i in range(len(names))]):
            for velocity in ([], [2.0]):
                effort = [-3.25 * i for i in range(len(names))]
                m = msg_cls(header=header(stamp=stamp(sec=12, nanosec=345), frame_id=frame_id),
                            name=names, position=np.array(position, dtype=float),
                            velocity=np.array(velocity, dtype=float),
                            effort=np.array(effort, dtype=float))
                raw = bytes(store.serialize_cdr(m, JS))
                assert encode_joint_state(12_000_000_345, names, position, effort, velocity,
                                          frame_id) == raw
                assert decode_joint_state(raw) == (12_000_000_345, names, tuple(position),
                                                   tuple(effort))


# ------------------------------------------------------------------------------ cycles

def test_sine_report_is_the_ellipse_and_the_core_metrics(tmp_path):
    msgs, t_ns, r, y = sine_run()
    write_bag(tmp_path / 'b', TOPICS, msgs, SINE_INFO)
    rep = analyze_bag(tmp_path / 'b')
    # Exactly what core.metrics computes on the 1 kHz grid samples (same code, same data).
    t, x, yy = grid(t_ns, r, y)
    expect = analyze_cycles(t, x, yy, 1.0 / F, ref=x)
    assert len(expect) == CYCLES
    assert rep['hysteresis_percent']['per_cycle'] == [c.hysteresis_percent for c in expect]
    assert rep['peak_to_peak_m']['per_cycle'] == [c.peak_to_peak for c in expect]
    assert rep['rms_tracking_error_m']['per_cycle'] == [c.rms_tracking_error for c in expect]
    # The ellipse x = A(1 - cos th), y = A(1 - cos(th - lag)): branch gap 2A sin(lag) on
    # a 2A range, so 100 sin(lag) % both ways (metrics: clean loops within ~0.1 %).
    for key in ('hysteresis_percent', 'hysteresis_input_axis_percent'):
        for h in rep[key]['per_cycle']:
            assert h == pytest.approx(100.0 * math.sin(LAG), rel=2e-3)
        # Section 4.3: the first and the last cycle are left out of the mean.
        assert rep[key]['mean'] == pytest.approx(np.mean(rep[key]['per_cycle'][1:-1]),
                                                 rel=1e-12)
    # y - r = -2A sin(lag/2) sin(th - lag/2): amplitude 2A sin(lag/2), rms of 100
    # equally spaced samples over a whole period exactly that / sqrt(2).
    amp = 2.0 * A * math.sin(LAG / 2.0)
    assert rep['max_tracking_error_m']['max'] == pytest.approx(amp, rel=1e-3)
    for v in rep['rms_tracking_error_m']['per_cycle']:
        assert v == pytest.approx(amp / math.sqrt(2.0), rel=1e-9)
    assert rep['peak_to_peak_m']['max'] == pytest.approx(2.0 * A, rel=1e-3)
    spec = {row['name'].split()[0]: row for row in rep['spec']}
    # 5.0 % hysteresis fails Table 5's 3 %; 15 um peak to peak is within +-15 um.
    assert spec['hysteresis_percent']['passed'] is False
    assert spec['hysteresis_percent']['margin'] == pytest.approx(
        thesis.SPEC_HYSTERESIS_PERCENT - rep['hysteresis_percent']['mean'])
    assert spec['peak_to_peak_m']['passed'] is True
    assert rep['rise_time_s'] is None and rep['bandwidth_3db_hz'] is None


def test_pairing_ignores_topic_interleaving_and_resent_references(tmp_path):
    base, *_ = sine_run()
    late, *_ = sine_run(order='reference late', duplicates=True)
    write_bag(tmp_path / 'a', TOPICS, base, SINE_INFO)
    write_bag(tmp_path / 'b', TOPICS, late, SINE_INFO)
    ra, rb = analyze_bag(tmp_path / 'a'), analyze_bag(tmp_path / 'b')
    for key in ('hysteresis_percent', 'max_tracking_error_m', 'rms_tracking_error_m',
                'peak_to_peak_m'):
        assert rb[key]['per_cycle'] == ra[key]['per_cycle']
    # 1 kHz grid: every 10th step; 5 cycles at 10 Hz = 0.5 s -> 501 grid stamps.
    assert ra['samples'] == rb['samples'] == 501
    assert rb['bag']['duplicate_stamps'] > 0


def test_time_origin_and_input_guard_as_online(tmp_path):
    msgs, t_ns, r, y = sine_run()
    full = analyze_bag(_write(tmp_path / 'full', msgs))
    # A recording that began in cycle 1: in simulated time (the analyzer's use_sim_time)
    # t counts from 0, not from the first sample recorded, so cycles keep their index.
    late = [m for m in msgs if decode_joint_state(m[2])[0] >= 100_000_000]
    info = {'analysis': dict(SINE_INFO['analysis'], sim_time=True)}
    rep = analyze_bag(_write(tmp_path / 'late', late, info))
    assert [c['index'] for c in rep['cycles']] == [1, 2, 3, 4]
    assert rep['hysteresis_percent']['per_cycle'] == full['hysteresis_percent']['per_cycle'][1:]
    # A laser reading beyond the analyzer's 1 mm guard is refused, as online.
    bad_ns = 205_000_000
    bad = encode_joint_state(bad_ns, ('strain_gauge', 'laser'), (2e-3, 2e-3), (1.0, 1.0))
    guarded = [(tp, log, bad if tp == '/measurement' and decode_joint_state(raw)[0] == bad_ns
                else raw) for tp, log, raw in msgs]
    rep = analyze_bag(_write(tmp_path / 'guard', guarded))
    assert rep['bag']['refused'] == 1
    t, x, yy = grid(t_ns, r, y)
    keep = np.abs(t - 0.205) > 1e-9
    expect = analyze_cycles(t[keep], x[keep], yy[keep], 1.0 / F, ref=x[keep])
    assert rep['hysteresis_percent']['per_cycle'] == [c.hysteresis_percent for c in expect]
    assert rep['rms_tracking_error_m']['per_cycle'] == [c.rms_tracking_error for c in expect]
    # 100 samples per cycle at 1 kHz and 10 Hz, one fewer in cycle 2.
    assert [c['samples'] for c in rep['cycles']] == [100, 100, 99, 100, 100]


def _wall_clock(msgs, t0_ns, run_time=True, shift_ns=0):
    """The run on the wall clock from t0_ns, measurements with run_time (s) or without.

    shift_ns delays the samples against the waveform (a reference held that long).
    """
    out = []
    for topic, log, raw in msgs:
        t, names, pos, eff = decode_joint_state(raw)
        if topic == '/measurement' and run_time:
            names, pos, eff = names + ['run_time'], pos + ((t + shift_ns) * 1e-9,), eff + (1.0,)
        out.append((topic, log, encode_joint_state(t0_ns + t + shift_ns, names, pos, eff)))
    return out


def test_wall_clock_origin_is_the_runs_first_sample_from_run_time(tmp_path):
    msgs, t_ns, r, y = sine_run()
    full = analyze_bag(_write(tmp_path / 'full', msgs))
    t0 = 1_765_000_000_123_456_789      # a wall-clock stamp, not on any 1 ms grid
    # Recorded from the run's start: the same figures as in simulated time.
    rep = analyze_bag(_write(tmp_path / 'wall', _wall_clock(msgs, t0)))
    assert rep['hysteresis_percent']['per_cycle'] == full['hysteresis_percent']['per_cycle']
    # A recording that began in cycle 1 (a late recorder): the first sample's run_time
    # gives the run's origin, so cycles keep their index and their samples.
    late = [m for m in _wall_clock(msgs, t0) if decode_joint_state(m[2])[0] - t0 >= 130_000_000]
    rep = analyze_bag(_write(tmp_path / 'late', late))
    assert [c['index'] for c in rep['cycles']] == [2, 3, 4]
    assert rep['hysteresis_percent']['per_cycle'] == full['hysteresis_percent']['per_cycle'][2:]
    # Without run_time (an older bag) its first sample is the origin: the cycles are cut
    # 0.13 s off the waveform's.
    old = [m for m in _wall_clock(msgs, t0, run_time=False)
           if decode_joint_state(m[2])[0] - t0 >= 130_000_000]
    rep = analyze_bag(_write(tmp_path / 'old', old))
    assert rep['hysteresis_percent']['per_cycle'] != full['hysteresis_percent']['per_cycle'][1:]
    # A waveform that started at start_s = 0.25 s into the run: cut from there, the same
    # cycles; cut from the run's start (start_s unknown), not.
    held = _wall_clock(msgs, t0, shift_ns=250_000_000)
    rep = analyze_bag(_write(tmp_path / 'held', held, {'analysis': dict(SINE_INFO['analysis'],
                                                                        start_s=0.25)}))
    assert rep['hysteresis_percent']['per_cycle'] == full['hysteresis_percent']['per_cycle']
    rep = analyze_bag(_write(tmp_path / 'held0', held))
    assert rep['hysteresis_percent']['per_cycle'] != full['hysteresis_percent']['per_cycle']
    with pytest.raises(AnalysisError, match='start_s'):
        analyze_bag(tmp_path / 'held', {'start_s': -1.0})


def test_online_figures_compare_on_the_cycles_the_bag_holds_whole(tmp_path):
    # Issue 21: a bag that joined mid-run holds the online analyzer's figures of cycle 0
    # but only part of its samples; the report said "DIFFERS" with a difference of 0.
    msgs, t_ns, r, y = sine_run()
    t, x, yy = grid(t_ns, r, y)
    online = analyze_cycles(t, x, yy, 1.0 / F, ref=x)     # what the node published
    closing = {c.index: int(round((c.t_end) * 1e9)) for c in online}
    with_online = []
    for topic, log, raw in msgs:
        with_online.append((topic, log, raw))
        stamp = decode_joint_state(raw)[0]
        for c in online:
            if topic == '/measurement' and stamp == closing[c.index]:
                values = (c.index, c.hysteresis_percent, c.hysteresis_input_axis_percent,
                          c.max_tracking_error, c.rms_tracking_error, c.peak_to_peak)
                with_online.append(('/analysis', log, encode_joint_state(
                    stamp, analysis.ONLINE_FIGURES, values)))
    info = {'analysis': dict(SINE_INFO['analysis'], sim_time=True)}
    topics = dict(TOPICS, **{'/analysis': JS})
    # The recorder joined 30 ms into cycle 0.
    late = [m for m in with_online if decode_joint_state(m[2])[0] >= 30_000_000]
    write_bag(tmp_path / 'late', topics, late, info)
    with open_bag(tmp_path / 'late') as bag:
        rep, data = analysis.analyze(bag)
    on = rep['online_analysis']
    assert [c['index'] for c in rep['cycles']] == [1, 2, 3, 4]
    assert on['cycles'] == 5 and on['compared'] == 4 and on['online_only'] == [0]
    assert on['agrees'] is True and on['max_relative_difference'] == 0.0
    line = [ln for ln in report.report_markdown(rep).splitlines() if ln.startswith('Online')]
    assert line == ['Online analyzer: 5 cycles, agrees on 4 (max relative difference 0). '
                    'Cycle 0: online only (not complete in the bag: it joined mid-run).']
    # A real difference still shows: cycle 2's figure off by 1e-6 relative.
    bad = []
    for topic, log, raw in late:
        if topic == '/analysis':
            stamp, names, pos, eff = decode_joint_state(raw)
            if pos[0] == 2:
                pos = (pos[0], pos[1] * (1 + 1e-6)) + tuple(pos[2:])
            raw = encode_joint_state(stamp, names, pos, eff)
        bad.append((topic, log, raw))
    write_bag(tmp_path / 'bad', topics, bad, info)
    rep = analyze_bag(tmp_path / 'bad')
    assert rep['online_analysis']['agrees'] is False
    assert rep['online_analysis']['max_relative_difference'] == pytest.approx(1e-6, rel=1e-3)


def _write(path, msgs, info=SINE_INFO):
    return write_bag(path, TOPICS, msgs, info)


def test_close_last_cycle_analyses_a_cycle_no_later_sample_closed(tmp_path):
    msgs, t_ns, r, y = sine_run()
    # Drop the final sample (t = 0.5 s), the one that closes cycle 4 online.
    msgs = [m for m in msgs if decode_joint_state(m[2])[0] != t_ns[-1]]
    write_bag(tmp_path / 'b', TOPICS, msgs, SINE_INFO)
    assert len(analyze_bag(tmp_path / 'b')['hysteresis_percent']['per_cycle']) == CYCLES - 1
    rep = analyze_bag(tmp_path / 'b', {'close_last_cycle': True})
    assert len(rep['hysteresis_percent']['per_cycle']) == CYCLES


def test_drive_input_pairs_with_the_drive_topic(tmp_path):
    msgs, t_ns, r, y = sine_run()
    volts = 100.0 * r / (2.0 * A)   # a 0-100 V drive in phase with the reference
    drive = [('/drive', encode_joint_state(int(t), ('drive',), (), (float(v),)))
             for t, v in zip(t_ns, volts)]
    merged = []
    for topic, _, raw in msgs:
        merged.append((topic, raw))
        if topic == '/measurement':
            merged.append(drive.pop(0))
    merged = [(topic, START + i, raw) for i, (topic, raw) in enumerate(merged)]
    info = json.loads(json.dumps(SINE_INFO))
    info['analysis']['input_signal'] = 'drive'
    write_bag(tmp_path / 'b', dict(TOPICS, **{'/drive': JS}), merged, info)
    rep = analyze_bag(tmp_path / 'b')
    t, x, yy, rr = grid(t_ns, volts, y, r)
    expect = analyze_cycles(t, x, yy, 1.0 / F, ref=rr)
    assert rep['hysteresis_percent']['per_cycle'] == [c.hysteresis_percent for c in expect]
    assert rep['max_tracking_error_m']['per_cycle'] == [c.max_tracking_error for c in expect]


# ------------------------------------------------------------------------ step, chirp

def test_step_report_of_a_first_order_response(tmp_path):
    tau, t_step, height = 0.4e-3, 2e-3, 15e-6
    n = int(0.02 * RATE) + 1
    t_ns = np.arange(n) * int(1e9 / RATE)
    t = t_ns * 1e-9     # the analysis's time: stamp - first stamp, in s
    ref = np.where(t >= t_step, height, 0.0)
    y = np.where(t >= t_step, height * (1.0 - np.exp(-(t - t_step) / tau)), 0.0)
    msgs = []
    for k in range(n):
        msgs.append(('/reference', START + 2 * k,
                     encode_joint_state(int(t_ns[k]), ('reference',), (ref[k],))))
        msgs.append(('/measurement', START + 2 * k + 1,
                     encode_joint_state(int(t_ns[k]), ('strain_gauge', 'laser'),
                                        (y[k], y[k]), (0.0, 0.0))))
    info = {'analysis': {'kind': 'step', 't_step_s': t_step, 'sample_rate_hz': 0.0,
                         'output_signal': 'strain_gauge'}}
    write_bag(tmp_path / 'b', TOPICS, msgs, info)
    rep = analyze_bag(tmp_path / 'b')
    assert rep['rise_time_s'] == step_info(t, y, t_step, band=0.01)['rise_time_s']
    # First order: 10-90 % in tau ln 9, into the 1 % band after tau ln 100; interpolation
    # between 0.1 ms samples of the exponential costs well under 1 %.
    assert rep['rise_time_s'] == pytest.approx(tau * math.log(9.0), rel=1e-2)
    assert rep['settling_time_s'] == pytest.approx(tau * math.log(100.0), rel=1e-2)
    # A monotonic rise: nothing over the final value (up to rounding), nothing below start.
    assert rep['overshoot_percent'] == pytest.approx(0.0, abs=1e-9)
    assert rep['undershoot_percent'] == pytest.approx(0.0, abs=1e-9)
    # 0.88 ms < 2 ms and 1.84 ms < 5 ms (Table 7).
    assert all(row['passed'] for row in rep['spec'])
    assert rep['hysteresis_percent']['mean'] is None


def test_chirp_report_of_a_second_order_system(tmp_path):
    fs, duration, fn, zeta = 5000.0, 8.0, 200.0, 1.0 / math.sqrt(2.0)
    t = np.arange(int(duration * fs) + 1) / fs
    u = 1e-6 * signal.chirp(t, 1.0, duration, 400.0)
    wn = 2.0 * math.pi * fn
    _, y, _ = signal.lsim(signal.lti([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), u, t)
    msgs = []
    for k in range(t.size):
        t_ns = int(round(t[k] * 1e9))
        msgs.append(('/reference', START + 2 * k,
                     encode_joint_state(t_ns, ('reference',), (u[k],))))
        msgs.append(('/measurement', START + 2 * k + 1,
                     encode_joint_state(t_ns, ('strain_gauge', 'laser'), (y[k], y[k]),
                                        (0.0, 0.0))))
    info = {'analysis': {'kind': 'chirp', 'sample_rate_hz': 0.0}}
    write_bag(tmp_path / 'b', TOPICS, msgs, info)
    rep = analyze_bag(tmp_path / 'b')
    f, h, coh = frequency_response(u, y, fs)
    assert rep['bandwidth_3db_hz'] == bandwidth_3db_hz(f, h, coherence=coh)
    assert rep['phase_90_hz'] == phase_crossing_hz(f, h, -90.0, coherence=coh)
    # zeta = 1/sqrt(2): |H|^2 = 1/(1 + (f/fn)^4), -3 dB at 0.9988 fn = 199.8 Hz; the
    # phase passes -90 deg at fn. The H1 estimate from one chirp: a few % on the former.
    assert rep['phase_90_hz'] == pytest.approx(fn, rel=1e-2)
    assert rep['bandwidth_3db_hz'] == pytest.approx(0.9988 * fn, rel=5e-2)
    # No resonant peak at this damping; Table 5's > 500 Hz then fails as not measured.
    assert rep['resonance_hz'] is None
    spec = {row['name'].split()[0]: row for row in rep['spec']}
    assert spec['bandwidth_3db_hz']['passed'] and spec['phase_90_hz']['passed']
    assert not spec['resonance_hz']['passed']


def test_quick_chirp_reports_no_resonance_from_outside_its_band(tmp_path):
    # Issue 21: section44_chirp_quick (1-300 Hz in 2 s, PI at 10 kHz) reported an 11 Hz
    # "resonance" of 1.8 dB, failing Table 5, and drew bins up to 5 kHz at +150 dB. The
    # run is the core loop (bit-identical to the graph's, README); the bag holds what a
    # recorder stores, the reference generator's f0/f1 in the parameter snapshot.
    from piezo_flapper_ros.core.loop import simulate
    from piezo_flapper_ros.core.signals import make_reference
    ref = make_reference('chirp', amplitude=1e-6, offset=7.5e-6, f0_hz=1.0, f1_hz=300.0,
                         duration=2.0, method='linear')
    run = simulate(ref, RATE, mode='pi')
    msgs = []
    for k in range(run.t.size):
        t_ns = int(round(run.t[k] * 1e9))
        msgs.append(('/reference', START + 2 * k,
                     encode_joint_state(t_ns, ('reference',), (run.reference[k],))))
        msgs.append(('/measurement', START + 2 * k + 1,
                     encode_joint_state(t_ns, ('strain_gauge', 'laser'),
                                        (run.strain_gauge[k], run.laser[k]), (0.0, 0.0))))
    info = {'analysis': {'kind': 'chirp', 'sample_rate_hz': 0.0},
            'parameters': {'/reference_generator': {'kind': 'chirp', 'f0_hz': 1.0,
                                                    'f1_hz': 300.0}}}
    write_bag(tmp_path / 'b', TOPICS, msgs, info)
    with open_bag(tmp_path / 'b') as bag:
        rep, data = analysis.analyze(bag)
    f, h, coh = frequency_response(run.reference, run.laser, RATE)
    # 4 Hz bins (20001 samples, nperseg 2500): the sweep's band less two bins each end.
    assert rep['chirp']['band_hz'] == [9.0, 292.0]
    used = data['bode']['used']
    assert f[used].min() == 12.0 and f[used].max() == 292.0
    assert np.all(coh[used] >= 0.9)
    # All bins: the biased 4 Hz bin (-1.4 dB, the start transient) makes the peak.
    assert 10.0 < analysis.resonance_hz(f, h, coherence=coh)[0] < 12.0
    assert rep['resonance_hz'] is None
    # Said, but not as a problem of the run: experiment.evaluate_checks reads `problems`.
    assert rep['chirp']['note'].startswith('no resonance up to 292 Hz')
    assert rep['problems'] == []
    # -3 dB from the lowest coherent bin, as before, up to the band's top: 182.6 Hz on
    # the default plant (issue 18's assembly), Table 7's > 150 Hz met, as the campaign's
    # check says.
    below = (coh >= 0.9) & (f > 0.0) & (f <= 292.0)
    assert rep['bandwidth_3db_hz'] == bandwidth_3db_hz(f[below], h[below])
    assert 150.0 < rep['bandwidth_3db_hz'] < 292.0
    # The plot shows no bin outside the band (the +150 dB ones were above 300 Hz); inside
    # it the loop falls from 0 dB to -10.1 dB at 292 Hz, past its 182.6 Hz bandwidth.
    assert np.all(np.abs(20 * np.log10(np.abs(h[used]))) < 20.0)
    assert np.all(np.isnan(data['bode']['phase_deg'][~used]))


# ---------------------------------------------------------------------------------- CLI

REPORT_KEYS = {'hysteresis_percent', 'max_tracking_error_m', 'rms_tracking_error_m',
               'peak_to_peak_m', 'rise_time_s', 'settling_time_s', 'overshoot_percent',
               'undershoot_percent', 'bandwidth_3db_hz', 'phase_90_hz', 'resonance_hz',
               'spec', 'run_info'}


def test_cli_writes_report_and_plots(tmp_path, capsys):
    msgs, *_ = sine_run()
    write_bag(tmp_path / 'b', TOPICS, msgs, dict(SINE_INFO, scenario={'name': 'table16_10hz'}))
    assert cli.main([str(tmp_path / 'b'), '--out', str(tmp_path / 'r')]) == 0
    rep = json.loads((tmp_path / 'r' / 'report.json').read_text())
    assert REPORT_KEYS <= set(rep)
    assert rep['run_info']['scenario'] == {'name': 'table16_10hz'}
    assert set(rep['hysteresis_percent']) >= {'mean', 'per_cycle'}
    for row in rep['spec']:
        assert set(row) == {'name', 'limit', 'measured', 'passed', 'margin'}
    assert sorted(rep['plots']) == ['loops.png', 'time.png']
    for name in rep['plots']:
        assert (tmp_path / 'r' / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert '| hysteresis |' in (tmp_path / 'r' / 'report.md').read_text()
    assert 'sine run' in capsys.readouterr().out


def _bad_bags(tmp_path):
    store = ts()
    bags = {}
    bags['missing path'] = tmp_path / 'nowhere'
    (tmp_path / 'empty').mkdir()
    bags['empty directory'] = tmp_path / 'empty'
    (tmp_path / 'text.txt').write_text('not a bag\n')
    bags['text file'] = tmp_path / 'text.txt'
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'junk.mcap').write_bytes(b'\x00' * 100)
    bags['garbage mcap'] = tmp_path / 'junk'
    msgs, *_ = sine_run(cycles=1)
    write_bag(tmp_path / 'noref', {'/measurement': JS},
              [m for m in msgs if m[0] == '/measurement'], SINE_INFO)
    bags['missing reference topic'] = tmp_path / 'noref'
    write_bag(tmp_path / 'nomeas', {'/reference': JS},
              [m for m in msgs if m[0] == '/reference'], SINE_INFO)
    bags['missing measurement topic'] = tmp_path / 'nomeas'
    f64 = store.types['std_msgs/msg/Float64']
    write_bag(tmp_path / 'wrongtype', {'/measurement': 'std_msgs/msg/Float64'},
              [('/measurement', START, bytes(store.serialize_cdr(f64(data=1.0),
                                                                 'std_msgs/msg/Float64')))],
              SINE_INFO)
    bags['measurement of another type'] = tmp_path / 'wrongtype'
    write_bag(tmp_path / 'trunc', TOPICS, msgs, SINE_INFO)
    mcap = tmp_path / 'trunc' / 'trunc.mcap'
    mcap.write_bytes(mcap.read_bytes()[:-200])
    bags['truncated closed bag'] = tmp_path / 'trunc'
    return bags


EXPECTED_WORDS = {'missing path': 'no such file', 'empty directory': 'not a rosbag2 bag',
                  'text file': 'not a rosbag2 bag', 'garbage mcap': 'not an MCAP file',
                  'missing reference topic': '/reference',
                  'missing measurement topic': 'no measurement topic',
                  'measurement of another type': 'std_msgs/msg/Float64',
                  'truncated closed bag': 'not a readable bag'}


def test_bad_bags_exit_2_with_one_line(tmp_path, capsys):
    for case, path in _bad_bags(tmp_path).items():
        code = cli.main([str(path), '--out', str(tmp_path / 'out'), '--no-plots'])
        err = capsys.readouterr().err
        assert code == 2, case
        assert err.count('\n') == 1 and err.startswith('analyze: '), (case, err)
        assert EXPECTED_WORDS[case] in err, (case, err)


def test_bad_bag_as_a_process_prints_no_traceback(tmp_path):
    bags = _bad_bags(tmp_path)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.run([sys.executable, '-m', 'piezo_flapper_ros.cli.analyze',
                        str(bags['truncated closed bag'])], capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, PYTHONPATH=root), check=False)
    assert p.returncode == 2
    assert p.stderr.count('\n') == 1 and 'Traceback' not in p.stderr
    assert p.stdout == ''


def test_analysis_of_a_bag_whose_recorder_was_killed(tmp_path):
    msgs, *_ = sine_run()
    write_bag(tmp_path / 'full', TOPICS, msgs, SINE_INFO)
    write_bag(tmp_path / 'b', TOPICS, msgs, SINE_INFO, chunk_bytes=4096)
    (tmp_path / 'b' / 'metadata.yaml').unlink()
    mcap = tmp_path / 'b' / 'b.mcap'
    mcap.write_bytes(mcap.read_bytes()[:mcap.stat().st_size * 6 // 10])
    assert cli.main([str(tmp_path / 'b'), '--out', str(tmp_path / 'r'), '--no-plots']) == 0
    rep = json.loads((tmp_path / 'r' / 'report.json').read_text())
    full = analyze_bag(tmp_path / 'full')
    assert rep['bag']['complete'] is False
    # 60 % of the file: the first cycles, figure for figure as in the whole bag.
    per = rep['hysteresis_percent']['per_cycle']
    assert 1 <= len(per) < CYCLES
    assert per == full['hysteresis_percent']['per_cycle'][:len(per)]


# ------------------------------------------------------------------- beyond the thesis

def _diagnostics(t_ns, statuses):
    """Serialised DiagnosticArray: statuses = [(name, {key: value string})]."""
    store = ts()
    t = store.types
    arr = t['diagnostic_msgs/msg/DiagnosticArray'](
        header=t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
            frame_id=''),
        status=[t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name=name, message='ok', hardware_id='simulator',
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in kv.items()])
            for name, kv in statuses])
    return bytes(store.serialize_cdr(arr, 'diagnostic_msgs/msg/DiagnosticArray'))


def test_drive_status_and_final_estimate_become_numbers_checks_can_test(tmp_path):
    from piezo_flapper_ros.runner.experiment import evaluate_checks
    msgs, *_ = sine_run()
    end = msgs[-1][1]
    plant = {'steps': '5000', 'drive_f_hz': '99.7', 'rate_f_eq_hz': '98.1'}
    # The plant's status before and after its hand-over (voltage -> charge); the
    # analyzer's status, later in the bag and with a drive_mode of its own, is not
    # the plant's and must be ignored.
    diag = [('/diagnostics', end + 1, _diagnostics(0, [('/plant_simulator', dict(
                plant, drive_mode='voltage', handovers='0', handover_max_step_v='0.0'))])),
            ('/diagnostics', end + 2, _diagnostics(1, [('/plant_simulator', dict(
                plant, drive_mode='charge', handovers='1',
                handover_max_step_v='0.25'))])),
            ('/diagnostics', end + 3, _diagnostics(2, [('/hysteresis_analyzer', {
                'drive_mode': 'voltage', 'handovers': '7'})]))]
    # Two estimates; the report keeps the last (names as bouc_wen_compensator sends them).
    names = ('bouc_wen_A', 'bouc_wen_B', 'bouc_wen_C', 'bouc_wen_d')
    est = [('/compensator_estimate', end + 4 + i, encode_joint_state(i, names, values))
           for i, values in enumerate([(0.1, 0.02, 0.001, 1.0), (0.125, 0.025, -0.005, 1.0)])]
    topics = dict(TOPICS, **{'/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
                             '/compensator_estimate': JS})
    write_bag(tmp_path / 'b', topics, msgs + diag + est, SINE_INFO)
    rep = analyze_bag(tmp_path / 'b')
    assert rep['drive_mode'] == 'charge' and rep['drive_mode_charge'] == 1.0
    assert rep['handovers'] == 1.0 and rep['handover_max_step_v'] == 0.25
    assert rep['drive_f_hz'] == 99.7 and rep['rate_f_eq_hz'] == 98.1
    assert (rep['estimate_A'], rep['estimate_B'], rep['estimate_C'], rep['estimate_d']) == \
        (0.125, 0.025, -0.005, 1.0)
    assert rep['estimate_count'] == 2
    # The loop figures are those of the same run without these topics.
    plain = analyze_bag(_write(tmp_path / 'plain', msgs))
    assert rep['hysteresis_percent'] == plain['hysteresis_percent']
    assert not set(rep) - set(plain) - {
        'drive_mode', 'drive_mode_charge', 'handovers', 'handover_max_step_v', 'drive_f_hz',
        'rate_f_eq_hz', 'estimate_A', 'estimate_B', 'estimate_C', 'estimate_d',
        'estimate_count'}
    assert 'drive_mode' not in plain and 'estimate_count' not in plain
    checks = evaluate_checks([{'metric': 'drive_mode_charge', 'min': 1},
                              {'metric': 'handover_max_step_v', 'max': 0.2},
                              {'metric': 'estimate_count', 'min': 1}], rep)
    assert [c['passed'] for c in checks] == [True, False, True]
    assert '| last drive mode | charge |' in report.report_markdown(rep)


@pytest.mark.parametrize('kind,settings,want', [
    ('sine', {'period_s': 0.1}, 'Settings: input reference, output laser, sample rate '
     '1000 Hz, period 0.1 s.'),
    ('step', {'t_step_s': 0.01, 'sample_rate_hz': 0.0}, 'Settings: input reference, '
     'output laser, every step analysed, t_step 0.01 s.'),
    ('chirp', {'sample_rate_hz': 0.0, 'f0_hz': 1.0, 'f1_hz': 300.0, 'start_s': 0.5},
     'Settings: input reference, output laser, every step analysed, sweep 1-300 Hz, '
     'bins used 9-292 Hz with coherence >= 0.9, start_s 0.5 s.'),
])
def test_report_md_prints_only_the_settings_that_apply(kind, settings, want):
    # Issue 21: a chirp's report.md printed a period and a t_step that do not apply.
    rep = analysis.empty_report()
    rep['kind'] = kind
    rep['settings'] = dict(input_signal='reference', output_signal='laser',
                           sample_rate_hz=1000.0, period_s=None, t_step_s=0.0,
                           start_s=0.0, f0_hz=None, f1_hz=None)
    rep['settings'].update(settings)
    if kind == 'chirp':
        rep['chirp'] = {'band_hz': [9.0, 292.0]}
    assert report._settings_line(rep) == want

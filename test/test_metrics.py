"""Metrics against analytic results, the thesis's worked numbers, and each other."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.core import metrics as m
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.signals import Sine, Triangle

UM = 1e-6


def ellipse(phi, n=20000, cycles=1):
    """x = sin(wt), y = sin(wt + phi): vertical branch gap 2 sin(phi) at x = 0, range 2."""
    th = np.linspace(0.0, 2 * np.pi * cycles, n * cycles, endpoint=False)
    return np.sin(th), np.sin(th + phi)


def parallelogram(k=1.0, g=0.1, n_leg=500, n_side=50):
    """Loop (0,0) -> (1,k) -> (1,k+g) -> (0,g) -> (0,0) with vertical sides (dx == 0).

    Vertical gap g everywhere, output range k + g: 100 g / (k + g) %. Horizontal gap
    between y = k x and y = k x + g is g / k over an input range 1: 100 g / k %.
    """
    up = np.linspace(0.0, 1.0, n_leg, endpoint=False)
    side = np.linspace(0.0, g, n_side, endpoint=False)
    x = np.concatenate((up, np.ones(n_side), 1.0 - up, np.zeros(n_side)))
    y = np.concatenate((k * up, k + side, k * (1.0 - up) + g, g - side))
    return x, y


def bouc_wen_um(v, A, B, C, d):
    """Thesis Bouc-Wen, n = 1, y = d V - h, exact per step (numerics.md), h in y's unit."""
    h = np.zeros_like(v)
    for i in range(1, v.size):
        dv = v[i] - v[i - 1]
        s = math.copysign(1.0, dv)
        r = 1.0 if h[i - 1] >= 0 else -1.0
        k = B + s * r * C
        h_inf = s * A / k
        h[i] = h_inf + (h[i - 1] - h_inf) * math.exp(-k * abs(dv))
    return d * v - h


# ------------------------------------------------------------------------- hysteresis

@pytest.mark.parametrize('phi', [0.02, 0.1, 0.5, 1.0, -0.3])
def test_ellipse_hysteresis_is_100_abs_sin_phi(phi):
    # Gap at x = 0 is |sin(phi) - sin(-phi)| = 2|sin(phi)|, range 2 -> 100|sin(phi)| %.
    # The horizontal gap is the same by the x <-> y symmetry of the ellipse.
    x, y = ellipse(phi)
    expected = 100 * abs(math.sin(phi))
    assert m.hysteresis_percent(x, y) == pytest.approx(expected, rel=1e-3)
    assert m.hysteresis_input_axis_percent(x, y) == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize('n', [30, 200, 2000])
def test_ellipse_sparse_sampling(n):
    # Few samples per cycle still give 100 sin(phi) within 0.5 % (relative).
    x, y = ellipse(0.1, n=n)
    assert m.hysteresis_percent(x, y) == pytest.approx(100 * math.sin(0.1), rel=5e-3)


def test_parallelogram_loop_both_readings():
    x, y = parallelogram(k=1.0, g=0.1)
    assert m.hysteresis_percent(x, y) == pytest.approx(100 * 0.1 / 1.1, rel=1e-6)  # 9.09 %
    assert m.hysteresis_input_axis_percent(x, y) == pytest.approx(10.0, rel=1e-6)  # g/k


def test_thesis_worked_example_fig61():
    # Section 4.3: (9.823 - 9.593) um / 19 um * 100 = 1.2 %. Build a 0-19 um loop whose
    # branches pass through 9.593 and 9.823 um at mid-stroke, the widest point.
    s = np.linspace(0.0, 1.0, 5001)
    bow = 4 * s * (1 - s)
    mid = 19.0 * s + (9.708 - 9.5) * bow
    gap = 0.230 * bow
    asc, desc = mid - gap / 2, mid + gap / 2
    assert asc[2500] == pytest.approx(9.593) and desc[2500] == pytest.approx(9.823)
    x = np.concatenate((s, s[::-1][1:]))            # the input, 0 -> 1 -> 0
    y = np.concatenate((asc, desc[::-1][1:])) * UM
    assert np.ptp(y) == pytest.approx(19.0 * UM)
    assert m.hysteresis_percent(x, y) == pytest.approx(100 * 0.23 / 19, rel=1e-3)  # 1.21
    assert round(m.hysteresis_percent(x, y), 1) == thesis.FIG61_PI_HYS_PERCENT


def test_thesis_reading_is_the_gap_at_mid_input_over_the_raw_range():
    # hysteresis_mid_gap_percent on the Fig. 61 loop above: the gap at mid input is
    # 9.823 - 9.593 um, the range 19 um: Section 4.3's 1.2 % exactly as it computed it.
    s = np.linspace(0.0, 1.0, 5001)
    bow = 4 * s * (1 - s)
    mid = 19.0 * s + (9.708 - 9.5) * bow
    asc, desc = mid - 0.115 * bow, mid + 0.115 * bow
    x = np.concatenate((s, s[::-1][1:]))
    y = np.concatenate((asc, desc[::-1][1:])) * UM
    assert m.hysteresis_mid_gap_percent(x, y) == pytest.approx(100 * 0.23 / 19, rel=1e-9)
    # A lagging sine, y = sin(th - phi) against x = sin th: at x = 0 the branches are at
    # -+sin(phi), the range 2, so 100 sin(phi) %; the mid gap is the widest one here.
    th = np.linspace(0.0, 2 * np.pi, 1000, endpoint=False)
    y = np.sin(th - 0.1)
    assert m.hysteresis_mid_gap_percent(np.sin(th), y) == pytest.approx(
        100 * math.sin(0.1), rel=1e-4)
    # Raw samples: one noise spike widens the range and so lowers the figure (the binned
    # reading takes it out); constant output or no crossing on one branch gives nan.
    y_spike = y.copy()
    y_spike[10] += 1.0
    assert m.hysteresis_mid_gap_percent(np.sin(th), y_spike) == pytest.approx(
        100 * math.sin(0.1) * 2 / np.ptp(y_spike), rel=1e-4)
    assert math.isnan(m.hysteresis_mid_gap_percent(np.sin(th), np.ones_like(th)))
    assert math.isnan(m.hysteresis_mid_gap_percent(s, s))


def test_cycle_results_carry_the_thesis_reading():
    # CycleAnalyzer / analyze_cycles (the online analyzer and the bag analysis) report it.
    t = np.arange(3000) * 1e-3
    x = np.sin(2 * np.pi * t)
    y = np.sin(2 * np.pi * t - 0.1)
    res = m.analyze_cycles(t, x, y, 1.0)
    assert [r.hysteresis_thesis_percent for r in res] == pytest.approx(
        [100 * math.sin(0.1)] * len(res), rel=1e-3)


def test_bouc_wen_table12_reference_value():
    # numerics.md: Table 12 parameters, 0-150 V sine, quasi-static: 75.6 um stroke and
    # 14.6 % hysteresis by the branch-gap definition (independent implementation).
    p = thesis.BW_TABLE12
    n = 20000
    th = np.linspace(0.0, 4 * np.pi, 2 * n + 1)
    v = 75.0 - 75.0 * np.cos(th)
    y = bouc_wen_um(v, p['A'] / UM, p['B'], p['C'], p['d'] / UM)
    loop = slice(n, 2 * n + 1)                     # second cycle: the steady loop
    assert np.ptp(y[loop]) == pytest.approx(75.6, abs=0.05)
    assert m.hysteresis_percent(v[loop], y[loop]) == pytest.approx(14.6, abs=0.05)
    # Inside Table 15's measured band 10.26-14.97 %.
    lo, hi = thesis.TABLE15_HYSTERESIS_BAND_PERCENT
    assert lo < m.hysteresis_percent(v[loop], y[loop]) < hi


def test_noise_on_y_does_not_inflate_the_loop():
    # Thesis noise 0.1 um on a 15 um stroke (Section 3.7): s / range = 0.67 %. With the
    # plain max - min the range would grow by ~7 s (-3.7 % here) and the largest raw gap
    # by several %; bin means and the smoothed range keep both small.
    rng = np.random.default_rng(7)
    s = thesis.SENSOR_NOISE_M / thesis.CLOSED_LOOP_STROKE_M * 2.0   # noise on a range of 2
    for phi, tol in ((1.0, 0.5), (0.1, 0.35), (0.02, 0.35)):
        x, y = ellipse(phi, n=10000)
        noisy = y + s * rng.standard_normal(y.size)
        # tolerance: 2.5 s sqrt(2/100) / 2 * 100 = 0.24 % bias plus scatter
        assert m.hysteresis_percent(x, noisy) == pytest.approx(100 * math.sin(phi), abs=tol)


def test_repeated_samples_change_nothing():
    # Every sample three times (dx == 0 between copies): same bins, same means.
    x, y = ellipse(0.3, n=2000)
    kw = dict(grid_points=50, samples_per_bin=1)
    ref = m.hysteresis_percent(x, y, **kw)
    assert m.hysteresis_percent(np.repeat(x, 3), np.repeat(y, 3), **kw) == pytest.approx(
        ref, rel=1e-12)


def test_sample_and_hold_input_and_dwell_at_the_turning_points():
    # A staircase input (command held for 10 samples) and a dwell at the top keep their
    # branch: the ellipse still gives 100 sin(phi).
    x, y = ellipse(0.2, n=20000)
    x_held = np.repeat(x[::10], 10)
    y_held = np.repeat(y[::10], 10)
    assert m.hysteresis_percent(x_held, y_held) == pytest.approx(100 * math.sin(0.2), rel=2e-3)
    # Branches y = x^2 up and y = 2x - x^2 down: gap 2x(1 - x), largest 1/2 at x = 1/2,
    # range 1 -> 50 %. A 300-sample dwell at the top (x held, y held) changes nothing.
    s = np.linspace(0, 1, 1000)
    up, down = s ** 2, (2 * s - s ** 2)[::-1]
    plain = m.hysteresis_percent(np.concatenate((s, s[::-1])), np.concatenate((up, down)))
    dwell = m.hysteresis_percent(np.concatenate((s, np.ones(300), s[::-1])),
                                 np.concatenate((up, np.ones(300), down)))
    assert plain == pytest.approx(50.0, rel=2e-3)
    assert dwell == pytest.approx(plain, rel=1e-3)


def test_non_finite_samples_are_dropped():
    x, y = ellipse(0.1, n=4000)
    y = y.copy()
    y[::97] = np.nan
    assert m.hysteresis_percent(x, y) == pytest.approx(100 * math.sin(0.1), rel=2e-3)


def test_no_loop_gives_nan():
    ramp = np.linspace(0.0, 1.0, 100)
    assert math.isnan(m.hysteresis_percent(ramp, ramp))          # no descending branch
    x, _ = ellipse(0.1, n=100)
    assert math.isnan(m.hysteresis_percent(x, np.ones_like(x)))  # constant output
    with pytest.raises(ValueError):
        m.hysteresis_percent([0, 1], [0, 1, 2])


def test_a_pure_phase_lag_through_the_reference_classes():
    # 10 Hz, 15 um sine reference; output lags by 1 ms = 2 pi 10 0.001 rad:
    # hysteresis = 100 sin(0.0628) = 6.28 % (close to Table 16's 7.0 % at 10 Hz, PI).
    ref = Sine(amplitude=7.5 * UM, offset=7.5 * UM, frequency_hz=10.0, cycles=5)
    t, x = ref.sample(10000.0)
    y = ref.value(t - 1e-3)
    y[t < 1e-3] = 0.0
    per = m.hysteresis_per_cycle(t, x, y, ref.period)
    assert len(per) == 5
    lag = 2 * np.pi * 10.0 * 1e-3
    assert m.inner_mean(per) == pytest.approx(100 * math.sin(lag), rel=5e-3)


# ------------------------------------------------------------------------- properties

@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.1, 10.0), b=st.floats(0.0, 5.0), c=st.floats(0.0, 5.0),
       k=st.floats(0.5, 5.0), n=st.integers(200, 4000), shift=st.floats(0.0, 1.0))
def test_single_valued_monotone_map_has_no_hysteresis(a, b, c, k, n, shift):
    # y = f(x) with f increasing: both branches are the same curve. The two branches are
    # sampled at different x (shifted triangle sampling), so this is not trivially zero;
    # with >= 50 samples per branch the interpolation error stays below 0.1 %.
    tri = Triangle(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=2)
    t = (np.arange(n) + shift) * tri.duration / n
    x = tri.value(t)
    y = a * x + b * x ** 3 + c * np.tanh(k * x)
    assert m.hysteresis_percent(x, y) < 0.1
    assert m.hysteresis_input_axis_percent(x, y) < 0.1


@settings(max_examples=40, deadline=None)
@given(phi=st.floats(0.01, 1.2), scale=st.floats(1e-7, 1e3), shift=st.floats(-10.0, 10.0),
       flip=st.booleans(), n=st.integers(40, 4000))
def test_hysteresis_is_invariant_under_affine_output_maps(phi, scale, shift, flip, n):
    # The offset is kept within 10 ranges so that a*y + b keeps y's significant digits.
    x, y = ellipse(phi, n=n)
    a = -scale if flip else scale
    offset = shift * scale
    ref = m.hysteresis_percent(x, y)
    assert m.hysteresis_percent(x, a * y + offset) == pytest.approx(ref, rel=1e-7)
    ref_in = m.hysteresis_input_axis_percent(x, y)
    assert m.hysteresis_input_axis_percent(a * x + offset, y) == pytest.approx(ref_in, rel=1e-7)


# ------------------------------------------------------------------- simple comparisons

def test_tracking_errors_of_a_known_offset_sine():
    t = np.linspace(0, 1, 100001)
    ref = np.sin(2 * np.pi * t)
    e = 0.3 * np.sin(2 * np.pi * 5 * t)
    mx, rms = m.tracking_errors(ref, ref + e)
    assert mx == pytest.approx(0.3, rel=1e-6)               # amplitude of the error
    assert rms == pytest.approx(0.3 / math.sqrt(2), rel=1e-4)  # sine rms = A / sqrt(2)
    assert all(math.isnan(v) for v in m.tracking_errors([np.nan], [1.0]))


def test_model_difference_section_4_2():
    # Section 4.2: 1.25 um largest model/measurement difference over 80 um = 1.6 %.
    y = np.linspace(0, 80, 101) * UM
    model = y + 1.25 * UM * np.sin(np.linspace(0, np.pi, 101))
    assert m.model_difference_percent(model, y, 80 * UM) == pytest.approx(1.5625)
    with pytest.raises(ValueError):
        m.model_difference_percent(model, y, 0.0)


def test_inner_mean_drops_first_and_last():
    # Section 4.3: 5 cycles, first and last not used.
    assert m.inner_mean([10.0, 1.0, 2.0, 3.0, 10.0]) == pytest.approx(2.0)
    assert m.inner_mean([1.0, 2.0]) == pytest.approx(1.5)    # < 3 cycles: all
    assert math.isnan(m.inner_mean([]))


def test_spec_check_table_rows():
    # Section 4.4: rise 1.15 ms against Table 7's < 2 ms.
    r = m.spec_check('rise time', thesis.STEP_RISE_TIME_S, thesis.SPEC_RISE_TIME_S)
    assert r['passed'] and r['margin'] == pytest.approx(0.85e-3)
    # Table 16 at 10 Hz: PI 7.0 % fails Table 5's < 3 %, PI + compensator 2.0 % passes.
    pi, pic = thesis.TABLE16[10.0]
    assert not m.spec_check('hys', pi, thesis.SPEC_HYSTERESIS_PERCENT)['passed']
    assert m.spec_check('hys', pic, thesis.SPEC_HYSTERESIS_PERCENT)['passed']
    # Bandwidth is a minimum: 100 Hz measured against > 150 Hz.
    b = m.spec_check('bw', 100.0, thesis.SPEC_BANDWIDTH_HZ, kind='min')
    assert not b['passed'] and b['margin'] == pytest.approx(-50.0)
    n = m.spec_check('bw', math.nan, thesis.SPEC_BANDWIDTH_HZ, kind='min')
    assert not n['passed'] and math.isnan(n['margin'])
    assert set(r) == {'name', 'limit', 'measured', 'passed', 'margin'}
    with pytest.raises(ValueError):
        m.spec_check('x', 1.0, 2.0, kind='less')


# ---------------------------------------------------------------------- cycle analysis

def closed_loop_run(f=1.0, fs=2000.0, cycles=5, noise=0.05 * UM, seed=3):
    """A 0-15 um sine reference and a lagging, slightly noisy output with a warm-up."""
    ref = Sine(amplitude=7.5 * UM, offset=7.5 * UM, frequency_hz=f, cycles=cycles)
    t, x = ref.sample(fs)
    rng = np.random.default_rng(seed)
    y = 0.97 * ref.value(t - 0.01 / f) + noise * rng.standard_normal(t.size)
    y *= 1.0 - np.exp(-t * f * 10)  # the first cycle differs, as in a real start
    return ref, t, x, y


def test_split_cycles_complete_only():
    ref, t, x, y = closed_loop_run()
    full = m.split_cycles(t, ref.period)
    assert [k for k, _ in full] == [0, 1, 2, 3, 4]   # the last sample at t = 5 s is alone
    assert [k for k, _ in m.split_cycles(t, ref.period, cycles=3)] == [0, 1, 2]
    late = t >= 0.3                                  # record starts inside cycle 0
    assert [k for k, _ in m.split_cycles(t[late], ref.period)] == [1, 2, 3, 4]
    early = t < 4.5                                  # record ends inside cycle 4
    assert [k for k, _ in m.split_cycles(t[early], ref.period)] == [0, 1, 2, 3]
    _, idx = full[2]
    assert t[idx].min() >= 2.0 and t[idx].max() < 3.0


def stream_all(analyzer, t, x, y, r, chunks=None):
    out = []
    if chunks is None:
        for i in range(t.size):
            out += analyzer.add(t[i], x[i], y[i], None if r is None else r[i])
    else:
        for idx in np.split(np.arange(t.size), chunks):
            out += analyzer.add_many(t[idx], x[idx], y[idx], None if r is None else r[idx])
    out += analyzer.finish()
    return out


@pytest.mark.parametrize('with_ref', [True, False])
def test_streaming_equals_batch(with_ref):
    ref, t, x, y = closed_loop_run(f=2.0, fs=5000.0)
    r = x if with_ref else None
    batch = m.analyze_cycles(t, x, y, ref.period, ref=r)
    one = stream_all(m.CycleAnalyzer(ref.period), t, x, y, r)
    many = stream_all(m.CycleAnalyzer(ref.period), t, x, y, r, chunks=[1, 700, 701, 4000])
    assert len(batch) == 5
    assert one == batch                     # dataclass equality: every field identical
    assert many == batch
    assert [c.hysteresis_percent for c in batch] == m.hysteresis_per_cycle(t, x, y, ref.period)
    if with_ref:
        assert all(c.max_tracking_error > 0 for c in batch)
    else:
        assert all(math.isnan(c.rms_tracking_error) for c in batch)


def test_cycle_results_are_the_per_cycle_metrics():
    ref, t, x, y = closed_loop_run(noise=0.0)
    res = m.analyze_cycles(t, x, y, ref.period, ref=x)
    c = res[2]
    sel = (t >= 2.0) & (t < 3.0)
    assert (c.index, c.t_start, c.t_end, c.n_samples) == (2, 2.0, 3.0, int(sel.sum()))
    assert c.hysteresis_percent == m.hysteresis_percent(x[sel], y[sel])
    # 0.97 of 15 um (the warm-up factor is 1 - 1e-11 by then).
    assert c.peak_to_peak == pytest.approx(0.97 * 15 * UM, rel=1e-5)
    # The 0.01-period lag: 100 sin(2 pi 0.01) = 6.28 % in the settled inner cycles.
    assert m.inner_mean([r.hysteresis_percent for r in res]) == pytest.approx(
        100 * math.sin(2 * np.pi * 0.01), rel=5e-3)
    mx, rms = m.tracking_errors(x[sel], y[sel])
    assert (c.max_tracking_error, c.rms_tracking_error) == (mx, rms)


def test_streaming_is_robust_to_odd_input_and_matches_batch():
    ref, t, x, y = closed_loop_run(f=1.0, fs=1000.0, cycles=6)
    t = t.copy()
    t[10] = np.nan            # broken stamp
    t[1500] = 0.2             # a late sample from cycle 0 while in cycle 1
    t0 = -0.25                # cycles shifted: cycle 0 starts before the data -> dropped
    batch = m.analyze_cycles(t, x, y, ref.period, ref=x, t0=t0, cycles=5)
    one = stream_all(m.CycleAnalyzer(ref.period, t0=t0, cycles=5), t, x, y, x)
    many = stream_all(m.CycleAnalyzer(ref.period, t0=t0, cycles=5), t, x, y, x,
                      chunks=[5, 1499, 1501, 3333])
    assert [c.index for c in batch] == [1, 2, 3, 4]
    assert one == batch and many == batch


@pytest.mark.parametrize('closed_loop', [True, False], ids=['ref', 'voltage_input'])
def test_the_analysis_ends_where_the_reference_ends(closed_loop):
    # Issue 21: a plant left running after its 5-cycle reference holds the last value;
    # the held output is no cycle. Recorded by hand, 3 more periods of it came after.
    ref, t, x, y = closed_loop_run(f=1.0, fs=1000.0, cycles=5)
    t_held = 5.0 + np.arange(1, 3001) / 1000.0
    t_all = np.concatenate([t, t_held])
    x_all = ref.value(t_all)        # the generator holds its last value after 5 s
    y_all = np.concatenate([y, np.full(t_held.size, y[-1])])
    r = x_all if closed_loop else None
    reference = m.analyze_cycles(t, x, y, ref.period, ref=None if r is None else x)
    assert [c.index for c in reference] == [0, 1, 2, 3, 4]
    batch = m.analyze_cycles(t_all, x_all, y_all, ref.period, ref=r)
    stream = m.CycleAnalyzer(ref.period)
    one = stream_all(stream, t_all, x_all, y_all, r)
    many = stream_all(m.CycleAnalyzer(ref.period), t_all, x_all, y_all, r,
                      chunks=[2500, 5001, 6500])
    # The five waveform cycles, bit for bit, and nothing of the hold.
    assert batch == one == many == reference
    assert stream.held_from == 5
    assert math.isfinite(m.inner_mean([c.hysteresis_percent for c in one]))


def test_finish_only_reports_a_complete_cycle():
    ref, t, x, y = closed_loop_run(f=1.0, fs=1000.0)
    a = m.CycleAnalyzer(ref.period)
    part = t < 2.5
    got = a.add_many(t[part], x[part], y[part])
    assert [c.index for c in got] == [0, 1]        # closed when cycle 2 began
    assert a.finish() == []                         # cycle 2 is half done
    b = m.CycleAnalyzer(ref.period)
    done = t < 3.0                                  # last sample at 2.999 s
    assert [c.index for c in b.add_many(t[done], x[done], y[done])] == [0, 1]
    assert [c.index for c in b.finish()] == [2]
    assert [c.index for c in b.results] == [0, 1, 2]


def test_memory_is_bounded_by_one_cycle():
    # 40 cycles of 1000 samples: the buffers never grow past the next power of two.
    ref = Sine(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=40)
    t, x = ref.sample(1000.0)
    a = m.CycleAnalyzer(ref.period)
    for i in range(0, t.size, 250):
        a.add_many(t[i:i + 250], x[i:i + 250], x[i:i + 250])
    assert len(a.results) == 40
    assert a._cap <= 1024 and a._t.size <= 1024


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(0, 3000), max_size=8), fs=st.sampled_from([500.0, 777.0]))
def test_streaming_equals_batch_for_any_chunking(cuts, fs):
    ref, t, x, y = closed_loop_run(f=1.0, fs=fs, cycles=4)
    batch = m.analyze_cycles(t, x, y, ref.period, ref=x)
    many = stream_all(m.CycleAnalyzer(ref.period), t, x, y, x,
                      chunks=sorted(c for c in cuts if c < t.size))
    assert many == batch
    assert len(batch) == 4

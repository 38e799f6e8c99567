"""Rate-dependent Bouc-Wen (core/rate_dependent.py, PlantParams.rate_dependent) vs Table 15."""

from dataclasses import replace
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.core import metrics, rate_dependent as rd, thesis
from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model


def model_params(**kw):
    """PlantParams on the thesis's model (no assembly terms, issue 18): these tests
    check the algorithm against the model it was built for."""
    return thesis_model(PlantParams(**kw))


P12 = BoucWenParams()
LAW = rd.RateLaw()
CLEAN = replace(model_params(rate_dependent=True), strain_gauge_noise_m=0.0, laser_noise_m=0.0,
                strain_gauge_quantum_m=0.0, laser_quantum_m=0.0, laser_rate_hz=0.0)
SAMPLES_PER_CYCLE = 2000


def _wave(kind, phase):
    """Table 15's test signals: 0-150 V sine or triangle (Section 4.2)."""
    s = rd.TABLE15_STROKE_V
    if kind == 'sine':
        return 0.5 * s - 0.5 * s * math.cos(2.0 * math.pi * phase)
    phase %= 1.0
    return s * (2.0 * phase if phase < 0.5 else 2.0 - 2.0 * phase)


def _plant_hysteresis(freq, kind, params=CLEAN, cycles=3):
    """Open-loop hysteresis (%) of the APA tip against the stack voltage, last cycle."""
    dt = 1.0 / (freq * SAMPLES_PER_CYCLE)
    # One sub-step per step: the mode and the amplifier are exact per sub-step.
    plant = Plant(replace(params, internal_rate_hz=1.0 / dt))
    v, x = [], []
    for k in range(SAMPLES_PER_CYCLE * cycles + 1):
        out = plant.step(_wave(kind, k / SAMPLES_PER_CYCLE), dt)
        v.append(out.v_piezo)
        x.append(out.x_apa)
    last = slice(SAMPLES_PER_CYCLE * (cycles - 1), None)
    return metrics.hysteresis_percent(np.array(v[last]), np.array(x[last]))


def _element_hysteresis(freq, kind, cycles=3):
    """Hysteresis (%) of the free stroke d·V − h alone (no amplifier, no mode)."""
    el = rd.RateDependentElement()
    dt = 1.0 / (freq * SAMPLES_PER_CYCLE)
    v = [_wave(kind, k / SAMPLES_PER_CYCLE) for k in range(SAMPLES_PER_CYCLE * cycles + 1)]
    y = [el.step(vi, dt) for vi in v]
    last = slice(SAMPLES_PER_CYCLE * (cycles - 1), None)
    return metrics.hysteresis_percent(np.array(v[last]), np.array(y[last]))


def _table15_rows():
    for name, row in thesis.BW_TABLE15.items():
        freq, kind = name.split('Hz_')
        yield float(freq), kind, row['hys_percent']


def test_law_defaults_are_the_least_squares_line_through_table15():
    f, hys = rd.table15_points()
    assert len(f) == 8                                   # Table 15: 4 frequencies × 2 waves
    x = np.log10(f / LAW.ref_hz)
    r = hys - (LAW.hys_ref_percent + LAW.slope_percent_per_decade * x)
    # Normal equations of least squares: residuals sum to 0 and are orthogonal to x.
    assert abs(r.sum()) < 1e-9 and abs((r * x).sum()) < 1e-9
    # Table 15 grows with frequency (11.7 % at 0.05 Hz to 14.4 % at 1 Hz, pair means).
    assert LAW.slope_percent_per_decade > 0.0
    # Largest residual, the 0.1 Hz triangle (10.26 % reported): the test tolerance below.
    assert np.max(np.abs(r)) < 1.7


def test_scaling_a_scales_h_exactly_so_the_factor_formula_is_exact():
    # n = 1: (A, h) -> (g·A, g·h) leaves dh = A·dV − B·|dV|·h − C·dV·|h| invariant.
    g = 1.2
    v = 75.0 - 75.0 * np.cos(np.linspace(0.0, 4.0 * np.pi, 4001))
    a, b = BoucWen(P12), BoucWen(P12.scaled_hysteresis(g))
    for vi in v:
        a.step(float(vi))
        b.step(float(vi))
        assert abs(b.h - g * a.h) <= 1e-12 * P12.h_bound
    # The closed form g·G/(d·S − g·R) against the thesis metric on a simulated loop.
    y = [BoucWen(P12.scaled_hysteresis(g)).simulate(v)][0]
    measured = metrics.hysteresis_percent(v[2000:], np.array(y[2000:]))
    assert rd.hysteresis_of_factor(P12, g, 150.0) == pytest.approx(measured, rel=2e-3)
    # g = 1 is Table 12 itself: 14.61 % on 0-150 V (docs/model.md, notes/numerics.md).
    assert rd.hysteresis_of_factor(P12, 1.0, 150.0) == pytest.approx(14.61, abs=0.01)


@pytest.mark.parametrize('freq,kind,reported', list(_table15_rows()))
def test_open_loop_hysteresis_is_table15_within_the_law_fit(freq, kind, reported):
    measured = _plant_hysteresis(freq, kind)
    # 2 pp: the log-linear fit's largest residual is 1.66 pp (0.1 Hz triangle), and no law
    # in the rate alone can do better there: sine and triangle at 0.1 Hz have the same
    # mean rate but Table 15 reports 12.41 % and 10.26 %, 2.15 pp apart.
    assert abs(measured - reported) <= 2.0
    # The causal rate estimate costs little: a sine's f_eq ripples ±6 % over a cycle,
    # 2.25 %/decade × log10(1.06) = 0.06 pp; 0.15 pp allows 2.5 times that.
    assert abs(measured - LAW.hysteresis_percent(freq)) <= 0.15


def test_hysteresis_grows_with_frequency_and_extrapolates_along_the_law():
    freqs = (0.05, 0.1, 0.5, 1.0, 10.0, 100.0)
    plant = [_plant_hysteresis(f, 'sine') for f in freqs]
    assert all(b > a for a, b in zip(plant, plant[1:]))
    for f in (10.0, 100.0):
        # Free stroke alone follows the law (16.42 % at 10 Hz, 18.67 % at 100 Hz); the
        # plant at 100 Hz adds the phase lag of the 1645 Hz mode on top.
        assert _element_hysteresis(f, 'triangle') == pytest.approx(
            LAW.hysteresis_percent(f), abs=0.05)
    assert plant[-1] > LAW.hysteresis_percent(100.0)


def test_rate_law_off_by_default_and_its_fields_are_inert():
    assert model_params().rate_dependent is False
    odd = replace(model_params(), rate_law=rd.RateLaw(slope_percent_per_decade=5.0),
                  max_handover_step_v=7.0)
    runs = []
    for p in (model_params(), odd):
        plant = Plant(p)
        runs.append([plant.step(40.0 + 30.0 * math.sin(0.01 * k), 1e-4).strain_gauge
                     for k in range(3000)])
    assert runs[0] == runs[1]                            # bit for bit


def test_flat_law_at_table12s_own_hysteresis_reproduces_the_default_plant():
    # Slope 0 at 14.609 % makes g = 1 (to rounding): the rate path must then be the
    # default plant, which checks the extended step loop against the original one.
    flat = rd.RateLaw(hys_ref_percent=rd.hysteresis_of_factor(P12, 1.0, 150.0),
                      slope_percent_per_decade=0.0)
    base = replace(CLEAN, rate_dependent=False)
    a, b = Plant(base), Plant(replace(base, rate_dependent=True, rate_law=flat))
    for k in range(5000):
        cmd = 75.0 - 75.0 * math.cos(2.0 * math.pi * 20.0 * k * 1e-4)
        xa, xb = a.step(cmd, 1e-4).x_apa, b.step(cmd, 1e-4).x_apa
        assert abs(xa - xb) <= 1e-9 * 50e-6


def test_rate_estimate_is_the_frequency_of_a_full_stroke_triangle_and_follows_the_rate():
    est = rd.RateEstimator(LAW)
    assert est.f_eq == LAW.f_min_hz                      # no history: slowest set
    f, dt = 3.0, 1e-4
    for _ in range(int(2.0 / (f * dt))):                 # two cycles, constant |dV/dt|
        est.update(2.0 * 150.0 * f * dt, dt)
    assert est.f_eq == pytest.approx(f, rel=1e-9)        # 0-150 V triangle: f_eq = f
    half = rd.RateEstimator(LAW)
    for _ in range(int(2.0 / (f * dt))):
        half.update(150.0 * f * dt, dt)                   # half the stroke, same f
    assert half.f_eq == pytest.approx(f / 2.0, rel=1e-9)  # a rate law, not a frequency law
    for _ in range(2000):                                # input stops for 2000 s
        est.update(0.0, 1.0)
    assert est.f_eq == LAW.f_min_hz


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-20.0, 150.0), st.floats(1e-6, 10.0)),
                min_size=1, max_size=300))
def test_h_stays_bounded_and_every_set_is_invertible(path):
    el = rd.RateDependentElement()
    bound = el.model.h_bound
    for v, dt in path:
        el.step(v, dt)
        assert abs(el.h) <= bound * (1.0 + 1e-12)
        p = el.model.params
        assert p.invertibility_problem() == ''
        assert LAW.f_min_hz <= el.model.f_eq <= LAW.f_max_hz


def test_law_refuses_what_would_break_the_model():
    # 6 % at 0.01 Hz, 30 % at 100 Hz: g = 1.75 there, past d(B+C)/(2AB) = 1.61.
    steep = rd.RateLaw(hys_ref_percent=18.0, slope_percent_per_decade=6.0)
    assert any('invertibility' in m for m in steep.problems(P12))
    assert any('> 0 %' in m for m in rd.RateLaw(hys_ref_percent=1.0).problems(P12))
    bad = model_params(rate_dependent=True, bouc_wen=replace(P12, n=2.0))
    assert any('n = 1' in m for m in bad.problems())
    with pytest.raises(ValueError):
        Plant(model_params(rate_dependent=True, rate_law=steep))

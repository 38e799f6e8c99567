"""The adaptive inverse Bouc-Wen (core/adaptive.py) and its closed loop (core/loop.py).

The recursive estimator re-identifies (A, B, C) at a fixed d from the piezo voltage and
the strain gauge. Shown here: it follows a step change of the plant's Bouc-Wen set
within a few cycles; no data, however poor or adversarial, takes it out of the
admissible set (d − 2AB/(B+C) >= margin·d); its covariance stays inside [p_min, p0];
freeze / reset / seed do what they say; and in closed loop on a plant whose set differs
from the compensator's it brings the hysteresis down to what the matched compensator
gives. Errors of C are stated relative to B (C is a small difference of two decay rates).
"""

from dataclasses import replace
import functools
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.core import bouc_wen as bw, loop, metrics, signals, thesis
from piezo_flapper_ros.core.adaptive import (AdaptiveInverseBoucWen, AdaptiveSettings,
                                             RecursiveBoucWen, admissible,
                                             settings_for_plant)
from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams
from piezo_flapper_ros.core.compensator import InverseBoucWen
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model, with_bouc_wen


def model_params(**kw):
    """PlantParams on the thesis's model (no assembly terms, issue 18): these tests
    check the algorithm against the model it was built for."""
    return thesis_model(PlantParams(**kw))


RATE = 10000.0                                      # control rate (docs/model.md)
GRID = int(round(RATE / thesis.LASER_RATE_HZ))      # the 1 kHz laser: every 10th sample
P12 = bw.NAMED_SETS['table12']
# The larger of the two Table 15 sets that are invertible with Table 12's d
# (test_compensator.py): A 15 % larger, B 28 % smaller, C 75 % larger than Table 12.
T15 = bw.NAMED_SETS['table15_1Hz_triangle']
PLANT15 = with_bouc_wen(model_params(), A=T15.A, B=T15.B, C=T15.C)
GAIN = model_params().stroke_gain
STROKE = thesis.CLOSED_LOOP_STROKE_M                # Table 16: 0-15 um


def _sine(freq, cycles):
    return signals.Sine(amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=freq,
                        cycles=cycles)


def _errors(estimate, true):
    """Per-sample |error| of (A, B, C) as % of (A, B, B); estimate is N x 3."""
    scale = np.array([true.A, true.B, true.B])
    return 100.0 * np.abs(np.asarray(estimate) - (true.A, true.B, true.C)) / scale


# --- convergence after a step change of the plant ------------------------------------

@functools.lru_cache(maxsize=None)
def _step_change_run(freq, cycles=10, change_cycle=2):
    rec = loop.simulate(_sine(freq, cycles), RATE, 'pi_feedforward', model_params(),
                        compensator_params=P12, adaptive=True,
                        plant_changes=[(change_cycle / freq, PLANT15)])
    return rec, int(round(RATE / freq)), change_cycle


# Measured, % of (A, B, B), 1 / 2 / 3 cycles after the change: 10 Hz 16 / 6.0 / 3.0,
# 1 Hz 26 / 9.1 / 3.8. Worst sample from two cycles on: 12 % at both (noise on C); last
# cycle's mean: 10 Hz 1.1 %, 1 Hz 7.5 % (C; A and B 1.3 %, 1.4 %). At 1 Hz the PI's dither
# is a larger share of the voltage travel, so C is noisier there.
@pytest.mark.parametrize('freq, end_mean', [(10.0, 3.0),
                                            pytest.param(1.0, 10.0, marks=pytest.mark.slow)])
def test_estimate_follows_a_step_change_of_the_plant_within_a_few_cycles(freq, end_mean):
    rec, per, k_change = _step_change_run(freq)
    err = np.max(_errors(rec.estimate, T15), axis=1)
    k0 = k_change * per
    # Before the change the plant is the seed: in the cycle before it the estimate stays
    # near Table 12 (measured 10.3-11.7 % at worst), far from the new set (> 40 %).
    assert np.max(np.max(_errors(rec.estimate[k0 - per:k0], P12), axis=1)) < 15.0
    assert err[k0] > 30.0
    assert err[k0 + 3 * per] < 5.0
    assert np.max(err[k0 + 2 * per:]) < 15.0
    last = np.mean(rec.estimate[-per:], axis=0)
    assert np.max(_errors(last[None, :], T15)) < end_mean
    # Invertibility with the default 5 % margin at every step.
    slope = T15.d - 2.0 * rec.estimate[:, 0] * rec.estimate[:, 1] / (
        rec.estimate[:, 1] + rec.estimate[:, 2])
    assert np.all(slope >= 0.05 * T15.d * (1 - 1e-9))


def test_lag_setting_is_the_plants_sampled_voltage_to_displacement_delay():
    # A 100 Hz sine through a hysteresis-free plant: the fundamental of x_flapper lags
    # the sampled stack voltage by what settings_for_plant predicts (13.9 us at 10 kHz;
    # the mode alone would be 2ζ/ωn = 33 us).
    lin = BoucWenParams(A=1e-12)
    p = replace(model_params(), bouc_wen=lin, strain_gauge_noise_m=0.0, laser_noise_m=0.0)
    plant = Plant(p)
    f, t = 100.0, np.arange(int(0.06 * RATE)) / RATE
    v, x = np.empty(t.size), np.empty(t.size)
    for k, tk in enumerate(t):
        v[k], x[k] = plant.output.v_piezo, plant.output.x_flapper
        plant.step(20.0 + 10.0 * math.sin(2 * math.pi * f * tk), 1 / RATE)
    m = t > 0.02

    def phase(z):
        return np.angle(np.sum((z[m] - z[m].mean()) * np.exp(-2j * math.pi * f * t[m])))

    lag = (phase(v) - phase(x)) / (2 * math.pi * f)
    assert settings_for_plant(p, RATE).lag_s == pytest.approx(lag, abs=0.5e-6)
    assert 2 * p.damping_ratio / (2 * math.pi * p.mode_hz) == pytest.approx(33.3e-6, abs=0.1e-6)


# --- invertibility under any data ------------------------------------------------------

INVERTIBLE = [n for n, p in bw.NAMED_SETS.items() if not p.invertibility_problem()]


@settings(max_examples=120, deadline=None)
@given(seed_name=st.sampled_from(INVERTIBLE),
       margin_share=st.sampled_from([0.05, 0.5, 0.95]),
       block_v=st.sampled_from([0.01, 0.5, 3.0]),
       memory_v=st.sampled_from([1.0, 30.0, 300.0]),
       data=st.lists(st.tuples(st.floats(-50.0, 200.0), st.floats(-1e-3, 1e-3)),
                     min_size=2, max_size=120),
       scale_y=st.sampled_from([1.0, 1e-3, 1e-6]))
def test_no_data_breaks_invertibility_or_the_covariance_bounds(
        seed_name, margin_share, block_v, memory_v, data, scale_y):
    # Margins up to 95 % of the seed's own (Table 12: 38 %, Table 15 0.1 Hz sine: 22 %).
    seed = bw.NAMED_SETS[seed_name]
    margin = margin_share * seed.min_slope / seed.d
    s = AdaptiveSettings(margin=margin, block_v=block_v, memory_v=memory_v)
    est = RecursiveBoucWen(bw.NAMED_SETS[seed_name], GAIN, s)
    for v, y in data:
        est.update(v, y * scale_y, 1e-4)
        assert admissible(est.params, margin)
        w = np.linalg.eigvalsh(est.P)
        assert np.all(w >= s.p_min * (1 - 1e-9)) and np.all(w <= s.p0 * (1 + 1e-9))
        InverseBoucWen(est.params, GAIN)  # the compensator accepts every estimate


@settings(max_examples=40, deadline=None)
@given(push=st.sampled_from([-1.0, 1.0]), amp=st.floats(1e-7, 1e-4),
       n=st.integers(50, 400))
def test_adversarial_loops_that_ask_for_a_non_invertible_set_are_projected(push, amp, n):
    # A measured "loop" much wider than d allows (h swinging by amp on every stroke of
    # 30 V) asks for A > d: the estimate must sit on the margin, never past it.
    s = AdaptiveSettings(block_v=1.0)
    est = RecursiveBoucWen(P12, 1.0, s)
    for k in range(n):
        v = 30.0 * (k % 20) / 20.0 if (k // 20) % 2 == 0 else 30.0 * (1 - (k % 20) / 20.0)
        y = P12.d * v - push * amp * (1 if (k // 20) % 2 == 0 else -1)
        est.update(v, y, 1e-4)
        assert admissible(est.params, s.margin)
    assert est.rows > 0


def test_covariance_stays_bounded_without_excitation_and_forgets_with_it():
    # Dither around one point, each tiny block closes a row: forgetting alone would grow
    # P by e^(travel/memory) in the unexcited directions (here e^(2000/30)); the clamp
    # holds it at p0.
    s = AdaptiveSettings(block_v=0.01, memory_v=30.0)
    est = RecursiveBoucWen(P12, 1.0, s)
    rng = np.random.default_rng(3)
    v = 20.0
    for _ in range(100000):
        v += 0.02 * (1 if rng.random() < 0.5 else -1)
        est.update(v, P12.d * v - 1e-6 + 3e-8 * rng.standard_normal(), 1e-4)
    assert est.rows > 1000
    w = np.linalg.eigvalsh(est.P)
    assert w.max() <= s.p0 * (1 + 1e-9)
    assert w.min() >= s.p_min * (1 - 1e-9)
    assert admissible(est.params, s.margin)


def test_a_standstill_closes_no_row():
    # The excitation check: net travel below block_v never updates, however long.
    est = RecursiveBoucWen(P12, 1.0, AdaptiveSettings(block_v=3.0))
    for k in range(20000):
        v = 20.0 + 1.0 * math.sin(k / 7.0)
        est.update(v, P12.d * v - 2e-6, 1e-4)
    assert est.rows == 0
    assert est.params == P12


# --- live operations ---------------------------------------------------------------------

def _feed(est, plant_set, cycles=3, n=400):
    model = BoucWen(plant_set)
    for k in range(cycles * n):
        v = 45.0 * 0.5 * (1 - math.cos(2 * math.pi * k / n))
        est.update(v, model.step(v), 1e-4)


def test_freeze_keeps_the_estimate_reset_returns_the_seed_and_seed_replaces_it():
    est = RecursiveBoucWen(P12, 1.0)
    _feed(est, T15, cycles=1)
    moved = est.params
    assert moved != P12
    est.freeze()
    _feed(est, bw.NAMED_SETS['table15_0.1Hz_sine'])
    assert est.params == moved              # bit for bit
    est.freeze(False)
    _feed(est, T15, cycles=4)
    assert np.max(_errors([(est.params.A, est.params.B, est.params.C)], T15)) < 1.0
    est.reset()
    assert est.params == P12
    np.testing.assert_array_equal(est.P, np.eye(3) * est.settings.p0)
    est.seed(T15)
    assert est.params == T15 and est.seed_params == T15
    bad = replace(P12, d=P12.d - P12.min_slope)          # min_slope = 0
    with pytest.raises(ValueError, match='not admissible'):
        est.seed(bad)
    assert est.params == T15


def test_a_larger_margin_reprojects_the_estimate():
    est = RecursiveBoucWen(P12, 1.0)
    # Table 12's own margin is 0.229/0.602 = 38 %: a 50 % margin must move it.
    assert P12.min_slope / P12.d == pytest.approx(0.381, abs=0.001)
    with pytest.raises(ValueError, match='seed is not admissible'):
        est.set_settings(AdaptiveSettings(margin=0.5))
    est.seed(replace(P12, A=0.5 * P12.A))
    est.set_settings(AdaptiveSettings(margin=0.5))
    assert admissible(est.params, 0.5)


def test_frozen_adaptive_compensator_is_the_fixed_one():
    comp = AdaptiveInverseBoucWen(P12, GAIN)
    comp.freeze()
    fixed = InverseBoucWen(P12, GAIN)
    model = BoucWen(P12)
    for k in range(3000):
        r = GAIN * 40e-6 * 0.5 * (1 - math.cos(2 * math.pi * k / 1000))
        comp.observe(model.v, GAIN * model.y, 1e-4)
        v = comp.step(r)
        assert v == fixed.step(r)
        model.step(v)


def test_adaptive_needs_a_feedforward_mode():
    with pytest.raises(ValueError, match='feedforward mode'):
        loop.simulate(_sine(10.0, 1), RATE, 'pi', adaptive=True)


# --- closed loop: PI + fixed (Table 12) compensator vs PI + adaptive, plant on Table 15 ---

def _fundamental_lag_s(t, ref, y, freq):
    """Delay (s) of y's fundamental behind the reference's, wrapped to ±half a period."""
    def phase(z):
        return np.angle(np.sum((z - z.mean()) * np.exp(-2j * math.pi * freq * t)))
    tau = (phase(ref) - phase(y)) / (2 * math.pi * freq)
    return (tau * freq + 0.5) % 1.0 / freq - 0.5 / freq


def aligned_hysteresis_percent(rec, ref, signal='x_flapper', grid=1):
    """Inner-mean hysteresis (%) against the reference moved by the output's lag.

    A proposed extra metric (not in core/metrics.py): hysteresis_percent counts a pure
    phase lag φ as a loop (an ellipse, gap/range = sin φ). Here the x axis is the
    reference at t − τ, τ the lag of the output's fundamental over the inner cycles, so
    what remains is the loop the lag does not explain.
    """
    per = ref.period
    m = (rec.t >= per) & (rec.t < (ref.cycles - 1) * per)
    y = getattr(rec, signal)
    tau = _fundamental_lag_s(rec.t[m], rec.reference[m], y[m], ref.frequency_hz)
    t = rec.t[::grid]
    x = np.asarray(ref.value(t - tau))
    return metrics.inner_mean(metrics.hysteresis_per_cycle(t, x, y[::grid], per, t0=tau)), tau


@functools.lru_cache(maxsize=None)
def _closed_loop(freq, compensator):
    ref = _sine(freq, thesis.CYCLES)
    kw = {'fixed': dict(compensator_params=P12), 'matched': dict(compensator_params=T15),
          'adaptive': dict(compensator_params=P12, adaptive=True)}[compensator]
    rec = loop.simulate(ref, RATE, 'pi_feedforward', PLANT15, **kw)
    laser = metrics.inner_mean(metrics.hysteresis_per_cycle(
        rec.t[::GRID], rec.reference[::GRID], rec.laser[::GRID], ref.period))
    x = metrics.inner_mean(metrics.hysteresis_per_cycle(rec.t, rec.reference, rec.x_flapper,
                                                        ref.period))
    aligned, tau = aligned_hysteresis_percent(rec, ref)
    return laser, x, aligned, tau


# Measured (laser 1 kHz vs reference, inner mean of 5 cycles, %), fixed / adaptive /
# matched: 0.05 Hz 0.095/0.095/0.095, 1 Hz 0.15/0.12/0.12, 10 Hz 0.67/0.39/0.39,
# 100 Hz 5.19/1.01/1.00. At 0.05 Hz the PI's dither leaves the stack nearly linear
# (test_thesis_core.py): nothing for any compensator to do, little for the estimator
# to learn from (its C ends 25 % of B off there), and no harm done.
# 0.05 Hz (2 minutes of simulation here) is left to the campaign's beyond_* scenarios.
CLOSED_LOOP = [pytest.param(1.0, 0.0, 0.05, marks=pytest.mark.slow),
               (10.0, 0.7, 0.05), (100.0, 0.3, 0.3)]


@pytest.mark.parametrize('freq, ratio, tol', CLOSED_LOOP)
def test_adaptive_compensator_removes_the_mismatch_the_fixed_one_leaves(freq, ratio, tol):
    fixed = _closed_loop(freq, 'fixed')[0]
    adaptive = _closed_loop(freq, 'adaptive')[0]
    matched = _closed_loop(freq, 'matched')[0]
    # From Table 12 it reaches what the compensator on the plant's own set gives ...
    assert adaptive <= matched + tol
    # ... which beats the fixed, mismatched compensator by `ratio` (0: only no worse
    # than it, within tol).
    if ratio > 0.0:
        assert adaptive <= ratio * fixed
    else:
        assert adaptive <= fixed + tol
    # Table 5: < 3 % with the adaptive compensator (Table 16 asks 2 % at 10 Hz).
    assert adaptive < thesis.SPEC_HYSTERESIS_PERCENT


def test_at_100hz_the_fixed_compensators_figure_is_mostly_phase_lag():
    # The branch-gap metric reads a phase lag φ as sin(φ) of the range: the fixed
    # compensator's 2.9° lag alone is 5.0 % of its 5.5 % (true x_flapper at 10 kHz);
    # against the lag-aligned reference the loop left is 0.5 %.
    _, x, aligned, tau = _closed_loop(100.0, 'fixed')
    lag_pct = 100.0 * math.sin(2 * math.pi * 100.0 * tau)
    assert 2.0 <= math.degrees(2 * math.pi * 100.0 * tau) <= 4.0
    assert aligned < 1.0
    assert x == pytest.approx(lag_pct + aligned, abs=0.5)
    # The adaptive compensator's lag is a quarter of it (0.75°), its aligned loop similar.
    _, x_a, aligned_a, tau_a = _closed_loop(100.0, 'adaptive')
    assert abs(tau_a) < 0.4 * abs(tau)
    assert aligned_a < 1.0


# --- (b) the rate-dependent plant (core/rate_dependent.py): A follows the input rate ----

@functools.lru_cache(maxsize=None)
def _rate_dependent(freq, adaptive):
    ref = _sine(freq, thesis.CYCLES)
    p = replace(model_params(), rate_dependent=True)
    rec = loop.simulate(ref, RATE, 'pi_feedforward', p, compensator_params=P12,
                        adaptive=adaptive or None)
    laser = metrics.inner_mean(metrics.hysteresis_per_cycle(
        rec.t[::GRID], rec.reference[::GRID], rec.laser[::GRID], ref.period))
    return laser, rec.estimate


def test_rate_dependent_plant_at_100hz_adaptive_follows_the_larger_loop():
    # Measured (laser, inner mean, %): fixed Table 12 4.01, adaptive 0.92; the estimate
    # ends with A 18 % above Table 12's (the rate law widens the loop at 100 Hz).
    fixed, _ = _rate_dependent(100.0, False)
    adaptive, est = _rate_dependent(100.0, True)
    assert adaptive <= 0.35 * fixed
    assert adaptive < thesis.SPEC_HYSTERESIS_PERCENT
    assert est[-1, 0] > 1.1 * P12.A


def test_rate_dependent_plant_at_10hz_adaptive_is_no_worse():
    # Measured: fixed 0.39 %, adaptive 0.40 % (the PI already holds the loop there).
    fixed, _ = _rate_dependent(10.0, False)
    adaptive, _ = _rate_dependent(10.0, True)
    assert adaptive <= fixed + 0.1


def test_drive_adaptive_inverse_keeps_one_estimate_per_drive_and_hands_over_its_state():
    from piezo_flapper_ros.core.adaptive import DriveAdaptiveInverse
    comp = DriveAdaptiveInverse(P12, GAIN, -20.0, 150.0, charge_factor=0.05)
    assert comp.drive == 'voltage' and comp.params == P12
    assert comp.inverses['charge'].params == replace(P12, A=P12.A * 0.05)
    for k in range(200):
        comp.observe(comp.v, GAIN * (P12.d * comp.v - comp.h), 1e-4)
        comp.step(GAIN * 5e-6 * math.sin(k / 20.0) + GAIN * 5e-6)
    v, h = comp.v, comp.h
    assert not comp.set_drive('voltage')
    assert comp.set_drive('charge') and comp.handovers == 1
    # The one taking over starts where the stack is: same voltage, same state.
    assert (comp.v, comp.h) == (v, h) and comp.params.A == P12.A * 0.05
    comp.freeze()
    assert all(inv.estimator.frozen for inv in comp.inverses.values())
    comp.seed_estimate(T15)
    assert comp.inverses['voltage'].params == T15
    assert comp.inverses['charge'].params == replace(T15, A=T15.A * 0.05)
    with pytest.raises(ValueError):
        comp.set_drive('current')


def test_adaptive_with_auto_drive_holds_100hz_below_1_percent_in_the_core():
    # Rate-dependent plant, automatic voltage/charge drive, one period of preview (the
    # beyond_100hz_adaptive_auto scenario in the core): the hand-over swaps to the
    # charge estimate, which learns the narrow loop instead of re-learning the wide one.
    ref = _sine(100.0, 20)
    p = replace(model_params(), rate_dependent=True, laser_rate_hz=0.0, amplifier_mode='auto')
    rec = loop.simulate(ref, RATE, 'pi_feedforward', p, compensator_params=P12,
                        adaptive=True, lead_periods=1.0)
    per = metrics.hysteresis_per_cycle(rec.t, rec.reference, rec.laser, ref.period)
    # Measured: 0.512 % (0.83, 0.84 on voltage drive, then 0.28-1.38 %); one estimator
    # across the hand-over gave 2.66 % with bursts of 12-14 % (docs/campaign.md).
    assert metrics.inner_mean(per) <= 1.0
    # No burst: every cycle far below the single estimate's 12-14 % cycles.
    assert max(per) < 2.0
    # It ended on the charge estimate: A about the plant's 5 % of the voltage loop.
    assert rec.estimate[-1][0] < 0.2 * P12.A

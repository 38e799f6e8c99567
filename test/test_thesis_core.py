"""The simulated system against the thesis's figures (Tables 7, 11, 12, 15, 16, 17; Fig. 60).

Every run goes through `loop.simulate` or the Plant. Hysteresis is measured as the thesis
does (Section 4.3): the laser at its 1 kHz rate (Section 1.4; the plant samples and holds
it, so every 10th sample of a 10 kHz run, t = 0, 1 ms, ...) against the clean input (the
voltage in open loop, the displacement reference otherwise), averaged over the inner
cycles of 5 (metrics.hysteresis_per_cycle + metrics.inner_mean). docs/model.md has the
table of thesis figure vs our figure for every test here.
"""

from dataclasses import replace
import functools
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from piezo_flapper_ros.core import design, loop, metrics, signals, thesis
from piezo_flapper_ros.core.bouc_wen import BoucWen, BoucWenParams
from piezo_flapper_ros.core.pi import PIGains
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model

UM = 1e-6
RATE = 10000.0                                      # control rate (docs/model.md)
GRID = int(round(RATE / thesis.LASER_RATE_HZ))      # every 10th sample: the 1 kHz laser
BAND = thesis.TABLE15_HYSTERESIS_BAND_PERCENT       # (10.26, 14.97) %
V_15UM = thesis.CLOSED_LOOP_STROKE_M / (PlantParams().stroke_gain * BoucWenParams().d)


def _laser_hysteresis(rec, period, cycles=None):
    """Per-cycle hysteresis (%) of the 1 kHz laser against the reference."""
    return metrics.hysteresis_per_cycle(rec.t[::GRID], rec.reference[::GRID],
                                        rec.laser[::GRID], period, cycles=cycles)


# --- Table 11 / 12 / 15: the hysteresis model -------------------------------------------

def test_table11_mass_and_stiffness_do_not_give_the_measured_mode():
    # Table 11: k = 50 N/um, m = 3.8 g -> 18.3 kHz; Section 3.7 measures 1645 Hz. The plant
    # uses 1645 Hz and keeps Table 11's damping ratio (docs/model.md).
    f_t11 = design.mode_frequency(thesis.T11_STIFFNESS_N_PER_M, thesis.T11_MASS_KG)
    assert f_t11 == pytest.approx(18.26e3, rel=1e-3)
    assert f_t11 > 10 * thesis.ASSEMBLY_MODE_HZ
    assert PlantParams().mode_hz == thesis.ASSEMBLY_MODE_HZ
    zeta = thesis.T11_DAMPING_NS_PER_M / (
        2 * math.sqrt(thesis.T11_STIFFNESS_N_PER_M * thesis.T11_MASS_KG))
    assert zeta == pytest.approx(0.172, abs=5e-4)
    assert PlantParams().damping_ratio == pytest.approx(zeta, rel=1e-12)


def test_bouc_wen_table12_quasi_static_sine_is_inside_the_table15_band():
    # 0-150 V sine, 2 cycles at 2000 points each; the second (steady) loop is measured.
    n = 4000
    v = 75.0 - 75.0 * np.cos(2 * math.pi * np.arange(2 * n + 1) / n)
    y = np.array(BoucWen().simulate(v))
    steady = slice(n, 2 * n + 1)
    hys = metrics.hysteresis_percent(v[steady], y[steady])
    assert BAND[0] <= hys <= BAND[1]
    # notes/numerics.md, an independent implementation: 14.6 % and 75.6 um free stroke.
    assert hys == pytest.approx(14.6, abs=0.05)
    assert np.ptp(y[steady]) == pytest.approx(75.6 * UM, abs=0.1 * UM)


@pytest.mark.slow
def test_plant_0p05hz_open_loop_sine_matches_the_quasi_static_model():
    # The full plant (amplifier, 1645 Hz mode, sensors) at 0.05 Hz: 20 s per cycle.
    ref = signals.Sine(amplitude=75.0, offset=75.0, frequency_hz=0.05, cycles=2, unit='V')
    # Table 15 was measured on the bare APA (Section 4.2, "at free condition"): no flapper,
    # coupling and lever 1, so the laser reads the free stroke.
    bare = PlantParams(flapper_mounted=False)
    rec = loop.simulate(ref, thesis.LASER_RATE_HZ, 'open_loop', bare)  # 1 kHz laser
    hys = metrics.hysteresis_per_cycle(rec.t, rec.reference, rec.laser, ref.period)[-1]
    assert BAND[0] <= hys <= BAND[1]
    assert hys == pytest.approx(14.6, abs=0.15)          # notes/numerics.md
    steady = rec.t >= ref.period
    free = np.ptp(rec.x_flapper[steady]) / (bare.load_coupling * bare.load_lever)
    assert free == pytest.approx(75.6 * UM, abs=0.2 * UM)  # notes/numerics.md


# --- Section 3.5.2: the flapper stiffness worked example ----------------------------------

def test_k_flapper_worked_example_through_the_plant_coupling():
    # The design chain of Section 3.5.2 on the thesis's model (no assembly terms, which
    # the design formula does not have).
    p = thesis_model()
    x_free_full, v_full = 80.0 * UM, 170.0  # Section 3.5.2's arithmetic: 80 um over 170 V
    # 24.2 um at 75 V (FEA) <- 80 um·(75/170)·K_APA/(K_APA + K_flapper), K_flapper 0.58 N/um.
    assert x_free_full * 75.0 / v_full * p.coupling == pytest.approx(24.2 * UM, abs=0.05 * UM)
    k = design.k_flapper_from_point(thesis.FEA_FLAPPER_POINT_M, x_free_full,
                                    thesis.FEA_FLAPPER_POINT_V, v_full, thesis.K_APA_N_PER_M)
    assert k == pytest.approx(0.58e6, abs=0.005e6)
    # The same through the Plant: a hysteresis-free stack with the thesis's 80 um/170 V.
    lin = BoucWenParams(A=1e-9 * x_free_full / v_full, d=x_free_full / v_full)
    plant = Plant(replace(p, bouc_wen=lin, strain_gauge_noise_m=0.0, laser_noise_m=0.0))
    for _ in range(200):
        out = plant.step(thesis.FEA_FLAPPER_POINT_V, 1e-4)
    assert out.x_apa == pytest.approx(24.2 * UM, abs=0.05 * UM)
    # The thesis's formula has no lever; the nozzle point moves d_f/d_p = 0.8 of it.
    assert out.x_flapper == pytest.approx(0.8 * out.x_apa, rel=1e-12)


# --- Section 3.7: the 1645 Hz mode ----------------------------------------------------------

def test_assembly_mode_found_by_h1_of_a_broadband_drive():
    rate = 20e3
    # The linear mode on the thesis's model: the flapper's play would cut a small-signal
    # drive (section 9 of docs/model.md). The laser is read every step; noise stays on.
    p = thesis_model(PlantParams(laser_rate_hz=0.0))
    plant = Plant(p)
    bias = 30.0  # small drive around a bias: the Bouc-Wen loops are tiny, near-linear
    for _ in range(2000):
        plant.step(bias, 1 / rate)
    drive = bias + np.random.default_rng(1).standard_normal(int(2 * rate))
    v = np.empty(drive.size)
    x = np.empty(drive.size)
    x_true = np.empty(drive.size)
    for k, u in enumerate(drive):
        out = plant.step(float(u), 1 / rate)
        v[k], x[k], x_true[k] = out.v_piezo, out.laser, out.x_flapper
    # Stack voltage -> nozzle point: the amplifier's own 2.9 kHz roll-off is left out.
    f, h, coh = metrics.frequency_response(v, x, rate, nperseg=2048)
    band = (f > 500.0) & (f < 3000.0) & (coh > 0.9)
    assert band.sum() > 100

    def residual(q):
        gain, fn, zeta = q
        r = f[band] / fn
        model = gain / np.sqrt((1 - r * r) ** 2 + (2 * zeta * r) ** 2)
        return np.log(np.abs(h[band])) - np.log(model)

    gain, fn, zeta = least_squares(residual, [abs(h[1]), 1500.0, 0.2]).x
    # Section 3.7: 1645 Hz; Table 11: ζ = 0.172.
    assert fn == pytest.approx(thesis.ASSEMBLY_MODE_HZ, rel=0.015)
    assert zeta == pytest.approx(p.damping_ratio, rel=0.1)
    # The magnitude peak sits at fn·sqrt(1 − 2ζ²) = 1596 Hz, 3 % below the mode. The
    # peak of a ζ = 0.17 mode is broad: its bin is read on the noise-free position.
    f, h, coh = metrics.frequency_response(v, x_true, rate, nperseg=2048)
    f_peak, _ = metrics.resonance_hz(f, h, coherence=coh)
    assert f_peak == pytest.approx(1645.0 * math.sqrt(1 - 2 * 0.172 ** 2), rel=0.015)


# --- Section 4.3 / Fig. 59-60: open loop vs feedforward on the ramp ----------------------

@functools.lru_cache(maxsize=None)
def _ramp_runs():
    high_v = thesis.RAMP_HIGH_INPUT_V * thesis.AMP_GAIN  # 2.5 V × 20 = 50 V at the piezo
    p = PlantParams()
    # Two cycles: the first starts from rest and from h = 0; the second is the steady loop.
    ol = loop.simulate(signals.Ramp(high=high_v, low=0.0, leg_s=thesis.RAMP_LEG_S, cycles=2,
                                    unit='V'), RATE, 'open_loop', p)
    # The compensated run asks for the nominal linear image of the same ramp.
    g = p.stroke_gain * p.bouc_wen.d
    ff = loop.simulate(signals.Ramp(high=g * high_v, low=0.0, leg_s=thesis.RAMP_LEG_S,
                                    cycles=2, unit='m'), RATE, 'feedforward', p)
    period = 2 * thesis.RAMP_LEG_S
    return _laser_hysteresis(ol, period)[-1], _laser_hysteresis(ff, period)[-1]


@pytest.mark.slow
def test_fig60_on_the_assembly_with_the_bare_apa_compensator():
    """Fig. 60 on the default plant (issue 18) with the compensator's Table 12 set.

    The plant is the flapper-loaded assembly, the compensator the bare-APA fit, as in the
    thesis: open loop 13.48 %, compensated 4.81 % (binned reading) against the thesis's
    12.6 / 5.26 %. Issue 18's goal is within 1.5 points of each; before issue 18 the
    compensator inverted the plant's own set (0.088 %), so the compensated figure must
    also stay well above that.
    """
    ol, ff = _ramp_runs()
    assert abs(ol - thesis.FIG60_OPEN_LOOP_HYS_PERCENT) <= 1.5
    assert abs(ff - thesis.FIG60_COMPENSATED_HYS_PERCENT) <= 1.5
    # No inverse crime: the compensator leaves a loop of its own (measured 4.81 %).
    assert ff >= 2.0
    # It still helps: the thesis cut 12.6 % to 5.26 % (a factor 2.4); ours 2.8.
    assert ol / ff >= thesis.FIG60_OPEN_LOOP_HYS_PERCENT / thesis.FIG60_COMPENSATED_HYS_PERCENT


# --- Table 16: closed loop 0-15 um, 5 cycles ----------------------------------------------

# Section 4.3's PI, K_p 0.05 and K_i 250 read as amplifier-input volts x 20 (the campaign's
# `thesis` profile, scenario.THESIS_GAINS and docs/campaign.md).
THESIS_PI = PIGains(kp=1.0e6, ki=5.0e9)


@functools.lru_cache(maxsize=None)
def _table16_run(freq, mode, gains=None):
    ref = signals.Sine(amplitude=thesis.CLOSED_LOOP_STROKE_M / 2,
                       offset=thesis.CLOSED_LOOP_STROKE_M / 2, frequency_hz=freq,
                       cycles=thesis.CYCLES)
    rec = loop.simulate(ref, RATE, mode, gains=gains)
    cycles = metrics.analyze_cycles(rec.t[::GRID], rec.reference[::GRID], rec.laser[::GRID],
                                    ref.period)
    thesis_reading = metrics.inner_mean([c.hysteresis_thesis_percent for c in cycles])
    return (metrics.inner_mean(_laser_hysteresis(rec, ref.period)), float(np.max(rec.drive)),
            thesis_reading)


TABLE16_CASES = [pytest.param(f, mode, i, marks=[pytest.mark.slow] if f < 0.1 else [])
                 for f in sorted(thesis.TABLE16) for i, mode in enumerate(('pi',
                                                                           'pi_feedforward'))]


@pytest.mark.parametrize('freq, mode, column', TABLE16_CASES)
def test_table16_thesis_pi_on_the_assembly_is_within_x1p5_of_the_thesis(freq, mode, column):
    """The thesis's PI on the default plant (the assembly, issue 18), its reading.

    Table 16 / Fig. 63-65: PI 1.3/1.7/7 %, PI + compensator 1.0/1.5/2 %; issue 18's goal
    for the thesis profile is within a factor 1.5, read the thesis's way (mid-input gap,
    raw samples). At 10 kHz with seed 0: 10 Hz 8.13 / 2.93 %, 1 Hz 1.70 / 1.21 %
    (docs/campaign.md section 0 has every point).
    """
    _, _, hys = _table16_run(freq, mode, THESIS_PI)
    value = thesis.TABLE16[freq][column]
    assert value / 1.5 <= hys <= value * 1.5


@pytest.mark.parametrize('freq, mode', [(1.0, 'pi'), (1.0, 'pi_feedforward'),
                                        (10.0, 'pi_feedforward')])
def test_table16_default_gains_on_the_assembly(freq, mode):
    """The default gains (PIGains) on the default plant, the project's reading (binned).

    Below Table 5's 3 % at 1 Hz (1.8 / 1.3 %); at 10 Hz PI + compensator not (3.2 %, the
    thesis 2 %): the residual is the bare-APA compensator on the mounted stack (A x 1.6,
    B x 0.44), which no PI within Table 7's margins removes (docs/campaign.md section 0).
    """
    hys, _, _ = _table16_run(freq, mode)
    if freq < 10.0:
        assert hys < thesis.SPEC_HYSTERESIS_PERCENT
    else:
        assert thesis.TABLE16[freq][1] < hys < 1.5 * thesis.SPEC_HYSTERESIS_PERCENT


def test_compensator_helps_the_pi_most_at_10hz():
    # Table 16: the compensator cuts 7 -> 2 % at 10 Hz (x 3.5), 1.7 -> 1.5 % at 1 Hz; with
    # the thesis's PI on the assembly 8.1 -> 2.9 % (x 2.8) and 1.70 -> 1.21 % (x 1.4).
    def cut(freq):
        return (_table16_run(freq, 'pi', THESIS_PI)[2]
                / _table16_run(freq, 'pi_feedforward', THESIS_PI)[2])
    assert cut(10.0) >= 2.5
    assert cut(10.0) > cut(1.0) > 1.0


@functools.lru_cache(maxsize=None)
def _assembly_identified():
    """The tuned profile's compensator (issue 18): identify on the mounted assembly.

    As the campaign's identification_assembly_1hz run: the default plant open loop, the
    0-150 V 1 Hz triangle of Table 12's fit (Section 3.4.5), the laser at the nozzle
    point on its 1 kHz instants, fitted at the design stroke gain.
    """
    from piezo_flapper_ros.core import identification as ident
    ref = signals.Triangle(amplitude=75.0, offset=75.0, frequency_hz=1.0, cycles=3, unit='V')
    rec = loop.simulate(ref, thesis.LASER_RATE_HZ, 'open_loop')
    keep = ident.sensor_instants(rec.t, thesis.LASER_RATE_HZ)
    run = ident.Run(rec.t[keep], rec.v_piezo[keep], rec.laser[keep], label='id',
                    kind='triangle', frequency_hz=1.0)
    return ident.fit_bouc_wen([run], PlantParams().stroke_gain).params


def _tuned_10hz(mode, compensator):
    from piezo_flapper_ros.runner import scenario
    gains = PIGains(**scenario.TUNED_GAINS['assembly'][RATE])
    ref = signals.Sine(amplitude=thesis.CLOSED_LOOP_STROKE_M / 2,
                       offset=thesis.CLOSED_LOOP_STROKE_M / 2, frequency_hz=10.0,
                       cycles=thesis.CYCLES)
    rec = loop.simulate(ref, RATE, mode, gains=gains, compensator_params=compensator)
    gauge = metrics.hysteresis_per_cycle(rec.t[::GRID], rec.reference[::GRID],
                                         rec.strain_gauge[::GRID], ref.period)
    return (metrics.inner_mean(_laser_hysteresis(rec, ref.period)),
            metrics.inner_mean(gauge))


@pytest.mark.parametrize('mode, column', [('pi', 0), ('pi_feedforward', 1)])
def test_table16_10hz_tuned_profile_is_at_or_below_the_thesis(mode, column):
    """The tuned profile at 10 Hz on the default plant (binned reading, as the campaign).

    Table 16 test 5 / 6: 7 % PI, 2 % PI + compensator; issue 18's goal for the tuned
    profile is at or below it. Measured: 6.47 / 1.41 % (laser), 5.26 / 0.38 % (gauge).
    Both the compensator and the gains are fitted to the mounted assembly (`identify` on
    its open-loop triangle, `tune` on that model): with the bare-APA model they read
    8.10 / 3.16 %. The 10 Hz PI figure is set by the integral gain (the loop's lag and
    the stack loop it leaves), which the gain margin over the stack's slopes limits.
    """
    comp = _assembly_identified() if mode == 'pi_feedforward' else None
    laser, gauge = _tuned_10hz(mode, comp)
    assert laser <= thesis.TABLE16[10.0][column]
    if mode == 'pi_feedforward':
        assert laser < thesis.SPEC_HYSTERESIS_PERCENT            # Table 5: 3 %
        # What is left at the laser is the flapper's play after the gauge, 2 x 0.08 um of
        # 15 um = 1.07 % (docs/model.md section 9): the loop leaves under 0.5 % at the gauge.
        assert gauge < 0.5
        play = 2 * PlantParams().flapper_hysteresis_m / thesis.CLOSED_LOOP_STROKE_M * 100
        assert laser - gauge == pytest.approx(play, abs=0.15)
        # The bare-APA compensator with the same gains leaves the mounted stack's residual.
        assert _tuned_10hz(mode, BoucWenParams())[0] > thesis.TABLE16[10.0][column]


@pytest.mark.slow
def test_sensor_noise_in_the_loop_dithers_the_bouc_wen_state_away():
    # A known property of this model, not a thesis figure (docs/model.md, "Dither"): the
    # PI feeds strain-gauge noise into the drive, every tiny reversal pulls h toward 0
    # (by 2·B·|h|·δ per ±δ), and at 0.05 Hz the noise's voltage travel (~2000 V per cycle
    # against 125 V of signal) leaves the stack nearly linear. The 15 um peak drive then
    # falls to the linear image 15 um/(stroke_gain·d) = 45.4 V, close to Section 4.3's
    # 45 V by coincidence; without noise the loop needs the full hysteretic range. The
    # thesis's PI, whose 0.05 Hz run the Table 16 test above made (cached): 45.7 V, and
    # 53.7 V noise-free (53.9 V with the default gains).
    _, v_noisy, _ = _table16_run(0.05, 'pi', THESIS_PI)
    assert v_noisy == pytest.approx(V_15UM, abs=1.0)
    assert v_noisy == pytest.approx(thesis.V_REF_15UM_V, abs=1.5)
    ref = signals.Sine(amplitude=thesis.CLOSED_LOOP_STROKE_M / 2,
                       offset=thesis.CLOSED_LOOP_STROKE_M / 2, frequency_hz=0.05, cycles=2)
    # Without noise, on the thesis's model: the loop's full hysteretic range shows.
    rec = loop.simulate(ref, RATE, 'pi', thesis_model(PlantParams(strain_gauge_noise_m=0.0)),
                        THESIS_PI)
    steady = rec.t >= ref.period
    assert np.max(rec.drive[steady]) > V_15UM + 5.0
    assert np.min(rec.drive[steady]) < -3.0


# --- Table 7: step and bandwidth -----------------------------------------------------------

def _step(rate, gains=None, signal='x_flapper', model=False):
    p = PlantParams(strain_gauge_noise_m=0.0, laser_noise_m=0.0)
    p = thesis_model(p) if model else p
    ref = signals.Step(amplitude=10 * UM, offset=0.0, t_step=0.01, duration=0.05)
    rec = loop.simulate(ref, rate, 'pi', p, gains)
    return metrics.step_info(rec.t, getattr(rec, signal), t_step=0.01, y0=0.0, yf=10 * UM,
                             band=thesis.SPEC_SETTLING_BAND)


@pytest.mark.parametrize('signal', ['x_flapper', 'strain_gauge'])
@pytest.mark.parametrize('model', [False, True])
def test_step_meets_table7_with_default_gains_at_10khz(signal, model):
    # Default plant (the assembly) and the thesis's model: Table 7 on both.
    s = _step(RATE, signal=signal, model=model)
    assert s['rise_time_s'] < thesis.SPEC_RISE_TIME_S            # Table 7: < 2 ms
    assert s['settling_time_s'] < thesis.SPEC_SETTLING_TIME_S    # < 5 ms to 1 %
    assert s['overshoot_percent'] < thesis.SPEC_OVERSHOOT_PERCENT    # < 10 %
    assert s['undershoot_percent'] < thesis.SPEC_UNDERSHOOT_PERCENT  # < 1 %
    if model:
        # Section 4.4 measured a 1.15 ms rise on the prototype; the model gives 1.13 ms.
        assert s['rise_time_s'] == pytest.approx(thesis.STEP_RISE_TIME_S, abs=0.5e-3)
    else:
        # The assembly's wider loop (Bouc-Wen A x 1.6) leaves a smaller slope after the
        # reversal at the step, d - A: the same gains rise in 1.66 ms.
        assert s['rise_time_s'] > _step(RATE, signal=signal, model=True)['rise_time_s']


def test_same_gains_ring_at_2khz():
    # docs/model.md: why 10 kHz. At 2 kHz the 1645 Hz mode is above Nyquist and the loop
    # delay eats the phase margin: the same gains overshoot far past Table 7's 10 %.
    assert _step(2000.0)['overshoot_percent'] > 3 * thesis.SPEC_OVERSHOOT_PERCENT
    assert _step(5000.0, PIGains())['overshoot_percent'] < thesis.SPEC_OVERSHOOT_PERCENT


@pytest.mark.parametrize('model', [True, False])
def test_closed_loop_bandwidth_above_150hz(model):
    # PI alone, 0.5 um: on the thesis's model 227 Hz at -3 dB (Table 7: > 150 Hz). On the
    # assembly the small-signal slope is lower (A x 1.6): 119 Hz, still above the 100 Hz
    # at which Section 4.4 saw the magnitude above -3 dB; -90 deg at 216 Hz (Table 7's
    # other reading, > 150 Hz).
    ref = signals.Chirp(amplitude=0.5 * UM, offset=0.0, f0_hz=5.0, f1_hz=2000.0,
                        duration=4.0)
    rec = loop.simulate(ref, RATE, 'pi', thesis_model() if model else None)
    f, h, coh = metrics.frequency_response(rec.reference, rec.x_flapper, RATE, nperseg=4096)
    bw = metrics.bandwidth_3db_hz(f, h, ref_freq=20.0, coherence=coh)
    assert bw > (thesis.SPEC_BANDWIDTH_HZ if model else thesis.CHIRP_F1_HZ)
    assert metrics.phase_crossing_hz(f, h, -90.0, coherence=coh) > thesis.SPEC_BANDWIDTH_HZ


# --- Table 17: the charge amplifier, open loop --------------------------------------------

@functools.lru_cache(maxsize=None)
def _open_loop_15um(freq, amplifier_mode, factor=None):
    # The charge-drive terms were fitted to Table 17 on the thesis's model (docs/model.md
    # section 6); on the default plant, which adds the assembly terms (section 9), the
    # campaign's table17_* runs give the figures (docs/campaign.md).
    p = thesis_model(PlantParams(amplifier_mode=amplifier_mode))
    if factor is not None:
        p = replace(p, charge_hysteresis_factor=factor)
    # The nominal voltage for 0-15 um at the nozzle point: 15 um/(stroke_gain·d) = 45.4 V.
    ref = signals.Sine(amplitude=V_15UM / 2, offset=V_15UM / 2, frequency_hz=freq,
                       cycles=thesis.CYCLES, unit='V')
    rec = loop.simulate(ref, RATE, 'open_loop', p)
    return metrics.inner_mean(_laser_hysteresis(rec, ref.period))


@functools.lru_cache(maxsize=None)
def _table17_run(freq, amplifier_mode):
    # As the campaign's table17_* scenarios: the default plant (the assembly), the nominal
    # 0-45.4 V drive, the laser against the stack voltage the plant reports, the thesis's
    # reading; 1 kHz (the laser's rate) up to 10 Hz, every 10 kHz step at 100 Hz.
    rate = 10000.0 if freq > 10.0 else thesis.LASER_RATE_HZ
    p = PlantParams(amplifier_mode=amplifier_mode,
                    laser_rate_hz=0.0 if freq > 10.0 else thesis.LASER_RATE_HZ)
    ref = signals.Sine(amplitude=V_15UM / 2, offset=V_15UM / 2, frequency_hz=freq,
                       cycles=thesis.CYCLES, unit='V')
    rec = loop.simulate(ref, rate, 'open_loop', p)
    cycles = metrics.analyze_cycles(rec.t, rec.v_piezo, rec.laser, ref.period)
    return metrics.inner_mean([c.hysteresis_thesis_percent for c in cycles])


@pytest.mark.parametrize('freq', [1.0, 10.0, 100.0])
def test_charge_drive_on_the_assembly_is_within_x1p5_of_table17(freq):
    """Table 17 (3 / 0.8 / 1.8 %), the charge-drive terms fitted on the assembly.

    kappa 0.065 and f_c 0.09 Hz (docs/model.md section 6) give 2.18 / 0.58 / 2.68 %, the
    thesis's reading (seed 0), each within issue 18's x1.5 band: the band is all the fit
    reaches (the 100 Hz row sits near its top, the mode's lag).
    """
    charge = _table17_run(freq, 'charge')
    assert thesis.TABLE17[freq] / 1.5 <= charge <= thesis.TABLE17[freq] * 1.5
    # Literature: charge drive removes 80-90 % of the hysteresis.
    assert charge <= 0.2 * _table17_run(freq, 'voltage')


def test_charge_drive_at_100hz_is_limited_by_the_dynamics_not_the_hysteresis():
    # Table 17 gives 1.8 % at 100 Hz; our model gives ~9 %. The loop is then the phase lag
    # of amplifier, 1645 Hz mode and one control step against the drive (docs/model.md):
    # a charge drive without any hysteresis above its corner gives nearly the same.
    voltage = _open_loop_15um(100.0, 'voltage')
    charge = _open_loop_15um(100.0, 'charge')
    lag_only = _open_loop_15um(100.0, 'charge', factor=0.0)
    assert charge <= 0.5 * voltage
    assert abs(charge - lag_only) <= 1.0
    assert lag_only > thesis.TABLE17[100.0]

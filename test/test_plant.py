"""The simulated actuator (core/plant.py): each block against its equation and default.

Amplifier (clamp, first-order bandwidth, slew), Bouc-Wen in the voltage, stiffness
coupling and lever, sensors (sample-and-hold, seeded noise, quantisation), parameter
checks and live changes. Thesis-level figures (1645 Hz, Table 15/17) are in
test_thesis_core.py.
"""

from dataclasses import replace
import math

import numpy as np
import pytest

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.bouc_wen import BoucWen
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model, with_bouc_wen

DT = 1e-4  # 10 kHz control step
# The blocks' own equations: the assembly terms (issue 18) neutral, tested on their own below.
CLEAN = thesis_model(PlantParams(strain_gauge_noise_m=0.0, laser_noise_m=0.0,
                                 strain_gauge_quantum_m=0.0, laser_quantum_m=0.0))


def _hold(plant, v, seconds, dt=DT):
    out = plant.output
    for _ in range(int(round(seconds / dt))):
        out = plant.step(v, dt)
    return out


# --- defaults and their sources -----------------------------------------------------------

def test_default_coupling_lever_damping_and_amplifier_figures():
    p = PlantParams()
    # Section 3.5.2: K_APA/(K_APA + K_flapper) = 1.264/(1.264 + 0.58).
    assert p.coupling == pytest.approx(1.264 / 1.844, rel=1e-12)
    # Table 13: d_f/d_p = 3.6/4.5 mm.
    assert p.lever == pytest.approx(0.8, rel=1e-12)
    assert p.stroke_gain == pytest.approx(0.8 * 1.264 / 1.844, rel=1e-12)
    # Table 11: 150/(2·sqrt(50e6·0.0038)) = 0.172.
    assert p.damping_ratio == pytest.approx(0.172, abs=0.0005)
    # Section 3.6 / Table 6: slew 2.4 A/1.55 uF; full-power bandwidth slew/(π·170 V).
    assert p.slew_v_per_s == pytest.approx(1.548e6, rel=1e-3)
    assert p.amp_bandwidth_hz == pytest.approx(2899.0, abs=1.0)
    assert (p.v_min, p.v_max) == (-20.0, 150.0)
    # Section 3.7: 0.1 um noise read as 3 sigma; Section 1.4: laser at 1 kHz.
    assert p.laser_noise_m == pytest.approx(0.1e-6 / 3.0)
    assert p.laser_rate_hz == 1000.0


# --- static chain ------------------------------------------------------------------------

def test_static_chain_is_lever_times_coupling_times_free_stroke():
    plant = Plant(CLEAN)
    for v in (40.0, 120.0, 10.0, 75.0):
        out = _hold(plant, v, 0.02)  # 20 ms: the 1645 Hz mode (ζ = 0.17) has settled
        x_free = plant.params.bouc_wen.d * plant.v - plant.h
        assert plant.v == pytest.approx(v, abs=1e-9)
        assert out.x_apa == pytest.approx(CLEAN.coupling * x_free, rel=1e-9)
        assert out.x_flapper == pytest.approx(CLEAN.lever * out.x_apa, rel=1e-15)
        # The strain gauge is calibrated to flapper-point metres (Section 3.7 loop).
        assert out.strain_gauge == out.x_flapper


def test_bouc_wen_inside_the_plant_is_integrated_in_the_voltage():
    # The plant's sub-steps split each control step's voltage change; by split invariance
    # an element fed only the end-of-step voltages must hold the same h.
    plant = Plant(CLEAN)
    el = BoucWen(CLEAN.bouc_wen)
    t = np.arange(0.0, 0.2, DT)
    drive = 75.0 - 75.0 * np.cos(2 * math.pi * 10.0 * t) + 5.0 * np.sin(2 * math.pi * 97 * t)
    for u in drive:
        out = plant.step(float(u), DT)
        el.step(out.v_piezo)
        assert abs(plant.h - el.h) <= 1e-11 * CLEAN.bouc_wen.h_bound


# --- the assembly against the bare-APA model (issue 18, docs/model.md section 9) ----------

def test_assembly_terms_defaults_and_the_bare_apa():
    p = PlantParams()
    bw = p.bouc_wen
    # bouc_wen_* is the bare APA, Table 12 (Section 3.4.5 fitted it there).
    assert (bw.A, bw.B, bw.C, bw.d) == pytest.approx((0.202306275e-6, 0.024332686,
                                                      0.002060996, 0.602451096e-6))
    # Fitted to Fig. 60 (12.6 % open loop, 5.26 % with the bare-APA compensator) and
    # Table 16 at 10 Hz (7 % PI, 2 % PI + compensator): docs/model.md section 9.
    m = p.mounted_bouc_wen
    assert m.A == pytest.approx(1.6 * bw.A, rel=1e-12)
    assert m.B == pytest.approx(0.44 * bw.B, rel=1e-12)
    assert (m.C, m.d, m.n) == (bw.C, bw.d, bw.n)
    assert p.mount(bw) == m
    # 2 x 0.08 um over the 15 um stroke = 1.07 %: Table 16's 0.05 Hz floor (1.0-1.3 %).
    assert 2 * p.flapper_hysteresis_m / thesis.CLOSED_LOOP_STROKE_M == pytest.approx(
        0.0107, abs=1e-4)
    bare = replace(p, flapper_mounted=False)
    assert bare.mounted_bouc_wen == bw
    assert (bare.load_coupling, bare.load_lever) == (1.0, 1.0)
    # The thesis's model: every assembly term neutral.
    assert thesis_model().mounted_bouc_wen == bw and thesis_model().flapper_hysteresis_m == 0
    assert 'assembly_shape_factor must be a positive finite number' in replace(
        p, assembly_shape_factor=0.0).problems()


def test_flapper_lost_motion_is_a_loop_between_gauge_and_laser():
    clean = replace(PlantParams(), strain_gauge_noise_m=0.0, laser_noise_m=0.0,
                    strain_gauge_quantum_m=0.0, laser_quantum_m=0.0)
    plant = Plant(clean)
    w = clean.flapper_hysteresis_m
    # A slow ramp (40 V in 0.2 s, the 1645 Hz mode follows without ringing): past the
    # first w of travel the laser trails the gauge by the play's half-width w.
    for v in np.linspace(0.0, 40.0, 2000):
        out = plant.step(float(v), DT)
    assert out.strain_gauge - out.laser == pytest.approx(w, rel=1e-6)
    assert out.laser == out.x_flapper
    # Falling: the gap turns to -w, a loop 2w wide the gauge cannot see.
    for v in np.linspace(40.0, 0.0, 2000):
        out = plant.step(float(v), DT)
    assert out.strain_gauge - out.laser == pytest.approx(-w, rel=1e-6)
    # Motion inside the gap does not pass: up to 0.2 V back up (66 nm of the 200 nm gap)
    # leaves the laser still; sensor noise fed back by a PI does not dither it away.
    x = _hold(plant, 0.0, 0.01).laser     # settled on the descending edge
    for v in (0.1, 0.2):
        out = _hold(plant, v, 0.01)
        assert out.laser == pytest.approx(x, abs=1e-15)


def test_bare_apa_laser_reads_the_free_stroke():
    bare = replace(CLEAN, flapper_mounted=False)
    plant = Plant(bare)
    out = _hold(plant, 75.0, 0.02)
    x_free = bare.bouc_wen.d * plant.v - plant.h
    # No flapper load (coupling 1), the laser on the APA tip (lever 1).
    assert out.x_apa == pytest.approx(x_free, rel=1e-9)
    assert out.laser == pytest.approx(x_free, abs=1e-15)


# --- amplifier --------------------------------------------------------------------------

def test_amplifier_clamps_to_its_output_range():
    plant = Plant(CLEAN)
    v = [plant.step(1000.0, DT).v_piezo for _ in range(100)]
    assert max(v) <= 150.0
    assert v[-1] == pytest.approx(150.0, abs=1e-9)
    v = [plant.step(-1000.0, DT).v_piezo for _ in range(100)]
    assert min(v) >= -20.0
    assert v[-1] == pytest.approx(-20.0, abs=1e-9)


def test_amplifier_small_step_is_first_order_at_the_bandwidth():
    plant = Plant(CLEAN)
    out = plant.step(1.0, DT)  # 1 V: far below the slew limit
    w = 2 * math.pi * CLEAN.amp_bandwidth_hz
    assert out.v_piezo == pytest.approx(-math.expm1(-w * DT), rel=1e-12)


def test_amplifier_large_step_is_slew_limited():
    plant = Plant(CLEAN)
    ds = 1.0 / CLEAN.internal_rate_hz  # one internal sub-step per call
    v = [0.0]
    for _ in range(40):
        v.append(plant.step(150.0, ds).v_piezo)
    rates = np.diff(v) / ds
    slew = CLEAN.slew_v_per_s  # 2.4 A / 1.55 uF = 1.548 V/us (Table 6, Section 3.6)
    assert np.max(rates) <= slew * (1 + 1e-12)
    # The 2.9 kHz first order alone would start at 2π·2899·150 = 2.7 V/us: the slew rules.
    assert rates[0] == pytest.approx(slew, rel=1e-12)


# --- sensors -------------------------------------------------------------------------------

def test_laser_is_sampled_and_held_at_1khz():
    plant = Plant(CLEAN)
    laser, true = [], []
    for k in range(200):  # a ramp, 20 ms
        out = plant.step(30.0 * k / 200.0, DT)
        laser.append(out.laser)
        true.append(out.x_flapper)
    laser = np.array(laser)
    # Output k is at t = (k + 1)·DT: fresh samples at 1 ms, 2 ms, ..., held in between;
    # until 1 ms the t = 0 sample (0 m) is held.
    assert np.all(laser[:9] == 0.0)
    for k in range(9, 200):
        t_ms = round((k + 1) * DT * 1e3, 9)
        if t_ms == int(t_ms):
            assert laser[k] == true[k]
        else:
            assert laser[k] == laser[k - 1]


def test_sensor_noise_is_seeded_gaussian_at_a_third_of_0_1_um():
    p = replace(PlantParams(), laser_rate_hz=0.0, laser_quantum_m=0.0,
                strain_gauge_quantum_m=0.0)
    plant = Plant(p)
    _hold(plant, 30.0, 0.02)
    err_l, err_s = [], []
    for _ in range(20000):
        out = plant.step(30.0, DT)
        err_l.append(out.laser - out.x_flapper)
        err_s.append(out.strain_gauge - out.x_flapper)
    sigma = thesis.SENSOR_NOISE_M / 3.0  # Section 3.7: "in a range of 0.1 microns" = 3σ
    # 2e4 samples: the sample std is within 1 % of σ with ~0.99 probability (2.6/sqrt(2n)).
    assert np.std(err_l) == pytest.approx(sigma, rel=0.02)
    assert np.std(err_s) == pytest.approx(sigma, rel=0.02)
    assert abs(np.mean(err_l)) < 4 * sigma / math.sqrt(len(err_l))
    # The two sensors draw from independent streams.
    assert abs(np.corrcoef(err_l, err_s)[0, 1]) < 0.05


def test_same_seed_same_record_and_streams_are_independent():
    def record(params):
        plant = Plant(params)
        return np.array([(o.strain_gauge, o.laser) for o in
                         (plant.step(20.0 + 5.0 * math.sin(k / 50.0), DT) for k in range(3000))])
    a = record(PlantParams(seed=7))
    assert np.array_equal(a, record(PlantParams(seed=7)))
    assert not np.array_equal(a[:, 0], record(PlantParams(seed=8))[:, 0])
    # Changing the laser's rate does not change the strain gauge's noise.
    b = record(PlantParams(seed=7, laser_rate_hz=2000.0))
    assert np.array_equal(a[:, 0], b[:, 0])


def test_quantisation_to_1_nm():
    plant = Plant(replace(CLEAN, laser_quantum_m=1e-9, strain_gauge_quantum_m=1e-9))
    out = _hold(plant, 33.3, 0.005)
    for value in (out.laser, out.strain_gauge):
        assert value / 1e-9 == pytest.approx(round(value / 1e-9), abs=1e-6)
    assert abs(out.strain_gauge - out.x_flapper) <= 0.5e-9 + 1e-15


# --- parameters and live changes ------------------------------------------------------------

@pytest.mark.parametrize('changes, reason', [
    ({'mode_hz': 0.0}, 'mode_hz must be a positive finite number'),
    ({'coupling': math.nan}, 'coupling must be a positive finite number'),
    ({'internal_rate_hz': -1.0}, 'internal_rate_hz must be a positive'),
    ({'damping_ratio': -0.1}, 'damping_ratio must be a finite number >= 0'),
    ({'laser_noise_m': math.inf}, 'laser_noise_m must be a finite number >= 0'),
    ({'v_min': 150.0}, 'voltage limits must be ordered'),
    ({'amplifier_mode': 'current'}, 'amplifier_mode must be one of'),
    ({'charge_hysteresis_factor': 1.5}, 'charge_hysteresis_factor must be <= 1'),
])
def test_bad_parameters_are_refused_with_a_reason(changes, reason):
    p = replace(PlantParams(), **changes)
    with pytest.raises(ValueError, match=reason):
        Plant(p)
    plant = Plant()
    with pytest.raises(ValueError, match=reason):
        plant.set_params(p)
    assert plant.params == PlantParams()


def test_bad_bouc_wen_parameters_reach_the_plant_check():
    with pytest.raises(ValueError, match=r'B must exceed \|C\|'):
        Plant(with_bouc_wen(PlantParams(), C=-1.0))


@pytest.mark.parametrize('bad', [math.nan, math.inf])
def test_non_finite_command_is_refused(bad):
    plant = Plant()
    with pytest.raises(ValueError, match='non-finite'):
        plant.step(bad, DT)


def test_live_parameter_change_keeps_the_physical_state():
    plant = Plant(CLEAN)
    _hold(plant, 60.0, 0.02)
    before = (plant.v, plant.h, plant.output.x_flapper)
    new = replace(with_bouc_wen(CLEAN, A=0.25e-6), mode_hz=2000.0, damping_ratio=0.3)
    plant.set_params(new)
    assert (plant.v, plant.h) == before[:2]
    out = plant.step(60.0, DT)
    # Nothing moves the drive, so one step changes the position by far less than 1 nm.
    assert abs(out.x_flapper - before[2]) < 1e-9


def test_switch_to_charge_drive_does_not_jump():
    plant = Plant(CLEAN)
    _hold(plant, 80.0, 0.02)
    x0 = plant.output.x_flapper
    plant.set_params(replace(CLEAN, amplifier_mode='charge'))
    out = plant.step(80.0, DT)
    assert abs(out.x_flapper - x0) < 1e-9


def test_charge_drive_keeps_full_hysteresis_below_its_corner():
    # Far below charge_corner_hz (0.1 Hz) the slow path sees all of h: a quasi-static
    # loop must look like voltage drive. One 0-60-0 V excursion over 400 s, 1 kHz steps.
    # 100 Hz internal rate: the mode and the amplifier are integrated exactly per sub-step.
    p = replace(CLEAN, laser_rate_hz=0.0, internal_rate_hz=100.0)
    outs = {}
    for mode in ('voltage', 'charge'):
        plant = Plant(replace(p, amplifier_mode=mode))
        xs = []
        for k in range(4001):
            v = 60.0 * math.sin(math.pi * k / 4000.0)
            xs.append(plant.step(v, 0.1).x_flapper)
        outs[mode] = np.array(xs)
    # Corner at 0.1 Hz vs a 1/800 Hz excursion: the slow path lags by ~1/64 of it.
    assert np.max(np.abs(outs['charge'] - outs['voltage'])) < 0.03 * np.ptp(outs['voltage'])

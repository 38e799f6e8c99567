"""Automatic voltage/charge drive (core/drive_select.py) and the plant's bumpless hand-over."""

import copy
from dataclasses import replace
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.core import drive_select as ds, thesis
from piezo_flapper_ros.core.plant import Plant, PlantParams, thesis_model

DT = 1e-4                        # 10 kHz control rate (docs/model.md)
SEL = ds.DriveSelectParams()
# Table 16/17's 0-15 um at the nozzle needs about 45 V (Section 4.3).
V_PP = thesis.V_REF_15UM_V


def _sine(freq, seconds, dt=DT, phase=0.0):
    t = np.arange(int(round(seconds / dt))) * dt
    return 0.5 * V_PP - 0.5 * V_PP * np.cos(2.0 * math.pi * freq * t + phase)


def _triangle(freq, seconds, dt=DT):
    ph = (np.arange(int(round(seconds / dt))) * dt * freq) % 1.0
    return V_PP * np.where(ph < 0.5, 2.0 * ph, 2.0 - 2.0 * ph)


def _switch_times(modes, dt):
    return [k * dt for k in range(1, len(modes)) if modes[k] != modes[k - 1]]


def test_defaults_follow_the_thesis():
    assert SEL.crossover_hz == 10.0        # Section 5.3: charge above 10 Hz, voltage below
    assert SEL.boundary == 'voltage'       # Table 16 tests 5-6: 10 Hz on the voltage amplifier
    assert SEL.to_charge_hz == pytest.approx(12.0)
    assert SEL.min_dwell_s == pytest.approx(thesis.CYCLES / SEL.crossover_hz)


@pytest.mark.parametrize('wave', [_sine, _triangle])
@pytest.mark.parametrize('freq', sorted(thesis.TABLE16))
def test_table16_frequencies_are_voltage_drive(wave, freq):
    # 5 cycles as in Table 16, and at least 2 s so the estimate has settled.
    modes, f, sel = ds.classify(wave(freq, max(thesis.CYCLES / freq, 2.0)), DT)
    assert sel.switches == 0 and modes[-1] == 'voltage'
    if freq >= 1.0:
        # Once settled the estimate is the tone's frequency to 0.1 % (the tolerance is 2 %).
        assert f[-1] == pytest.approx(freq, rel=1e-3)


@pytest.mark.parametrize('wave', [_sine, _triangle])
def test_table17_100hz_is_charge_drive(wave):
    modes, f, sel = ds.classify(wave(100.0, 1.0), DT)
    assert sel.switches == 1 and modes[-1] == 'charge'
    # Four half periods after the first event (2.5 cycles), plus the high-pass start-up
    # from rest (time constant 53 ms): within 7 cycles.
    assert _switch_times(modes, DT)[0] < 0.07


@pytest.mark.parametrize('boundary,expected', [('voltage', 'voltage'), ('charge', 'charge')])
@pytest.mark.parametrize('start', ds.DRIVE_MODES)
def test_the_10hz_boundary_goes_to_its_owner_from_either_side(boundary, expected, start):
    # 'voltage': Table 16's 10 Hz; 'charge': Table 17's 10 Hz (test 2).
    p = replace(SEL, boundary=boundary, initial_mode=start)
    modes, _, sel = ds.classify(_sine(10.0, 3.0), DT, p)
    assert modes[-1] == expected
    assert sel.switches == (0 if start == expected else 1)


def test_ramp_and_step_stay_on_voltage_drive():
    t = np.arange(int(40.0 / DT)) * DT
    # Fig. 59: amplifier input 2.5 V -> 0 -> 2.5 V, 10 s each way (x 20 at the stack).
    hi = thesis.RAMP_HIGH_INPUT_V * thesis.AMP_GAIN
    leg = thesis.RAMP_LEG_S
    ramp = np.where(t % (2 * leg) < leg, hi - hi * (t % leg) / leg, hi * (t % leg) / leg)
    modes, f, sel = ds.classify(ramp, DT)
    assert sel.switches == 0
    # 5 V/s through the 3 Hz high-pass is 0.27 V, under the 0.5 V floor: never a tone.
    assert np.all(np.isnan(f))
    # Started in charge drive, the upper bound sends it to voltage drive within 0.3 s.
    modes, _, sel = ds.classify(ramp, DT, replace(SEL, initial_mode='charge'))
    assert sel.switches == 1 and modes[int(0.3 / DT)] == 'voltage'
    # A step with the 1645 Hz mode's ringing (zeta 0.172) and drive noise on it.
    t = np.arange(int(3.0 / DT)) * DT
    after = np.clip(t - 0.5, 0.0, None)
    wn = 2 * math.pi * thesis.ASSEMBLY_MODE_HZ
    ring = 5.0 * np.exp(-0.172 * wn * after) * np.sin(wn * after)
    step = np.where(t >= 0.5, V_PP + ring, 0.0)
    step += 0.05 * np.random.default_rng(1).standard_normal(t.size)
    modes, f, sel = ds.classify(step, DT)
    assert sel.switches == 0 and modes[-1] == 'voltage'


def _chirp(f0, f1, seconds, dt, noise=0.0):
    t = np.arange(int(round(seconds / dt))) * dt
    phase = 2.0 * math.pi * (f0 * t + 0.5 * (f1 - f0) / seconds * t * t)
    x = 0.5 * V_PP - 0.5 * V_PP * np.cos(phase)
    if noise:
        x += noise * np.random.default_rng(2).standard_normal(t.size)
    return x, f0 + (f1 - f0) * t / seconds


def test_thesis_chirp_switches_once_just_past_the_band():
    # Section 4.4: 0.1 -> 100 Hz in 100 s; 2 kHz samples keep 20 a cycle at 100 Hz.
    dt = 5e-4
    x, inst = _chirp(thesis.CHIRP_F0_HZ, thesis.CHIRP_F1_HZ, thesis.CHIRP_DURATION_S, dt)
    modes, _, sel = ds.classify(x, dt)
    assert sel.switches == 1 and modes[-1] == 'charge'
    k = int(round(_switch_times(modes, dt)[0] / dt))
    # The estimate spans two cycles, so it lags the sweep by about one cycle (~0.1 Hz).
    assert SEL.to_charge_hz <= inst[k] <= SEL.to_charge_hz + 0.5


# 0.1 V: the thesis's 0.1 um sensor noise (Section 3.7, a 3-sigma peak) as if it reached
# the drive one to one, 0.1 um / (0.548 × 0.602 um/V) / 3; the 0.5 V trigger floor is above
# its peaks.
@pytest.mark.parametrize('noise', [0.0, 0.1])
def test_no_chatter_on_fast_chirps_either_way(noise):
    up, inst = _chirp(1.0, 100.0, 10.0, DT, noise)
    modes, _, sel = ds.classify(up, DT)
    assert sel.switches == 1
    k = int(round(_switch_times(modes, DT)[0] / DT))
    assert SEL.to_charge_hz <= inst[k] <= 14.0
    down, inst = _chirp(100.0, 1.0, 10.0, DT, noise)
    modes, _, sel = ds.classify(down, DT, replace(SEL, initial_mode='charge'))
    assert sel.switches == 1 and modes[-1] == 'voltage'
    k = int(round(_switch_times(modes, DT)[0] / DT))
    assert 8.0 <= inst[k] <= SEL.to_voltage_hz


def test_a_tone_wandering_across_the_band_is_held_by_the_dwell_time():
    # 12 +- 4 Hz, swept at 3 Hz: the estimate crosses both thresholds again and again.
    t = np.arange(int(10.0 / DT)) * DT
    f_inst = 12.0 + 4.0 * np.sin(2 * math.pi * 3.0 * t)
    x = 0.5 * V_PP - 0.5 * V_PP * np.cos(2 * math.pi * np.cumsum(f_inst) * DT)
    modes, _, sel = ds.classify(x, DT)
    times = _switch_times(modes, DT)
    assert sel.switches == len(times) >= 1
    assert all(b - a >= SEL.min_dwell_s - DT for a, b in zip(times, times[1:]))


def test_settings_that_would_chatter_are_refused():
    with pytest.raises(ValueError, match='band must exceed tolerance'):
        ds.DriveSelector(replace(SEL, band=0.01))
    bad = PlantParams(amplifier_mode='auto', drive_select=replace(SEL, boundary='both'))
    assert any('boundary' in m for m in bad.problems())


# --- the plant: 'auto' and set_amplifier -----------------------------------------------

def test_auto_below_the_crossover_is_exactly_the_voltage_plant():
    a, b = Plant(PlantParams()), Plant(PlantParams(amplifier_mode='auto'))
    for cmd in _sine(1.0, 4.0):
        assert a.step(float(cmd), DT) == b.step(float(cmd), DT)
    assert b.drive_mode == 'voltage' and b.handover_count == 0
    assert b.drive_f_hz == pytest.approx(1.0, rel=1e-3)


def test_auto_plant_hands_over_once_on_a_chirp_within_the_bound():
    plant = Plant(PlantParams(amplifier_mode='auto'))
    x, _ = _chirp(1.0, 100.0, 4.0, DT)
    for cmd in x:
        plant.step(float(cmd), DT)
    assert plant.handover_count == 1 and plant.drive_mode == 'charge'
    assert 0.0 < plant.handover_max_step_v <= plant.params.max_handover_step_v
    # Default bound: the 0.1 um sensor noise (Section 3.7) at the nozzle, 0.30 V.
    p = PlantParams()
    assert p.max_handover_step_v * p.bouc_wen.d * p.stroke_gain == pytest.approx(
        thesis.SENSOR_NOISE_M)


def _offset(plant):
    return plant.v_stack - plant.output.v_piezo


# On the thesis's model (the assembly terms neutral) and up to 50 Hz: the hand-over ends
# only once the stack-voltage offset catches its target, which a target moving faster than
# the bound per step never lets it do (thesis model: 100 Hz at 0.125-0.3 V; the refitted
# assembly's wider loop, issue 18: already 50 Hz at 0.125 V). A limit of the hand-over,
# not of this property; the selector hands over near its 10 Hz crossover.
@settings(max_examples=25, deadline=None)
@given(freq=st.floats(1.0, 50.0), k_switch=st.integers(50, 2000),
       to=st.sampled_from(ds.DRIVE_MODES), bound=st.floats(0.05, 2.0))
def test_handover_moves_the_stack_voltage_by_at_most_the_bound_per_step(freq, k_switch, to,
                                                                        bound):
    start = 'voltage' if to == 'charge' else 'charge'
    plant = Plant(thesis_model(PlantParams(amplifier_mode=start, max_handover_step_v=bound)))
    cmd = 0.5 * 150.0 - 0.5 * 150.0 * np.cos(2 * math.pi * freq * np.arange(6000) * DT)
    for c in cmd[:k_switch]:
        plant.step(float(c), DT)
    twin = copy.deepcopy(plant)
    twin.set_params(replace(twin.params, amplifier_mode=to))   # the old, abrupt switch
    plant.set_amplifier(to)
    assert plant.handover_count == 1
    at_switch = _offset(plant)
    prev, worst, jump = at_switch, 0.0, 0.0
    for k, c in enumerate(cmd[k_switch:]):
        active = plant.handover_active
        plant.step(float(c), DT)
        if k == 0:
            twin.step(float(c), DT)
            jump = abs(_offset(twin) - prev)
        if active:
            worst = max(worst, abs(_offset(plant) - prev))
        prev = _offset(plant)
    # Measured from the outputs, not the plant's own counter.
    assert worst <= bound * (1.0 + 1e-9)
    assert plant.handover_max_step_v == pytest.approx(worst, rel=1e-9, abs=1e-12)
    assert not plant.handover_active          # it ended within the 0.4-0.6 s left
    if to == 'voltage':
        # The abrupt switch drops the whole charge-drive offset at once (the reason for
        # the slew), so the same measure flags it whenever that offset exceeds the bound.
        assert jump == pytest.approx(abs(at_switch), abs=1e-12)


def test_set_amplifier_is_refused_in_auto_and_for_unknown_modes():
    with pytest.raises(ValueError, match='auto'):
        Plant(PlantParams(amplifier_mode='auto')).set_amplifier('charge')
    with pytest.raises(ValueError, match='mode must be one of'):
        Plant().set_amplifier('current')

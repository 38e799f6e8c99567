"""Reference generators: shapes, phase conventions, hold, chirp frequency, factory errors."""

import dataclasses
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from scipy import signal

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.signals import (
    Chirp, make_reference, Ramp, Sine, Step, Triangle)


# ------------------------------------------------------------------------------ sine

def test_sine_0_15um_starts_at_zero_and_peaks_at_15um():
    # Section 4.3 / Table 16: closed loop 0-15 um, 5 cycles.
    stroke = thesis.CLOSED_LOOP_STROKE_M
    s = Sine(amplitude=stroke / 2, offset=stroke / 2, frequency_hz=1.0, cycles=thesis.CYCLES)
    assert s.period == 1.0                         # 1 / 1 Hz
    assert s.duration == 5.0                       # 5 cycles of 1 s
    assert s.value(0.0) == pytest.approx(0.0, abs=1e-18)       # starts at the minimum
    assert s.value(0.5) == pytest.approx(stroke, rel=1e-12)    # maximum at half a period
    assert s.value(0.25) == pytest.approx(stroke / 2, rel=1e-12)
    t, v = s.sample(10000.0)
    assert v.min() == pytest.approx(0.0, abs=1e-15)
    assert v.max() == pytest.approx(stroke, rel=1e-9)
    assert s.unit == 'm'


def test_sine_0_150V_drive():
    # Section 4.3: the open-loop runs drive the APA 0-150 V (thesis.AMP_OUTPUT_MAX_V).
    s = Sine(amplitude=75.0, offset=75.0, frequency_hz=0.1, cycles=5, unit='V')
    t, v = s.sample(100.0)
    assert v.max() == pytest.approx(thesis.AMP_OUTPUT_MAX_V, rel=1e-9)
    assert v.min() == pytest.approx(0.0, abs=1e-9)
    assert s.period == pytest.approx(10.0)         # 1 / 0.1 Hz


def test_sine_is_periodic_and_holds_outside_the_run():
    s = Sine(amplitude=2.0, offset=1.0, frequency_hz=3.0, cycles=4)
    t = np.linspace(0.0, s.duration - s.period, 101)
    np.testing.assert_allclose(s.value(t + s.period), s.value(t), atol=1e-12)
    end = s.value(s.duration)
    assert end == pytest.approx(-1.0)              # offset - amplitude: whole cycles end low
    assert s.value(s.duration + 10.0) == end       # hold after the run
    assert s.value(-1.0) == s.value(0.0)           # hold before it


def test_scalar_in_scalar_out_array_in_array_out():
    s = Sine(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=1)
    assert isinstance(s.value(0.1), float)
    assert s.value(np.zeros((2, 3))).shape == (2, 3)


# -------------------------------------------------------------------------- triangle

def test_triangle_extremes_period_and_linearity():
    tr = Triangle(amplitude=7.5e-6, offset=7.5e-6, frequency_hz=2.0, cycles=3)
    assert tr.period == 0.5
    assert tr.duration == 1.5
    assert tr.value(0.0) == pytest.approx(0.0, abs=1e-18)        # min at t = 0
    assert tr.value(0.25) == pytest.approx(15e-6, rel=1e-12)     # max at half period
    assert tr.value(0.125) == pytest.approx(7.5e-6, rel=1e-12)   # offset at a quarter
    # Straight legs: second differences vanish inside each leg; slope = 2*pp / period.
    t = np.linspace(0.01, 0.24, 50)
    v = tr.value(t)
    np.testing.assert_allclose(np.diff(v, 2), 0.0, atol=1e-18)
    assert np.diff(v)[0] / np.diff(t)[0] == pytest.approx(2 * 15e-6 / 0.5, rel=1e-9)


# ------------------------------------------------------------------------------- ramp

def test_ramp_fig59_values():
    # Fig. 59 / Section 4.3: 2.5 V -> 0 V in 10 s -> 2.5 V in 10 s, at the amplifier input.
    r = make_reference('ramp', high=thesis.RAMP_HIGH_INPUT_V, low=0.0,
                       leg_s=thesis.RAMP_LEG_S, unit='V')
    assert isinstance(r, Ramp)
    assert r.value(0.0) == pytest.approx(2.5)
    assert r.value(10.0) == pytest.approx(0.0, abs=1e-12)
    assert r.value(20.0) == pytest.approx(2.5)
    assert r.value(5.0) == pytest.approx(1.25)     # halfway down the first leg
    assert r.value(15.0) == pytest.approx(1.25)    # halfway back up
    assert r.period == 20.0 and r.duration == 20.0
    assert r.value(30.0) == pytest.approx(2.5)     # hold after the run
    # Times the amplifier gain of 20 (Section 4.2) this is 50 V at the APA.
    assert r.value(0.0) * thesis.AMP_GAIN == pytest.approx(50.0)


def test_ramp_cycles_and_cycle_index():
    r = Ramp(high=1.0, low=-1.0, leg_s=0.5, cycles=3)
    assert r.duration == 3.0
    np.testing.assert_array_equal(r.cycle_index([-1.0, 0.0, 0.99, 1.0, 2.5, 3.0, 9.0]),
                                  [0, 0, 0, 1, 2, 2, 2])
    assert isinstance(r.cycle_index(1.2), int)


def test_cycle_index_sine():
    s = Sine(amplitude=1.0, offset=0.0, frequency_hz=10.0, cycles=5)
    np.testing.assert_array_equal(s.cycle_index([0.0, 0.0999, 0.1, 0.45, 0.5, 7.0]),
                                  [0, 0, 1, 4, 4, 4])   # clipped to [0, cycles - 1]


# ------------------------------------------------------------------------------- step

def test_step_levels():
    st_ = Step(amplitude=-5e-6, offset=10e-6, t_step=0.01, duration=0.05)
    assert st_.period is None
    np.testing.assert_allclose(st_.value([0.0, 0.00999, 0.01, 0.04, 1.0]),
                               [10e-6, 10e-6, 5e-6, 5e-6, 5e-6])


# ------------------------------------------------------------------------------ chirp

@pytest.mark.parametrize('method', ['linear', 'logarithmic'])
def test_chirp_section_4_4_frequency_at_start_and_end(method):
    # Section 4.4: 0.1 Hz to 100 Hz in 100 s.
    c = Chirp(amplitude=1e-6, offset=5e-6, f0_hz=thesis.CHIRP_F0_HZ, f1_hz=thesis.CHIRP_F1_HZ,
              duration=thesis.CHIRP_DURATION_S, method=method)
    assert c.instantaneous_frequency(0.0) == pytest.approx(0.1, rel=1e-12)
    assert c.instantaneous_frequency(100.0) == pytest.approx(100.0, rel=1e-12)
    assert c.instantaneous_frequency(500.0) == pytest.approx(100.0, rel=1e-12)  # clipped
    assert c.value(0.0) == pytest.approx(5e-6, rel=1e-12)   # starts at the offset, phase 0
    assert c.period is None


def test_chirp_midpoint_frequency_distinguishes_the_methods():
    lin = Chirp(1.0, 0.0, 0.1, 100.0, 100.0, 'linear')
    log = Chirp(1.0, 0.0, 0.1, 100.0, 100.0, 'logarithmic')
    assert lin.instantaneous_frequency(50.0) == pytest.approx(50.05)          # (0.1+100)/2
    assert log.instantaneous_frequency(50.0) == pytest.approx(math.sqrt(10))  # sqrt(0.1*100)


@pytest.mark.parametrize('method', ['linear', 'logarithmic'])
def test_chirp_phase_matches_its_instantaneous_frequency(method):
    # d(phase)/dt / (2 pi) must be the instantaneous frequency; compare with scipy's own
    # chirp (cos-based, so phi = -90 deg gives sin).
    c = Chirp(amplitude=2.0, offset=1.0, f0_hz=0.1, f1_hz=100.0, duration=100.0,
              method=method)
    t = np.linspace(0.0, 100.0, 200001)
    expected = 1.0 + 2.0 * signal.chirp(t, 0.1, 100.0, 100.0, method=method, phi=-90.0)
    np.testing.assert_allclose(c.value(t), expected, atol=1e-6)
    phase = c._phase(t)
    f_num = np.gradient(phase, t) / (2 * np.pi)
    np.testing.assert_allclose(f_num[1:-1], c.instantaneous_frequency(t)[1:-1], rtol=1e-4)


def test_chirp_appendix_d_amplitude():
    # Appendix D: 20 um chirp, 0.1-2000 Hz in 100 s.
    c = make_reference('chirp', amplitude=thesis.MODEL_CHIRP_AMPLITUDE_M, offset=0.0,
                       f0_hz=0.1, f1_hz=thesis.MODEL_CHIRP_F1_HZ, duration=100.0)
    t, v = c.sample(20000.0)
    assert np.max(np.abs(v)) == pytest.approx(20e-6, rel=1e-3)
    assert c.instantaneous_frequency(100.0) == pytest.approx(2000.0)


def test_chirp_equal_frequencies_log_is_a_sine():
    c = Chirp(1.0, 0.0, 5.0, 5.0, 2.0, 'logarithmic')
    t = np.linspace(0, 2, 101)
    np.testing.assert_allclose(c.value(t), np.sin(2 * np.pi * 5.0 * t), atol=1e-12)


# ---------------------------------------------------------------------------- factory

def test_factory_builds_every_kind():
    kinds = {
        'sine': dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=5),
        'triangle': dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=5),
        'ramp': dict(high=2.5, low=0.0, leg_s=10.0),
        'step': dict(amplitude=1.0, offset=0.0, t_step=0.0, duration=1.0),
        'chirp': dict(amplitude=1.0, offset=0.0, f0_hz=0.1, f1_hz=100.0, duration=100.0),
    }
    for kind, params in kinds.items():
        ref = make_reference(kind, **params)
        assert ref.kind == kind
        assert ref.duration > 0
    # ROS integer parameters and surrounding blanks / capitals are fine.
    assert make_reference(' Sine ', amplitude=1, offset=0, frequency_hz=2, cycles=3).cycles == 3


@pytest.mark.parametrize('kind, params, words', [
    ('sinus', {}, ['sinus', 'sine']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=0.0, cycles=5), ['frequency_hz']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=-1.0, cycles=5), ['frequency_hz']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=math.nan, cycles=5),
     ['frequency_hz', 'finite']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=math.inf, cycles=5),
     ['frequency_hz']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=0), ['cycles']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=2.5), ['cycles']),
    ('sine', dict(amplitude=-1.0, offset=0.0, frequency_hz=1.0, cycles=2), ['amplitude']),
    ('sine', dict(amplitude='1', offset=0.0, frequency_hz=1.0, cycles=2), ['amplitude']),
    ('sine', dict(amplitude=True, offset=0.0, frequency_hz=1.0, cycles=2), ['amplitude']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=5, freq=3.0),
     ['freq']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=1.0), ['cycles', 'missing']),
    ('sine', dict(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=1, unit='um'),
     ['unit']),
    ('ramp', dict(high=2.5, low=0.0, leg_s=0.0), ['leg_s']),
    ('step', dict(amplitude=1.0, offset=0.0, t_step=2.0, duration=1.0), ['t_step']),
    ('step', dict(amplitude=1.0, offset=0.0, t_step=0.0, duration=-1.0), ['duration']),
    ('chirp', dict(amplitude=1.0, offset=0.0, f0_hz=0.1, f1_hz=100.0, duration=0.0),
     ['duration']),
    ('chirp', dict(amplitude=1.0, offset=0.0, f0_hz=0.0, f1_hz=100.0, duration=1.0),
     ['f0_hz']),
    ('chirp', dict(amplitude=1.0, offset=0.0, f0_hz=0.1, f1_hz=100.0, duration=1.0,
                   method='exponential'), ['method', 'exponential']),
])
def test_factory_errors_name_the_bad_key(kind, params, words):
    with pytest.raises(ValueError) as err:
        make_reference(kind, **params)
    for word in words:
        assert word in str(err.value)


def test_references_are_immutable():
    s = Sine(amplitude=1.0, offset=0.0, frequency_hz=1.0, cycles=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.amplitude = 2.0


# ------------------------------------------------------------------------ properties

@settings(max_examples=60, deadline=None)
@given(amplitude=st.floats(0.0, 1e3), offset=st.floats(-1e3, 1e3),
       f=st.floats(1e-2, 1e3), cycles=st.integers(1, 20),
       frac=st.lists(st.floats(-0.5, 1.5), min_size=1, max_size=20))
def test_waves_stay_in_their_band_and_start_at_the_minimum(amplitude, offset, f, cycles, frac):
    for cls in (Sine, Triangle):
        w = cls(amplitude=amplitude, offset=offset, frequency_hz=f, cycles=cycles)
        v = w.value(np.asarray(frac) * w.duration)
        tol = 1e-9 * (abs(offset) + amplitude + 1.0)
        assert np.all(v >= offset - amplitude - tol)
        assert np.all(v <= offset + amplitude + tol)
        assert w.value(0.0) == pytest.approx(offset - amplitude, abs=tol)
        assert w.value(w.period / 2) == pytest.approx(offset + amplitude, abs=tol)

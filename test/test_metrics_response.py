"""Step and frequency response metrics (core/step_response.py, core/frequency_response.py).

Exact responses of first- and second-order systems and pure delays; the hysteresis,
comparison and cycle metrics are in test_metrics.py.
"""

import math

import numpy as np
import pytest
from scipy import signal

from piezo_flapper_ros.core import metrics as m
from piezo_flapper_ros.core import thesis


# ----------------------------------------------------------------------- step response

def first_order_step(tau=0.5e-3, t_step=1e-3, dt=1e-6, t_end=20e-3, y0=2.0, dy=3.0):
    t = np.arange(0.0, t_end, dt)
    y = y0 + dy * np.where(t >= t_step, 1.0 - np.exp(-(t - t_step) / tau), 0.0)
    return t, y


def test_step_info_first_order_exact():
    # y = 1 - exp(-t/tau): 10 % at tau ln(10/9), 90 % at tau ln 10 -> rise tau ln 9;
    # |y - 1| = exp(-t/tau) = 1 % at tau ln 100 (Table 7's band).
    tau = 0.5e-3
    t, y = first_order_step(tau=tau)
    info = m.step_info(t, y, t_step=1e-3)         # y0, yf from the data
    assert info['y0'] == pytest.approx(2.0) and info['yf'] == pytest.approx(5.0, rel=1e-9)
    assert info['rise_time_s'] == pytest.approx(tau * math.log(9), rel=1e-5)
    assert info['settling_time_s'] == pytest.approx(tau * math.log(100), rel=1e-5)
    assert info['overshoot_percent'] == pytest.approx(0.0, abs=1e-9)
    assert info['undershoot_percent'] == 0.0


def test_step_info_interpolates_coarse_samples_and_steps_down():
    tau = 1e-3
    t, y = first_order_step(tau=tau, t_step=0.0, dt=tau / 20, t_end=30e-3, y0=10.0, dy=-4.0)
    info = m.step_info(t, y, y0=10.0)
    assert info['rise_time_s'] == pytest.approx(tau * math.log(9), rel=2e-3)
    assert info['settling_time_s'] == pytest.approx(tau * math.log(100), rel=2e-3)


@pytest.mark.parametrize('zeta', [0.1, 0.3, 0.6])
def test_step_info_second_order_overshoot(zeta):
    # Overshoot exp(-pi zeta / sqrt(1 - zeta^2)), peak time pi / wd.
    wn = 2 * np.pi * 500.0
    wd = wn * math.sqrt(1 - zeta ** 2)
    t = np.arange(0.0, 0.1, 1e-6)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t)
                                      + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))
    info = m.step_info(t, y, y0=0.0, yf=1.0)
    assert info['overshoot_percent'] == pytest.approx(
        100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), rel=1e-5)
    assert info['peak_time_s'] == pytest.approx(math.pi / wd, abs=2e-6)
    # Table 7: 10 % overshoot is passed only by the better damped cases.
    ok = m.spec_check('os', info['overshoot_percent'], thesis.SPEC_OVERSHOOT_PERCENT)['passed']
    assert ok == (zeta >= 0.6)


def test_step_info_undershoot_of_a_non_minimum_phase_step():
    # G(s) = (1 - a s) / (1 + tau s): y(t) = 1 - (1 + a/tau) exp(-t/tau), y(0+) = -a/tau.
    # a = tau / 100 gives 1 % undershoot, Table 7's limit.
    tau = 1e-3
    a = tau / 100
    t = np.arange(0.0, 0.02, 1e-6)
    y = 1.0 - (1.0 + a / tau) * np.exp(-t / tau)
    info = m.step_info(t, y, y0=0.0)
    assert info['undershoot_percent'] == pytest.approx(100 * a / tau, rel=1e-6)


def test_step_info_unsettled_and_no_step():
    t = np.linspace(0, 1.05, 1051)
    y = np.sin(2 * np.pi * 5 * t) + np.where(t > 0.1, 1.0, 0.0)
    info = m.step_info(t, y, t_step=0.1, y0=0.0, yf=1.0)
    assert math.isnan(info['settling_time_s'])     # at the peak of the ripple at the end
    with pytest.raises(ValueError):
        m.step_info(t, np.ones_like(t))


# ------------------------------------------------------------------ frequency response

def white(n, seed=0):
    return np.random.default_rng(seed).standard_normal(n)


def test_pure_delay_phase_and_coherence():
    # y(t) = u(t - tau): phase -360 f tau degrees. csd conjugates its first argument, so
    # a wrong argument order would give +360 f tau.
    fs, lag = 1000.0, 5
    tau = lag / fs
    u = white(2 ** 16)
    y = np.concatenate((np.zeros(lag), u[:-lag]))
    f, H, coh = m.frequency_response(u, y, fs, nperseg=1024)
    band = (f > 0) & (f < 0.45 * fs)
    err = np.angle(H[band] * np.exp(2j * np.pi * f[band] * tau), deg=True)
    assert np.max(np.abs(err)) < 1.0                             # degrees
    k = np.argmin(np.abs(f - 1 / (8 * tau)))
    assert np.degrees(np.angle(H[k])) == pytest.approx(-45.0, abs=1.0)  # -360 f tau at 25 Hz
    # Several segments: coherence ~ 1 (1 - lag/nperseg squared for the segment overlap).
    assert np.min(coh[band]) > 0.98
    np.testing.assert_allclose(np.abs(H[band]), 1.0 - lag / 1024, atol=0.02)
    assert m.phase_crossing_hz(f, H, -90.0) == pytest.approx(1 / (4 * tau), abs=0.5)  # 50 Hz


def test_default_segments_make_coherence_meaningful():
    # An unrelated output must show low coherence: with a single segment it would be 1.
    u, y = white(50000, 1), white(50000, 2)
    f, H, coh = m.frequency_response(u, y, 1000.0)
    assert np.mean(coh[1:]) < 0.2


def first_order_lowpass(fc, fs, u):
    """y[n] = a y[n-1] + (1 - a) u[n], a = exp(-2 pi fc / fs); returns (y, exact -3 dB Hz)."""
    a = math.exp(-2 * math.pi * fc / fs)
    y = signal.lfilter([1 - a], [1, -a], u)
    # |H|^2 = (1-a)^2 / (1 - 2a cos w + a^2) = 1/2  ->  cos w = (1 + a^2 - 2(1-a)^2) / 2a
    w = math.acos((1 + a * a - 2 * (1 - a) ** 2) / (2 * a))
    return y, w * fs / (2 * math.pi)


def test_first_order_bandwidth():
    # Table 7 bandwidth spec 150 Hz as the corner of a known discrete filter.
    fs = 10000.0
    u = white(2 ** 17, 4)
    y, f3 = first_order_lowpass(thesis.SPEC_BANDWIDTH_HZ, fs, u)
    f, H, coh = m.frequency_response(u, y, fs, nperseg=8192)
    assert m.bandwidth_3db_hz(f, H) == pytest.approx(f3, rel=1e-2)
    assert m.bandwidth_3db_hz(f, H, coherence=coh) == pytest.approx(f3, rel=1e-2)
    # -45 deg where a sin w = 1 - a cos w, i.e. w = asin(1 / (a sqrt 2)) - pi/4 (166 Hz;
    # the analogue pole would give fc).
    a = math.exp(-2 * math.pi * thesis.SPEC_BANDWIDTH_HZ / fs)
    f45 = (math.asin(1 / (a * math.sqrt(2))) - math.pi / 4) * fs / (2 * math.pi)
    assert m.phase_crossing_hz(f, H, -45.0) == pytest.approx(f45, rel=1e-2)
    assert math.isnan(m.resonance_hz(f, H, coherence=coh)[0])    # no peak


def second_order(fn, zeta, fs):
    """Tustin discretisation prewarped at wn: the digital response at wn equals the analogue."""
    wn = 2 * np.pi * fn
    wp = 2 * fs * math.tan(wn / (2 * fs))
    return signal.bilinear([wp ** 2], [1, 2 * zeta * wp, wp ** 2], fs=fs)


def warped_hz(fn, fs, ratio):
    """Digital frequency of the analogue point ratio*wp: w = 2 fs atan(ratio wp / 2 fs)."""
    wp = 2 * fs * math.tan(2 * np.pi * fn / (2 * fs))
    return 2 * fs * math.atan(ratio * wp / (2 * fs)) / (2 * np.pi)


def test_second_order_resonance_phase_and_bandwidth_on_exact_response():
    fs, fn, zeta = 10000.0, 200.0, 0.1
    b, a = second_order(fn, zeta, fs)
    f = np.linspace(0.0, 1000.0, 2001)                # 0.5 Hz bins
    _, H = signal.freqz(b, a, worN=f, fs=fs)
    f_res, peak_db = m.resonance_hz(f, H)
    # Peak at wn sqrt(1 - 2 zeta^2) = 197.99 Hz, height 1 / (2 zeta sqrt(1 - zeta^2)).
    # (Tustin moves it by < 0.01 Hz here: warped_hz gives 197.99 too.)
    assert f_res == pytest.approx(fn * math.sqrt(1 - 2 * zeta ** 2), abs=0.1)
    assert f_res == pytest.approx(warped_hz(fn, fs, math.sqrt(1 - 2 * zeta ** 2)), abs=0.1)
    assert peak_db == pytest.approx(20 * math.log10(1 / (2 * zeta * math.sqrt(1 - zeta ** 2))),
                                    abs=0.01)
    assert m.phase_crossing_hz(f, H, -90.0) == pytest.approx(fn, abs=0.05)   # 90 deg at wn
    # -3 dB at wn sqrt(1 - 2 z^2 + sqrt(4 z^4 - 4 z^2 + 2)) = 308.6 Hz analogue, 307.9 Hz
    # after the Tustin warp; the resonant peak above DC is skipped.
    ratio = math.sqrt(1 - 2 * zeta ** 2 + math.sqrt(4 * zeta ** 4 - 4 * zeta ** 2 + 2))
    assert m.bandwidth_3db_hz(f, H) == pytest.approx(warped_hz(fn, fs, ratio), rel=5e-4)


def test_resonance_of_a_mode_on_a_falling_response():
    # Section 3.7: the assembly's mode at 1645 Hz (zeta 0.05), here on a 100 Hz first-order
    # roll-off so the peak (-4 dB) is below the DC gain: still the resonance, found at the
    # maximum of the product computed on a fine grid.
    def H(f):
        s = 1j * f / thesis.ASSEMBLY_MODE_HZ
        return 1 / (1 + 1j * f / 100.0) / (1 + 2 * 0.05 * s + s ** 2)
    fine = np.linspace(1000.0, 2500.0, 1500001)
    expected = fine[np.argmax(np.abs(H(fine)))]
    f = np.linspace(0.0, 3000.0, 3001)
    f_res, peak_db = m.resonance_hz(f, H(f))
    assert f_res == pytest.approx(expected, abs=0.5)
    assert f_res == pytest.approx(thesis.ASSEMBLY_MODE_HZ, rel=2e-2)
    assert peak_db < 0.0
    assert f_res > thesis.SPEC_RESONANCE_HZ            # Table 5: > 500 Hz
    # A plateau with estimator-size ripple (0.05 dB) has no resonance.
    ripple = 10 ** (0.05 / 20 * np.sin(f / 7.0))
    assert math.isnan(m.resonance_hz(f, ripple / (1 + 1j * f / 100.0))[0])


def test_second_order_through_the_estimator():
    fs, fn, zeta = 10000.0, 200.0, 0.1
    b, a = second_order(fn, zeta, fs)
    u = white(2 ** 18, 5)
    f, H, coh = m.frequency_response(u, signal.lfilter(b, a, u), fs, nperseg=8192)
    assert m.resonance_hz(f, H, coherence=coh)[0] == pytest.approx(
        fn * math.sqrt(1 - 2 * zeta ** 2), rel=1e-2)     # H1 with a Hann window: ~0.5 %
    assert m.phase_crossing_hz(f, H, coherence=coh) == pytest.approx(fn, rel=5e-3)
    assert np.min(coh[(f > 0) & (f < 1000)]) > 0.95


def test_coherence_mask_ignores_unexcited_bins():
    # Input only excites < 500 Hz; above it the H1 estimate is noise over nothing.
    fs = 10000.0
    u = signal.sosfilt(signal.butter(10, 500.0, fs=fs, output='sos'), white(2 ** 17, 6))
    y, f3 = first_order_lowpass(100.0, fs, u)
    y = y + 1e-3 * white(y.size, 7)
    f, H, coh = m.frequency_response(u, y, fs, nperseg=4096)
    assert not math.isnan(m.resonance_hz(f, H)[0])      # a spurious "peak" in the noise
    assert math.isnan(m.resonance_hz(f, H, coherence=coh)[0])
    assert m.bandwidth_3db_hz(f, H, coherence=coh) == pytest.approx(f3, rel=2e-2)


def test_bandwidth_never_crossed_is_nan():
    f = np.linspace(0, 100, 101)
    H = np.ones_like(f, dtype=complex)
    assert math.isnan(m.bandwidth_3db_hz(f, H))
    assert math.isnan(m.phase_crossing_hz(f, H))
    # Section 4.4: "at 100 Hz the magnitude is still higher than -3 dB".
    H2 = 1 / (1 + 1j * f / 300.0)
    assert math.isnan(m.bandwidth_3db_hz(f, H2))


def test_bandwidth_reference_frequency():
    # |H| = 1 / sqrt(1 + (f/30)^2), reference at 5 Hz: |H(f)|^2 = |H(5)|^2 / 10^0.3
    # -> f = 30 sqrt((1 + (5/30)^2) 10^0.3 - 1).
    f = np.linspace(0, 100, 1001)
    H = 1 / (1 + 1j * f / 30.0)
    expected = 30 * math.sqrt((1 + (5 / 30) ** 2) * 10 ** 0.3 - 1)
    assert m.bandwidth_3db_hz(f, H, ref_freq=5.0) == pytest.approx(expected, rel=1e-3)
    assert m.bandwidth_3db_hz(f, H) == pytest.approx(30 * math.sqrt(
        (1 + (0.1 / 30) ** 2) * 10 ** 0.3 - 1), rel=1e-3)   # lowest bin 0.1 Hz

"""Frequency response by the H1 estimator (Section 4.4 chirp) and the figures read off it.

Bandwidth (-3 dB), the -90 degree phase crossing and the resonance, each on the bins
whose coherence reaches min_coherence.
"""

import math

import numpy as np

DB_3 = 10.0 ** (-3.0 / 20.0)  # magnitude ratio of -3 dB


def frequency_response(u, y, fs, nperseg=None, window='hann', noverlap=None):
    """H1 estimate of the frequency response from input u to output y.

    H = csd(u, y) / welch(u) with the same fs (Hz), window, nperseg and noverlap (default
    nperseg // 2). scipy's csd conjugates its first argument, so csd(u, y) = E[conj(U) Y]
    = H |U|^2 and the phase sign is right (a delay gives negative phase). nperseg defaults
    to len(u) // 8 (at least 256 or the whole record), about 15 averaged segments:
    coherence is trivially 1 with a single segment. Resolution is fs / nperseg.
    Returns ``(f, H, coherence)``: f in Hz, H complex (unit of y per unit of u),
    coherence in [0, 1].
    """
    u = np.asarray(u, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if u.size != y.size:
        raise ValueError(f'u and y must have the same length, got {u.size} and {y.size}')
    fs = float(fs)
    if not (math.isfinite(fs) and fs > 0.0):
        raise ValueError(f'fs must be finite and > 0, got {fs!r}')
    if nperseg is None:
        nperseg = max(min(u.size, 256), u.size // 8)
    kw = dict(fs=fs, window=window, nperseg=int(nperseg), noverlap=noverlap)
    from scipy import signal     # here: 0.4-0.8 s of import the online analyzer never needs
    f, puu = signal.welch(u, **kw)
    _, puy = signal.csd(u, y, **kw)
    _, coh = signal.coherence(u, y, **kw)
    with np.errstate(divide='ignore', invalid='ignore'):
        h = puy / puu
    return f, h, coh


def _valid_bins(f, h, coherence, min_coherence):
    f = np.asarray(f, dtype=float).ravel()
    h = np.asarray(h).ravel()
    ok = (f > 0.0) & np.isfinite(h) & (np.abs(h) > 0.0)
    if coherence is not None:
        ok &= np.asarray(coherence, dtype=float).ravel() >= min_coherence
    return f[ok], h[ok]


def bandwidth_3db_hz(f, H, ref_freq=None, coherence=None, min_coherence=0.9):
    """First frequency (Hz) where |H| falls below |H(f_ref)| * 10^(-3/20); nan if never.

    f_ref is ``ref_freq`` (|H| interpolated there) or, by default, the lowest bin above
    0 Hz. Only frequencies above f_ref are searched, and a resonant peak above the
    reference does not count (as python-control's bandwidth). The crossing is linearly
    interpolated in dB between bins. With ``coherence`` given, bins whose coherence is
    below ``min_coherence`` are ignored.
    """
    fv, hv = _valid_bins(f, H, coherence, min_coherence)
    if fv.size < 2:
        return math.nan
    db = 20.0 * np.log10(np.abs(hv))
    if ref_freq is None:
        f_prev, db_ref = fv[0], db[0]
        above = np.arange(1, fv.size)
    else:
        f_prev = float(ref_freq)
        db_ref = float(np.interp(f_prev, fv, db))
        above = np.flatnonzero(fv > f_prev)
    level = db_ref + 20.0 * math.log10(DB_3)
    below = above[db[above] < level]
    if below.size == 0:
        return math.nan
    i = below[0]
    if i > 0 and fv[i - 1] >= f_prev:
        f_prev, db_prev = fv[i - 1], db[i - 1]
    else:
        db_prev = db_ref
    frac = (db_prev - level) / (db_prev - db[i])
    return float(f_prev + frac * (fv[i] - f_prev))


def phase_deg(H):
    """Unwrapped phase of H in degrees (unwrapping from the first bin)."""
    return np.degrees(np.unwrap(np.angle(np.asarray(H))))


def phase_crossing_hz(f, H, degrees=-90.0, coherence=None, min_coherence=0.9):
    """First frequency (Hz) where the unwrapped phase crosses ``degrees``; nan if never.

    Bins at 0 Hz (and, with ``coherence``, bins below ``min_coherence``) are left out
    before unwrapping; the crossing is linearly interpolated between bins.
    """
    fv, hv = _valid_bins(f, H, coherence, min_coherence)
    if fv.size < 2:
        return math.nan
    p = phase_deg(hv) - degrees
    if p[0] == 0.0:
        return float(fv[0])
    cross = np.flatnonzero(np.sign(p[1:]) != np.sign(p[:-1]))
    if cross.size == 0:
        return math.nan
    i = cross[0]
    frac = p[i] / (p[i] - p[i + 1])
    return float(fv[i] + frac * (fv[i + 1] - fv[i]))


def resonance_hz(f, H, coherence=None, min_coherence=0.9, min_prominence_db=1.0):
    """Return ``(f_peak_hz, peak_db)`` of the resonance: the highest peak of |H|.

    A peak is a local maximum of |H| in dB standing at least ``min_prominence_db`` above
    the lower of the valleys on either side (scipy.signal.find_peaks prominence), so a
    low-frequency plateau, estimator ripple or a maximum at either end of the band is
    not taken for a resonance; a mode sitting on a falling response still is. Of the
    peaks, the highest wins; it is refined by a parabola through its three bins (dB).
    ``peak_db`` is its height over the gain at the lowest valid bin, 20 log10(|H_peak| /
    |H_low|), so it does not depend on the unit of H. (nan, nan) when there is no peak.
    With ``coherence`` given, bins below ``min_coherence`` are ignored.
    """
    fv, hv = _valid_bins(f, H, coherence, min_coherence)
    if fv.size < 3:
        return math.nan, math.nan
    db = 20.0 * np.log10(np.abs(hv))
    from scipy import signal
    peaks, _ = signal.find_peaks(db, prominence=min_prominence_db)
    if peaks.size == 0:
        return math.nan, math.nan
    i = int(peaks[np.argmax(db[peaks])])
    f3, d3 = fv[i - 1:i + 2], db[i - 1:i + 2]
    a, b, c = np.polyfit(f3 - f3[1], d3, 2)
    if a < 0.0:
        df = float(np.clip(-b / (2.0 * a), f3[0] - f3[1], f3[2] - f3[1]))
        f_peak = float(f3[1] + df)
        db_peak = float(c - b * b / (4.0 * a))
    else:
        f_peak, db_peak = float(fv[i]), float(db[i])
    return f_peak, db_peak - float(db[0])

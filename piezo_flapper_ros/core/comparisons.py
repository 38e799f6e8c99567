"""Simple comparisons of a measured signal with a reference, a model or a spec limit.

numpy arrays in, plain floats / dicts out (the rest of core.metrics builds on them).
"""

import math

import numpy as np


def finite_pairs(x, y):
    """Return x and y as flat float arrays without the pairs where either is not finite."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f'x and y must have the same length, got {x.size} and {y.size}')
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok]


def tracking_errors(ref, y):
    """Return ``(max_abs, rms)`` of ``y - ref`` over finite pairs; (nan, nan) if none."""
    r, y = finite_pairs(ref, y)
    if r.size == 0:
        return math.nan, math.nan
    e = y - r
    return float(np.max(np.abs(e))), float(np.sqrt(np.mean(e * e)))


def model_difference_percent(y_model, y_meas, full_stroke):
    """Return max |y_model - y_meas| as % of ``full_stroke`` (Section 4.2: 1.25/80 um = 1.6 %)."""
    full_stroke = float(full_stroke)
    if not (math.isfinite(full_stroke) and full_stroke > 0.0):
        raise ValueError(f'full_stroke must be finite and > 0, got {full_stroke!r}')
    m, y = finite_pairs(y_model, y_meas)
    if m.size == 0:
        return math.nan
    return 100.0 * float(np.max(np.abs(m - y))) / full_stroke


def inner_mean(values):
    """Mean over the inner cycles: drop the first and the last (Section 4.3).

    With fewer than 3 values all are used; an empty input gives nan.
    """
    v = np.asarray(values, dtype=float).ravel()
    if v.size >= 3:
        v = v[1:-1]
    if v.size == 0:
        return math.nan
    return float(np.mean(v))


def spec_check(name, measured, limit, kind='max'):
    """Compare a measured value with a specification limit (Table 5 / Table 7 rows).

    ``kind='max'``: passes when measured <= limit (rise time, hysteresis, overshoot);
    ``kind='min'``: passes when measured >= limit (bandwidth, resonance). ``margin`` is
    positive when the spec is met. A nan measurement fails with a nan margin.
    Returns dict(name, limit, measured, passed, margin).
    """
    if kind not in ('max', 'min'):
        raise ValueError(f"kind must be 'max' or 'min', got {kind!r}")
    measured = float(measured)
    limit = float(limit)
    margin = limit - measured if kind == 'max' else measured - limit
    passed = bool(math.isfinite(margin) and margin >= 0.0)
    return {'name': name, 'limit': limit, 'measured': measured,
            'passed': passed, 'margin': margin}

"""Step-response metrics against Table 7 (rise, settling, overshoot, undershoot)."""

import math

import numpy as np

from .comparisons import finite_pairs


def _crossing_time(t, z, level):
    """First time z reaches ``level`` (z rising through it), interpolated; nan if never."""
    hit = np.flatnonzero(z >= level)
    if hit.size == 0:
        return math.nan
    i = hit[0]
    if i == 0:
        return float(t[0])
    frac = (level - z[i - 1]) / (z[i] - z[i - 1])
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def step_info(t, y, t_step=0.0, y0=None, yf=None, band=0.01):
    """Step-response metrics (Table 7: rise < 2 ms, settling < 5 ms at 1 %, OS 10 %, US 1 %).

    The response is normalised z = (y - y0) / (yf - y0), so steps down work the same way.
    ``y0`` defaults to the mean of y before ``t_step`` (the first sample if there is
    none), ``yf`` to the mean of the last 10 % of the samples. Only samples at
    t >= t_step are measured; non-finite samples are dropped. Returned dict:

    - rise_time_s: time between the first samples reaching 10 % and 90 % of the step, each
      crossing linearly interpolated between the sample before and the sample reaching it
      (python-control takes the sample itself: no interpolation).
    - settling_time_s: from t_step to where the response last enters the band
      +-band*|yf - y0| around yf (interpolated between the last sample outside and the next
      one); 0 if never outside, nan if the last sample is still outside.
    - overshoot_percent: max(z) - 1, in % of the step (0 if none).
    - undershoot_percent: the excursion opposite to the step before the peak, -min(z) in %
      of the step (0 if none).
    - peak_time_s: time of the first maximum of z, from t_step.
    - y0, yf, peak: the levels used and the peak value of y.
    """
    t, y = finite_pairs(t, y)
    if t.size < 2:
        raise ValueError('step_info needs at least 2 finite samples')
    t_step = float(t_step)
    band = float(band)
    if not (math.isfinite(band) and band > 0.0):
        raise ValueError(f'band must be finite and > 0, got {band!r}')
    if y0 is None:
        pre = y[t < t_step]
        y0 = float(np.mean(pre)) if pre.size else float(y[0])
    if yf is None:
        tail = max(1, int(round(0.1 * y.size)))
        yf = float(np.mean(y[-tail:]))
    y0 = float(y0)
    yf = float(yf)
    step = yf - y0
    if not (math.isfinite(step) and step != 0.0):
        raise ValueError(f'no step: y0 = {y0!r}, yf = {yf!r}')
    post = t >= t_step
    tp = t[post]
    z = (y[post] - y0) / step
    if tp.size == 0:
        raise ValueError('no samples at or after t_step')

    rise = _crossing_time(tp, z, 0.9) - _crossing_time(tp, z, 0.1)

    err = np.abs(z - 1.0)
    outside = np.flatnonzero(err > band)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == tp.size - 1:
        settling = math.nan
    else:
        j = outside[-1]
        frac = (err[j] - band) / (err[j] - err[j + 1])
        settling = float(tp[j] + frac * (tp[j + 1] - tp[j]) - t_step)

    ipk = int(np.argmax(z))
    overshoot = 100.0 * max(0.0, float(z[ipk]) - 1.0)
    undershoot = 100.0 * max(0.0, -float(np.min(z[:ipk + 1])))
    return {'rise_time_s': float(rise), 'settling_time_s': settling,
            'overshoot_percent': overshoot, 'undershoot_percent': undershoot,
            'peak_time_s': float(tp[ipk] - t_step),
            'y0': y0, 'yf': yf, 'peak': float(y[post][ipk])}

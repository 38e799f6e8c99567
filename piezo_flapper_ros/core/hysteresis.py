"""Hysteresis of an input-output loop, three readings (docs/bags.md).

- hysteresis_percent (Section 4.3 worked example, (9.823 - 9.593) um / 19 um = 1.2 %):
  the largest vertical gap between the ascending and the descending branch of the y-x
  loop, as % of the output range. Branches are told apart by the direction of the input
  x (branch_masks), which must be the clean signal (reference or commanded voltage); y
  may be noisy.
- hysteresis_input_axis_percent: the servovalve datasheets' reading (largest
  horizontal gap, % of the input range).
- hysteresis_mid_gap_percent: the thesis's own reading, on raw samples at the mid input
  level only.
"""

import math

import numpy as np
from scipy.interpolate import Akima1DInterpolator

from .comparisons import finite_pairs

MIN_BINS = 10  # fewest x bins a hysteresis branch is averaged into
SAMPLES_PER_BIN = 100  # default wanted samples per bin (noise on y averages over them)
NOISE_FLOOR = 1e-4  # noise / range below which y counts as clean (no extra averaging)


def branch_masks(x):
    """Return (ascending, descending) sample masks from the direction of x.

    A segment with dx == 0 (repeated or held samples; |dx| below 1e-12 of the input range
    counts as 0, so rounding does not pick the branch of a turning point) takes the
    direction of the last moving segment before it, so a staircase or sample-and-hold
    input stays on its branch.
    A sample belongs to the branch of the segment before it and the one after it, so a
    turning point is on both branches.
    """
    n = x.size
    asc = np.zeros(n, dtype=bool)
    desc = np.zeros(n, dtype=bool)
    if n < 2:
        return asc, desc
    dx = np.diff(x)
    d = np.where(np.abs(dx) > 1e-12 * (x.max() - x.min()), np.sign(dx), 0.0)
    moving = np.flatnonzero(d)
    if moving.size == 0:
        return asc, desc
    last = np.where(d != 0, np.arange(d.size), 0)
    last = np.maximum.accumulate(last)
    last[:moving[0]] = moving[0]  # leading dwell: the first movement's direction
    d = d[last]
    asc[:-1] |= d > 0
    asc[1:] |= d > 0
    desc[:-1] |= d < 0
    desc[1:] |= d < 0
    return asc, desc


def _branch_means(u, v, lo, hi, n_bins):
    """Average the branch v(u) into n_bins equal bins of [lo, hi]; return the bin means.

    The (mean u, mean v) of a straight stretch lie on it, so nothing is lost where the
    branch is straight, and noise on v is averaged over the samples of a bin.
    """
    width = (hi - lo) / n_bins
    idx = np.clip(((u - lo) / width).astype(np.int64), 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    su = np.bincount(idx, weights=u, minlength=n_bins)
    sv = np.bincount(idx, weights=v, minlength=n_bins)
    filled = count > 0
    um = su[filled] / count[filled]
    vm = sv[filled] / count[filled]
    # Rounding at a bin edge must not leave two means out of order.
    keep = np.concatenate(([True], np.diff(um) > 0.0))
    return um[keep], vm[keep]


class _Branch:
    """One branch of a loop as a smooth curve v(u) through its bin means."""

    def __init__(self, u, v, lo, hi, n_bins):
        self.lo = float(u.min())
        self.hi = float(u.max())
        self.um, self.vm = _branch_means(u, v, lo, hi, n_bins)
        self.curve = None
        if self.um.size >= 2:
            # Akima's cubic follows curved branches better than straight lines between
            # the means, and keeps straight stretches straight next to a kink (PCHIP and
            # splines bend them there, which overstates e.g. a backlash loop by 5 %).
            self.curve = Akima1DInterpolator(self.um, self.vm, extrapolate=True)


def _max_gap(a, d, grid_points):
    """Largest |a(u) - d(u)| over the u-range both branches cover; nan if they do not."""
    lo = max(a.lo, d.lo)
    hi = min(a.hi, d.hi)
    if not hi > lo:
        return math.nan
    at = np.concatenate((np.linspace(lo, hi, grid_points), a.um, d.um))
    at = at[(at >= lo) & (at <= hi)]
    return float(np.max(np.abs(a.curve(at) - d.curve(at))))


def _smoothed_range(y, noisy, samples_per_bin):
    """Return max - min of y (in time order), after a short moving average if noisy.

    The average over min(samples_per_bin, n // 100) samples takes the noise peaks out
    and barely lowers the real extremes (a one-cycle sine loses < 0.02 % of its range,
    the sharp tip of a triangle response up to about 1 %).
    """
    if y.size == 0:
        return 0.0
    w = max(1, min(samples_per_bin, y.size // 100))
    if not noisy or w == 1:
        return float(np.max(y) - np.min(y))
    c = np.cumsum(np.concatenate(([0.0], y - y[0])))
    ys = (c[w:] - c[:-w]) / w
    return float(np.max(ys) - np.min(ys))


def check_count(name, value, least):
    if isinstance(value, bool) or int(value) != value or value < least:
        raise ValueError(f'{name} must be an integer >= {least}, got {value!r}')
    return int(value)


def check_grid_points(grid_points):
    return check_count('grid_points', grid_points, 2)


def _noise_std(y):
    """Estimate white noise on the time series y from its fourth differences.

    A smooth signal leaves almost nothing there (a sine sampled 37 times a cycle keeps
    0.08 % of its amplitude), and the median ignores the few samples at kinks. White
    noise of std s gives diff(y, 4) a std of s*sqrt(70), median |.| 0.6745 times that.
    """
    if y.size < 5:
        return 0.0
    return float(np.median(np.abs(np.diff(y, 4)))) / (0.6745 * math.sqrt(70.0))


def _is_noisy(y):
    span = float(np.max(y) - np.min(y)) if y.size else 0.0
    return span > 0.0 and _noise_std(y) >= NOISE_FLOOR * span


def _hysteresis_branches(u, v, x, noisy, grid_points, samples_per_bin):
    """Ascending and descending _Branch of v(u), split by the direction of x, or None.

    Both branches are binned on the same edges, so a loop that retraces itself gives
    identical means and a zero gap. Clean data get up to grid_points bins of any
    occupancy; noisy data (see _is_noisy) about samples_per_bin samples per bin.
    """
    grid_points = check_grid_points(grid_points)
    samples_per_bin = check_count('samples_per_bin', samples_per_bin, 1)
    if not noisy:
        samples_per_bin = 1
    asc, desc = branch_masks(x)
    ua, va, ud, vd = u[asc], v[asc], u[desc], v[desc]
    if ua.size < 2 or ud.size < 2:
        return None, grid_points
    lo = min(ua.min(), ud.min())
    hi = max(ua.max(), ud.max())
    if not hi > lo:
        return None, grid_points
    n_bins = min(grid_points, max(MIN_BINS, min(ua.size, ud.size) // samples_per_bin))
    a = _Branch(ua, va, lo, hi, n_bins)
    d = _Branch(ud, vd, lo, hi, n_bins)
    if a.curve is None or d.curve is None:
        return None, grid_points
    return (a, d), grid_points


def hysteresis_percent(x, y, grid_points=200, samples_per_bin=SAMPLES_PER_BIN):
    """Return the thesis hysteresis error (%): max vertical branch gap / output range * 100.

    ``x`` is the clean input (reference or commanded voltage), ``y`` the output, both in
    time order. The loop is split into ascending (dx > 0) and descending (dx < 0)
    branches by the direction of x; each branch becomes a curve y(x): an Akima cubic
    through its bin means over x (at most ``grid_points`` bins). The largest
    |y_asc - y_desc| over the x-range both cover (``grid_points`` points plus every bin
    mean) is divided by the output range max(y) - min(y). Repeated x values and dx == 0
    stretches stay on their branch; non-finite samples are dropped. Returns nan without
    an ascending/descending overlap or for constant y.

    Noise: when the fourth differences of y show white noise above NOISE_FLOOR of the
    range, the bins hold about ``samples_per_bin`` samples (at least 10 bins) and the
    range is taken after a moving average over min(samples_per_bin, n // 100) samples,
    so noise neither widens the range nor, much, the gap. What remains is about
    +2.5*s*sqrt(2/samples_per_bin) on the gap for noise s: with the thesis's 0.1 um on a
    15 um stroke and 500 samples per branch (10 Hz at 10 kHz), about +0.2 % hysteresis.
    Passing several cycles at once pools them, which averages noise. Clean loops come
    out within about 0.1 % (relative) of the exact value, even at 30 samples a cycle.
    """
    x, y = finite_pairs(x, y)
    noisy = _is_noisy(y)
    br, grid_points = _hysteresis_branches(x, y, x, noisy, grid_points, samples_per_bin)
    span = _smoothed_range(y, noisy, samples_per_bin)
    if br is None or not span > 0.0:
        return math.nan
    return 100.0 * _max_gap(br[0], br[1], grid_points) / span


def hysteresis_input_axis_percent(x, y, grid_points=200, samples_per_bin=SAMPLES_PER_BIN):
    """Return the datasheet hysteresis (%): max horizontal branch gap / input range * 100.

    Same branches as hysteresis_percent (told apart by the direction of x), but taken as
    x_asc(y) and x_desc(y) on the output range both cover; the largest |x_asc - x_desc|
    is divided by max(x) - min(x). Servovalve datasheets state hysteresis this way (% of
    rated command); numerics.md asks for both readings.
    """
    x, y = finite_pairs(x, y)
    noisy = _is_noisy(y)
    br, grid_points = _hysteresis_branches(y, x, x, noisy, grid_points, samples_per_bin)
    span = float(np.ptp(x)) if x.size else 0.0
    if br is None or not span > 0.0:
        return math.nan
    return 100.0 * _max_gap(br[0], br[1], grid_points) / span


def hysteresis_mid_gap_percent(x, y):
    """Return the thesis's reading of hysteresis (%): the branch gap at mid input / range.

    Section 4.3's worked example, (9.823 - 9.593) um / 19 um = 1.2 %: on raw samples (no
    binning, no smoothing), the output of the ascending and of the descending branch
    (told apart by the direction of x, as in hysteresis_percent) where the input crosses
    its mid level (max(x) + min(x)) / 2, each linearly interpolated between the two
    samples around the crossing (crossings of one branch averaged), their difference
    divided by the raw output range max(y) - min(y). Per cycle; the thesis then averages
    the inner cycles (inner_mean). Returns nan without a crossing on both branches or for
    constant y. Noise enters it undamped: on the gap (about sqrt(2) s for noise s) and on
    the range (its peaks).
    """
    x, y = finite_pairs(x, y)
    if x.size < 2:
        return math.nan
    span = float(np.max(y) - np.min(y))
    mid = 0.5 * (float(np.max(x)) + float(np.min(x)))
    if not span > 0.0:
        return math.nan
    dx = np.diff(x)
    z = x - mid
    # Segments whose ends lie on both sides of mid (or end on it), with their direction.
    cross = (z[:-1] * z[1:] <= 0.0) & (dx != 0.0)
    idx = np.flatnonzero(cross)
    if idx.size == 0:
        return math.nan
    w = (mid - x[idx]) / dx[idx]
    y_at = y[idx] + w * (y[idx + 1] - y[idx])
    up = dx[idx] > 0.0
    if not (np.any(up) and np.any(~up)):
        return math.nan
    return 100.0 * abs(float(np.mean(y_at[up])) - float(np.mean(y_at[~up]))) / span

"""Performance metrics shared by the online analyzer node and the offline bag analysis.

numpy arrays in, plain floats / dicts / dataclasses out. Definitions follow the thesis:

- Hysteresis (Section 4.3 worked example, (9.823 - 9.593) um / 19 um = 1.2 %): the largest
  vertical gap between the ascending and the descending branch of the y-x loop, as % of the
  output range. Branches are told apart by the direction of the input x, which must be the
  clean signal (reference or commanded voltage); y may be noisy. The input-axis reading of
  servovalve datasheets (largest horizontal gap, % of the input range) is given as well.
  The thesis's own reading, on raw samples at the mid input level only
  (hysteresis_mid_gap_percent), is given beside them (docs/bags.md).
- Per-cycle values are averaged over the inner cycles (Section 4.3: "the first and the last
  data is not used ... averaging is used with 5 cycle data").
- Step metrics against Table 7, frequency response by the H1 estimator (Section 4.4 chirp).
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.interpolate import Akima1DInterpolator

DB_3 = 10.0 ** (-3.0 / 20.0)  # magnitude ratio of -3 dB
MIN_BINS = 10  # fewest x bins a hysteresis branch is averaged into
SAMPLES_PER_BIN = 100  # default wanted samples per bin (noise on y averages over them)
NOISE_FLOOR = 1e-4  # noise / range below which y counts as clean (no extra averaging)


# --------------------------------------------------------------------------- hysteresis

def _finite_pairs(x, y):
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f'x and y must have the same length, got {x.size} and {y.size}')
    ok = np.isfinite(x) & np.isfinite(y)
    return x[ok], y[ok]


def _branch_masks(x):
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


def _count(name, value, least):
    if isinstance(value, bool) or int(value) != value or value < least:
        raise ValueError(f'{name} must be an integer >= {least}, got {value!r}')
    return int(value)


def _grid_points(grid_points):
    return _count('grid_points', grid_points, 2)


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
    grid_points = _grid_points(grid_points)
    samples_per_bin = _count('samples_per_bin', samples_per_bin, 1)
    if not noisy:
        samples_per_bin = 1
    asc, desc = _branch_masks(x)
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
    x, y = _finite_pairs(x, y)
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
    x, y = _finite_pairs(x, y)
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
    x, y = _finite_pairs(x, y)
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


# ------------------------------------------------------------------- simple comparisons

def tracking_errors(ref, y):
    """Return ``(max_abs, rms)`` of ``y - ref`` over finite pairs; (nan, nan) if none."""
    r, y = _finite_pairs(ref, y)
    if r.size == 0:
        return math.nan, math.nan
    e = y - r
    return float(np.max(np.abs(e))), float(np.sqrt(np.mean(e * e)))


def model_difference_percent(y_model, y_meas, full_stroke):
    """Return max |y_model - y_meas| as % of ``full_stroke`` (Section 4.2: 1.25/80 um = 1.6 %)."""
    full_stroke = float(full_stroke)
    if not (math.isfinite(full_stroke) and full_stroke > 0.0):
        raise ValueError(f'full_stroke must be finite and > 0, got {full_stroke!r}')
    m, y = _finite_pairs(y_model, y_meas)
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


# ------------------------------------------------------------------------- cycle analysis

@dataclass(frozen=True)
class CycleResult:
    """Metrics of one complete cycle.

    ``t_start``/``t_end`` (s) are the nominal cycle bounds ``t0 + index*period`` and
    ``t0 + (index + 1)*period``; hysteresis values in %, errors and ``peak_to_peak`` (of y)
    in the unit of y; tracking errors are nan when no reference was given.
    """

    index: int
    t_start: float
    t_end: float
    hysteresis_percent: float
    hysteresis_input_axis_percent: float
    max_tracking_error: float
    rms_tracking_error: float
    peak_to_peak: float
    n_samples: int
    # Section 4.3's reading on raw samples (hysteresis_mid_gap_percent), docs/bags.md.
    hysteresis_thesis_percent: float = math.nan


def _cycle_is_complete(t, t_start, t_end):
    """Return True when the samples reach both cycle bounds within 1.5 mean sample spacings.

    This is what lets a cycle that was cut off at the start or at the end of a record (or
    by finish()) be dropped instead of reported with a distorted loop.
    """
    n = t.size
    if n < 2:
        return False
    lo = float(np.min(t))
    hi = float(np.max(t))
    tol = 1.5 * (hi - lo) / (n - 1)
    return tol > 0.0 and lo <= t_start + tol and hi >= t_end - tol


def _cycle_result(index, t_start, t_end, t, x, y, r, grid_points, samples_per_bin):
    x = np.array(x, dtype=float)
    y = np.array(y, dtype=float)
    r = np.array(r, dtype=float)
    finite_y = y[np.isfinite(y)]
    max_e, rms_e = tracking_errors(r, y)
    return CycleResult(
        index=int(index), t_start=float(t_start), t_end=float(t_end),
        hysteresis_percent=hysteresis_percent(x, y, grid_points, samples_per_bin),
        hysteresis_input_axis_percent=hysteresis_input_axis_percent(
            x, y, grid_points, samples_per_bin),
        max_tracking_error=max_e, rms_tracking_error=rms_e,
        peak_to_peak=float(np.ptp(finite_y)) if finite_y.size else math.nan,
        n_samples=int(t.size),
        hysteresis_thesis_percent=hysteresis_mid_gap_percent(x, y))


def _check_cycle_args(period, t0, cycles):
    period = float(period)
    if not (math.isfinite(period) and period > 0.0):
        raise ValueError(f'period must be finite and > 0, got {period!r}')
    t0 = float(t0)
    if not math.isfinite(t0):
        raise ValueError(f't0 must be finite, got {t0!r}')
    if cycles is not None:
        if isinstance(cycles, bool) or int(cycles) != cycles or cycles < 1:
            raise ValueError(f'cycles must be None or an integer >= 1, got {cycles!r}')
        cycles = int(cycles)
    return period, t0, cycles


def split_cycles(t, period, cycles=None, t0=0.0):
    """Return ``[(index, sample_indices), ...]`` for the complete cycles in ``t``.

    Sample i belongs to cycle ``floor((t[i] - t0) / period)``; samples before ``t0``, with
    non-finite time, from cycle ``cycles`` on (when given), or arriving after a sample of a
    later cycle are dropped, exactly as CycleAnalyzer drops them. A cycle is kept when its
    samples reach both of its bounds (within 1.5 mean sample spacings).
    """
    period, t0, cycles = _check_cycle_args(period, t0, cycles)
    t = np.asarray(t, dtype=float).ravel()
    k = np.full(t.size, -1, dtype=np.int64)
    fin = np.isfinite(t)
    k[fin] = np.floor((t[fin] - t0) / period).astype(np.int64)
    if t.size == 0:
        return []
    before = np.maximum.accumulate(np.concatenate(([0], k[:-1])))
    keep = k >= before
    if cycles is not None:
        keep &= k < cycles
    kept = np.flatnonzero(keep)
    out = []
    if kept.size == 0:
        return out
    starts = np.concatenate(([0], np.flatnonzero(np.diff(k[kept])) + 1))
    for group in np.split(kept, starts[1:]):
        index = int(k[group[0]])
        t_start = t0 + index * period
        if _cycle_is_complete(t[group], t_start, t_start + period):
            out.append((index, group))
    return out


def analyze_cycles(t, x, y, period, ref=None, t0=0.0, cycles=None, grid_points=200,
                   samples_per_bin=SAMPLES_PER_BIN):
    """Batch per-cycle analysis: a CycleResult for every complete cycle (see split_cycles).

    ``x`` is the clean input, ``y`` the output, ``ref`` (optional) the reference y should
    follow, all sampled at ``t`` (s); ``period`` (s) and ``t0`` (s) place the cycles.
    ``grid_points`` and ``samples_per_bin`` go to hysteresis_percent. Gives the same
    results as feeding the same samples to CycleAnalyzer.
    """
    grid_points = _grid_points(grid_points)
    samples_per_bin = _count('samples_per_bin', samples_per_bin, 1)
    t = np.asarray(t, dtype=float).ravel()
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if not t.size == x.size == y.size:
        raise ValueError('t, x and y must have the same length')
    r = np.full(t.size, math.nan) if ref is None else np.asarray(ref, dtype=float).ravel()
    if r.size != t.size:
        raise ValueError('ref must have the same length as t')
    period, t0, cycles = _check_cycle_args(period, t0, cycles)
    results = []
    for index, idx in split_cycles(t, period, cycles, t0):
        if reference_held(x[idx], r[idx]):
            break
        t_start = t0 + index * period
        results.append(_cycle_result(index, t_start, t_start + period,
                                     t[idx], x[idx], y[idx], r[idx], grid_points,
                                     samples_per_bin))
    return results


def reference_held(x, ref):
    """Return True when a cycle's reference never moves: the waveform is over and held.

    A reference generator holds its last value after its cycles; the plant's output
    after it is no cycle of the run (issue 21). The reference is ``ref`` where it has
    finite values (closed loop), else the input ``x`` (an open-loop voltage reference).
    """
    ref = np.asarray(ref, dtype=float)
    ref = ref[np.isfinite(ref)]
    if ref.size == 0:
        ref = np.asarray(x, dtype=float)
        ref = ref[np.isfinite(ref)]
    return ref.size > 1 and float(np.ptp(ref)) == 0.0


def hysteresis_per_cycle(t, x, y, period, t0=0.0, cycles=None, grid_points=200,
                         samples_per_bin=SAMPLES_PER_BIN):
    """Return hysteresis_percent of every complete cycle, in cycle order."""
    return [c.hysteresis_percent
            for c in analyze_cycles(t, x, y, period, None, t0, cycles, grid_points,
                                    samples_per_bin)]


class CycleAnalyzer:
    """Streaming per-cycle analysis in memory bounded by one cycle of samples.

    Samples go in with add() (one at a time) or add_many() (a batch); each call returns
    the cycles it completed as CycleResult. A cycle is closed when a sample of a later
    cycle arrives, or by finish() at the end of the record. Cycle membership, dropped
    samples and completeness are those of split_cycles, so the results equal
    analyze_cycles on the same data. All results so far are kept in ``results``.

    Parameters: ``period`` (s) of the reference, ``t0`` (s) the time cycle 0 starts,
    ``grid_points`` and ``samples_per_bin`` as in hysteresis_percent, ``cycles`` (optional)
    the number of cycles to analyse; later samples are ignored. Memory is one cycle of
    samples (arrays that double when full), whatever the length of the run. A complete
    cycle whose reference does not move (reference_held) ends the analysis: ``held_from``
    is its index, it and every later sample are not counted.
    """

    def __init__(self, period, t0=0.0, grid_points=200, cycles=None,
                 samples_per_bin=SAMPLES_PER_BIN):
        self._period, self._t0, self._cycles = _check_cycle_args(period, t0, cycles)
        self._grid_points = _grid_points(grid_points)
        self._samples_per_bin = _count('samples_per_bin', samples_per_bin, 1)
        self._cap = 1024
        self._t = np.empty(self._cap)
        self._x = np.empty(self._cap)
        self._y = np.empty(self._cap)
        self._r = np.empty(self._cap)
        self._n = 0
        self._k = 0
        self.results = []
        # The first cycle whose reference did not move (reference_held): the analysis
        # ends there, later samples are ignored. None while the waveform runs.
        self.held_from = None

    @property
    def period(self):
        return self._period

    @property
    def current_cycle(self):
        """Index of the cycle being filled."""
        return self._k

    def _reserve(self, n):
        if n <= self._cap:
            return
        cap = self._cap
        while cap < n:
            cap *= 2
        for name in ('_t', '_x', '_y', '_r'):
            new = np.empty(cap)
            new[:self._n] = getattr(self, name)[:self._n]
            setattr(self, name, new)
        self._cap = cap

    def _close(self):
        n = self._n
        self._n = 0
        if n == 0:
            return []
        t = self._t[:n].copy()
        t_start = self._t0 + self._k * self._period
        t_end = t_start + self._period
        if not _cycle_is_complete(t, t_start, t_end):
            return []
        if reference_held(self._x[:n], self._r[:n]):
            self.held_from = self._k
            return []
        result = _cycle_result(self._k, t_start, t_end, t, self._x[:n], self._y[:n],
                               self._r[:n], self._grid_points, self._samples_per_bin)
        self.results.append(result)
        return [result]

    def add(self, t, x, y, ref=None):
        """Add one sample (t in s); return the cycles this sample completed."""
        if not math.isfinite(t) or self.held_from is not None:
            return []
        k = math.floor((t - self._t0) / self._period)
        if k < self._k:
            return []
        done = []
        if k > self._k:
            done = self._close()
            self._k = k
        if self._cycles is not None and k >= self._cycles:
            return done
        n = self._n
        if n == self._cap:
            self._reserve(n + 1)
        self._t[n] = t
        self._x[n] = x
        self._y[n] = y
        self._r[n] = math.nan if ref is None else ref
        self._n = n + 1
        return done

    def add_many(self, t, x, y, ref=None):
        """Add a batch of samples (arrays of equal length); return the cycles completed."""
        t = np.asarray(t, dtype=float).ravel()
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if not t.size == x.size == y.size:
            raise ValueError('t, x and y must have the same length')
        if ref is None:
            r = np.full(t.size, math.nan)
        else:
            r = np.asarray(ref, dtype=float).ravel()
            if r.size != t.size:
                raise ValueError('ref must have the same length as t')
        if t.size == 0 or self.held_from is not None:
            return []
        k = np.full(t.size, -1, dtype=np.int64)
        fin = np.isfinite(t)
        k[fin] = np.floor((t[fin] - self._t0) / self._period).astype(np.int64)
        before = np.maximum.accumulate(np.concatenate(([self._k], k[:-1])))
        kept = np.flatnonzero(k >= before)
        done = []
        if kept.size == 0:
            return done
        starts = np.concatenate(([0], np.flatnonzero(np.diff(k[kept])) + 1))
        for group in np.split(kept, starts[1:]):
            index = int(k[group[0]])
            if index > self._k:
                done += self._close()
                self._k = index
                if self.held_from is not None:
                    break
            if self._cycles is not None and index >= self._cycles:
                continue
            n0 = self._n
            n1 = n0 + group.size
            self._reserve(n1)
            self._t[n0:n1] = t[group]
            self._x[n0:n1] = x[group]
            self._y[n0:n1] = y[group]
            self._r[n0:n1] = r[group]
            self._n = n1
        return done

    def finish(self):
        """Close the cycle being filled; return it if it is complete, else nothing.

        Samples of that cycle arriving afterwards are dropped.
        """
        done = self._close()
        self._k += 1
        return done


# --------------------------------------------------------------------------- step response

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
    t, y = _finite_pairs(t, y)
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


# ---------------------------------------------------------------------- frequency response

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

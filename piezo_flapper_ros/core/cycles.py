"""Per-cycle figures of a periodic run, in one pass (CycleAnalyzer) or on whole arrays.

Per-cycle values are averaged over the inner cycles (Section 4.3: "the first and the
last data is not used ... averaging is used with 5 cycle data"; comparisons.inner_mean).
The online analyzer node and the offline bag analysis share CycleAnalyzer.
"""

from dataclasses import dataclass
import math

import numpy as np

from .comparisons import tracking_errors
from .hysteresis import (check_count, check_grid_points, hysteresis_input_axis_percent,
                         hysteresis_mid_gap_percent, hysteresis_percent, SAMPLES_PER_BIN)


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
    grid_points = check_grid_points(grid_points)
    samples_per_bin = check_count('samples_per_bin', samples_per_bin, 1)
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
        self._grid_points = check_grid_points(grid_points)
        self._samples_per_bin = check_count('samples_per_bin', samples_per_bin, 1)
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

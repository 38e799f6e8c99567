"""Samples made from a bag's topics as the hysteresis_analyzer node makes them.

SamplePairer joins measurement, input and reference by identical header stamp (never
by log time); Decimator keeps a bounded, evenly strided share of a stream for plots.
"""

from collections import deque
import math

import numpy as np


class SamplePairer:
    """Join measurement, input and reference by identical stamp, in stamp order.

    The hysteresis_analyzer node keeps dicts keyed by stamp; here each topic is a queue
    (one publisher per topic delivers its stamps in order), so the join is a merge that
    waits until every stream it needs has reached a stamp, whatever the order the topics
    were interleaved in the bag. ``emit(t_ns, x, y, r)`` gets each sample: x the input,
    y the output, r the displacement reference (nan if there is none).
    """

    def __init__(self, input_signal, emit, has_reference=True, has_drive=True):
        self.input = input_signal
        self.emit = emit
        self.m = deque()
        self.r = deque()
        self.d = deque()
        self.m_last = self.r_last = self.d_last = -1
        self.r_ended = not has_reference
        self.d_ended = not has_drive
        self.duplicates = 0
        self.unpaired = 0
        self.refused = 0

    def measurement(self, t_ns, y, v):
        if t_ns <= self.m_last:
            self.duplicates += 1
            return
        self.m_last = t_ns
        if math.isfinite(y):
            self.m.append((t_ns, y, v))
            self._drain()

    def reference(self, t_ns, position, effort):
        if t_ns <= self.r_last:
            self.duplicates += 1
            return
        self.r_last = t_ns
        self.r.append((t_ns, position, effort))
        self._drain()

    def drive(self, t_ns, effort):
        if t_ns <= self.d_last:
            self.duplicates += 1
            return
        self.d_last = t_ns
        self.d.append((t_ns, effort))
        self._drain()

    def finish(self):
        self.r_ended = self.d_ended = True
        self._drain()

    def _drain(self):
        m, r, d = self.m, self.r, self.d
        by_drive = self.input == 'drive'
        while m:
            t, y, v = m[0]
            if self.r_last < t and not self.r_ended:
                return
            if by_drive and self.d_last < t and not self.d_ended:
                return
            m.popleft()
            while r and r[0][0] < t:
                r.popleft()
            pos = eff = math.nan
            if r and r[0][0] == t:
                _, pos, eff = r.popleft()
            if self.input == 'reference':
                x = pos if math.isfinite(pos) else eff
            elif by_drive:
                while d and d[0][0] < t:
                    d.popleft()
                if not (d and d[0][0] == t):
                    self.unpaired += 1
                    continue
                x = d.popleft()[1]
            else:
                x = v
            if math.isfinite(x):
                self.emit(t, x, y, pos)
            else:
                self.unpaired += 1


class Decimator:
    """Keep at most about ``points`` evenly strided rows of a stream of unknown length."""

    def __init__(self, points):
        self.points = int(points)
        self.stride = 1
        self.n = 0
        self.rows = []

    def add(self, row):
        if self.n % self.stride == 0:
            self.rows.append(row)
            if len(self.rows) >= 2 * self.points:
                self.rows = self.rows[::2]
                self.stride *= 2
        self.n += 1

    def array(self, columns):
        if not self.rows:
            return np.empty((0, columns))
        return np.asarray(self.rows, dtype=float)

"""Bouc-Wen hysteresis of the piezo stack (thesis Eq. 3.15/3.16), integrated in the input.

    y = d·V − h
    dh = A·dV − B·|dV|·h·|h|^(n−1) − C·dV·|h|^n

The model is rate-independent, so it is integrated along the voltage path, never with a
time step. For n = 1 a stretch on which sgn(dV) = s and sgn(h) = r stay fixed is linear
in h, with the exact solution h(u) = h∞ + (h0 − h∞)·e^(−k·u), u = |ΔV|, k = B + s·r·C,
h∞ = s·A/k; a step is split where h crosses zero. That makes every step exact, so any
split of the same voltage path gives the same state (up to rounding). For n ≠ 1 a
fixed-step RK4 in u is used, each sub-step 1/100 of the input scale on which h relaxes.

Units: V in volts, h and y in metres, A and d in m/V; for n = 1, B and C are in 1/V
(Table 12 gives A and d in µm/V for h in µm; B and C keep their numbers in SI). For
general n, B and C are in 1/(V·m^(n−1)).
"""

from dataclasses import dataclass
from functools import cached_property
import math

from . import thesis


@dataclass(frozen=True)
class BoucWenParams:
    """Bouc-Wen parameters (defaults: thesis Table 12, d converted from µm/V to m/V)."""

    A: float = thesis.BW_TABLE12['A']
    B: float = thesis.BW_TABLE12['B']
    C: float = thesis.BW_TABLE12['C']
    d: float = thesis.BW_TABLE12['d']
    n: float = thesis.BW_TABLE12['n']

    def problems(self):
        """Return the reasons these parameters are unusable (empty when fine)."""
        out = []
        for name in ('A', 'B', 'C', 'd', 'n'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'{name} must be finite')
        if out:
            return out
        if self.A <= 0.0:
            out.append('A must be > 0 m/V (it sets the loop width)')
        if self.d <= 0.0:
            out.append('d must be > 0 m/V')
        if self.n < 1.0:
            out.append('n must be >= 1')
        # Both decay rates B ± C must be positive or h runs away (see docs/model.md).
        if self.B <= abs(self.C):
            out.append('B must exceed |C| so that h stays bounded (B > |C|)')
        return out

    @property
    def h_bound(self):
        """Largest |h| reachable from inside: (A/(B+C))^(1/n), in the unit of h."""
        return (self.A / (self.B + self.C)) ** (1.0 / self.n)

    @property
    def min_slope(self):
        """Smallest slope of the forward map dy/dV (m/V), reached just after a reversal.

        For n = 1 it is d − 2AB/(B+C); the inverse multiplicative structure is well posed
        only while it is positive (Rakotondrabe 2010, thesis ref. [34]).
        """
        if self.n == 1.0:
            return self.d - 2.0 * self.A * self.B / (self.B + self.C)
        hb = self.h_bound
        return self.d - (self.A + (self.B - self.C) * hb ** self.n)

    def invertibility_problem(self):
        """Return why the inverse compensator would be ill posed, or '' if it is fine."""
        bad = self.problems()
        if bad:
            return '; '.join(bad)
        if self.min_slope <= 0.0:
            return (f'invertibility requires d > 2AB/(B+C): d = {self.d:.6g} m/V but '
                    f'2AB/(B+C) = {self.d - self.min_slope:.6g} m/V')
        return ''

    @cached_property
    def _exact_n1(self):
        # h_step's n = 1 coefficients, made once per set: k = B + s·r·C and h∞ = s·A/k for
        # r == s and r != s, each for s = +1 and s = -1, as h_step's loop computes them.
        if self.n != 1.0:
            return None
        k_same, k_opp = self.B + 1.0 * self.C, self.B + -1.0 * self.C
        if k_same == 0.0 or k_opp == 0.0:
            return None     # the loop raises where it divides: let it
        return (k_same, -k_same, 1.0 * self.A / k_same, -1.0 * self.A / k_same,
                k_opp, -k_opp, 1.0 * self.A / k_opp, -1.0 * self.A / k_opp)

    def scaled_hysteresis(self, factor):
        """Return the same model with the loop width scaled by `factor` (A -> factor·A)."""
        return BoucWenParams(self.A * factor, self.B, self.C, self.d, self.n)


# Table 15: the per-frequency sets as named alternatives (d and n from Table 12).
NAMED_SETS = {'table12': BoucWenParams()}
for _name, _row in thesis.BW_TABLE15.items():
    NAMED_SETS['table15_' + _name] = BoucWenParams(_row['A'] * thesis.UM, _row['B'], _row['C'])


def h_step(p, h0, dv):
    """Return the hysteresis state after the input moves by dv from state h0 (exact, n = 1)."""
    if dv == 0.0:
        return h0
    try:
        c = p._exact_n1
    except AttributeError:      # a parameter object other than BoucWenParams
        c = None
    if c is None:
        return _h_step_loop(p, h0, dv)
    # _h_step_loop unrolled (it crosses zero at most once) with its coefficients made
    # once per set: the same operations on the same operands, so the same bits, faster
    # (the plant calls this 10 times per 10 kHz step; test_bouc_wen checks the bits).
    k_same, nk_same, hp_same, hn_same, k_opp, nk_opp, hp_opp, hn_opp = c
    if dv > 0.0:
        if h0 < 0.0:
            u0 = math.log1p(-h0 / hp_opp) / k_opp
            if u0 < dv:
                return hp_same + (0.0 - hp_same) * math.exp(nk_same * (dv - u0))
            return hp_opp + (h0 - hp_opp) * math.exp(nk_opp * dv)
        return hp_same + (h0 - hp_same) * math.exp(nk_same * dv)
    if dv < 0.0:
        u = -dv
        if h0 > 0.0:
            u0 = math.log1p(-h0 / hn_opp) / k_opp
            if u0 < u:
                return hn_same + (0.0 - hn_same) * math.exp(nk_same * (u - u0))
            return hn_opp + (h0 - hn_opp) * math.exp(nk_opp * u)
        return hn_same + (h0 - hn_same) * math.exp(nk_same * u)
    return h0       # dv is nan: no move


def _h_step_loop(p, h0, dv):
    # The step as first written, for n != 1 and degenerate sets, and h_step's reference.
    if p.n != 1.0:
        return _h_step_general(p, h0, dv)
    s = 1.0 if dv > 0.0 else -1.0
    u = abs(dv)
    while u > 0.0:
        r = 1.0 if h0 > 0.0 else (-1.0 if h0 < 0.0 else s)
        k = p.B + s * r * p.C
        h_inf = s * p.A / k
        if r != s:
            # h runs toward zero: find where it gets there, integrate past it with r = s.
            u0 = math.log1p(-h0 / h_inf) / k
            if u0 < u:
                h0 = 0.0
                u -= u0
                continue
        return h_inf + (h0 - h_inf) * math.exp(-k * u)
    return h0


def _h_step_general(p, h0, dv):
    s = 1.0 if dv > 0.0 else -1.0
    u = abs(dv)

    def f(h):
        return s * p.A - p.B * h * abs(h) ** (p.n - 1.0) - s * p.C * abs(h) ** p.n

    # Sub-steps small next to the input scale on which h relaxes: 1/|df/dh|, with
    # |df/dh| <= n·(B + |C|)·|h|^(n-1). For n = 1 that is 1/(B + |C|); for n != 1, B and C
    # carry a unit of h^(1-n), so the bound must include the |h| scale (not B + |C| alone).
    h_scale = max(abs(h0), p.h_bound)
    rate = p.n * (p.B + abs(p.C)) * h_scale ** (p.n - 1.0)
    steps = max(1, int(math.ceil(u * rate * 100.0)))
    du = u / steps
    h = h0
    for _ in range(steps):
        k1 = f(h)
        k2 = f(h + 0.5 * du * k1)
        k3 = f(h + 0.5 * du * k2)
        k4 = f(h + du * k3)
        h += du * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    return h


def slope_dh_dv(p, h, direction):
    """dh/dV at state h when the input moves in `direction` (+1 or −1)."""
    s = 1.0 if direction >= 0.0 else -1.0
    return p.A - s * p.B * h * abs(h) ** (p.n - 1.0) - p.C * abs(h) ** p.n


class BoucWen:
    """Stateful Bouc-Wen element: feed it voltages, read the displacement y = d·V − h."""

    def __init__(self, params=None, v0=0.0, h0=0.0):
        self.params = params or BoucWenParams()
        bad = self.params.problems()
        if bad:
            raise ValueError('Bouc-Wen parameters: ' + '; '.join(bad))
        self.v = float(v0)
        self.h = float(h0)

    def set_params(self, params):
        """Change parameters keeping the state (a live change must not jump the output)."""
        bad = params.problems()
        if bad:
            raise ValueError('Bouc-Wen parameters: ' + '; '.join(bad))
        self.params = params

    def reset(self, v0=0.0, h0=0.0):
        self.v = float(v0)
        self.h = float(h0)

    def step(self, v):
        """Move the input to v (volts) and return the output y (metres)."""
        self.h = h_step(self.params, self.h, v - self.v)
        self.v = v
        return self.params.d * v - self.h

    @property
    def y(self):
        return self.params.d * self.v - self.h

    def simulate(self, voltages):
        """Return the outputs for a sequence of voltages (state carried over)."""
        out = []
        for v in voltages:
            out.append(self.step(float(v)))
        return out

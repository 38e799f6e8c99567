"""Rate-dependent Bouc-Wen: the loop width follows the input rate (Table 15, Section 4.2).

The thesis fitted one (A, B, C) set per test frequency (Table 15, 0.05-1 Hz, sine and
triangle, 0-150 V) and reports hysteresis growing with frequency (10.3-15.0 %). Those
sets cannot be used as they are: they list no d, and with Table 12's d their own loops
span 13.5-24.3 % (docs/model.md) and six of eight are not invertible. So the law here
keeps Table 12's loop shape (B, C, d, n = 1) and scales A with the rate:

    H(f) = H_ref + s·log10(f / f_ref)          least squares on Table 15's 8 reported values
    A(f) = g(H(f))·A_0,  g(H) = H·d·S / (G + H·R)

For n = 1, scaling A by g scales h by exactly g (dh = A·dV − B·|dV|·h − C·dV·|h| is
homogeneous in (A, h)), so on the 0-S V quasi-static loop of the base set, with branch
gap G and h rise R (both at g = 1), the hysteresis share of y = d·V − g·h is
g·G/(d·S − g·R); g(H) is its exact inverse.

The plant does not know the reference, so f is an equivalent frequency from the input
alone: the mean |dV/dt| over about one cycle of travel, divided by 2·S (a 0-S V sine or
triangle at f has mean |dV/dt| = 2·S·f, so f_eq = f in the Table 15 tests). It is a rate
law (V/s), the form of the rate-dependent hysteresis literature (e.g. Ang, Khosla and
Riviere, IEEE/ASME Trans. Mechatronics 12(2), 2007): a smaller stroke at the same
frequency is a lower rate.
"""

from dataclasses import dataclass
import functools
import math

import numpy as np

from . import thesis
from .bouc_wen import BoucWenParams, h_step

# Section 4.2: the 0-7.5 V supply through the gain-20 amplifier, 0-150 V at the stack.
TABLE15_STROKE_V = thesis.AMP_INPUT_MAX_V * thesis.AMP_GAIN


def table15_points():
    """Return (frequencies in Hz, reported hysteresis in %) of Table 15's 8 rows."""
    f, hys = [], []
    for name, row in thesis.BW_TABLE15.items():
        f.append(float(name.split('Hz')[0]))
        hys.append(row['hys_percent'])
    return np.array(f), np.array(hys)


def fit_log_law(ref_hz=1.0):
    """Least-squares (H_ref %, slope % per decade) of hysteresis on log10(f / ref_hz)."""
    f, hys = table15_points()
    x = np.log10(f / ref_hz)
    slope, intercept = np.polyfit(x, hys, 1)
    return float(intercept), float(slope)


_FIT = fit_log_law(1.0)


@dataclass(frozen=True)
class RateLaw:
    """Parameters of the rate law (defaults: fitted to Table 15, see module docstring)."""

    # Least squares on Table 15's 8 rows: 14.17 % at 1 Hz, +2.25 % per decade.
    hys_ref_percent: float = _FIT[0]
    slope_percent_per_decade: float = _FIT[1]
    ref_hz: float = 1.0
    # Section 4.2: Table 15 was measured on 0-150 V; rates are normalised by that stroke.
    stroke_v: float = TABLE15_STROKE_V
    # Section 4.2: creep shows below 0.01 Hz [34], outside a rate-only Bouc-Wen law.
    f_min_hz: float = 0.01
    # Section 4.5: the prototype's frequency range of interest ends at 100 Hz; no
    # extrapolation beyond it.
    f_max_hz: float = 100.0
    # Rate window: the forgetting length in volts of travel (2·stroke = one full cycle).
    window_cycles: float = 1.0

    def problems(self, base=None):
        """Return the reasons this law is unusable with the base set (empty when fine)."""
        out = []
        for name in ('hys_ref_percent', 'slope_percent_per_decade', 'ref_hz', 'stroke_v',
                     'f_min_hz', 'f_max_hz', 'window_cycles'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'rate law: {name} must be finite')
        if out:
            return out
        for name in ('ref_hz', 'stroke_v', 'f_min_hz', 'window_cycles'):
            if getattr(self, name) <= 0.0:
                out.append(f'rate law: {name} must be > 0')
        if not self.f_max_hz > self.f_min_hz > 0.0:
            out.append('rate law: need 0 < f_min_hz < f_max_hz')
            return out
        lo, hi = sorted((self.hysteresis_percent(self.f_min_hz),
                         self.hysteresis_percent(self.f_max_hz)))
        if not 0.0 < lo:
            out.append(f'rate law: hysteresis must stay > 0 % (it reaches {lo:.3g} %)')
        if base is not None and not out and not base.problems() and base.n == 1.0:
            g_hi = factor_for(base, hi, self.stroke_v)
            if not (math.isfinite(g_hi) and g_hi > 0.0):
                out.append(f'rate law: {hi:.3g} % hysteresis is out of reach of the base set')
            else:
                bad = base.scaled_hysteresis(g_hi).invertibility_problem()
                if bad:
                    out.append(f'rate law at {self.f_max_hz:g} Hz: {bad}')
        return out

    def hysteresis_percent(self, f_hz):
        """Target open-loop hysteresis (%) at equivalent frequency f_hz (clamped)."""
        f = min(max(f_hz, self.f_min_hz), self.f_max_hz)
        return self.hys_ref_percent + self.slope_percent_per_decade * math.log10(f / self.ref_hz)


@functools.lru_cache(maxsize=64)
def base_loop(base, stroke_v, points=3001):
    """Return (G, R) in m for the quasi-static 0-stroke_v loop of `base` (n = 1).

    G: largest gap between the descending and ascending branches of h; R: h at the top
    of the loop minus h at its bottom. Two cycles are run so the loop is the periodic one.
    """
    v_up = np.linspace(0.0, stroke_v, points)
    h = 0.0
    v = 0.0
    up = down = None
    for _ in range(2):
        up = np.empty(points)
        for i, vi in enumerate(v_up):
            h = h_step(base, h, vi - v)
            v = vi
            up[i] = h
        down = np.empty(points)
        for i, vi in enumerate(v_up[::-1]):
            h = h_step(base, h, vi - v)
            v = vi
            down[i] = h
    down = down[::-1]
    return float(np.max(np.abs(down - up))), float(up[-1] - up[0])


def hysteresis_of_factor(base, g, stroke_v):
    """Hysteresis (%) of y = d·V − g·h on the quasi-static 0-stroke_v loop of `base`."""
    gap, rise = base_loop(base, stroke_v)
    return 100.0 * g * gap / (base.d * stroke_v - g * rise)


def factor_for(base, hys_percent, stroke_v):
    """A-scale factor g that gives `hys_percent` on the 0-stroke_v loop (exact for n = 1)."""
    gap, rise = base_loop(base, stroke_v)
    h = hys_percent / 100.0
    return h * base.d * stroke_v / (gap + h * rise)


class RateEstimator:
    """Causal equivalent frequency from the input alone: mean |dV/dt| / (2·stroke).

    Two sums, travel N = Σw·|ΔV| and time D = Σw·Δt, share one forgetting weight that
    decays with travel (window_cycles full cycles of 2·stroke volts each) and with time
    (1/f_min_hz), so R = N/D adapts within about one cycle at any frequency and falls to
    zero when the input stops.
    """

    def __init__(self, law):
        self.law = law
        self._travel_window = 2.0 * law.stroke_v * law.window_cycles
        self._time_window = 1.0 / law.f_min_hz
        self.reset()

    def reset(self):
        """Forget the input history (the estimate starts at f_min_hz)."""
        self.travel = 0.0
        self.time = 0.0
        self.f_eq = self.law.f_min_hz

    def update(self, travel, dt):
        """Add `travel` volts of |ΔV| moved in dt seconds; return the equivalent frequency."""
        w = math.exp(-(travel / self._travel_window + dt / self._time_window))
        self.travel = self.travel * w + travel
        self.time = self.time * w + dt
        law = self.law
        if self.time > 0.0:
            f = self.travel / self.time / (2.0 * law.stroke_v)
            self.f_eq = min(max(f, law.f_min_hz), law.f_max_hz)
        return self.f_eq


class RateDependentBoucWen:
    """Bouc-Wen whose A follows the causal rate estimate; stepping stays exact (n = 1).

    The parameters are chosen at the start of each step from the rate seen before it and
    held during the step, so each step is the exact n = 1 solution of h_step. |h| stays
    below the largest A(f)/(B + C) the law reaches (A shrinking only makes h relax).
    """

    def __init__(self, base=None, law=None):
        self.base = base or BoucWenParams()
        self.law = law or RateLaw()
        bad = self.base.problems() + self.law.problems(self.base)
        if self.base.n != 1.0:
            bad.append('the rate law needs n = 1 (exact scaling of h with A)')
        if bad:
            raise ValueError('rate-dependent Bouc-Wen: ' + '; '.join(bad))
        self.estimator = RateEstimator(self.law)
        self._loop = base_loop(self.base, self.law.stroke_v)
        self.params = self.params_at(self.estimator.f_eq)

    def params_at(self, f_hz):
        """Return the Bouc-Wen parameters the law gives at equivalent frequency f_hz."""
        b = self.base
        gap, rise = self._loop
        h = self.law.hysteresis_percent(f_hz) / 100.0
        # factor_for, inlined: this runs once per plant step.
        g = h * b.d * self.law.stroke_v / (gap + h * rise)
        return BoucWenParams(g * b.A, b.B, b.C, b.d, b.n)

    @property
    def h_bound(self):
        """Largest |h| the law allows: the bound of the widest set (at f_max_hz)."""
        return max(self.params_at(self.law.f_min_hz).h_bound,
                   self.params_at(self.law.f_max_hz).h_bound)

    def reset(self):
        """Forget the rate history."""
        self.estimator.reset()
        self.params = self.params_at(self.estimator.f_eq)

    def update(self, travel, dt):
        """Feed the last step's |ΔV| travel and length; return the parameters for the next."""
        self.params = self.params_at(self.estimator.update(travel, dt))
        return self.params

    @property
    def f_eq(self):
        """The current equivalent frequency (Hz)."""
        return self.estimator.f_eq


class RateDependentElement:
    """Stand-alone rate-dependent element: feed (time step, voltage), read y = d·V − h."""

    def __init__(self, base=None, law=None, v0=0.0):
        self.model = RateDependentBoucWen(base, law)
        self.v = float(v0)
        self.h = 0.0

    def step(self, v, dt):
        """Move the input to v (volts) over dt seconds and return y (metres)."""
        p = self.model.params
        dv = v - self.v
        self.h = h_step(p, self.h, dv)
        self.v = float(v)
        self.model.update(abs(dv), dt)
        return p.d * self.v - self.h

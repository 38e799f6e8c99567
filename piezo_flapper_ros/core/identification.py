"""Identify the Bouc-Wen stack from recorded runs (thesis 3.4.4).

The thesis fitted Table 12 (and one set per test frequency, Table 15) with a simplex search
followed by trust-region-reflective least squares in MATLAB. Here the same model is fitted
from arrays of (piezo voltage, displacement), in three stages that use its structure:

1. For n = 1 and a given d, the state h = d·V − x (x the free stroke) obeys
   dh = A·dV − B·|dV|·h − C·dV·|h|, linear in (A, B, C). Summed from the start of the run,
   h_k = h_0 + A·(V_k − V_0) − B·Σ|ΔV|·h̄ − C·ΣΔV·|h̄|: ordinary least squares on the
   running sums, whose regressors average the sensor noise instead of differencing it
   (a sensor offset is found with them, see ols_abc).
2. A 1-D search on d (a log grid, then a bounded scalar search around its best point),
   each d scored by the simulation error of its OLS model. This derivative-free stage
   stands where the thesis ran its simplex search.
3. A joint refinement of the simulation error with scipy.optimize.least_squares
   (method 'trf', bounds) in (d, A, B + C, B − C), so that B > |C| is a box bound, plus
   optionally n and a time shift between the voltage and the displacement records.
   Each run's displacement offset is removed in closed form (variable projection), so the
   optimiser sees only the model's parameters.

Displacement and stroke gain: the sensors read the nozzle point, y = g·(d·V − h) with
g = coupling × lever (PlantParams.stroke_gain). A fit of y alone sees only g·d and g·A (B
and C are unchanged by scaling h for n = 1), so g must come from elsewhere: here it is an
input (the design value by default) and the fit works on x = y/g, giving the plant's own
d and A. The compensator needs only the products, so any g used consistently with the
compensator's `stroke_gain` gives the same feedforward. Runs are assumed to start from
rest (h = 0 at the first sample), as every run of the simulator does.

The linear dynamics (mode frequency, damping ratio, static gain) are fitted in
core/dynamics_fit.py.

Internally lengths are micrometres (numbers near 1 for the optimiser); results are SI.
"""

from dataclasses import dataclass, field
import math
import time

import numpy as np

from .bouc_wen import BoucWenParams, h_step

UM = 1e-6
PARAMS = ('d', 'A', 'B', 'C', 'n')


# --------------------------------------------------------------------------- records

@dataclass(frozen=True)
class Run:
    """One record: time t (s), piezo voltage v (V), displacement y (m) at the same instants."""

    t: np.ndarray
    v: np.ndarray
    y: np.ndarray
    label: str = ''
    kind: str = ''                 # reference kind when known: sine, triangle, chirp, step
    frequency_hz: float = math.nan  # test frequency when known (else estimated)

    def __post_init__(self):
        t, v, y = (np.asarray(a, dtype=float).ravel() for a in (self.t, self.v, self.y))
        if not t.size == v.size == y.size:
            raise ValueError(f'{self.label or "run"}: t, v and y must have the same length')
        ok = np.isfinite(t) & np.isfinite(v) & np.isfinite(y)
        object.__setattr__(self, 't', t[ok])
        object.__setattr__(self, 'v', v[ok])
        object.__setattr__(self, 'y', y[ok])
        if self.t.size < 10:
            raise ValueError(f'{self.label or "run"}: fewer than 10 finite samples')

    @property
    def stroke(self):
        """Full stroke of the record, max(y) − min(y) (m)."""
        return float(np.max(self.y) - np.min(self.y))

    @property
    def test_frequency_hz(self):
        """The given frequency, or the strongest line of the voltage spectrum."""
        if math.isfinite(self.frequency_hz):
            return float(self.frequency_hz)
        return dominant_frequency_hz(self.t, self.v)


def dominant_frequency_hz(t, v):
    """Frequency (Hz) of the largest non-DC bin of the spectrum of v (uniform samples)."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    dt = float(np.median(np.diff(t)))
    spec = np.abs(np.fft.rfft(v - np.mean(v)))
    f = np.fft.rfftfreq(v.size, dt)
    return float(f[1 + int(np.argmax(spec[1:]))])


def sensor_instants(t, rate_hz, tol=1e-6):
    """Mask of the samples at which a sample-and-hold sensor at rate_hz took a new value.

    The simulator's sensors sample at whole multiples of their period (core/plant.py
    Sensor), so a 1 kHz laser in a 10 kHz run is read at t = 0, 1 ms, 2 ms, ... .
    rate_hz <= 0 keeps every sample.
    """
    t = np.asarray(t, dtype=float)
    if not rate_hz > 0.0:
        return np.ones(t.size, dtype=bool)
    phase = t * rate_hz
    # Stamps are whole nanoseconds: only rounding separates an instant from k/rate.
    return np.abs(phase - np.round(phase)) < tol + 1e-12 * np.abs(phase)


# --------------------------------------------------------------- fast Bouc-Wen path

def hysteresis_path(p, v, h0=0.0):
    """Return the Bouc-Wen state h at every voltage of the path v, from h0 at v[0].

    Same units as p (h in the unit A·V is in). For n = 1 this is bouc_wen.h_step's exact
    solution written out in one loop (the identification evaluates it thousands of times);
    for n != 1 it calls h_step.
    """
    v = np.asarray(v, dtype=float).ravel()
    out = np.empty(v.size)
    if v.size == 0:
        return out
    if p.n != 1.0:
        h = float(h0)
        prev = float(v[0])
        for i, vi in enumerate(v.tolist()):
            h = h_step(p, h, vi - prev)
            prev = vi
            out[i] = h
        return out
    a, b, c = float(p.A), float(p.B), float(p.C)
    exp, log1p = math.exp, math.log1p
    # Per direction s and sign r of h: rate k = B + s·r·C and target h_inf = s·A/k.
    k_same, k_opp = b + c, b - c          # r == s, r != s
    hi_same, hi_opp = a / k_same, a / k_opp
    h = float(h0)
    prev = float(v[0])
    for i, vi in enumerate(v.tolist()):
        dv = vi - prev
        prev = vi
        if dv != 0.0:
            if dv > 0.0:
                u = dv
                if h < 0.0:
                    # Toward zero at rate B − C; past zero continue on the same branch.
                    u0 = log1p(-h / hi_opp) / k_opp
                    if u0 < u:
                        u -= u0
                        h = hi_same - hi_same * exp(-k_same * u)
                    else:
                        h = hi_opp + (h - hi_opp) * exp(-k_opp * u)
                else:
                    h = hi_same + (h - hi_same) * exp(-k_same * u)
            else:
                u = -dv
                if h > 0.0:
                    u0 = log1p(h / hi_opp) / k_opp
                    if u0 < u:
                        u -= u0
                        h = -hi_same + hi_same * exp(-k_same * u)
                    else:
                        h = -hi_opp + (h + hi_opp) * exp(-k_opp * u)
                else:
                    h = -hi_same + (h + hi_same) * exp(-k_same * u)
        out[i] = h
    return out


def model_stroke(p, v, h0=0.0):
    """Free stroke x = d·V − h along the voltage path v (unit of p's d·V)."""
    v = np.asarray(v, dtype=float)
    return p.d * v - hysteresis_path(p, v, h0)


# ------------------------------------------------------------------- stage 1: OLS

def _sums(v, h):
    """Return the running sums of the n = 1 update along a path (h̄: step means).

    Returns (V − V_0, Σ|ΔV|·h̄, ΣΔV·|h̄|, Σ|ΔV|, ΣΔV·sgn h̄).
    """
    dv = np.diff(v)
    hm = 0.5 * (h[1:] + h[:-1])
    z = np.zeros(1)

    def run(q):
        return np.concatenate((z, np.cumsum(q)))

    return (v - v[0], run(np.abs(dv) * hm), run(dv * np.abs(hm)), run(np.abs(dv)),
            run(dv * np.sign(hm)))


def ols_abc(paths, d, iterations=10):
    """Least-squares (A, B, C) for n = 1 at a fixed d, and each path's offset in h.

    ``paths``: (v, x) pairs, voltage and free stroke, one per run (units follow x). For
    each run h = d·v − x − c with an unknown constant c (the sensor's zero). Summed from
    the start, h_k = h_0 + A·(v_k − v_0) − B·Σ|Δv|·h̄ − C·Σ Δv·|h̄| is linear in (h_0, A,
    B, C). An error δ in c adds δ to h, B·δ·Σ|Δv| and (to first order) C·δ·ΣΔv·sgn h̄
    to the sums: one column of each per run measures them and c is corrected by
    δ = (B·δ)/B, a Gauss-Newton step, repeated until c settles. Returns
    (A, B, C, [c per run]).
    """
    paths = [(np.asarray(v, dtype=float), np.asarray(x, dtype=float)) for v, x in paths]
    offsets = [0.0] * len(paths)
    n_runs = len(paths)
    tol = 1e-10 * max(float(np.ptp(x)) for _, x in paths)
    a = b = c = 0.0
    for _ in range(iterations):
        blocks, rhs = [], []
        for i, (v, x) in enumerate(paths):
            h = d * v - x - offsets[i]
            x1, s_h, s_abs, s_v, s_sgn = _sums(v, h)
            own = np.zeros((v.size, 3 * n_runs))
            own[:, 3 * i] = 1.0
            own[:, 3 * i + 1] = s_v
            own[:, 3 * i + 2] = s_sgn
            blocks.append(np.column_stack((x1, -s_h, -s_abs, own)))
            rhs.append(h)
        m = np.vstack(blocks)
        scale = np.max(np.abs(m), axis=0)
        scale[scale == 0.0] = 1.0
        coef, *_ = np.linalg.lstsq(m / scale, np.concatenate(rhs), rcond=None)
        coef = coef / scale
        a, b, c = (float(q) for q in coef[:3])
        if not b > 0.0:
            break
        steps = [float(coef[4 + 3 * i]) / b for i in range(n_runs)]
        offsets = [o + s for o, s in zip(offsets, steps)]
        if max(abs(s) for s in steps) <= tol:
            break
    return a, b, c, offsets


# ---------------------------------------------------------------- results

@dataclass
class BoucWenFit:
    """A Bouc-Wen fit: SI parameters, their standard errors and how well the model fits.

    params are the plant's own (free-stroke) values: d and A in m/V, B and C in 1/V for
    n = 1 (1/(V·m^(n−1)) otherwise). stderr holds one standard error per fitted name, from
    the Jacobian at the solution: s²·(JᵀJ)⁻¹ with s² = SSR/(N − p − offsets). rms_percent
    and max_percent are the simulation error as % of each run's full stroke (worst run);
    offsets_m the displacement offset removed per run (nozzle metres); delay_s the time
    by which the displacement lags the voltage record (negative: it leads).
    """

    params: BoucWenParams
    stroke_gain: float
    stderr: dict
    delay_s: float
    rms_percent: float
    max_percent: float
    rms_m: float
    offsets_m: list
    labels: list
    n_samples: int
    evaluations: int
    seconds: float
    success: bool
    message: str
    ols_start: dict = field(default_factory=dict)
    per_run: list = field(default_factory=list)

    @property
    def invertibility_margin(self):
        """Return d − 2AB/(B+C) (m/V, n = 1), the smallest forward slope; must be > 0."""
        return self.params.min_slope

    @property
    def relative_stderr(self):
        """Standard error over |value| per parameter."""
        out = {}
        for k, s in self.stderr.items():
            value = self.delay_s if k == 'delay_s' else getattr(self.params, k)
            out[k] = s / abs(value) if value else math.inf
        return out

    def summary(self):
        """Plain dict for reports (SI values, % figures)."""
        p = self.params
        return {'d': p.d, 'A': p.A, 'B': p.B, 'C': p.C, 'n': p.n, 'delay_s': self.delay_s,
                'stderr': dict(self.stderr),
                'relative_stderr_percent': {k: 100.0 * v
                                            for k, v in self.relative_stderr.items()},
                'stroke_gain': self.stroke_gain,
                'invertibility_margin_m_per_v': self.invertibility_margin,
                'invertible': self.invertibility_margin > 0.0,
                'rms_percent_of_stroke': self.rms_percent,
                'max_percent_of_stroke': self.max_percent, 'rms_m': self.rms_m,
                'offsets_m': list(self.offsets_m), 'runs': list(self.labels),
                'per_run': list(self.per_run), 'samples': self.n_samples,
                'evaluations': self.evaluations, 'seconds': self.seconds,
                'success': self.success, 'message': self.message,
                'ols_start': dict(self.ols_start)}


# ------------------------------------------------------------ fit and evaluation

def shifted_voltage(run, delay_s):
    """Return the voltage record moved later by delay_s: v(t − delay), interpolated."""
    if delay_s == 0.0:
        return run.v
    return np.interp(run.t - delay_s, run.t, run.v)


class _Problem:
    """Runs as free stroke (µm) and the simulation residual of parameters (µm).

    The refined vector phi = (d, A, B + C, B − C[, n][, delay]) keeps B > |C| a box
    bound; each run's offset is removed in closed form (its mean residual).
    """

    def __init__(self, runs, stroke_gain, fit_offset, fit_n, fit_delay):
        self.runs = runs
        self.x = [r.y / stroke_gain / UM for r in runs]
        self.fit_offset = fit_offset
        self.fit_n = fit_n
        self.fit_delay = fit_delay
        self.evaluations = 0

    def unpack(self, phi):
        d, a, kp, km = phi[:4]
        i = 4
        n = 1.0
        if self.fit_n:
            n = float(phi[i])
            i += 1
        delay = float(phi[i]) if self.fit_delay else 0.0
        return BoucWenParams(A=a, B=0.5 * (kp + km), C=0.5 * (kp - km), d=d, n=n), delay

    def parts(self, p, delay=0.0):
        """Model minus measurement per run (µm, free stroke), offsets not removed."""
        self.evaluations += 1
        return [model_stroke(p, shifted_voltage(r, delay)) - x
                for r, x in zip(self.runs, self.x)]

    def vector(self, p, delay=0.0):
        """Return the residual vector and the offsets removed from each run (µm)."""
        parts = self.parts(p, delay)
        offsets = [float(np.mean(q)) if self.fit_offset else 0.0 for q in parts]
        return np.concatenate([q - o for q, o in zip(parts, offsets)]), offsets


def _valid_start(a, b, c, d):
    """Clip an OLS start into the admissible region (A > 0, B > |C|), n = 1."""
    a = max(a, 1e-3 * d)
    b = max(b, 1e-4)
    c = float(np.clip(c, -0.9 * b, 0.9 * b))
    return BoucWenParams(A=a, B=b, C=c, d=d, n=1.0)


def fit_bouc_wen(runs, stroke_gain, fit_n=False, fit_offset=True, fit_delay=True,
                 d_bounds=None, max_nfev=200):
    """Fit one Bouc-Wen set (d, A, B, C and optionally n) to one or more runs.

    ``runs``: Run records of open-loop voltage-driven tests (v in V, y in m at the nozzle);
    ``stroke_gain``: nozzle metres per metre of free stroke (see the module doc).
    ``fit_offset``: remove a constant displacement offset per run (a laser's zero is
    arbitrary). ``fit_delay``: fit one time shift between the voltage and the displacement
    records (sensor latency, or the mode's response to a stepwise drive, which at a
    1 kHz drive leads the sampled voltage by about 0.14 ms; docs/identification.md).
    ``d_bounds`` (m/V): search range of the 1-D stage (default from the data).
    Returns a BoucWenFit with SI parameters.
    """
    from scipy import optimize   # here: the nodes import this module and never fit
    runs = list(runs)
    if not runs:
        raise ValueError('no runs to fit')
    if not (stroke_gain > 0.0 and math.isfinite(stroke_gain)):
        raise ValueError('stroke_gain must be a positive finite number')
    start = time.perf_counter()
    prob = _Problem(runs, stroke_gain, fit_offset, fit_n, fit_delay)
    v_span = float(np.ptp(np.concatenate([r.v for r in runs])))
    if v_span <= 0.0:
        raise ValueError('the voltage does not move: nothing to identify')
    chord = float(np.ptp(np.concatenate(prob.x))) / v_span
    if d_bounds is None:
        lo, hi = 0.5 * chord, 3.0 * chord
    else:
        lo, hi = d_bounds[0] / UM, d_bounds[1] / UM
    paths = [(r.v, x) for r, x in zip(runs, prob.x)]

    def ols_model(d):
        return _valid_start(*ols_abc(paths, d)[:3], d)

    def sim_cost(d):
        r, _ = prob.vector(ols_model(d))
        return float(np.dot(r, r))

    # Stage 2: the simulation error of the OLS model as a function of d alone. It has a
    # sharp valley at the right d and can be ragged far from it: a coarse grid first,
    # then a bounded scalar search between the grid points around the best one.
    grid = np.geomspace(lo, hi, 25)
    costs = [sim_cost(d) for d in grid]
    i = int(np.argmin(costs))
    best = optimize.minimize_scalar(sim_cost, bounds=(grid[max(i - 1, 0)],
                                                      grid[min(i + 1, grid.size - 1)]),
                                    method='bounded', options={'xatol': 1e-5 * chord})
    d0 = float(best.x) if best.fun <= costs[i] else float(grid[i])
    p0 = ols_model(d0)
    ols_start = {'d': p0.d * UM, 'A': p0.A * UM, 'B': p0.B, 'C': p0.C}

    # Stage 3: joint refinement of the simulation error.
    phi0 = [p0.d, p0.A, p0.B + p0.C, p0.B - p0.C]
    lower = [1e-6 * chord, 1e-9 * chord, 1e-9, 1e-9]
    upper = [np.inf] * 4
    scale = [abs(q) for q in phi0]
    if fit_n:
        phi0.append(1.0)
        lower.append(1.0)
        upper.append(5.0)
        scale.append(0.1)
    if fit_delay:
        dt = max(float(np.median(np.diff(r.t))) for r in runs)
        phi0.append(0.0)
        lower.append(-2.0 * dt)
        upper.append(2.0 * dt)
        scale.append(0.1 * dt)

    def fun(phi):
        return prob.vector(*prob.unpack(phi))[0]

    sol = optimize.least_squares(fun, np.array(phi0), bounds=(lower, upper), method='trf',
                                 x_scale=np.array(scale), max_nfev=max_nfev)
    p_um, delay = prob.unpack(sol.x)
    r, offsets = prob.vector(p_um, delay)
    # Standard errors: s²(JᵀJ)⁻¹ in phi, mapped to (d, A, B, C, ...) by the linear
    # change B = (k+ + k−)/2, C = (k+ − k−)/2.
    m = sol.x.size
    dof = max(1, r.size - m - (len(runs) if fit_offset else 0))
    s2 = float(np.dot(r, r)) / dof
    t = np.eye(m)
    t[2, 2:4] = (0.5, 0.5)
    t[3, 2:4] = (0.5, -0.5)
    try:
        cov = s2 * t @ np.linalg.pinv(sol.jac.T @ sol.jac) @ t.T
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(m, math.nan)
    # µm-based units to SI: d, A scale by 1e-6; B, C by (1e6)^(n − 1) (h in µm inside).
    n = p_um.n
    bc = (1.0 / UM) ** (n - 1.0)
    params = BoucWenParams(A=p_um.A * UM, B=p_um.B * bc, C=p_um.C * bc, d=p_um.d * UM, n=n)
    stderr = {'d': se[0] * UM, 'A': se[1] * UM, 'B': se[2] * bc, 'C': se[3] * bc}
    if fit_n:
        stderr['n'] = float(se[4])
    if fit_delay:
        stderr['delay_s'] = float(se[-1])
    per_run = []
    sizes = np.cumsum([0] + [x.size for x in prob.x])
    for k, run in enumerate(runs):
        per_run.append(_error_figures(run, r[sizes[k]:sizes[k + 1]] * stroke_gain * UM))
    return BoucWenFit(params=params, stroke_gain=float(stroke_gain), stderr=stderr,
                      delay_s=delay,
                      rms_percent=max(q['rms_percent'] for q in per_run),
                      max_percent=max(q['max_percent'] for q in per_run),
                      rms_m=float(math.sqrt(np.mean(r * r))) * stroke_gain * UM,
                      offsets_m=[-o * stroke_gain * UM for o in offsets],
                      labels=[run.label for run in runs], n_samples=int(r.size),
                      evaluations=prob.evaluations,
                      seconds=time.perf_counter() - start, success=bool(sol.success),
                      message=str(sol.message), ols_start=ols_start, per_run=per_run)


def _error_figures(run, e):
    stroke = run.stroke
    rms = float(math.sqrt(np.mean(e * e)))
    peak = float(np.max(np.abs(e)))
    return {'label': run.label, 'rms_m': rms, 'max_m': peak, 'stroke_m': stroke,
            'rms_percent': 100.0 * rms / stroke, 'max_percent': 100.0 * peak / stroke,
            'frequency_hz': run.test_frequency_hz, 'kind': run.kind, 'samples': int(e.size)}


def simulation_error(params, run, stroke_gain, fit_offset=True, delay_s=0.0):
    """Simulate the run's voltage through the model; return its error figures (SI, %).

    The model's nozzle displacement is stroke_gain·(d·V − h) from rest at the first
    sample, V shifted by delay_s; with ``fit_offset`` a constant offset (the mean error)
    is removed first.
    """
    pred = stroke_gain * model_stroke(params, shifted_voltage(run, delay_s))
    e = pred - run.y
    if fit_offset:
        e = e - np.mean(e)
    return _error_figures(run, e)


# ---------------------------------------------------------- per-frequency fits

def fit_per_run(runs, stroke_gain, **kwargs):
    """One fit per run (one parameter set per test frequency, as Table 15 does)."""
    return [fit_bouc_wen([r], stroke_gain, **kwargs) for r in runs]


def drift_report(fits, runs, pooled=None):
    """How the per-run parameters move with the test frequency.

    For each parameter: the values and standard errors in frequency order, the spread
    (max − min) as % of the pooled (or mean) value, the slope per decade of frequency of
    a weighted straight-line fit and its standard error, and whether the spread exceeds
    three times the largest standard error (a drift the noise does not explain).
    """
    freqs = [r.test_frequency_hz for r in runs]
    order = np.argsort(freqs)
    names = [k for k in PARAMS if all(k in f.stderr for f in fits)]
    out = {'frequencies_hz': [float(freqs[i]) for i in order],
           'labels': [runs[i].label for i in order], 'parameters': {}}
    for k in names:
        vals = np.array([getattr(fits[i].params, k) for i in order])
        errs = np.array([fits[i].stderr[k] for i in order])
        ref = getattr(pooled.params, k) if pooled is not None else float(np.mean(vals))
        spread = float(np.ptp(vals))
        entry = {'values': vals.tolist(), 'stderr': errs.tolist(),
                 'pooled': ref if pooled is not None else None,
                 'spread_percent': 100.0 * spread / abs(ref) if ref else math.inf,
                 'significant': bool(spread > 3.0 * float(np.max(errs)))}
        lf = np.log10(np.array(out['frequencies_hz']))
        if vals.size >= 2 and np.ptp(lf) > 0.0:
            w = 1.0 / np.maximum(errs, 1e-300) ** 2
            xm = np.sum(w * lf) / np.sum(w)
            sxx = np.sum(w * (lf - xm) ** 2)
            slope = float(np.sum(w * (lf - xm) * vals) / sxx)
            entry['slope_per_decade'] = slope
            entry['slope_stderr'] = float(1.0 / math.sqrt(sxx))
        out['parameters'][k] = entry
    return out

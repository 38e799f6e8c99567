"""Fit the linear dynamics of the stack and flapper from a chirp or step run (thesis 3.7).

The mode frequency, damping ratio and static gain come from an output-error fit of one
second-order mode driven by the measured voltage (or by the Bouc-Wen stroke when a
hysteresis model is given), discretised with a first-order hold. Runs are
identification.Run records; internally lengths are micrometres, results are SI.
"""

from dataclasses import dataclass
import math

import numpy as np

from .identification import model_stroke, UM


@dataclass
class DynamicsFit:
    """Second-order mode fitted to a run: y ≈ gain·M(u) + offset, M with unit DC gain.

    u is the piezo voltage (gain in m/V: the small-signal static gain, voltage to nozzle)
    or, with a Bouc-Wen model, its nozzle stroke g·(d·V − h) (gain in m/m: 1 when the
    static part of the model is right). stderr from the Jacobian as for the Bouc-Wen fit.
    """

    mode_hz: float
    damping_ratio: float
    gain: float
    gain_unit: str
    offset_m: float
    delay_s: float
    stderr: dict
    rms_m: float
    rms_percent: float
    label: str
    success: bool
    message: str

    def summary(self):
        """Plain dict for reports."""
        return {'mode_hz': self.mode_hz, 'damping_ratio': self.damping_ratio,
                'static_gain': self.gain, 'static_gain_unit': self.gain_unit,
                'offset_m': self.offset_m, 'delay_s': self.delay_s,
                'stderr': dict(self.stderr), 'rms_m': self.rms_m,
                'rms_percent_of_stroke': self.rms_percent, 'run': self.label,
                'success': self.success, 'message': self.message}


def mode_response(u, dt, mode_hz, damping_ratio):
    """Response of ω²/(s² + 2ζωs + ω²) to samples u (first-order hold between samples)."""
    from scipy import signal
    w = 2.0 * math.pi * mode_hz
    num, den = [w * w], [1.0, 2.0 * damping_ratio * w, w * w]
    bd, ad, _ = signal.cont2discrete((num, den), dt, method='foh')
    bd = np.atleast_1d(np.squeeze(bd))
    u = np.asarray(u, dtype=float)
    # Start at rest at u[0]: filter the deviation so the initial value has no transient.
    return u[0] + signal.lfilter(bd, ad, u - u[0])


def fit_dynamics(run, bouc_wen=None, stroke_gain=1.0, mode_hz_range=None):
    """Fit mode frequency, damping ratio and static gain to a chirp or step run.

    The output-error fit y(t) ≈ K·M(u)(t − τ) + c: K and c in closed form for every
    (f_n, ζ, τ), which least_squares (trf, bounds) refines from the best point of a grid
    in f_n. τ (within ±1 sample) absorbs the voltage's path between samples, which the
    first-order hold only approximates (the amplifier's exponential approach to each new
    command). Samples must be uniform and fast enough to see the mode (below Nyquist).
    """
    from scipy import optimize
    t, v, y = run.t, run.v, run.y
    dt = float(np.median(np.diff(t)))
    if not dt > 0.0:
        raise ValueError(f'{run.label}: time stamps must increase')
    nyquist = 0.5 / dt
    if bouc_wen is not None:
        u = stroke_gain * model_stroke(bouc_wen, v)
        unit = 'm/m'
    else:
        u = v.copy()
        unit = 'm/V'
    y_um = y / UM
    lo, hi = mode_hz_range or (5.0 / (t[-1] - t[0]), 0.9 * nyquist)
    lo = max(lo, 1e-3)

    def solve(fn, zeta, delay):
        m = mode_response(np.interp(t - delay, t, u), dt, fn, zeta)
        basis = np.column_stack((m, np.ones(m.size)))
        coef, *_ = np.linalg.lstsq(basis, y_um, rcond=None)
        return basis @ coef - y_um, coef

    def fun(q):
        return solve(math.exp(q[0]), q[1], q[2] * dt)[0]

    grid = np.geomspace(lo, hi, 60)
    costs = [float(np.sum(fun((math.log(f), 0.2, 0.0)) ** 2)) for f in grid]
    f0 = float(grid[int(np.argmin(costs))])
    sol = optimize.least_squares(fun, [math.log(f0), 0.2, 0.0],
                                 bounds=([math.log(lo), 1e-4, -1.0], [math.log(hi), 5.0, 1.0]),
                                 method='trf')
    fn, zeta, delay = math.exp(sol.x[0]), float(sol.x[1]), float(sol.x[2]) * dt
    r, coef = solve(fn, zeta, delay)
    s2 = float(np.dot(r, r)) / max(1, r.size - 5)
    try:
        cov = s2 * np.linalg.pinv(sol.jac.T @ sol.jac)
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        se = np.full(3, math.nan)
    # y was fitted in µm: µm per V (or per m of stroke) back to SI.
    gain = float(coef[0]) * UM
    rms = float(math.sqrt(np.mean(r * r))) * UM
    return DynamicsFit(mode_hz=fn, damping_ratio=zeta, gain=gain, gain_unit=unit,
                       offset_m=float(coef[1]) * UM,
                       delay_s=delay,
                       stderr={'mode_hz': fn * float(se[0]), 'damping_ratio': float(se[1]),
                               'delay_s': float(se[2]) * dt},
                       rms_m=rms, rms_percent=100.0 * rms / run.stroke, label=run.label,
                       success=bool(sol.success), message=str(sol.message))

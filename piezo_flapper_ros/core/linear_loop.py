"""The PI loop linearised at the stack's local slope, discretised at the control rate.

Zero-order hold of the drive, the strain gauge read at the step instants: the plant's
discrete state-space model, the controller's and the loop's frequency responses, the
closed-loop matrix, gain and phase margins, and the figures core/tuning.py judges a
candidate (kp, ki) by (bandwidth at -3 dB and -90 degrees, margins, pole radius) at the
slopes a quasi-static loop over the design stroke meets.
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy.linalg import expm

from .bouc_wen import h_step, slope_dh_dv
from .metrics import bandwidth_3db_hz, phase_crossing_hz


def discrete_plant(plant_params, slope, rate_hz):
    """(Φ, Γ, C) of the plant linearised at stack slope dy/dV = slope (m/V), ZOH at rate_hz.

    States: amplifier output v (first order at amp_bandwidth_hz), APA tip x and its rate
    (the mode). Input: the drive command (V). Output: the strain gauge, lever·x.
    """
    p = plant_params
    wa = 2.0 * math.pi * p.amp_bandwidth_hz
    wn = 2.0 * math.pi * p.mode_hz
    a = np.array([[-wa, 0.0, 0.0],
                  [0.0, 0.0, 1.0],
                  [wn * wn * p.coupling * slope, -wn * wn, -2.0 * p.damping_ratio * wn]])
    b = np.array([wa, 0.0, 0.0])
    dt = 1.0 / rate_hz
    m = np.zeros((4, 4))
    m[:3, :3] = a * dt
    m[:3, 3] = b * dt
    e = expm(m)
    return e[:3, :3], e[:3, 3], np.array([0.0, p.lever, 0.0])


def _freq_grid(rate_hz, points=1500):
    return np.geomspace(1.0, 0.4999 * rate_hz, points)


def plant_frequency_response(plant, rate_hz, f):
    """G(e^{jωT}) of a discrete plant (Φ, Γ, C) at frequencies f (Hz)."""
    phi, gam, c = plant
    z = np.exp(2j * math.pi * np.asarray(f) / rate_hz)
    mats = z[:, None, None] * np.eye(phi.shape[0]) - phi
    rhs = np.broadcast_to(gam, (z.size, gam.size))[..., None]
    return np.linalg.solve(mats, rhs)[..., 0] @ c


def controller_response(gains, rate_hz, f):
    """C(e^{jωT}) of the PI as core/pi.py steps it: C(z) = kp + T·ki/(z − 1).

    (u_k = kp·e_k + I_k, then I_{k+1} = I_k + T·ki·e_k.)
    """
    z = np.exp(2j * math.pi * np.asarray(f) / rate_hz)
    return gains.kp + gains.ki / rate_hz / (z - 1.0)


def closed_loop_matrix(plant, gains, rate_hz):
    """State matrix of the linear closed loop, states (plant, integral)."""
    phi, gam, c = plant
    dt = 1.0 / rate_hz
    n = phi.shape[0]
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = phi - gains.kp * np.outer(gam, c)
    a[:n, n] = gam
    a[n, :n] = -dt * gains.ki * c
    a[n, n] = 1.0
    return a


def margins(f, loop):
    """Gain margin (dB) and phase margin (deg), the worst over all crossings; inf if none.

    Returns (gm_db, pm_deg, f_gain_crossover_hz, f_phase_crossover_hz) of the worst ones.
    """
    mag = np.abs(loop)
    ph = np.degrees(np.unwrap(np.angle(loop)))
    gm, f_pc = math.inf, math.nan
    # Phase crossings of −180° + k·360°.
    k = np.floor((ph + 180.0) / 360.0)
    for i in np.flatnonzero(np.diff(k) != 0):
        level = 360.0 * max(k[i], k[i + 1]) - 180.0
        frac = (level - ph[i]) / (ph[i + 1] - ph[i])
        m = mag[i] + frac * (mag[i + 1] - mag[i])
        g = -20.0 * math.log10(max(m, 1e-300))
        if g < gm:
            gm, f_pc = g, float(f[i] + frac * (f[i + 1] - f[i]))
    pm, f_gc = math.inf, math.nan
    above = mag >= 1.0
    for i in np.flatnonzero(above[1:] != above[:-1]):
        frac = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        p = ph[i] + frac * (ph[i + 1] - ph[i])
        margin = (p + 180.0) % 360.0
        margin = margin - 360.0 if margin > 180.0 else margin
        if margin < pm:
            pm, f_gc = margin, float(f[i] + frac * (f[i + 1] - f[i]))
    return gm, pm, f_gc, f_pc


def operating_slopes(plant_params, stroke_m):
    """Stack slopes dy/dV (m/V): (smallest, at rest, largest) over a loop of the stroke.

    The loop is quasi-static: from rest up to the voltage that gives stroke_m at the
    nozzle, down to 0 V, and up again (the second rise is on the settled loop).
    """
    bw = plant_params.bouc_wen
    g = plant_params.stroke_gain
    target = stroke_m / g
    # Voltage of the first rise that reaches the stroke (free stroke is monotone in V).
    lo, hi = 0.0, plant_params.v_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if bw.d * mid - h_step(bw, 0.0, mid) < target:
            lo = mid
        else:
            hi = mid
    v_top = hi
    path = np.concatenate((np.linspace(0.0, v_top, 200), np.linspace(v_top, 0.0, 200)[1:],
                           np.linspace(0.0, v_top, 200)[1:]))
    h = 0.0
    slopes = []
    for a, b in zip(path[:-1], path[1:]):
        slopes.append(bw.d - slope_dh_dv(bw, h, b - a))
        h = h_step(bw, h, b - a)
    return min(slopes), bw.d - bw.A, max(slopes)


@dataclass
class LinearFigures:
    """Linear-loop figures at one stack slope."""

    slope: float
    stable: bool
    spectral_radius: float
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    bandwidth_3db_hz: float
    bandwidth_90deg_hz: float

    @property
    def bandwidth_hz(self):
        """The smaller of the −3 dB and the −90° bandwidths (Table 7 asks for both)."""
        vals = [b for b in (self.bandwidth_3db_hz, self.bandwidth_90deg_hz)
                if math.isfinite(b)]
        return min(vals) if vals else math.nan


class LinearLoop:
    """The plant linearised at one stack slope: matrices and G on a frequency grid, kept."""

    def __init__(self, plant_params, slope, rate_hz):
        self.slope = float(slope)
        self.rate_hz = float(rate_hz)
        self.plant = discrete_plant(plant_params, slope, rate_hz)
        self.f = _freq_grid(rate_hz)
        self.g = plant_frequency_response(self.plant, rate_hz, self.f)

    def figures(self, gains):
        """Poles, margins and closed-loop bandwidth with these gains."""
        a = closed_loop_matrix(self.plant, gains, self.rate_hz)
        rho = float(np.max(np.abs(np.linalg.eigvals(a))))
        loop = controller_response(gains, self.rate_hz, self.f) * self.g
        cl = loop / (1.0 + loop)
        gm, pm, f_gc, _ = margins(self.f, loop)
        stable = rho < 1.0
        return LinearFigures(
            slope=self.slope, stable=stable, spectral_radius=rho, gain_margin_db=gm,
            phase_margin_deg=float(pm), crossover_hz=f_gc,
            bandwidth_3db_hz=bandwidth_3db_hz(self.f, cl) if stable else math.nan,
            bandwidth_90deg_hz=phase_crossing_hz(self.f, cl, -90.0) if stable else math.nan)

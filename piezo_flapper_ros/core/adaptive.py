"""Adaptive inverse Bouc-Wen: recursive least squares on the n = 1 update, kept invertible.

The estimator re-identifies (A, B, C) online from the piezo voltage V and the measured
nozzle displacement y. With d fixed, h = d·V − x (x = y/stroke_gain, the free stroke) and

    Δh = A·ΔV − B·|ΔV|·h̄ − C·ΔV·|h̄|

is linear in (A, B, C) (identification.py, stage 1). One regression row sums this update
over a block of control steps (identification._sums gives the running sums), so the row's
target h_end − h_start carries the noise of two samples while its regressors grow with the
block (their h is an observer's, see Noise below). A block closes only once V has moved
`block_v` volts net from where it started. That is the excitation check: dither from
the PI at a standstill never closes a block, and no row means no forgetting, so an idle
loop keeps its estimate.

Why d is held fixed: the update is linear in (A, B, C) only for a known d (h itself is
d·V − x, so an unknown d multiplies B and C and sits inside |h|); d is the anhysteretic
gain, the part of the model that the loop's static gain pins and the least variable one;
and (A, d) trade off along the redundancy of the classical parameters (numerics.md),
which poor excitation would turn into drift. A slow outer search on d (as stage 2 of the
batch fit) could be added later.

Row scaling: each row is divided by the standard deviation of its target's noise,
sqrt(2)·noise_m, and the parameters are in units of the seed (A/A_seed, B/B_seed,
C/B_seed). P is then the relative covariance of the estimate; it starts at p0·I and its
eigenvalues are clamped to [p_min, p0] after every row: with forgetting and poor
excitation P can never grow past the prior (no covariance wind-up), and the floor keeps
the estimator able to follow a change.

Invertibility: after every row the estimate is projected into the admissible set

    A >= a_min,  B >= b_min,  |C| <= c_ratio·B,  2AB/(B+C) <= (1 − margin)·d,

that is min_slope = d − 2AB/(B+C) >= margin·d: a linearised projection in the metric of
P⁻¹ (moves the estimate along its least certain direction) and then, to guarantee the
result, a clip in a fixed order (B, then C, then A). A compensator fed the estimate is
therefore always well posed.

Measurement and dynamics: x = y/stroke_gain is the free stroke only statically. The APA +
flapper mode (1645 Hz, ζ = 0.172) delays y by 2ζ/ωn = 33 µs behind the continuous stroke;
against the sampled voltage the delay is 14 µs at 10 kHz (the amplifier puts most of
each step's change early in the step, see settings_for_plant). Uncorrected, h_meas =
d·V − y/g = h + (dx/dt)·τ widens the measured loop with velocity: at 100 Hz on a 0-15 µm
nozzle stroke B came out +8 % and A +2 %. `lag_s` advances the measured stroke by the
model's stroke change over that delay (the last step's change times lag_s/dt); the
voltage path itself is never shifted or smoothed, because the stack sees it dither
included (interpolating it shrinks the dither's travel and inflates B). With it the
100 Hz bias is about 1 % on A and B.

Noise: the regressors do not use the raw h_meas. The PI turns the strain gauge's noise
at sample k into the voltage step k → k+1, and the mode turns each voltage step into
the next samples' h error, so raw h (step mean or either end) correlates with ΔV and
biased B by +10 % and C by −30 % of itself in closed loop at 1 Hz. The regressors use
an observer instead: the model's own exact step along the measured voltage path,
pulled toward h_meas by `observer_gain` per sample; only the rows' targets (h at the
block ends) are measured. Quantisation (1 nm) is far below the noise (33 nm at the
nozzle, 61 nm of h).
"""

from dataclasses import dataclass, replace
import math

import numpy as np

from .bouc_wen import BoucWenParams, h_step
from .compensator import InverseBoucWen
from .identification import _sums
from . import thesis

NAMES = ('A', 'B', 'C')


@dataclass(frozen=True)
class AdaptiveSettings:
    """Settings of the recursive estimator (all may change live via set_settings).

    margin: required min_slope as a fraction of d (0 < margin < 1). block_v: net voltage
    travel (V) that closes a regression row. memory_v: net travel (V) over which old rows
    fade to 1/e (forgetting λ = exp(−travel/memory_v) per row). noise_m: standard
    deviation of h_meas noise (free-stroke metres). p0: prior relative variance (also the
    covariance ceiling); p_min: its floor. c_ratio: largest |C|/B. lag_s: delay of y
    behind the stroke to compensate (s). dead_zone: |row error| in noise standard
    deviations at or below which a row is skipped (0: off). max_block_steps: a block
    still short of block_v after this many samples is dropped (not enough excitation).
    """

    margin: float = 0.05
    block_v: float = 3.0
    memory_v: float = 150.0
    noise_m: float = 0.06e-6
    p0: float = 0.25
    p_min: float = 1e-6
    c_ratio: float = 0.95
    lag_s: float = 0.0
    dead_zone: float = 0.0
    observer_gain: float = 0.02
    max_block_steps: int = 200000

    def problems(self):
        """Return the reasons these settings are unusable (empty when fine)."""
        out = []
        for name in ('margin', 'block_v', 'memory_v', 'noise_m', 'p0', 'p_min', 'c_ratio',
                     'lag_s', 'dead_zone', 'observer_gain'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'{name} must be finite')
        if out:
            return out
        if not 0.0 < self.margin < 1.0:
            out.append('margin must be in (0, 1)')
        if not 0.0 < self.c_ratio < 1.0:
            out.append('c_ratio must be in (0, 1)')
        for name in ('block_v', 'memory_v', 'noise_m', 'p0', 'p_min'):
            if not getattr(self, name) > 0.0:
                out.append(f'{name} must be > 0')
        if self.p_min >= self.p0:
            out.append('p_min must be below p0')
        if not 0.0 < self.observer_gain <= 1.0:
            out.append('observer_gain must be in (0, 1]')
        if self.lag_s < 0.0 or self.dead_zone < 0.0:
            out.append('lag_s and dead_zone must be >= 0')
        if int(self.max_block_steps) != self.max_block_steps or self.max_block_steps < 2:
            out.append('max_block_steps must be an integer >= 2')
        return out


def settings_for_plant(plant_params, rate_hz, **changes):
    """Return settings matched to a PlantParams run at rate_hz (noise_m and lag_s).

    noise_m is the strain gauge's noise in free-stroke metres. lag_s is the delay of the
    sampled displacement behind the sampled voltage at low frequency: the mode's 2ζ/ωn
    (33 µs) less two leads of the continuous voltage over the line through its samples.
    The amplifier reaches most of each new command early in the step (first order at
    amp_bandwidth_hz), which puts the voltage ahead by T·(m − ½), m the mean of its step
    shape (14 µs at 10 kHz); the simulator applies each sub-step's end value to the mode
    (ds/2, 5 µs). At 10 kHz that leaves 14 µs, as a 100 Hz sine through the plant shows.
    """
    g = plant_params.stroke_gain
    noise = max(plant_params.strain_gauge_noise_m, plant_params.strain_gauge_quantum_m) / g
    period = 1.0 / rate_hz
    lag = 2.0 * plant_params.damping_ratio / (2.0 * math.pi * plant_params.mode_hz)
    at = 2.0 * math.pi * plant_params.amp_bandwidth_hz * period
    reach = -math.expm1(-at)
    mean_shape = (1.0 - reach / at) / reach
    substeps = max(1, int(math.ceil(period * plant_params.internal_rate_hz - 1e-9)))
    lag -= period * (mean_shape - 0.5) + 0.5 * period / substeps
    return replace(AdaptiveSettings(noise_m=noise, lag_s=max(lag, 0.0)), **changes)


def admissible(params, margin):
    """Return True when params lie in the estimator's admissible set for this margin."""
    return (not params.invertibility_problem()
            and params.min_slope >= margin * params.d * (1.0 - 1e-9))


class RecursiveBoucWen:
    """Recursive least squares with forgetting for (A, B, C) at a fixed d (n = 1)."""

    def __init__(self, seed=None, stroke_gain=1.0, settings=None):
        self.settings = settings or AdaptiveSettings()
        bad = self.settings.problems()
        if bad:
            raise ValueError('adaptive settings: ' + '; '.join(bad))
        if not (stroke_gain > 0.0 and math.isfinite(stroke_gain)):
            raise ValueError('stroke_gain must be a positive finite number')
        self.stroke_gain = float(stroke_gain)
        self.frozen = False
        self.seed(seed or BoucWenParams())

    # ----------------------------------------------------------- live operations

    def seed(self, params):
        """Start over from params: they become the seed and the scale of the estimate."""
        if params.n != 1.0:
            raise ValueError('the recursive estimator needs n = 1')
        if not admissible(params, self.settings.margin):
            raise ValueError(f'seed is not admissible: min_slope {params.min_slope:.6g} m/V '
                             f'must be >= margin·d = {self.settings.margin * params.d:.6g} '
                             f'm/V ({params.invertibility_problem() or "margin"})')
        self._seed = params
        self.d = params.d
        self._scale = np.array([params.A, params.B, params.B])
        self.reset()

    def reset(self):
        """Return the estimate to the seed and the covariance to its prior; drop the block."""
        self.theta = np.ones(3) * (1.0, 1.0, self._seed.C / self._seed.B)
        self.P = np.eye(3) * self.settings.p0
        self.rows = 0
        self.skipped = 0
        self._block = None
        self._v_last = None
        self._h_obs = 0.0
        self._p = self.params

    def freeze(self, frozen=True):
        """Hold the estimate (True) or let it adapt again (False)."""
        self.frozen = bool(frozen)
        self._block = None

    def restart_data(self):
        """Forget the open block and the observer (data resumes after a gap); keep the estimate."""
        self._block = None
        self._v_last = None

    def set_settings(self, settings):
        """Change settings live; a new margin re-projects the current estimate."""
        bad = settings.problems()
        if bad:
            raise ValueError('adaptive settings: ' + '; '.join(bad))
        if not admissible(self._seed, settings.margin):
            raise ValueError('the seed is not admissible with this margin')
        self.settings = settings
        self.P = self._clamp(self.P)
        self._project()
        self._p = self.params

    @property
    def seed_params(self):
        """The seed the estimator resets to."""
        return self._seed

    @property
    def params(self):
        """The current estimate as BoucWenParams (d fixed, n = 1)."""
        a, b, c = self.theta * self._scale
        return BoucWenParams(A=float(a), B=float(b), C=float(c), d=self.d, n=1.0)

    @property
    def covariance(self):
        """Covariance of (A, B, C) in SI units (relative P times the scales)."""
        s = np.diag(self._scale)
        return s @ self.P @ s

    # ------------------------------------------------------------------ data

    def update(self, v, y, dt=None):
        """Feed one sample: piezo voltage v (V) and nozzle displacement y (m).

        dt (s) is the sample spacing, needed only when lag_s > 0. Returns True when a
        regression row changed the estimate.
        """
        if not (math.isfinite(v) and math.isfinite(y)):
            return False
        if self.frozen:
            return False
        v = float(v)
        x = float(y) / self.stroke_gain
        if self._v_last is None:
            self._v_last, self._h_obs = v, self.d * v - x
        dv = v - self._v_last
        self._v_last = v
        h_prev = self._h_obs
        h_obs = h_step(self._p, h_prev, dv)
        # y lags the stroke by lag_s (the mode): advance the measured stroke by the
        # model's stroke change over that time, the last step's change times lag/dt.
        # The voltage path itself is left alone: the stack sees it, dither included.
        lead = self.settings.lag_s / dt if dt and dt > 0.0 else 0.0
        h = self.d * v - x - lead * (self.d * dv - (h_obs - h_prev))
        # Regressor state: the model's own step along the measured voltage path, pulled
        # toward the measurement by observer_gain. Raw h would correlate with the drive:
        # the PI turns sample k's noise into this step's voltage change, and the mode
        # turns each step's voltage change into the next samples' h error.
        h_obs += self.settings.observer_gain * (h - h_obs)
        self._h_obs = h_obs
        blk = self._block
        if blk is None:
            self._block = ([v], [h_obs], h)
            return False
        vs, hs, h_start = blk
        vs.append(v)
        hs.append(h_obs)
        if abs(v - vs[0]) < self.settings.block_v:
            if len(vs) >= self.settings.max_block_steps:
                self._block = None
            return False
        self._block = ([v], [h_obs], h)
        dv_sum, s_h, s_abs = (float(q[-1]) for q in _sums(np.array(vs), np.array(hs))[:3])
        return self._row(dv_sum, s_h, s_abs, h - h_start)

    def _row(self, dv, s_h, s_abs, dh):
        """One RLS row from a block's sums: ΣΔV, Σ|ΔV|·h, ΣΔV·|h| and Δh (SI)."""
        sd = math.sqrt(2.0) * self.settings.noise_m
        phi = np.array([dv, -s_h, -s_abs]) * self._scale / sd
        e = dh / sd - float(phi @ self.theta)
        if abs(e) <= self.settings.dead_zone:
            self.skipped += 1
            return False
        lam = math.exp(-abs(dv) / self.settings.memory_v)
        p = self.P / lam
        pphi = p @ phi
        k = pphi / (1.0 + float(phi @ pphi))
        self.theta = self.theta + k * e
        p = p - np.outer(k, pphi)
        self.P = self._clamp(0.5 * (p + p.T))
        self.rows += 1
        self._project()
        self._p = self.params
        return True

    # ----------------------------------------------------- covariance, projection

    def _clamp(self, p):
        w, q = np.linalg.eigh(p)
        w = np.clip(w, self.settings.p_min, self.settings.p0)
        return (q * w) @ q.T

    def _project(self):
        """Move theta into the admissible set (every row, and on a margin change)."""
        st = self.settings
        sa, sb = self._scale[0], self._scale[1]
        lim = (1.0 - st.margin) * self.d
        th = self.theta.copy()
        # g(θ) = 2AB − lim·(B + C) <= 0 (B > 0), scaled: a, b, c in seed units.
        for _ in range(3):
            a, b, c = th
            g = 2.0 * sa * a * sb * b - lim * sb * (b + c)
            if g <= 0.0 or b <= 0.0:
                break
            grad = np.array([2.0 * sa * sb * b, 2.0 * sa * a * sb - lim * sb, -lim * sb])
            pg = self.P @ grad
            den = float(grad @ pg)
            if not den > 0.0:
                break
            # Aim a little inside so the clip below rarely has to act.
            th = th - pg * (g + 1e-6 * lim * sb * max(b, 1e-12)) / den
        # Guarantee, in a fixed order.
        b_min = 1e-3
        a, b, c = th
        b = max(b, b_min)
        c = min(max(c, -st.c_ratio * b), st.c_ratio * b)
        a_max = lim * (b + c) / (2.0 * b) / sa * (1.0 - 1e-9)
        a = min(max(a, 1e-3), a_max)
        th = np.array([a, b, c])
        if not np.all(np.isfinite(th)):
            th = np.array([1.0, 1.0, self._seed.C / self._seed.B])
        self.theta = th


class AdaptiveInverseBoucWen(InverseBoucWen):
    """InverseBoucWen whose parameters follow a RecursiveBoucWen estimate.

    Call observe(v_piezo, y) once per control step with the measured piezo voltage and
    nozzle displacement (before step(y_ref) of the same step); the compensator's own
    state ĥ carries over each parameter change, as in set_params.
    """

    def __init__(self, params=None, stroke_gain=1.0, v_min=-20.0, v_max=150.0,
                 settings=None):
        super().__init__(params, stroke_gain, v_min, v_max)
        self.estimator = RecursiveBoucWen(self.params, self.stroke_gain, settings)

    def observe(self, v_piezo, y, dt=None):
        """Feed the estimator one measured sample; adopt its estimate when it changed."""
        if self.estimator.update(v_piezo, y, dt):
            self.set_params(self.estimator.params)
            return True
        return False

    def freeze(self, frozen=True):
        """Hold (True) or release (False) the estimate."""
        self.estimator.freeze(frozen)

    def reset_estimate(self):
        """Return the estimate (and the compensator's parameters) to the seed."""
        self.estimator.reset()
        self.set_params(self.estimator.params)

    def seed_estimate(self, params):
        """Seed the estimator with params and use them now."""
        self.estimator.seed(params)
        self.set_params(self.estimator.params)


DRIVES = ('voltage', 'charge')


def charge_seed(params, charge_factor):
    """Return the charge-drive seed: params with A scaled by charge_factor (loop width ∝ A)."""
    return replace(params, A=params.A * charge_factor)


class DriveAdaptiveInverse:
    """One AdaptiveInverseBoucWen per amplifier drive, swapped at a hand-over.

    Charge drive cuts the stack's hysteresis to a fraction of voltage drive's (the default
    plant's κ = 0.065, docs/model.md §6; the seed's fraction is the thesis's own ratio,
    thesis.CHARGE_HYSTERESIS_RATIO 0.053, not the plant's). A single estimator
    carried across the hand-over inverted the wide voltage-drive loop on a nearly linear
    stack for cycles (14 % hysteresis cycles at 100 Hz) and then, B and C barely
    excited, wandered near the invertibility margin (bursts of 12 %): 2.91 % over 20
    cycles at 100 Hz (docs/campaign.md). Here each drive has its own estimate, the charge
    one seeded with A scaled by `charge_factor`; the one taking over starts from the
    other's state (v, ĥ): the stack voltage and displacement are continuous at the
    hand-over, so is y = d·v − ĥ. The idle estimate keeps what it learnt and resumes
    with a fresh block (restart_data) when its drive comes back.
    """

    def __init__(self, params=None, stroke_gain=1.0, v_min=-20.0, v_max=150.0,
                 settings=None, charge_factor=thesis.CHARGE_HYSTERESIS_RATIO, drive='voltage'):
        if drive not in DRIVES:
            raise ValueError(f'drive must be one of {", ".join(DRIVES)}')
        if not 0.0 < charge_factor <= 1.0:
            raise ValueError('charge_factor must be in (0, 1]')
        params = params or BoucWenParams()
        self.charge_factor = float(charge_factor)
        self.inverses = {
            'voltage': AdaptiveInverseBoucWen(params, stroke_gain, v_min, v_max, settings),
            'charge': AdaptiveInverseBoucWen(charge_seed(params, charge_factor), stroke_gain,
                                             v_min, v_max, settings)}
        self.drive = drive
        self.handovers = 0

    @property
    def active(self):
        return self.inverses[self.drive]

    def set_drive(self, drive):
        """Use drive's estimate from the next step on; True when it changed."""
        if drive not in DRIVES:
            raise ValueError(f'drive must be one of {", ".join(DRIVES)}')
        if drive == self.drive:
            return False
        old, new = self.active, self.inverses[drive]
        new.reset(old.v, old.h)
        new.estimator.restart_data()
        self.drive = drive
        self.handovers += 1
        return True

    # The compensator interface, on the active drive's inverse.
    def observe(self, v_piezo, y, dt=None):
        return self.active.observe(v_piezo, y, dt)

    def step(self, y_ref):
        return self.active.step(y_ref)

    def model_output(self):
        return self.active.model_output()

    def reset(self, v0=0.0, h0=0.0):
        self.active.reset(v0, h0)

    @property
    def params(self):
        return self.active.params

    @property
    def estimator(self):
        return self.active.estimator

    @property
    def v(self):
        return self.active.v

    @property
    def h(self):
        return self.active.h

    def freeze(self, frozen=True):
        for inv in self.inverses.values():
            inv.freeze(frozen)

    def reset_estimate(self):
        for inv in self.inverses.values():
            inv.reset_estimate()

    def seed_estimate(self, params):
        self.inverses['voltage'].seed_estimate(params)
        self.inverses['charge'].seed_estimate(charge_seed(params, self.charge_factor))

    def set_settings(self, settings):
        for inv in self.inverses.values():
            inv.estimator.set_settings(settings)
            inv.set_params(inv.estimator.params)

    def set_limits(self, stroke_gain, v_min, v_max):
        for inv in self.inverses.values():
            inv.set_limits(stroke_gain, v_min, v_max)

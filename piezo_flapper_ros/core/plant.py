"""The simulated actuator: amplifier → Bouc-Wen stack → APA + flapper dynamics → sensors.

Signal path per internal sub-step (docs/model.md has the choices and their sources):

1. Amplifier (LA75C, Section 3.6): the command is the wanted piezo voltage (amplifier
   input × gain 20), clamped to −20…+150 V, followed by a first-order bandwidth and a
   slew limit I_max/C = 2.4 A / 1.55 µF (Table 6). In charge mode (Section 4.3, Table 17)
   the stack sees charge drive above a DC-stabilisation corner: the hysteresis is cut to
   `charge_hysteresis_factor` of the voltage-drive value there, full below it.
2. Bouc-Wen (Eq. 3.15/3.16) driven by the piezo voltage: the free stroke x_free = d·V − h.
3. APA + flapper (Eq. 3.17-3.20): one second-order mode at the measured 1645 Hz
   (Section 3.7), static gain the stiffness coupling K_APA/(K_APA+K_flapper) of Section
   3.5.2, integrated exactly for a piecewise-constant input (discretised state space).
4. The nozzle point moves lever = d_f/d_p (Table 13) times the APA tip.
5. Sensors: strain gauge on the APA (calibrated to flapper-point metres), laser on the
   flapper, each with its own sample rate, seeded Gaussian noise and quantisation.

Beyond the thesis, both off by default (docs/beyond_thesis_plant.md): `rate_dependent`
makes the Bouc-Wen A follow the input rate (core/rate_dependent.py, fitted to Table 15),
and amplifier_mode 'auto' picks voltage or charge drive from the drive's dominant
frequency (core/drive_select.py, Section 5.3) with a bumpless hand-over, which
`Plant.set_amplifier` also offers to a selector outside the plant.
"""

from dataclasses import dataclass, field, replace
import math

import numpy as np
from scipy.linalg import expm

from . import design, thesis
from .bouc_wen import BoucWenParams, h_step
from .drive_select import DRIVE_MODES, DriveSelectParams, DriveSelector
from .rate_dependent import RateDependentBoucWen, RateLaw

AMPLIFIER_MODES = ('voltage', 'charge', 'auto')

# Hand-over bound: one control step of hand-over may move the nozzle by no more than the
# 0.1 um sensor noise (Section 3.7): 0.1 um / (d · coupling · lever) = 0.30 V.
_HANDOVER_STEP_V = thesis.SENSOR_NOISE_M / (
    thesis.BW_TABLE12['d']
    * design.flapper_coupling(thesis.K_APA_N_PER_M, thesis.K_FLAPPER_N_PER_M)
    * design.lever_ratio(thesis.FLAPPER_DF_M, thesis.FLAPPER_DP_M))


# Issue 18 (docs/model.md section 9): what the thesis's assembly adds to the bare-APA fit,
# fitted with the bare-APA compensator to Fig. 60 (12.6 % open loop, 5.26 % compensated,
# the compensated loop the same way round as the open one) and Table 16 at 10 Hz (7 % PI,
# 2 % PI + compensator): a wider (A x 1.6), rounder (B x 0.44) loop on the mounted stack.
# The flapper's play, 2 x 0.08 um of 15 um = 1.07 %, is the floor a loop closed on the
# strain gauge leaves at the laser (Table 16 at 0.05 Hz: 1.0-1.3 %), less what the loop's
# noise-driven jitter wears off it.
ASSEMBLY_HYSTERESIS_FACTOR = 1.6
ASSEMBLY_SHAPE_FACTOR = 0.44
FLAPPER_HYSTERESIS_M = 0.08e-6


@dataclass(frozen=True)
class PlantParams:
    """All settings of the simulated plant, SI units, thesis defaults (docs/model.md)."""

    bouc_wen: BoucWenParams = field(default_factory=BoucWenParams)
    # Section 3.7: the assembled fundamental mode measured by chirp.
    mode_hz: float = thesis.ASSEMBLY_MODE_HZ
    # Table 11: b/(2·sqrt(k·m)) = 150/(2·sqrt(50e6·0.0038)) = 0.172 (docs/model.md).
    damping_ratio: float = (thesis.T11_DAMPING_NS_PER_M
                            / (2.0 * math.sqrt(thesis.T11_STIFFNESS_N_PER_M * thesis.T11_MASS_KG)))
    # Section 3.5.2: K_APA/(K_APA + K_flapper), from the design module.
    coupling: float = design.flapper_coupling(thesis.K_APA_N_PER_M, thesis.K_FLAPPER_N_PER_M)
    # Table 13: d_f/d_p.
    lever: float = design.lever_ratio(thesis.FLAPPER_DF_M, thesis.FLAPPER_DP_M)
    amplifier_mode: str = 'voltage'
    v_min: float = thesis.AMP_OUTPUT_MIN_V
    v_max: float = thesis.AMP_OUTPUT_MAX_V
    slew_v_per_s: float = thesis.AMP_SLEW_V_PER_S
    # Full-power bandwidth of the current-limited LA75C at 170 V p-p: slew/(π·170 V).
    amp_bandwidth_hz: float = thesis.AMP_SLEW_V_PER_S / (math.pi * 170.0)
    # Charge drive: hysteresis left above the corner (literature: 80-90 % less; the
    # value and corner are fitted to Table 17 in docs/model.md).
    charge_hysteresis_factor: float = 0.065
    charge_corner_hz: float = 0.09
    internal_rate_hz: float = 100e3
    strain_gauge_rate_hz: float = 0.0        # 0: sampled every control step
    laser_rate_hz: float = thesis.LASER_RATE_HZ
    # Section 3.7: "noise amplitude ... in a range of 0.1 microns", read as a 3-sigma peak.
    strain_gauge_noise_m: float = thesis.SENSOR_NOISE_M / 3.0
    laser_noise_m: float = thesis.SENSOR_NOISE_M / 3.0
    # Table 6: 1 nm resolution of the APA; the ILD2300 resolves better than the noise.
    strain_gauge_quantum_m: float = 1e-9
    laser_quantum_m: float = 1e-9
    seed: int = 0
    # Beyond the thesis (docs/beyond_thesis_plant.md); the defaults change nothing.
    # Rate-dependent Bouc-Wen: A follows the causal input rate (law fitted to Table 15).
    rate_dependent: bool = False
    rate_law: RateLaw = field(default_factory=RateLaw)
    # amplifier_mode 'auto': the selector's settings (crossover 10 Hz, Section 5.3).
    drive_select: DriveSelectParams = field(default_factory=DriveSelectParams)
    # Largest stack-voltage change a hand-over may add per step() call.
    max_handover_step_v: float = _HANDOVER_STEP_V
    # The thesis's hardware against its model (issue 18, docs/model.md section 9). The
    # bouc_wen set is the bare APA (Table 12 was fitted on it, Section 3.4.5); what the
    # flapper adds is below. flapper_mounted False: the bare APA of Sections 3.4.5 and
    # 4.2 (no flapper load: coupling and lever 1, the laser on the APA tip).
    flapper_mounted: bool = True
    # Mounted assembly's Bouc-Wen A over the bare APA's (Fig. 60 against Table 15).
    assembly_hysteresis_factor: float = ASSEMBLY_HYSTERESIS_FACTOR
    # Mounted assembly's Bouc-Wen B over the bare APA's (the loop's shape, Table 15's B).
    assembly_shape_factor: float = ASSEMBLY_SHAPE_FACTOR
    # Lost motion between the APA tip (strain gauge) and the nozzle point (laser): a play
    # of this half-width at the nozzle point (Table 16 at 0.05 Hz, Fig. 61).
    flapper_hysteresis_m: float = FLAPPER_HYSTERESIS_M

    @property
    def stroke_gain(self):
        """Static nozzle-point metres per metre of free stroke: coupling × lever."""
        return self.coupling * self.lever

    @property
    def load_coupling(self):
        """The coupling in force: 1 for the bare APA (no flapper load)."""
        return self.coupling if self.flapper_mounted else 1.0

    @property
    def load_lever(self):
        """The lever in force: 1 for the bare APA (the laser on the APA tip)."""
        return self.lever if self.flapper_mounted else 1.0

    @property
    def mounted_bouc_wen(self):
        """The stack's Bouc-Wen set in this setup: A and B × the assembly factors if mounted."""
        return self.mount(self.bouc_wen)

    def mount(self, bw):
        """Return the bare-APA set `bw` as the mounted stack has it (the assembly factors)."""
        if not self.flapper_mounted or (self.assembly_hysteresis_factor,
                                        self.assembly_shape_factor) == (1.0, 1.0):
            return bw
        return replace(bw, A=bw.A * self.assembly_hysteresis_factor,
                       B=bw.B * self.assembly_shape_factor)

    def problems(self):
        """Return the reasons these settings are unusable (empty when fine)."""
        out = list(self.bouc_wen.problems())
        positive = ('mode_hz', 'coupling', 'lever', 'slew_v_per_s', 'amp_bandwidth_hz',
                    'internal_rate_hz', 'charge_corner_hz', 'assembly_hysteresis_factor',
                    'assembly_shape_factor')
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                out.append(f'{name} must be a positive finite number')
        for name in ('damping_ratio', 'strain_gauge_rate_hz', 'laser_rate_hz',
                     'strain_gauge_noise_m', 'laser_noise_m', 'strain_gauge_quantum_m',
                     'laser_quantum_m', 'charge_hysteresis_factor', 'flapper_hysteresis_m'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                out.append(f'{name} must be a finite number >= 0')
        if not self.v_min < self.v_max:
            out.append(f'voltage limits must be ordered: v_min {self.v_min} < v_max {self.v_max}')
        if self.amplifier_mode not in AMPLIFIER_MODES:
            out.append(f'amplifier_mode must be one of {", ".join(AMPLIFIER_MODES)}')
        if self.charge_hysteresis_factor > 1.0:
            out.append('charge_hysteresis_factor must be <= 1')
        v = self.max_handover_step_v
        if not (math.isfinite(v) and v > 0.0):
            out.append('max_handover_step_v must be a positive finite number')
        if self.rate_dependent:
            if self.bouc_wen.n != 1.0:
                out.append('rate_dependent needs bouc_wen n = 1')
            elif not self.bouc_wen.problems():
                out.extend(self.rate_law.problems(self.bouc_wen))
        if self.amplifier_mode == 'auto':
            out.extend(self.drive_select.problems())
        return out


def discretise_mode(wn, zeta, dt):
    """Exact ZOH discretisation of x'' + 2ζωx' + ω²x = ω²u: returns (Φ, Γ) as 2×2, 2."""
    a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    b = np.array([0.0, wn * wn])
    m = np.zeros((3, 3))
    m[:2, :2] = a * dt
    m[:2, 2] = b * dt
    e = expm(m)
    return e[:2, :2], e[:2, 2]


class Sensor:
    """Sample-and-hold sensor with seeded Gaussian noise and quantisation."""

    def __init__(self, rate_hz, noise, quantum, rng):
        self.period = 1.0 / rate_hz if rate_hz > 0.0 else 0.0
        self.noise = noise
        self.quantum = quantum
        self.rng = rng
        self.next_t = 0.0
        self.value = 0.0

    def sample(self, t, x):
        """Return the reading at time t of true value x (held between sample instants)."""
        # Tolerance: sample instants on the control grid must not be missed by rounding.
        if self.period == 0.0 or t >= self.next_t - 1e-12:
            v = x + (self.rng.standard_normal() * self.noise if self.noise > 0.0 else 0.0)
            if self.quantum > 0.0:
                v = round(v / self.quantum) * self.quantum
            self.value = v
            if self.period > 0.0:
                self.next_t = (math.floor(t / self.period + 1e-9) + 1.0) * self.period
        return self.value


@dataclass
class PlantOutput:
    """One control step's worth of plant signals (SI units)."""

    v_piezo: float      # V across the stack at the end of the step
    x_apa: float        # m, APA tip (loaded by the flapper)
    x_flapper: float    # m, nozzle point (true)
    strain_gauge: float  # m, strain-gauge reading, flapper-point calibrated
    laser: float        # m, laser reading at the nozzle point


class Plant:
    """The actuator simulator. step(command, dt) advances one control period."""

    def __init__(self, params=None):
        self.params = params or PlantParams()
        bad = self.params.problems()
        if bad:
            raise ValueError('plant parameters: ' + '; '.join(bad))
        self._cache = {}
        self._rate = None
        self.selector = None
        self.reset()

    def reset(self):
        p = self.params
        rng = np.random.default_rng(p.seed)
        # Independent streams so changing one sensor's rate leaves the other's noise alone.
        sg_rng, laser_rng = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(2))
        self.strain_gauge = Sensor(p.strain_gauge_rate_hz, p.strain_gauge_noise_m,
                                   p.strain_gauge_quantum_m, sg_rng)
        self.laser = Sensor(p.laser_rate_hz, p.laser_noise_m, p.laser_quantum_m, laser_rng)
        self.t = 0.0
        self.v = 0.0          # amplifier output, V
        self.h = 0.0          # Bouc-Wen state, m
        self.h_lp = 0.0       # charge mode: slow part of h the DC path still sees
        self.x = np.zeros(2)  # APA tip [m, m/s]
        self.x_nozzle = 0.0   # nozzle point behind the flapper's play, m
        self._setup()
        self._reset_extensions()
        self.output = self._sample()

    def _setup(self):
        p = self.params
        self._bw = p.mounted_bouc_wen
        self._coupling = p.load_coupling
        self._lever = p.load_lever
        self._play = p.flapper_hysteresis_m if p.flapper_mounted else 0.0

    def _reset_extensions(self):
        p = self.params
        # Opt-in paths (rate law, 'auto', set_amplifier) run a separate step loop, so the
        # default plant's arithmetic is untouched.
        self._extended = p.rate_dependent or p.amplifier_mode == 'auto'
        # The rate law sets the loop from the bare APA's set (the one its Table 15 fit and
        # PlantParams.problems check), so the assembly's Bouc-Wen factors are off under it.
        self._rate = (RateDependentBoucWen(p.bouc_wen, p.rate_law) if p.rate_dependent
                      else None)
        self.selector = DriveSelector(p.drive_select) if p.amplifier_mode == 'auto' else None
        self.drive_mode = self.selector.mode if self.selector else p.amplifier_mode
        self.e = 0.0          # stack voltage minus amplifier output (charge drive), V
        self.handover_active = False
        self.handover_count = 0
        self.handover_max_step_v = 0.0
        self.last_handover_t = math.nan

    def set_params(self, params):
        """Apply new settings live, keeping the physical state (no jump in position)."""
        bad = params.problems()
        if bad:
            raise ValueError('plant parameters: ' + '; '.join(bad))
        old = self.params
        rates_changed = (params.strain_gauge_rate_hz != self.params.strain_gauge_rate_hz
                         or params.laser_rate_hz != self.params.laser_rate_hz)
        self.params = params
        self._cache.clear()
        self._setup()
        if rates_changed:
            self.strain_gauge.period = (1.0 / params.strain_gauge_rate_hz
                                        if params.strain_gauge_rate_hz > 0 else 0.0)
            self.laser.period = 1.0 / params.laser_rate_hz if params.laser_rate_hz > 0 else 0.0
        self.strain_gauge.noise = params.strain_gauge_noise_m
        self.laser.noise = params.laser_noise_m
        self._apply_extensions(old)

    def _apply_extensions(self, old):
        p = self.params
        if (p.rate_dependent, p.rate_law, p.bouc_wen) != (old.rate_dependent, old.rate_law,
                                                          old.bouc_wen):
            est = self._rate.estimator if self._rate else None
            self._rate = (RateDependentBoucWen(p.bouc_wen, p.rate_law)
                          if p.rate_dependent else None)
            if self._rate and est:
                # Keep the rate history: a live change must not reset the loop width.
                self._rate.estimator.travel, self._rate.estimator.time = est.travel, est.time
                self._rate.update(0.0, 0.0)
        if p.rate_dependent or p.amplifier_mode == 'auto':
            self._enter_extended()
        if p.amplifier_mode == 'auto':
            if self.selector is None or p.drive_select != old.drive_select:
                self.selector = DriveSelector(p.drive_select)
                self.selector.reset(self.drive_mode)
        else:
            self.selector = None
            if p.amplifier_mode != old.amplifier_mode:
                if self._extended:
                    self._hand_over(p.amplifier_mode)
                else:
                    self.drive_mode = p.amplifier_mode

    def _enter_extended(self):
        if not self._extended:
            # Take over the charge path's stack-voltage offset so nothing jumps.
            self.e = self._offset_of_state()
            self._extended = True

    def _offset_of_state(self):
        p = self.params
        if self.drive_mode != 'charge':
            return 0.0
        return (1.0 - p.charge_hysteresis_factor) * (self.h - self.h_lp) / p.bouc_wen.d

    def _hand_over(self, mode):
        if mode != self.drive_mode:
            self.drive_mode = mode
            self.handover_active = True
            self.handover_count += 1
            self.last_handover_t = self.t

    def set_amplifier(self, mode):
        """Switch to 'voltage' or 'charge' drive at the next step, without a jump.

        For a selector outside the plant (e.g. one that sees the reference). The stack
        voltage then slews from its present value to the new drive's, by at most
        max_handover_step_v per step() call. With amplifier_mode 'auto' the plant's own
        selector decides, and this refuses.
        """
        if mode not in DRIVE_MODES:
            raise ValueError(f'mode must be one of {", ".join(DRIVE_MODES)}')
        if self.params.amplifier_mode == 'auto':
            raise ValueError("amplifier_mode is 'auto': the plant's selector chooses the drive")
        self._enter_extended()
        self._hand_over(mode)

    @property
    def v_stack(self):
        """Voltage across the stack (V).

        The amplifier output, plus in charge drive the part of the hysteresis the charge
        source takes up (to first order (h − h_eff)/d).
        """
        if self._extended:
            return self.v + self.e
        return self.v + self._offset_of_state()

    @property
    def drive_f_hz(self):
        """The selector's dominant-frequency estimate (Hz), nan without 'auto'."""
        return self.selector.f_hz if self.selector else math.nan

    @property
    def rate_f_eq_hz(self):
        """The rate law's equivalent frequency (Hz), nan when the law is off."""
        return self._rate.f_eq if self._rate else math.nan

    @property
    def bouc_wen_now(self):
        """The Bouc-Wen parameters in force for the next step."""
        return self._rate.params if self._rate else self._bw

    def _coefficients(self, dt):
        key = dt
        c = self._cache.get(key)
        if c is None:
            p = self.params
            n = max(1, int(math.ceil(dt * p.internal_rate_hz - 1e-9)))
            ds = dt / n
            phi, gam = discretise_mode(2.0 * math.pi * p.mode_hz, p.damping_ratio, ds)
            # Python floats, not numpy scalars: the same doubles, a quarter less time per
            # step in the inner loop below (benchmarks/core_bits.py checks the bits).
            c = (n, ds, float(phi[0, 0]), float(phi[0, 1]), float(phi[1, 0]), float(phi[1, 1]),
                 float(gam[0]), float(gam[1]),
                 1.0 - math.exp(-2.0 * math.pi * p.amp_bandwidth_hz * ds),
                 p.slew_v_per_s * ds,
                 1.0 - math.exp(-2.0 * math.pi * p.charge_corner_hz * ds))
            self._cache[key] = c
        return c

    def step(self, command, dt):
        """Apply the piezo-voltage command (V) for dt seconds; return the PlantOutput."""
        if not math.isfinite(command):
            raise ValueError('non-finite drive command refused')
        if self._extended:
            return self._step_extended(command, dt)
        p = self.params
        n, ds, p00, p01, p10, p11, g0, g1, a_bw, slew, a_lp = self._coefficients(dt)
        target = min(max(command, p.v_min), p.v_max)
        bw = self._bw
        d = bw.d
        charge = p.amplifier_mode == 'charge'
        kappa = p.charge_hysteresis_factor
        gain = self._coupling
        v, h, h_lp = self.v, self.h, self.h_lp
        x0, x1 = float(self.x[0]), float(self.x[1])
        for _ in range(n):
            dv = (target - v) * a_bw
            if dv > slew:
                dv = slew
            elif dv < -slew:
                dv = -slew
            if dv != 0.0:
                h = h_step(bw, h, dv)
                v += dv
            if charge:
                h_lp += (h - h_lp) * a_lp
                h_eff = kappa * h + (1.0 - kappa) * h_lp
            else:
                h_lp = h    # so a switch to charge drive starts without a jump
                h_eff = h
            u = gain * (d * v - h_eff)
            x0, x1 = p00 * x0 + p01 * x1 + g0 * u, p10 * x0 + p11 * x1 + g1 * u
        self.v, self.h, self.h_lp = v, h, h_lp
        self.x[0], self.x[1] = x0, x1
        self.t += dt
        self.output = self._sample()
        return self.output

    def _step_extended(self, command, dt):
        p = self.params
        n, ds, p00, p01, p10, p11, g0, g1, a_bw, slew, a_lp = self._coefficients(dt)
        target = min(max(command, p.v_min), p.v_max)
        if self.selector is not None:
            # The plant sees only its drive, so the selector runs on it (causal).
            self._hand_over(self.selector.update(target, dt))
        bw = self._rate.params if self._rate else self._bw
        d = bw.d
        charge = self.drive_mode == 'charge'
        kappa = p.charge_hysteresis_factor
        gain = self._coupling
        v, h, h_lp, e = self.v, self.h, self.h_lp, self.e
        e_start = e
        handing = self.handover_active
        lim = p.max_handover_step_v / n
        caught_up = True
        travel = 0.0
        x0, x1 = float(self.x[0]), float(self.x[1])
        for _ in range(n):
            dv = (target - v) * a_bw
            if dv > slew:
                dv = slew
            elif dv < -slew:
                dv = -slew
            if dv != 0.0:
                h = h_step(bw, h, dv)
                v += dv
                travel += abs(dv)
            if charge:
                h_lp += (h - h_lp) * a_lp
                e_target = (1.0 - kappa) * (h - h_lp) / d
            else:
                h_lp = h
                e_target = 0.0
            if handing:
                # Slew the stack-voltage offset to the new drive's value: no jump.
                de = e_target - e
                caught_up = -lim <= de <= lim
                e += min(max(de, -lim), lim)
            else:
                e = e_target
            u = gain * (d * (v + e) - h)
            x0, x1 = p00 * x0 + p01 * x1 + g0 * u, p10 * x0 + p11 * x1 + g1 * u
        if handing:
            self.handover_max_step_v = max(self.handover_max_step_v, abs(e - e_start))
            self.handover_active = not caught_up
        self.v, self.h, self.h_lp, self.e = v, h, h_lp, e
        self.x[0], self.x[1] = x0, x1
        if self._rate is not None:
            self._rate.update(travel, dt)
        self.t += dt
        self.output = self._sample()
        return self.output

    def _sample(self):
        x_apa = float(self.x[0])
        # The SG75 conditioner is calibrated so the strain gauge reads flapper-point metres
        # of the APA tip; what the flapper loses between there and the nozzle it cannot see.
        x_g = self._lever * x_apa
        w = self._play
        # Play (backlash) operator: the nozzle moves only once the gauge point pushes it
        # from one side of the gap; motion inside the gap (noise) does not pass.
        x_f = min(max(self.x_nozzle, x_g - w), x_g + w) if w > 0.0 else x_g
        self.x_nozzle = x_f
        return PlantOutput(self.v, x_apa, x_f,
                           self.strain_gauge.sample(self.t, x_g),
                           self.laser.sample(self.t, x_f))


# The assembly terms at their neutral values: the thesis's own model of its assembly
# (Table 12 on the mounted APA, nothing between gauge and laser), for tests of the model's
# identities and for runs that ask what the model alone would give.
MODEL_TERMS = {'assembly_hysteresis_factor': 1.0, 'assembly_shape_factor': 1.0,
               'flapper_hysteresis_m': 0.0}


def thesis_model(params=None):
    """Return PlantParams with the assembly terms neutral (MODEL_TERMS)."""
    return replace(params or PlantParams(), **MODEL_TERMS)


def with_bouc_wen(params, **changes):
    """Return PlantParams with some Bouc-Wen fields changed."""
    return replace(params, bouc_wen=replace(params.bouc_wen, **changes))

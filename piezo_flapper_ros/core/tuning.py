"""Tune the PI gains (and the anti-windup time constant) on a plant model to Table 7.

The thesis tuned its PI with Simulink's Response Optimization against Table 7 (rise
< 2 ms, settling < 5 ms to 1 %, overshoot < 10 %, undershoot < 1 %, bandwidth > 150 Hz at
−3 dB or 90°). Here every candidate (kp, ki) is judged on two models of the same plant:

- the nonlinear plant itself (core.plant: amplifier range and slew, Bouc-Wen, mode,
  sensors without noise) running the Table 7 step under core.loop.simulate's control law,
  watched at the plant's internal rate so that ringing between control instants counts
  (at the control instants the record is simulate()'s, hence a lockstep graph run's):
  rise, settling, overshoot, undershoot, and whether the drive stays inside the
  amplifier's range and below its slew limit (yes/no requirements);
- the loop linearised at the stack's local slope dy/dV (core/linear_loop.py), discretised
  exactly at the control rate (zero-order hold of the drive, strain gauge read at the
  step instants): closed-loop poles, bandwidth (−3 dB and −90° of reference to position),
  gain and phase margins. The slope of a hysteretic stack depends on its state, so the margins are
  taken at the smallest and the largest slope met on a quasi-static loop over the design
  stroke, the bandwidth at the relaxed state (h = 0, slope d − A).

Each requirement becomes a normalised slack (> 0 met, e.g. 1 − rise/2 ms,
(bandwidth − 150 Hz)/150 Hz, (PM − 45°)/45°); the tuner maximises the smallest slack (a
maximin design: the most margin on the tightest requirement), first on a log grid of
(kp, ki), then with a Nelder-Mead search in log space. The limiting constraint is the one
with the smallest slack; a negative slack at the optimum means the spec cannot be met at
that control rate, and its size says by how much. The back-calculation time constant is
then picked from a few candidates by the recovery from a drive into saturation.
"""

from dataclasses import dataclass, field, replace
import math

import numpy as np
from scipy import optimize

from . import thesis
from .bouc_wen import h_step
from .compensator import InverseBoucWen
from .linear_loop import LinearLoop, operating_slopes
from .loop import LoopController, simulate
from .metrics import step_info
from .pi import PIGains
from .plant import Plant
from .signals import Step


@dataclass(frozen=True)
class Spec:
    """What the tuned loop must meet: Table 7 plus robustness margins (SI, %, dB, deg)."""

    rise_time_s: float = thesis.SPEC_RISE_TIME_S
    settling_time_s: float = thesis.SPEC_SETTLING_TIME_S
    settling_band: float = thesis.SPEC_SETTLING_BAND
    overshoot_percent: float = thesis.SPEC_OVERSHOOT_PERCENT
    undershoot_percent: float = thesis.SPEC_UNDERSHOOT_PERCENT
    bandwidth_hz: float = thesis.SPEC_BANDWIDTH_HZ
    # Not in Table 7: the usual robustness floor for a loop whose gain moves with the
    # hysteresis state (and the margins Simulink's optimiser would be given).
    phase_margin_deg: float = 45.0
    gain_margin_db: float = 6.0


@dataclass(frozen=True)
class StepTest:
    """The Table 7 step: 0 → amplitude at t_step, run for duration (Section 4.4 test)."""

    amplitude: float = 10e-6
    t_step: float = 2e-3
    duration: float = 30e-3


# ------------------------------------------------------------ nonlinear step

def quiet(plant_params):
    """Return the plant without sensor noise (the tuner judges control, not noise)."""
    return replace(plant_params, strain_gauge_noise_m=0.0, laser_noise_m=0.0)


@dataclass
class StepRecord:
    """A step run on the nonlinear plant at the plant's internal rate (SI units).

    t, x_flapper, v_piezo: every internal sub-step; every `every`-th sample (from 0) is a
    control instant. drive: the command of each control step.
    """

    t: np.ndarray
    x_flapper: np.ndarray
    v_piezo: np.ndarray
    drive: np.ndarray
    every: int

    @property
    def sampled(self):
        """(t, x_flapper) at the control instants only: what a recorded run shows."""
        return self.t[::self.every], self.x_flapper[::self.every]


def step_run(plant_params, gains, rate_hz, test=StepTest(), mode='pi'):
    """Run the Table 7 step on the nonlinear plant, seen between the control instants.

    The control is core.loop.simulate's step for step (the same LoopController and
    compensator, the same order, dt from the integer-nanosecond period), and the plant
    is advanced in its own internal sub-steps, so the record shows what happens between
    control instants (a mode above the loop's Nyquist rate rings there unseen by the
    samples). At the control instants it equals simulate()'s record.
    """
    p = plant_params
    ref = Step(amplitude=test.amplitude, offset=0.0, t_step=test.t_step,
               duration=test.duration, unit='m')
    plant = Plant(p)
    ctrl = LoopController(gains, mode)
    comp = None
    if mode in ('feedforward', 'pi_feedforward'):
        comp = InverseBoucWen(p.bouc_wen, p.stroke_gain, gains.u_min, gains.u_max)
    dt = 1.0 / rate_hz
    dt_ns = int(round(1e9 / rate_hz))
    # The plant's own sub-step count for one control step (Plant._coefficients): stepping
    # it by dt/n n times uses the same sub-step and the same coefficients.
    n = max(1, int(math.ceil(dt * p.internal_rate_hz - 1e-9)))
    steps = int(round(ref.duration * rate_hz)) + 1
    t_out = np.empty(steps * n)
    x_out = np.empty(steps * n)
    v_out = np.empty(steps * n)
    drive = np.empty(steps)
    out = plant.output
    for k in range(steps):
        t = k * dt_ns * 1e-9
        r = float(ref.value(t))
        ff = comp.step(r) if comp is not None else math.nan
        u = ctrl.step(dt_ns * 1e-9, ref_displacement=r, feedforward=ff,
                      feedback=out.strain_gauge)
        drive[k] = u
        i = k * n
        t_out[i], x_out[i], v_out[i] = t, out.x_flapper, out.v_piezo
        for j in range(1, n + 1):
            out = plant.step(u, dt / n)
            if j < n:
                t_out[i + j] = t + j * dt / n
                x_out[i + j] = out.x_flapper
                v_out[i + j] = out.v_piezo
    return StepRecord(t_out, x_out, v_out, drive, n)


def step_figures(rec, test=StepTest(), band=thesis.SPEC_SETTLING_BAND):
    """Table 7 step metrics of the true nozzle position, between samples and at them.

    Returns step_info of the internal-rate record, plus 'sampled' (step_info at the
    control instants: what a recorded run shows) and the amplifier use: drive range and
    the peak rate of the piezo voltage (V/s).
    """
    info = step_info(rec.t, rec.x_flapper, test.t_step, band=band)
    info['sampled'] = step_info(*rec.sampled, test.t_step, band=band)
    dv = np.abs(np.diff(rec.v_piezo)) / np.diff(rec.t)
    info['drive_max_v'] = float(np.max(rec.drive))
    info['drive_min_v'] = float(np.min(rec.drive))
    info['slew_peak_v_per_s'] = float(np.max(dv)) if dv.size else 0.0
    return info


# ---------------------------------------------------------------- evaluation

@dataclass
class Evaluation:
    """Everything measured for one set of gains, and the slack of every requirement."""

    gains: PIGains
    step: dict
    linear: dict            # 'min', 'rest', 'max' slope -> LinearFigures
    constraints: dict       # name -> {'value', 'limit', 'kind', 'slack', 'passed', 'where'}

    @property
    def worst(self):
        """(name, slack) of the limiting constraint."""
        name = min(self.constraints, key=lambda k: self.constraints[k]['slack'])
        return name, self.constraints[name]['slack']

    @property
    def feasible(self):
        return all(c['passed'] for c in self.constraints.values())

    @property
    def score(self):
        """Return what the tuner maximises: the smallest slack.

        An unstable loop scores far below any stable one (the less unstable, the better).
        """
        c = self.constraints['stable']
        if not c['passed']:
            return -10.0 - c['value']
        return self.worst[1]


def _upper(value, limit):
    if not math.isfinite(value):
        return -1.0
    return 1.0 - value / limit


def _lower(value, limit):
    if not math.isfinite(value):
        return 1.0 if value > 0 else -1.0
    return value / limit - 1.0


def linear_loops(plant_params, rate_hz, stroke_m=thesis.CLOSED_LOOP_STROKE_M):
    """{'min', 'rest', 'max'}: LinearLoop at the operating slopes of the design stroke."""
    slopes = operating_slopes(plant_params, stroke_m)
    return {name: LinearLoop(plant_params, s, rate_hz)
            for name, s in zip(('min', 'rest', 'max'), slopes)}


def evaluate(gains, plant_params, rate_hz, spec=Spec(), test=StepTest(), mode='pi',
             loops=None, stroke_m=thesis.CLOSED_LOOP_STROKE_M):
    """Measure one set of gains against the spec on the (noise-free) plant model.

    ``loops``: linear_loops(...) of this plant and rate, computed once by the caller
    when many gains are judged.
    """
    quiet_plant = quiet(plant_params)
    if loops is None:
        loops = linear_loops(quiet_plant, rate_hz, stroke_m)
    lin = {name: loop.figures(gains) for name, loop in loops.items()}
    cons = {}

    def add(name, value, limit, kind, where):
        slack = _upper(value, limit) if kind == 'max' else _lower(value, limit)
        cons[name] = {'value': value, 'limit': limit, 'kind': kind, 'slack': slack,
                      'passed': slack >= 0.0, 'where': where}

    def hard(name, value, limit, passed, where):
        # A yes/no requirement: it never limits while met, and any other slack it beats.
        cons[name] = {'value': value, 'limit': limit, 'kind': 'must', 'passed': passed,
                      'slack': math.inf if passed else -1.0, 'where': where}

    stable = all(q.stable for q in lin.values())
    rho = max(q.spectral_radius for q in lin.values())
    hard('stable', rho, 1.0, stable, 'linear loop at every operating slope: largest |pole|')
    if stable:
        try:
            info = step_figures(step_run(quiet_plant, gains, rate_hz, test, mode), test,
                                spec.settling_band)
        except ValueError:
            info = {}
    else:
        info = {}
    where = f'nonlinear plant, {test.amplitude * 1e6:g} um step'
    add('rise_time_s', info.get('rise_time_s', math.nan), spec.rise_time_s, 'max', where)
    add('settling_time_s', info.get('settling_time_s', math.nan), spec.settling_time_s,
        'max', where)
    add('overshoot_percent', info.get('overshoot_percent', math.nan),
        spec.overshoot_percent, 'max', where)
    add('undershoot_percent', info.get('undershoot_percent', math.nan),
        spec.undershoot_percent, 'max', where)
    bw = lin['rest'].bandwidth_hz
    add('bandwidth_hz', bw, spec.bandwidth_hz, 'min',
        'linear loop at rest (slope d - A): min of -3 dB and -90 deg')
    pm = min(q.phase_margin_deg for q in lin.values())
    gm = min(q.gain_margin_db for q in lin.values())
    add('phase_margin_deg', pm, spec.phase_margin_deg, 'min',
        'linear loop, worst operating slope')
    add('gain_margin_db', gm, spec.gain_margin_db, 'min', 'linear loop, worst operating slope')
    p = plant_params
    if info:
        # The plant clamps the drive to [v_min, v_max] and its rate at the slew limit:
        # touching either means the linear design no longer holds.
        inside = p.v_min < info['drive_min_v'] and info['drive_max_v'] < p.v_max
        hard('amplifier_range', [info['drive_min_v'], info['drive_max_v']],
             [p.v_min, p.v_max], inside, where + ': drive command stays inside the range')
        hard('amplifier_slew', info['slew_peak_v_per_s'], p.slew_v_per_s,
             info['slew_peak_v_per_s'] < 0.999 * p.slew_v_per_s,
             where + ': piezo voltage rate below the slew limit (V/s)')
    return Evaluation(gains=gains, step=info, linear=lin, constraints=cons)


# ---------------------------------------------------------------------- tuning

@dataclass
class TuningResult:
    """Tuned gains, what they achieve, and whether (and by how much) the spec is met."""

    gains: PIGains
    rate_hz: float
    mode: str
    evaluation: Evaluation
    spec: Spec
    test: StepTest
    slopes: tuple
    message: str
    evaluations: int
    antiwindup: dict = field(default_factory=dict)

    @property
    def feasible(self):
        return self.evaluation.feasible

    @property
    def limiting(self):
        return self.evaluation.worst[0]

    def summary(self):
        """Plain dict for reports and the gains file's comments."""
        e = self.evaluation
        lin = {k: vars(q) | {'bandwidth_hz': q.bandwidth_hz} for k, q in e.linear.items()}
        return {'kp': self.gains.kp, 'ki': self.gains.ki,
                'antiwindup': self.gains.antiwindup,
                'tracking_time_constant': self.gains.tracking_time_constant,
                'u_min': self.gains.u_min, 'u_max': self.gains.u_max,
                'rate_hz': self.rate_hz, 'mode': self.mode, 'feasible': self.feasible,
                'limiting_constraint': self.limiting,
                'limiting_slack': e.worst[1], 'message': self.message,
                'constraints': e.constraints, 'step': e.step, 'linear': lin,
                'operating_slopes_m_per_v': list(self.slopes),
                'step_test': vars(self.test), 'spec': vars(self.spec),
                'evaluations': self.evaluations, 'antiwindup_search': self.antiwindup}


def _shortfall(evaluation):
    parts = []
    for name, c in sorted(evaluation.constraints.items(), key=lambda kv: kv[1]['slack']):
        if c['passed']:
            continue
        if c['kind'] in ('max', 'min') and math.isfinite(c['value']):
            diff = c['value'] - c['limit']
            parts.append(f"{name} {c['value']:.4g} against {c['kind']} {c['limit']:.4g} "
                         f"(short by {abs(diff):.3g}, {100.0 * abs(c['slack']):.3g} % of "
                         'the limit)')
        else:
            parts.append(f"{name} fails ({c['where']})")
    return '; '.join(parts)


def tune(plant_params, rate_hz, spec=Spec(), test=StepTest(), mode='pi',
         stroke_m=thesis.CLOSED_LOOP_STROKE_M, grid=(9, 13), tune_antiwindup=True):
    """Find (kp, ki) maximising the smallest slack of the spec, then the anti-windup Tt.

    The search is centred on the gains that put the crossover of the integral-dominated
    loop at the bandwidth spec: ki0 = 2π·f_bw / G0 with G0 = stroke_gain·(d − A), the
    loop gain at rest. Returns a TuningResult; its message says whether the spec is met
    and, if not, which requirement misses and by how much.
    """
    if not (rate_hz > 0.0 and math.isfinite(rate_hz)):
        raise ValueError('rate_hz must be a positive finite number')
    p = quiet(plant_params)
    loops = linear_loops(p, rate_hz, stroke_m)
    slopes = tuple(loops[k].slope for k in ('min', 'rest', 'max'))
    g0 = p.stroke_gain * slopes[1]
    ki0 = 2.0 * math.pi * spec.bandwidth_hz / g0
    kp0 = 1.0 / g0
    base = PIGains(u_min=p.v_min, u_max=p.v_max)
    cache = {}

    def judge(log_kp, log_ki):
        key = (round(log_kp, 6), round(log_ki, 6))
        if key not in cache:
            gains = replace(base, kp=10.0 ** log_kp, ki=10.0 ** log_ki)
            cache[key] = evaluate(gains, p, rate_hz, spec, test, mode, loops)
        return cache[key]

    def cost(q):
        return -judge(*q).score

    # kp·G0 from 1e-3 to 1 (the loop is integral dominated), ki within a decade and a half
    # either side of the crossover estimate.
    kps = np.linspace(math.log10(1e-3 * kp0), math.log10(kp0), grid[0])
    kis = np.linspace(math.log10(ki0) - 1.0, math.log10(ki0) + 1.5, grid[1])
    best = min(((a, b) for a in kps for b in kis), key=cost)
    sol = optimize.minimize(cost, np.array(best), method='Nelder-Mead',
                            options={'xatol': 1e-3, 'fatol': 1e-4, 'maxfev': 150,
                                     'initial_simplex': np.array([best,
                                                                  (best[0] + 0.2, best[1]),
                                                                  (best[0], best[1] + 0.1)])})
    q = sol.x if sol.fun <= cost(best) else np.array(best)
    # Nelder-Mead may wander below the grid's kp: keep kp within the searched range.
    q[0] = float(np.clip(q[0], kps[0], kps[-1]))
    ev = judge(*q)
    gains = ev.gains
    aw = {}
    if tune_antiwindup:
        gains, aw = tune_tracking_time(p, gains, rate_hz, mode)
        ev = evaluate(gains, p, rate_hz, spec, test, mode, loops)
    name, slack = ev.worst
    if ev.feasible:
        msg = (f'Table 7 met at {rate_hz:g} Hz with margin: the limiting requirement is '
               f'{name}, {100.0 * slack:.3g} % inside its limit')
    else:
        msg = (f'Table 7 cannot be met at {rate_hz:g} Hz on this model; the best gains '
               f'found miss: {_shortfall(ev)}')
    return TuningResult(gains=gains, rate_hz=float(rate_hz), mode=mode, evaluation=ev,
                        spec=spec, test=test, slopes=tuple(slopes), message=msg,
                        evaluations=len(cache), antiwindup=aw)


def saturation_recovery(plant_params, gains, rate_hz, mode='pi', hold_s=10e-3,
                        after_s=20e-3):
    """Settling time (s, 1 %) after leaving saturation: unreachable target, then half stroke.

    The reference asks for 1.2× the stroke the amplifier can reach (so the drive sits at
    u_max for hold_s and a windup-prone integral grows), then for half the closed-loop
    design stroke; the time to settle within 1 % of that second step is returned (nan if
    it does not settle within after_s).
    """
    p = plant_params
    bw = p.bouc_wen
    reach = p.stroke_gain * (bw.d * p.v_max - h_step(bw, 0.0, p.v_max))
    high, low = 1.2 * reach, 0.5 * thesis.CLOSED_LOOP_STROKE_M

    class _Profile:
        duration = hold_s + after_s
        unit = 'm'

        @staticmethod
        def value(t):
            return high if t < hold_s else low

    rec = simulate(_Profile(), rate_hz, mode=mode, plant_params=p, gains=gains)
    info = step_info(rec.t, rec.x_flapper, hold_s, y0=float(rec.x_flapper[rec.t < hold_s][-1]),
                     yf=low, band=thesis.SPEC_SETTLING_BAND)
    return info['settling_time_s'], info


def tune_tracking_time(plant_params, gains, rate_hz, mode='pi'):
    """Pick the back-calculation time constant with the fastest recovery from saturation.

    Candidates: 1/4 to 64 control steps (geometric) and the control_toolbox default
    kp/ki. Ties within 2 % go to the largest Tt (the gentlest reset of the integral).
    Returns (gains with antiwindup='back_calculation' and the Tt, {Tt: settling s}).
    """
    dt = 1.0 / rate_hz
    cands = sorted(set([dt * 2.0 ** k for k in range(-2, 7)]
                       + ([gains.kp / gains.ki] if gains.kp > 0.0 and gains.ki > 0.0 else [])))
    results = {}
    for tt in cands:
        g = replace(gains, antiwindup='back_calculation', tracking_time_constant=tt)
        ts, _ = saturation_recovery(plant_params, g, rate_hz, mode)
        results[tt] = ts if math.isfinite(ts) else math.inf
    best = min(results.values())
    if not math.isfinite(best):
        chosen = cands[0]
    else:
        chosen = max(tt for tt, ts in results.items() if ts <= best * 1.02 + 1e-12)
    return (replace(gains, antiwindup='back_calculation', tracking_time_constant=chosen),
            {'candidates_s': list(results), 'recovery_settling_s': list(results.values()),
             'chosen_s': chosen})

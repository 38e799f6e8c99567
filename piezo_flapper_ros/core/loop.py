"""The control law per step for each operating mode, and an in-process closed-loop run.

The PI controller node calls `LoopController.step` with exactly the values it received over
topics, so a lockstep run of the node graph and `simulate()` here produce the same numbers.
"""

from array import array
from dataclasses import dataclass
import math

import numpy as np

from .adaptive import AdaptiveSettings, DriveAdaptiveInverse, settings_for_plant
from .bouc_wen import BoucWenParams
from .compensator import InverseBoucWen, ReferencePreview
from .pi import PIController, PIGains
from . import thesis

# Section 4.3 / Fig. 41: open loop, feedforward compensator only, PI only, PI + compensator.
MODES = ('open_loop', 'feedforward', 'pi', 'pi_feedforward')


class LoopController:
    """Drive voltage from reference, feedforward and feedback, for one of MODES."""

    def __init__(self, gains=None, mode='pi_feedforward'):
        if mode not in MODES:
            raise ValueError(f'mode must be one of {", ".join(MODES)}')
        self.pi = PIController(gains or PIGains())
        self.mode = mode
        self.drive = 0.0
        self._switching = False
        self._ramp = None       # [displacement at the join (m), ramp length (s), elapsed (s)]

    def set_mode(self, mode):
        """Switch mode bumplessly: the integral takes up the difference to the last drive."""
        if mode not in MODES:
            raise ValueError(f'mode must be one of {", ".join(MODES)}')
        if mode != self.mode and mode in ('pi', 'pi_feedforward'):
            self._switching = True
        self.mode = mode

    @property
    def ramping(self):
        """True while the reference ramp of a join (start_from with ramp_s) is under way."""
        return self._ramp is not None

    def start_from(self, drive, feedback=None, ramp_s=0.0):
        """Join a running actuator: the next PI step outputs `drive` (V), not a step to it.

        With ``ramp_s`` > 0 and the ``feedback`` (m) at the join, the PI's reference moves
        from that displacement to the true one over ramp_s (s) of steps: a controller
        joining a stack that its watchdog drove to the safe voltage, far from the
        reference, brings it back along a ramp instead of with its full step response
        (at the 500 Hz real-time gains, ~10 V per step for a 10 um error).
        """
        self.drive = float(drive)
        if self.mode in ('pi', 'pi_feedforward'):
            self._switching = True
        self._ramp = None
        if ramp_s > 0.0 and feedback is not None and math.isfinite(feedback):
            self._ramp = [float(feedback), float(ramp_s), 0.0]

    def step(self, dt, ref_displacement=math.nan, ref_voltage=math.nan, feedforward=math.nan,
             feedback=math.nan):
        """Return the drive voltage (V) for this step; the inputs a mode needs must be finite."""
        g = self.pi.gains
        mode = self.mode
        if mode == 'open_loop':
            u = _need(ref_voltage, 'voltage reference')
            u = min(max(u, g.u_min), g.u_max)
        elif mode == 'feedforward':
            u = _need(feedforward, 'feedforward')
            u = min(max(u, g.u_min), g.u_max)
        else:
            r = _need(ref_displacement, 'displacement reference')
            y = _need(feedback, 'feedback')
            if self._ramp is not None:
                y0, length, elapsed = self._ramp
                if not self._switching:
                    elapsed += dt
                w = min(1.0, elapsed / length)
                r = y0 + (r - y0) * w
                self._ramp = None if w >= 1.0 else [y0, length, elapsed]
            e = r - y
            ff = _need(feedforward, 'feedforward') if mode == 'pi_feedforward' else 0.0
            if self._switching:
                # Bumpless entry: this step's output equals the last drive.
                self.pi.integral = self.drive - g.kp * e - ff
                self._switching = False
            u = self.pi.step(e, dt, ff)
        self.drive = u
        return u


# A stack holding more than this is a running plant a controller joins ('held' rule of
# StampedLoop): its first drive then equals the held voltage (bumpless restart); below it a
# fresh run starts as simulate() does, with kp*e + ff.
JOIN_THRESHOLD_V = 1e-3
# While a join's ramp is under way, a stack voltage further than this from the last drive
# means the plant is not applying our drives (yet): each applied drive shows in the next
# sample within the amplifier's lag, and the ramp's drive steps stay well below 1 V.
JOIN_FOLLOW_V = 1.0
# Longest step (in nominal periods) the integral advances by in one go: a real-time tick
# that ran late integrates a few periods; a restart or a cut may leave seconds.
MAX_DT_STEPS = 10
JOIN_RULES = ('always', 'never', 'held')


class StampedLoop:
    """A LoopController stepped on stamped samples, as the PI controller node steps it.

    dt is the stamps' difference, at most MAX_DT_STEPS nominal periods (one while a join's
    ramp runs: a joining controller's first samples come irregularly, and a gap integrated
    in one go would step the drive, 6.3 V measured after a real-time restart). At the
    first sample the controller joins the stack's voltage (``join``: 'always', 'never', or
    'held' when the stack holds more than JOIN_THRESHOLD_V) along a ``ramp_s`` reference
    ramp, and joins again from the stack's voltage while the ramp runs and the stack does
    not follow its drives. The real-time test replays a run through this class to show
    that the graph's figures are the core's under the run's recorded timing.
    """

    def __init__(self, loop, nominal_dt, join='never', ramp_s=0.0):
        if join not in JOIN_RULES:
            raise ValueError(f'join must be one of {", ".join(JOIN_RULES)}')
        self.loop = loop
        self.nominal_dt = float(nominal_dt)
        self.join = join
        self.ramp_s = float(ramp_s)
        self.last_ns = None
        self.v_joined = 0.0     # the stack's voltage at the first sample (V)
        self.rejoins = 0        # joins repeated while the stack did not follow the drives
        self.rejoined_from = None   # (stack V, last drive V) of the latest re-join

    @property
    def needs_stack_voltage(self):
        """True while step() uses the stack voltage: the first sample and a join's ramp."""
        return self.last_ns is None or self.loop.ramping

    def step(self, t_ns, feedback, stack_voltage=math.nan, ref_displacement=math.nan,
             ref_voltage=math.nan, feedforward=math.nan):
        """Return the drive (V) for the sample stamped t_ns (int ns).

        Raises ValueError as LoopController.step does; a step that raises still counts as
        taken (the next dt runs from t_ns).
        """
        loop = self.loop
        if self.last_ns is None:
            dt = self.nominal_dt
            self.v_joined = stack_voltage if math.isfinite(stack_voltage) else 0.0
            if self.join == 'always' or (self.join == 'held'
                                         and abs(self.v_joined) > JOIN_THRESHOLD_V):
                loop.start_from(self.v_joined, feedback, self.ramp_s)
        else:
            dt = min((t_ns - self.last_ns) * 1e-9, MAX_DT_STEPS * self.nominal_dt)
            if loop.ramping:
                dt = min(dt, self.nominal_dt)
                v = stack_voltage
                if math.isfinite(v) and abs(v - loop.drive) > JOIN_FOLLOW_V:
                    # The plant still steps at its safe voltage, or refuses our first drives
                    # as stale: the integral would wind up on an error no drive of ours
                    # acted on (measured: 43 V after 27 such samples, then a 19 V jump).
                    self.rejoins += 1
                    self.rejoined_from = (v, loop.drive)
                    loop.start_from(v, feedback, self.ramp_s)
        try:
            return loop.step(dt, ref_displacement=ref_displacement, ref_voltage=ref_voltage,
                             feedforward=feedforward, feedback=feedback)
        finally:
            self.last_ns = t_ns


def _need(value, what):
    if not math.isfinite(value):
        raise ValueError(f'{what} missing or non-finite')
    return value


@dataclass
class RunRecord:
    """Arrays of one closed-loop run, one row per control step (SI units)."""

    t: np.ndarray
    reference: np.ndarray      # m or V (the reference's unit)
    feedforward: np.ndarray    # V (nan where unused)
    drive: np.ndarray          # V commanded
    v_piezo: np.ndarray        # V across the stack (end of step)
    strain_gauge: np.ndarray   # m
    laser: np.ndarray          # m
    x_flapper: np.ndarray      # m, true nozzle point
    estimate: np.ndarray = None  # adaptive runs: (A, B, C) in use at each step, SI


def simulate(reference, rate_hz, mode='pi_feedforward', plant_params=None, gains=None,
             compensator_params=None, duration=None, adaptive=None, plant_changes=(),
             lead_periods=0.0, charge_factor=thesis.CHARGE_HYSTERESIS_RATIO):
    """Run the loop in process, with the same step order the node graph uses.

    Step k: the plant's sample at t_k (strain gauge) and the reference at t_k give the
    drive, which the plant holds over [t_k, t_k+1).

    ``adaptive`` (feedforward modes only): True, or AdaptiveSettings, runs the
    compensator as an AdaptiveInverseBoucWen seeded with compensator_params (True:
    settings_for_plant of the default PlantParams at rate_hz); it observes the plant's
    piezo voltage and strain gauge at t_k before making the feedforward at t_k, and
    RunRecord.estimate holds the (A, B, C) it used. ``plant_changes``: (t_s, PlantParams)
    pairs, each applied with Plant.set_params at the first step with t_k >= t_s (a live
    change).
    ``lead_periods``: the compensator inverts the reference this many periods ahead
    (ReferencePreview; the compensator node's `lead_periods`). An adaptive compensator
    keeps one estimate per amplifier drive (DriveAdaptiveInverse, the charge one seeded
    with A x ``charge_factor``) and follows the drive the plant reports with each sample.
    """
    is_adaptive = adaptive is not None and adaptive is not False
    need_ff = mode in ('feedforward', 'pi_feedforward')
    if is_adaptive and not need_ff:
        raise ValueError('adaptive needs a feedforward mode (feedforward or pi_feedforward)')
    # Here: pi_controller imports this module for LoopController.
    from .plant import Plant, PlantParams
    plant = Plant(plant_params)
    p = plant.params
    # The compensator's model is its own (the compensator node's default, Table 12, unless
    # given): never the plant's set, which it would invert exactly (issue 18).
    compensator_params = compensator_params or BoucWenParams()
    changes = sorted(plant_changes, key=lambda c: c[0])
    ctrl = LoopController(gains, mode)
    g = ctrl.pi.gains
    comp = None
    if is_adaptive:
        settings = adaptive
        if not isinstance(adaptive, AdaptiveSettings):
            # The nominal thesis plant's noise and lag, as the node's defaults: the
            # running plant's own figures are not the compensator's to know (issue 18).
            settings = settings_for_plant(PlantParams(), rate_hz)
        comp = DriveAdaptiveInverse(compensator_params, p.stroke_gain,
                                    g.u_min, g.u_max, settings, charge_factor,
                                    plant.drive_mode)
    elif need_ff:
        comp = InverseBoucWen(compensator_params, p.stroke_gain,
                              g.u_min, g.u_max)
    preview = ReferencePreview(lead_periods)
    dt = 1.0 / rate_hz
    # The nodes pair messages by integer-nanosecond stamps and take the controller's dt
    # from them: do the same so this run and a lockstep graph run agree to the bit.
    dt_ns = int(round(1e9 / rate_hz))
    dt_ctrl = dt_ns * 1e-9
    duration = reference.duration if duration is None else duration
    n = int(round(duration * rate_hz)) + 1
    # One column of doubles per RunRecord field, filled step by step: cheaper per step
    # than a numpy row, and the same bits.
    cols = [array('d', bytes(8 * n)) for _ in range(8)]
    c_t, c_r, c_ff, c_u, c_v, c_sg, c_laser, c_x = cols
    est = np.empty((n, 3)) if is_adaptive else None
    out = plant.output
    value = reference.value
    open_loop = mode == 'open_loop'
    for k in range(n):
        t = k * dt_ns * 1e-9
        r = float(value(t))
        ff = math.nan
        if need_ff:
            if is_adaptive:
                comp.set_drive(plant.drive_mode)
                comp.observe(out.v_piezo, out.strain_gauge, dt_ctrl)
            ff = comp.step(preview.step(r))
        if open_loop:
            u = ctrl.step(dt_ctrl, ref_voltage=r)
        else:
            u = ctrl.step(dt_ctrl, ref_displacement=r, feedforward=ff,
                          feedback=out.strain_gauge)
        if is_adaptive:
            q = comp.params
            est[k] = (q.A, q.B, q.C)
        c_t[k] = t
        c_r[k] = r
        c_ff[k] = ff
        c_u[k] = u
        c_v[k] = out.v_piezo
        c_sg[k] = out.strain_gauge
        c_laser[k] = out.laser
        c_x[k] = out.x_flapper
        while changes and t >= changes[0][0]:
            plant.set_params(changes.pop(0)[1])
        out = plant.step(u, dt)
    return RunRecord(*(np.frombuffer(c, dtype=float).copy() for c in cols), estimate=est)

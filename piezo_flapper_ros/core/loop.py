"""The control law per step for each operating mode, and an in-process closed-loop run.

The PI controller node calls `LoopController.step` with exactly the values it received over
topics, so a lockstep run of the node graph and `simulate()` here produce the same numbers.
"""

from dataclasses import dataclass
import math

import numpy as np

from .compensator import InverseBoucWen
from .pi import PIController, PIGains
from .plant import Plant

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

    def set_mode(self, mode):
        """Switch mode bumplessly: the integral takes up the difference to the last drive."""
        if mode not in MODES:
            raise ValueError(f'mode must be one of {", ".join(MODES)}')
        if mode != self.mode and mode in ('pi', 'pi_feedforward'):
            self._switching = True
        self.mode = mode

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
            e = _need(ref_displacement, 'displacement reference') - _need(feedback, 'feedback')
            ff = _need(feedforward, 'feedforward') if mode == 'pi_feedforward' else 0.0
            if self._switching:
                # Bumpless entry: this step's output equals the last drive.
                self.pi.integral = self.drive - g.kp * e - ff
                self._switching = False
            u = self.pi.step(e, dt, ff)
        self.drive = u
        return u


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


def simulate(reference, rate_hz, mode='pi_feedforward', plant_params=None, gains=None,
             compensator_params=None, duration=None):
    """Run the loop in process, with the same step order the node graph uses.

    Step k: the plant's sample at t_k (strain gauge) and the reference at t_k give the
    drive, which the plant holds over [t_k, t_k+1).
    """
    plant = Plant(plant_params)
    p = plant.params
    ctrl = LoopController(gains, mode)
    need_ff = mode in ('feedforward', 'pi_feedforward')
    comp = None
    if need_ff:
        comp = InverseBoucWen(compensator_params or p.bouc_wen, p.stroke_gain,
                              ctrl.pi.gains.u_min, ctrl.pi.gains.u_max)
    dt = 1.0 / rate_hz
    # The nodes pair messages by integer-nanosecond stamps and take the controller's dt
    # from them: do the same so this run and a lockstep graph run agree to the bit.
    dt_ns = int(round(1e9 / rate_hz))
    dt_ctrl = dt_ns * 1e-9
    duration = reference.duration if duration is None else duration
    n = int(round(duration * rate_hz)) + 1
    rows = np.full((n, 8), np.nan)
    out = plant.output
    for k in range(n):
        t = k * dt_ns * 1e-9
        r = float(reference.value(t))
        ff = comp.step(r) if need_ff else math.nan
        if mode == 'open_loop':
            u = ctrl.step(dt_ctrl, ref_voltage=r)
        else:
            u = ctrl.step(dt_ctrl, ref_displacement=r, feedforward=ff,
                          feedback=out.strain_gauge)
        rows[k] = (t, r, ff, u, out.v_piezo, out.strain_gauge, out.laser, out.x_flapper)
        out = plant.step(u, dt)
    return RunRecord(*(rows[:, i].copy() for i in range(8)))

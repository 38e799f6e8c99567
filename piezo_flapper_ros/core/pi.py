"""PI position controller on the strain-gauge signal (thesis Section 3.7, Fig. 40/41).

The integral is stored as ∫Ki·e·dt (not ∫e·dt), so a live change of Ki changes the slope
of the integral, never its value: no bump in the drive (control_toolbox PR #294 does the
same). Output = clamp(Kp·e + I + feedforward, u_min, u_max). Anti-windup is either
back-calculation (I += dt·Ki·e + (1 − e^(−dt/Tt))·(u_sat − u), the exact step of
dI/dt = (u_sat − u)/Tt, stable for any dt/Tt) or conditional integration (no
integration while saturated and the error pushes further into the limit), or none.
"""

from dataclasses import dataclass, replace
import math

ANTIWINDUP = ('none', 'back_calculation', 'conditional_integration')


@dataclass(frozen=True)
class PIGains:
    """PI settings; the defaults are tuned on this model (docs/model.md, test_pi.py)."""

    kp: float = 1.0e5            # V/m
    ki: float = 5.0e9            # V/(m·s)
    u_min: float = -20.0         # V, LA75C output range (Section 3.6)
    u_max: float = 150.0         # V
    antiwindup: str = 'back_calculation'
    tracking_time_constant: float = 0.0   # s; 0 means Kp/Ki (control_toolbox's default)

    def problems(self):
        """Return the reasons these gains are unusable (empty when fine)."""
        out = []
        for name in ('kp', 'ki', 'u_min', 'u_max', 'tracking_time_constant'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'{name} must be finite')
        if out:
            return out
        if self.kp < 0.0 or self.ki < 0.0:
            out.append('kp and ki must be >= 0')
        if not self.u_min < self.u_max:
            out.append(f'output limits must be ordered: u_min {self.u_min} < u_max {self.u_max}')
        if self.antiwindup not in ANTIWINDUP:
            out.append(f'antiwindup must be one of {", ".join(ANTIWINDUP)}')
        if self.tracking_time_constant < 0.0:
            out.append('tracking_time_constant must be >= 0 s')
        if (self.antiwindup == 'back_calculation' and self.tracking_time_constant == 0.0
                and (self.kp == 0.0 or self.ki == 0.0)):
            out.append('back_calculation needs tracking_time_constant > 0 when kp or ki is 0 '
                       '(the default Tt = kp/ki is undefined)')
        return out

    @property
    def tt(self):
        if self.tracking_time_constant > 0.0:
            return self.tracking_time_constant
        return self.kp / self.ki if self.ki > 0.0 and self.kp > 0.0 else math.inf


class PIController:
    """Discrete PI with saturation, selectable anti-windup, feedforward and bumpless gains."""

    def __init__(self, gains=None):
        self.gains = gains or PIGains()
        bad = self.gains.problems()
        if bad:
            raise ValueError('PI gains: ' + '; '.join(bad))
        self.integral = 0.0      # V, ∫Ki·e·dt
        self.u = 0.0             # last saturated output, V
        self.saturated = False

    def set_gains(self, gains):
        bad = gains.problems()
        if bad:
            raise ValueError('PI gains: ' + '; '.join(bad))
        self.gains = gains

    def update_gains(self, **changes):
        self.set_gains(replace(self.gains, **changes))

    def reset(self, integral=0.0):
        self.integral = float(integral)
        self.u = 0.0
        self.saturated = False

    def step(self, error, dt, feedforward=0.0):
        """Return the saturated output (V) for this error (m) over a step of dt seconds."""
        if not (math.isfinite(error) and math.isfinite(feedforward)):
            raise ValueError('non-finite error or feedforward refused')
        if not (dt > 0.0 and math.isfinite(dt)):
            return self.u
        g = self.gains
        u_raw = g.kp * error + self.integral + feedforward
        u = min(max(u_raw, g.u_min), g.u_max)
        self.saturated = u != u_raw
        # The integral is advanced after the output, so this step's command uses the
        # state the previous steps built (forward Euler on the integral).
        if g.antiwindup == 'back_calculation':
            # dI/dt = (u - u_raw)/Tt integrated exactly over the step. Forward Euler
            # (dt/Tt) overshoots once dt > Tt and diverges past 2·Tt; at the defaults
            # Tt = kp/ki = 20 us against a 100 us step, so the output would chatter
            # between the limits while the integral grows without bound.
            # 1 - exp(-dt/Tt) <= 1 never removes more than the excess.
            self.integral += dt * g.ki * error - math.expm1(-dt / g.tt) * (u - u_raw)
        elif g.antiwindup == 'conditional_integration':
            if not (self.saturated and error * (u_raw - u) > 0.0):
                self.integral += dt * g.ki * error
        else:
            self.integral += dt * g.ki * error
        self.u = u
        return u

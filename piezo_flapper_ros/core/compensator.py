"""Inverse Bouc-Wen feedforward in Rakotondrabe's inverse multiplicative structure.

    V = (y_ref + ĥ) / d,   ĥ = the Bouc-Wen state driven by V itself

(thesis Section 3.4.5, ref. [34]). ĥ depends on the V it produces, so each step solves
d·V − ĥ(V) = y_ref exactly for V (a monotone scalar equation while d > 2AB/(B+C),
the forward map's smallest slope; Newton with a bracket). Solving it rather than using
last step's ĥ removes the one-sample lag, so compensator ∘ model is the identity.

The displacement reference is at the flapper's nozzle point; the Bouc-Wen model gives the
APA's free stroke. `stroke_gain` (flapper metres per free-stroke metre: the stiffness
coupling times the lever, docs/model.md) converts one to the other.
"""

import math

from .bouc_wen import BoucWenParams, h_step, slope_dh_dv


class InverseBoucWen:
    """Feedforward voltage for a wanted displacement, clamped to the amplifier's range."""

    def __init__(self, params=None, stroke_gain=1.0, v_min=-20.0, v_max=150.0):
        self.params = params or BoucWenParams()
        problem = self.params.invertibility_problem()
        if problem:
            raise ValueError(problem)
        if not (stroke_gain > 0.0 and math.isfinite(stroke_gain)):
            raise ValueError('stroke_gain must be a positive finite number')
        if not v_min < v_max:
            raise ValueError('v_min must be below v_max')
        self.stroke_gain = float(stroke_gain)
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.v = 0.0
        self.h = 0.0

    def set_params(self, params):
        """Swap the model live; the state carries over so the output does not jump."""
        problem = params.invertibility_problem()
        if problem:
            raise ValueError(problem)
        self.params = params

    def rebase(self, params, stroke_gain):
        """Swap the model and stroke gain live with no step in the voltage (bumpless).

        V = (y/g + h)/d jumps when d or g changes at the same h. Instead h is moved so
        the new model predicts, at the voltage held now, the displacement the old one
        did: h' = d'·v − (g/g')·(d·v − h). The offset then fades as the Bouc-Wen state
        forgets its start, over about 1/(B + |C|) volts of voltage travel (docs/model.md).
        A change of A, B or C alone leaves h as it is.
        """
        y = self.model_output()
        self.set_params(params)
        if not (stroke_gain > 0.0 and math.isfinite(stroke_gain)):
            raise ValueError('stroke_gain must be a positive finite number')
        self.stroke_gain = float(stroke_gain)
        self.h = params.d * self.v - y / self.stroke_gain

    def set_limits(self, stroke_gain, v_min, v_max):
        """Change the stroke gain and the voltage window live (the state carries over)."""
        self.stroke_gain = float(stroke_gain)
        self.v_min, self.v_max = float(v_min), float(v_max)

    def reset(self, v0=0.0, h0=0.0):
        self.v = float(v0)
        self.h = float(h0)

    def model_output(self):
        """Displacement (m, nozzle point) the model predicts for the current voltage."""
        return self.stroke_gain * (self.params.d * self.v - self.h)

    def step(self, y_ref):
        """Return the voltage for the displacement reference y_ref (metres)."""
        if not math.isfinite(y_ref):
            raise ValueError('non-finite displacement reference')
        p = self.params
        d = p.d
        target = y_ref / self.stroke_gain
        v0, h0 = self.v, self.h
        # The residual d·V − ĥ(V) − target, with ĥ(V) = h_step(p, h0, V − v0), is written
        # out where it is needed so each ĥ is computed once (the state kept is the last).
        lo, hi = self.v_min, self.v_max
        h = h_step(p, h0, lo - v0)
        if d * lo - h - target >= 0.0:
            v = lo
        else:
            h = h_step(p, h0, hi - v0)
            if d * hi - h - target <= 0.0:
                v = hi
            else:
                v = min(max(v0 + (target - (d * v0 - h0)) / d, lo), hi)
                for _ in range(50):
                    h = h_step(p, h0, v - v0)
                    r = d * v - h - target
                    if r > 0.0:
                        hi = v
                    else:
                        lo = v
                    if abs(r) <= 1e-15 or hi - lo <= 1e-12:
                        break
                    slope = d - slope_dh_dv(p, h, v - v0)
                    nxt = v - r / slope if slope > 0.0 else 0.5 * (lo + hi)
                    v = nxt if lo < nxt < hi else 0.5 * (lo + hi)
                else:
                    h = h_step(p, h0, v - v0)   # the last Newton step's v is untried
        self.h = h
        self.v = v
        return v


class ReferencePreview:
    """The displacement reference `lead` sample periods ahead, from its last three samples.

    The drive made from the sample at t_k is held over [t_k, t_k+1), so the plant first
    shows it at t_k+1: a feedforward that inverts y_ref(t_k) reaches the flapper one
    period late, a phase lag of 360°·f/rate (3.6° at 100 Hz and 10 kHz) that the
    thesis's hysteresis metric reads as a loop of sin(lag) of the range. Inverting the
    reference one period ahead removes that part. The reference is smooth and sampled on a
    uniform grid, so the quadratic through its last three samples (Newton backward
    differences) predicts it to third order: for a sine of amplitude a the error is at most
    a·(2π f T)³·lead(lead+1)(lead+2)/6, 1e-4 of a at 100 Hz, 10 kHz, lead 1, and in phase
    with the reference, so it opens no loop. lead 0 (the thesis's compensator) passes
    the reference through unchanged.
    """

    def __init__(self, lead=0.0):
        self.lead = float(lead)
        self._last = []

    def reset(self):
        self._last = []

    def step(self, y_ref):
        """Return the reference predicted `lead` periods after this sample (metres)."""
        last = self._last
        last.append(float(y_ref))
        if len(last) > 3:
            del last[0]
        s = self.lead
        if s == 0.0 or len(last) < 2:
            return float(y_ref)
        d1 = last[-1] - last[-2]
        if len(last) < 3:
            return last[-1] + s * d1
        d2 = last[-1] - 2.0 * last[-2] + last[-3]
        return last[-1] + s * d1 + 0.5 * s * (s + 1.0) * d2

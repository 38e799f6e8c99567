"""Automatic choice between voltage and charge drive from the signal's dominant frequency.

Section 5.3 of the thesis: "APA is used with charge amplifier for higher than 10 Hz and
is also used with voltage amplifier for lower than 10 Hz. In the experiments, the
amplifier is selected manually according to input frequency. Consequently, a superior
amplifier which changes voltage and charge mods automatically with respect to the
driving signal frequency can be designed". This module is that selector.

Estimator (causal, per sample): a first-order high-pass below the crossover removes the
operating point and slow trends; a Schmitt trigger with a threshold of max(floor,
fraction × envelope) turns the result into alternate up/down events, so noise and ripple
below the threshold never count; the events' instants are interpolated inside the
sample. The frequency is (k − 1)/(2·span) over the last k events (k − 1 half
periods, k = half_periods + 1), capped by 1/(time since the event before last), so it
falls toward zero as soon as the signal stops oscillating (step, hold, slow ramp). Until
k events are seen there is no estimate (nan), only the upper bound (k + 1)/(2·t): the
selector then holds its mode, or leaves charge drive once that bound is below the
crossover. Below about the high-pass corner a signal may not trip the trigger at all; it
then never gets an estimate, and voltage drive is right for it.

Decision: the crossover belongs to one side (`boundary`). To enter the other side the
estimate must pass the crossover by `band`; to come back it must be within `tolerance`
of it (the estimator's accuracy on a clean tone), and no switch follows another within
`min_dwell_s`.
"""

from collections import deque
from dataclasses import dataclass
import math

DRIVE_MODES = ('voltage', 'charge')


@dataclass(frozen=True)
class DriveSelectParams:
    """Selector settings; each default says where it comes from."""

    # Section 5.3 (and 4.3: charge drive "for the dynamic condition which is higher than
    # 10 Hz").
    crossover_hz: float = 10.0
    # f == crossover is voltage drive: Table 16 tests 5-6 ran 10 Hz on the voltage amplifier
    # and Section 4.3 gives charge drive to "higher than 10 Hz". ('charge' puts 10 Hz with
    # Table 17 test 2 instead.)
    boundary: str = 'voltage'
    # Entering the other side needs 20 % past the crossover (12 Hz with the defaults): far
    # from the thesis's test frequencies, which are a decade apart (1, 10, 100 Hz).
    band: float = 0.2
    # Estimator accuracy on a clean tone: < 0.1 % once settled (test_drive_select), up
    # to 7 % in the first 0.3 s, which the 20 % band absorbs.
    tolerance: float = 0.02
    # 5 cycles at the crossover: each thesis test is 5 cycles (Tables 16/17).
    min_dwell_s: float = 0.5
    # 0.3 × the crossover: passes it with 4 % amplitude loss, and its start-up transient
    # when a drive starts from rest (time constant 53 ms) delays the first decision by
    # under 40 ms (1 Hz: 120 ms, test_drive_select). Slower content may not trip the
    # trigger at all and then reads 0 Hz: voltage drive, as it should be.
    highpass_hz: float = 3.0
    # Schmitt threshold: a quarter of the recent amplitude, at least the floor. 0.5 V is
    # 0.17 um at the nozzle (0.5 V × 0.602 um/V × 0.548), above the 0.1 um sensor noise
    # (Section 3.7) that the PI passes into the drive.
    threshold_fraction: float = 0.25
    threshold_floor_v: float = 0.5
    envelope_s: float = 1.0
    # Half periods averaged: two full cycles, so asymmetric up/down halves cancel.
    half_periods: int = 4
    initial_mode: str = 'voltage'

    def problems(self):
        """Return the reasons these settings are unusable (empty when fine)."""
        out = []
        for name in ('crossover_hz', 'highpass_hz', 'envelope_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                out.append(f'drive select: {name} must be a positive finite number')
        for name in ('band', 'tolerance', 'min_dwell_s', 'threshold_fraction',
                     'threshold_floor_v'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                out.append(f'drive select: {name} must be a finite number >= 0')
        if out:
            return out
        if self.boundary not in DRIVE_MODES:
            out.append(f'drive select: boundary must be one of {", ".join(DRIVE_MODES)}')
        if self.initial_mode not in DRIVE_MODES:
            out.append(f'drive select: initial_mode must be one of {", ".join(DRIVE_MODES)}')
        if not self.band > self.tolerance:
            out.append('drive select: band must exceed tolerance (else the decision chatters)')
        if self.boundary == 'charge' and self.band >= 1.0:
            out.append('drive select: band must be < 1 when the boundary is charge')
        if not (isinstance(self.half_periods, int) and self.half_periods >= 2):
            out.append('drive select: half_periods must be an integer >= 2')
        if not self.highpass_hz < self.crossover_hz:
            out.append('drive select: highpass_hz must be below crossover_hz')
        return out

    @property
    def to_charge_hz(self):
        """Estimate above (or at, boundary 'charge') which charge drive is wanted."""
        if self.boundary == 'voltage':
            return self.crossover_hz * (1.0 + self.band)
        return self.crossover_hz * (1.0 - self.tolerance)

    @property
    def to_voltage_hz(self):
        """Estimate at or below (below, boundary 'charge') which voltage drive is wanted."""
        if self.boundary == 'voltage':
            return self.crossover_hz * (1.0 + self.tolerance)
        return self.crossover_hz * (1.0 - self.band)


class FrequencyEstimator:
    """Dominant frequency of a sampled signal: high-pass, Schmitt trigger, event spacing."""

    def __init__(self, params=None):
        self.params = params or DriveSelectParams()
        self.reset()

    def reset(self):
        """Forget the signal (the estimate reads 0 Hz until two events are seen)."""
        self.t = 0.0
        self._x = None
        self.hp = 0.0
        self.envelope = 0.0
        self._state = 0
        self._events = deque(maxlen=self.params.half_periods + 1)
        self.f_hz = math.nan
        self.f_upper_hz = math.inf

    def update(self, x, dt):
        """Add the sample x taken dt after the previous one; return the estimate (Hz)."""
        p = self.params
        t_prev = self.t
        self.t += dt
        hp_prev = self.hp
        if self._x is None:
            self._x = x
        self.hp = math.exp(-2.0 * math.pi * p.highpass_hz * dt) * (self.hp + x - self._x)
        self._x = x
        self.envelope = max(abs(self.hp), self.envelope * math.exp(-dt / p.envelope_s))
        thr = max(p.threshold_floor_v, p.threshold_fraction * self.envelope)
        side = 1 if self.hp > thr else (-1 if self.hp < -thr else 0)
        if side != 0 and side != self._state:
            if self._state != 0:
                level = side * thr
                step = self.hp - hp_prev
                frac = (level - hp_prev) / step if step != 0.0 else 1.0
                self._events.append(t_prev + dt * min(max(frac, 0.0), 1.0))
            self._state = side
        self._estimate()
        return self.f_hz

    @property
    def settled(self):
        """Return True once enough events were seen for an estimate."""
        return len(self._events) == self._events.maxlen

    def _estimate(self):
        ev = self._events
        if not self.settled:
            # Fewer than `half_periods` halves: one half alone is skewed by the
            # high-pass's start-up offset. All that is known is an upper bound: a tone
            # at f would have given about 2·f·t events by now.
            self.f_hz = math.nan
            self.f_upper_hz = ((self.params.half_periods + 2) / (2.0 * self.t)
                               if self.t > 0.0 else math.inf)
            return
        f = (len(ev) - 1) / (2.0 * (ev[-1] - ev[0])) if ev[-1] > ev[0] else math.inf
        # A full period (the last half plus the open one) must fit since the event before
        # last: a cap that never bites on a steady tone, even with unequal halves.
        since = self.t - ev[-2]
        if since > 0.0:
            f = min(f, 1.0 / since)
        self.f_hz = self.f_upper_hz = f


class DriveSelector:
    """Causal voltage/charge choice with a decision band and a minimum dwell time.

    Feed it the drive (or the reference) sample by sample; `mode` is the choice,
    `switches` counts the changes (for a node to publish), `f_hz` is the estimate.
    """

    def __init__(self, params=None):
        self.params = params or DriveSelectParams()
        bad = self.params.problems()
        if bad:
            raise ValueError('; '.join(bad))
        self.estimator = FrequencyEstimator(self.params)
        self.reset()

    def reset(self, mode=None):
        """Start again in `mode` (default: initial_mode) with no signal history."""
        self.estimator.reset()
        self.mode = mode or self.params.initial_mode
        if self.mode not in DRIVE_MODES:
            raise ValueError(f'mode must be one of {", ".join(DRIVE_MODES)}')
        self.switches = 0
        self.last_switch_t = -math.inf

    @property
    def t(self):
        """Return the elapsed seconds, the sum of every dt fed."""
        return self.estimator.t

    @property
    def f_hz(self):
        """Return the dominant-frequency estimate (Hz), nan until it has settled."""
        return self.estimator.f_hz

    def wanted(self, f_hz):
        """Return the mode the estimate f_hz asks for from the current mode (band applied)."""
        p = self.params
        if self.mode == 'voltage':
            above = f_hz > p.to_charge_hz if p.boundary == 'voltage' else f_hz >= p.to_charge_hz
            return 'charge' if above else 'voltage'
        below = f_hz <= p.to_voltage_hz if p.boundary == 'voltage' else f_hz < p.to_voltage_hz
        return 'voltage' if below else 'charge'

    def update(self, x, dt):
        """Add one sample; return the mode to drive with from now on."""
        est = self.estimator
        est.update(x, dt)
        if est.settled:
            want = self.wanted(est.f_hz)
        else:
            # No estimate yet: only leave charge drive, and only once even the upper
            # bound on the frequency asks for voltage drive (a step, a hold, a slow ramp).
            want = 'voltage' if self.wanted(est.f_upper_hz) == 'voltage' else self.mode
        if want != self.mode and self.t - self.last_switch_t >= self.params.min_dwell_s:
            self.mode = want
            self.switches += 1
            self.last_switch_t = self.t
        return self.mode


def classify(samples, dt, params=None):
    """Run a fresh selector over samples at a fixed dt; return (modes, estimates, selector)."""
    sel = DriveSelector(params)
    modes, freqs = [], []
    for x in samples:
        modes.append(sel.update(float(x), dt))
        freqs.append(sel.f_hz)
    return modes, freqs, sel

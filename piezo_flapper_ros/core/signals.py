"""Reference signals for the thesis test runs (Section 4.3, 4.4, Fig. 59, Appendix D).

Every signal is a small immutable object with the same interface:

- ``duration`` (s): length of the run the signal defines; after it the value holds.
- ``period`` (s): cycle length of periodic signals (sine, triangle, ramp), else ``None``.
- ``unit``: ``'m'`` (position reference) or ``'V'`` (voltage command).
- ``value(t)``: the signal at time ``t`` (s), scalar or array; before ``t = 0`` it holds
  its starting value, after ``duration`` its last value.

Periodic signals start at a turning point so a run is a whole number of loops: the sine and
triangle start at their minimum (``offset - amplitude``), so the thesis's 0-15 um test is
``Sine(amplitude=7.5e-6, offset=7.5e-6, frequency_hz=f, cycles=5)``. The ramp of Fig. 59
starts at ``high``. ``make_reference(kind, **params)`` builds any of them from plain keyword
arguments (e.g. ROS parameters) and raises ``ValueError`` naming the offending key.
"""

from dataclasses import dataclass, fields, MISSING
import math
import numbers

import numpy as np

UNITS = ('m', 'V')
CHIRP_METHODS = ('linear', 'logarithmic')


def _number(name, value):
    """Return ``value`` as a finite float, or raise ValueError naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f'{name} must be a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value!r}')
    return value


def _positive(name, value):
    value = _number(name, value)
    if value <= 0.0:
        raise ValueError(f'{name} must be > 0, got {value!r}')
    return value


def _non_negative(name, value):
    value = _number(name, value)
    if value < 0.0:
        raise ValueError(f'{name} must be >= 0, got {value!r}')
    return value


def _cycle_count(name, value):
    value = _positive(name, value)
    if value != int(value):
        raise ValueError(f'{name} must be a whole number of cycles, got {value!r}')
    return int(value)


def _unit(value):
    if value not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {value!r}")
    return value


class Reference:
    """Base of all reference signals: ``value(t)`` with hold outside ``[0, duration]``.

    Subclasses provide ``duration`` (s), ``period`` (s or None), ``unit`` and ``_raw(t)``,
    the signal on ``0 <= t <= duration`` for an array ``t``.
    """

    kind = ''
    period = None

    def value(self, t):
        """Evaluate the signal at ``t`` (s, scalar or array); returns float or ndarray."""
        if type(t) is float and 0.0 < t < self.duration:
            # A run's per-step call: the clip leaves t alone and _raw gets the float64
            # scalar it gets below, without np.clip's few microseconds.
            return float(self._raw(np.float64(t)))
        ta = np.asarray(t, dtype=float)
        out = self._raw(np.clip(ta, 0.0, self.duration))
        if ta.ndim == 0:
            return float(out)
        return out

    def sample(self, rate_hz):
        """Return ``(t, value)`` sampled at ``rate_hz`` (Hz) from 0 to ``duration`` inclusive."""
        rate_hz = _positive('rate_hz', rate_hz)
        n = int(round(self.duration * rate_hz))
        t = np.arange(n + 1) / rate_hz
        return t, self.value(t)

    def _raw(self, t):
        raise NotImplementedError


class _Periodic(Reference):
    """Shared parts of the periodic signals: ``cycles`` whole periods, then hold."""

    @property
    def duration(self):
        return self.cycles * self.period

    def cycle_index(self, t):
        """Return the cycle number ``int(t // period)`` clipped to ``[0, cycles - 1]``."""
        ta = np.asarray(t, dtype=float)
        k = np.clip(np.floor(ta / self.period), 0, self.cycles - 1).astype(int)
        if ta.ndim == 0:
            return int(k)
        return k


@dataclass(frozen=True)
class _Wave(_Periodic):
    """Fields and checks shared by Sine and Triangle."""

    amplitude: float
    offset: float
    frequency_hz: float
    cycles: int
    unit: str = 'm'

    def __post_init__(self):
        object.__setattr__(self, 'amplitude', _non_negative('amplitude', self.amplitude))
        object.__setattr__(self, 'offset', _number('offset', self.offset))
        object.__setattr__(self, 'frequency_hz', _positive('frequency_hz', self.frequency_hz))
        object.__setattr__(self, 'cycles', _cycle_count('cycles', self.cycles))
        object.__setattr__(self, 'unit', _unit(self.unit))

    @property
    def period(self):
        return 1.0 / self.frequency_hz


@dataclass(frozen=True)
class Sine(_Wave):
    """Sine starting at its minimum: ``offset - amplitude*cos(2*pi*frequency_hz*t)``.

    Parameters: ``amplitude`` (unit, >= 0, half the peak-to-peak), ``offset`` (unit, the
    mean), ``frequency_hz`` (Hz, > 0), ``cycles`` (whole number > 0), ``unit`` ('m' or 'V').
    """

    kind = 'sine'

    def _raw(self, t):
        return self.offset - self.amplitude * np.cos(2.0 * np.pi * self.frequency_hz * t)


@dataclass(frozen=True)
class Triangle(_Wave):
    """Triangle wave with the sine's phase: minimum at t = 0, maximum at half a period.

    Parameters: ``amplitude`` (unit, >= 0), ``offset`` (unit), ``frequency_hz`` (Hz, > 0),
    ``cycles`` (whole number > 0), ``unit`` ('m' or 'V').
    """

    kind = 'triangle'

    def _raw(self, t):
        phase = np.mod(t * self.frequency_hz, 1.0)
        rise = 1.0 - np.abs(2.0 * phase - 1.0)  # 0 at the cycle ends, 1 at mid-cycle
        return self.offset - self.amplitude + 2.0 * self.amplitude * rise


@dataclass(frozen=True)
class Ramp(_Periodic):
    """Fig. 59 ramp: from ``high`` linearly to ``low`` in ``leg_s``, back to ``high`` in ``leg_s``.

    Parameters: ``high`` and ``low`` (unit), ``leg_s`` (s, > 0, one leg; period 2*leg_s),
    ``cycles`` (whole number > 0), ``unit`` ('m' or 'V'). The thesis runs 2.5 V -> 0 -> 2.5 V
    at the amplifier input with 10 s legs (thesis.RAMP_HIGH_INPUT_V, thesis.RAMP_LEG_S).
    """

    high: float
    low: float
    leg_s: float
    cycles: int = 1
    unit: str = 'm'

    kind = 'ramp'

    def __post_init__(self):
        object.__setattr__(self, 'high', _number('high', self.high))
        object.__setattr__(self, 'low', _number('low', self.low))
        object.__setattr__(self, 'leg_s', _positive('leg_s', self.leg_s))
        object.__setattr__(self, 'cycles', _cycle_count('cycles', self.cycles))
        object.__setattr__(self, 'unit', _unit(self.unit))

    @property
    def period(self):
        return 2.0 * self.leg_s

    def _raw(self, t):
        phase = np.mod(t / self.period, 1.0)
        away = 1.0 - np.abs(2.0 * phase - 1.0)  # 0 at high, 1 at low
        return self.high + (self.low - self.high) * away


@dataclass(frozen=True)
class Step(Reference):
    """Step: ``offset`` before ``t_step``, ``offset + amplitude`` from ``t_step`` on.

    Parameters: ``amplitude`` (unit, any sign), ``offset`` (unit), ``t_step`` (s,
    0 <= t_step < duration), ``duration`` (s, > 0), ``unit`` ('m' or 'V').
    """

    amplitude: float
    offset: float
    t_step: float
    duration: float
    unit: str = 'm'

    kind = 'step'

    def __post_init__(self):
        object.__setattr__(self, 'amplitude', _number('amplitude', self.amplitude))
        object.__setattr__(self, 'offset', _number('offset', self.offset))
        object.__setattr__(self, 'duration', _positive('duration', self.duration))
        t_step = _non_negative('t_step', self.t_step)
        if t_step >= self.duration:
            raise ValueError(f't_step must be < duration ({self.duration!r} s), got {t_step!r}')
        object.__setattr__(self, 't_step', t_step)
        object.__setattr__(self, 'unit', _unit(self.unit))

    def _raw(self, t):
        return np.where(t >= self.t_step, self.offset + self.amplitude, self.offset)


@dataclass(frozen=True)
class Chirp(Reference):
    """Sine sweep ``offset + amplitude*sin(phase(t))`` with phase(0) = 0, from f0 to f1.

    Parameters: ``amplitude`` (unit, >= 0), ``offset`` (unit), ``f0_hz`` and ``f1_hz`` (Hz,
    > 0, start and end frequency; f1 < f0 sweeps down), ``duration`` (s, > 0, sweep time),
    ``method`` ('linear': frequency linear in time; 'logarithmic': frequency geometric in
    time, the same time per decade), ``unit`` ('m' or 'V'). Section 4.4: 0.1-100 Hz in
    100 s; Appendix D: 0.1-2000 Hz in 100 s at 20 um.
    """

    amplitude: float
    offset: float
    f0_hz: float
    f1_hz: float
    duration: float
    method: str = 'linear'
    unit: str = 'm'

    kind = 'chirp'

    def __post_init__(self):
        object.__setattr__(self, 'amplitude', _non_negative('amplitude', self.amplitude))
        object.__setattr__(self, 'offset', _number('offset', self.offset))
        object.__setattr__(self, 'f0_hz', _positive('f0_hz', self.f0_hz))
        object.__setattr__(self, 'f1_hz', _positive('f1_hz', self.f1_hz))
        object.__setattr__(self, 'duration', _positive('duration', self.duration))
        if self.method not in CHIRP_METHODS:
            raise ValueError(f'method must be one of {CHIRP_METHODS}, got {self.method!r}')
        object.__setattr__(self, 'unit', _unit(self.unit))

    def _phase(self, t):
        f0, f1, T = self.f0_hz, self.f1_hz, self.duration
        if self.method == 'linear':
            return 2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / T)
        ratio = f1 / f0
        if ratio == 1.0:
            return 2.0 * np.pi * f0 * t
        # Integral of f0*ratio**(t/T): expm1 keeps it accurate for ratios near 1.
        rate = math.log(ratio) / T
        return 2.0 * np.pi * f0 * np.expm1(rate * t) / rate

    def _raw(self, t):
        return self.offset + self.amplitude * np.sin(self._phase(t))

    def instantaneous_frequency(self, t):
        """Return the sweep frequency (Hz) at ``t`` (s), with ``t`` clipped to the sweep."""
        ta = np.asarray(t, dtype=float)
        tc = np.clip(ta, 0.0, self.duration)
        f0, f1 = self.f0_hz, self.f1_hz
        if self.method == 'linear':
            f = f0 + (f1 - f0) * tc / self.duration
        else:
            f = f0 * (f1 / f0) ** (tc / self.duration)
        if ta.ndim == 0:
            return float(f)
        return f


_KINDS = {cls.kind: cls for cls in (Sine, Triangle, Ramp, Step, Chirp)}


def make_reference(kind, **params):
    """Build a reference from its kind name and keyword parameters (SI units).

    ``kind`` is one of 'sine', 'triangle', 'ramp', 'step', 'chirp'; the keywords are the
    constructor arguments of Sine, Triangle, Ramp, Step or Chirp (see their docstrings).
    Raises ValueError naming the unknown kind, the unknown or missing keyword, or the
    parameter whose value is invalid.
    """
    key = kind.strip().lower() if isinstance(kind, str) else kind
    if key not in _KINDS:
        raise ValueError(f'unknown reference kind {kind!r}; expected one of {sorted(_KINDS)}')
    cls = _KINDS[key]
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ValueError(f'unknown parameter(s) {unknown} for {key!r}; expected {names}')
    required = [f.name for f in fields(cls)
                if f.default is MISSING and f.name not in params]
    if required:
        raise ValueError(f'missing parameter(s) {required} for {key!r}')
    try:
        return cls(**params)
    except ValueError as err:
        raise ValueError(f'{key} reference: {err}') from None

"""What may reach the amplifier: the bridge's safety gate and AO check (no ROS, no I/O).

SafetyGate clamps each drive to the amplifier's -20...+150 V and to [v_min, v_max],
slew-limits it, replaces it by a ramp to safe_voltage when no fresh drive came within
command_timeout_s, and latches an emergency stop when the displacement leaves
[estop_min_m, estop_max_m]; AoCheck holds the AO the target reports against what the
bridge sent. nodes/hardware_bridge.py feeds them; the tests drive them without rclpy.
"""

import math

from . import protocol as P
from ..core import thesis
from ..core.limits import MAX_VOLTAGE_V

# The default e-stop window: Table 5's +-15 um stroke plus the 10 % overshoot Table 7
# allows a loop that meets the spec, i.e. +-16.5 um. A 0-15 um run (Table 16) uses the
# whole + half of the stroke and its PI tracking error and laser noise take the laser to
# ~15.1 um (core loop at 500 Hz): inside, with 1.4 um to spare; a loop that overshoots
# the full stroke by more than Table 7 allows is stopped.
ESTOP_WINDOW_M = thesis.SPEC_STROKE_M * (1.0 + thesis.SPEC_OVERSHOOT_PERCENT / 100.0)

# Over the first START_GRACE_S of a stream, the watchdog and the staleness limit are this
# long instead of command_timeout_s: a cold graph's first round trips are slow (its
# nodes' first messages: the first drive came 50-160 ms after the first sample on this
# machine at 500 Hz, and the controller then lags by tens of ms for a while), and a
# watchdog that fired then would override, with safe commands, the very drives the
# controller is catching up with, while its PI winds up. The stack is at rest then.
START_GRACE_S = 1.0


def drive_plausible(value):
    """Whether a drive (piezo V) is data at all: finite and within +-MAX_VOLTAGE_V."""
    return math.isfinite(value) and abs(value) <= MAX_VOLTAGE_V


class SafetyGate:
    """Decide, per sample and per drive, what may reach the amplifier (no ROS, no I/O).

    All voltages are at the piezo. A command answering sample k replaces, at tick k + 1,
    the AO the target reported in force over tick k (`applied`): every value let through
    is within [lo, hi] and at most slew × period from `applied`, so the amplifier input
    never steps faster than the limit, whatever the controller sends or how many of its
    commands were late. Time is counted in samples (the target's clock): the watchdog
    fires at the first sample more than command_timeout_s after the newest sample a
    drive answered, and a drive answering a sample older than that is not fresh; both
    limits are START_GRACE_S over the first START_GRACE_S of a stream.
    """

    def __init__(self, v_min, v_max, slew_v_per_s, safe_voltage, command_timeout_s,
                 estop_min_m, estop_max_m, estop_samples, period_s):
        self.period_s = period_s
        self.configure(v_min, v_max, slew_v_per_s, safe_voltage, command_timeout_s,
                       estop_min_m, estop_max_m, estop_samples)
        self.applied = self.safe_voltage
        self.last = self.safe_voltage
        self.newest = None           # newest sample seen
        self.fresh = None            # newest sample a drive answered
        self.begin = None            # the stream's first sample
        self.estop = ''              # reason, while latched
        self.watchdog = False
        self.fired = {}              # 'watchdog' / 'estop' -> sample index it last fired at
        self._outside = 0
        self.counts = {'rejected_commands': 0, 'clamped_commands': 0,
                       'slew_limited_commands': 0, 'timeouts': 0, 'estops': 0,
                       'ignored_commands': 0, 'stale_commands': 0, 'ao_mismatches': 0}

    def configure(self, v_min, v_max, slew_v_per_s, safe_voltage, command_timeout_s,
                  estop_min_m, estop_max_m, estop_samples):
        self.lo = max(v_min, thesis.AMP_OUTPUT_MIN_V)
        self.hi = min(v_max, thesis.AMP_OUTPUT_MAX_V)
        self.slew = slew_v_per_s
        self.safe_voltage = min(max(safe_voltage, self.lo), self.hi)
        self.command_timeout_s = command_timeout_s
        self.timeout_samples = max(1, int(round(command_timeout_s / self.period_s)))
        self.grace_samples = max(self.timeout_samples,
                                 int(round(START_GRACE_S / self.period_s)))
        self.estop_min = estop_min_m
        self.estop_max = estop_max_m
        self.estop_samples = int(estop_samples)

    def start(self, seq, applied_v):
        """Begin a stream at sample seq with this AO in force (watchdog: START_GRACE_S)."""
        self.fired = {}
        self._applied(applied_v)
        self.last = self.applied
        self.newest = self.begin = seq
        self.fresh = None
        self.watchdog = False

    def _applied(self, applied_v):
        if math.isfinite(applied_v):
            self.applied = applied_v

    @property
    def fault(self):
        if self.estop:
            return self.estop
        return 'command timeout: driving to safe_voltage' if self.watchdog else ''

    def _let_through(self, value):
        """Slew-limit from the AO in force, then clamp to the window (the window wins).

        Only an AO in force outside the window (tightened live, or found so at the start
        of a stream) is brought back faster than the slew limit, in one step.
        """
        room = self.slew * self.period_s
        v = min(max(value, self.applied - room), self.applied + room)
        if v != value:
            self.counts['slew_limited_commands'] += 1
        w = min(max(v, self.lo), self.hi)
        if w != v:
            self.counts['clamped_commands'] += 1
        self.last = w
        return w

    def on_sample(self, seq, displacement_m, applied_v):
        """Check the window and the watchdog; return the safe drive to send now, or None.

        seq: the sample's sequence number, counted from the stream start (no wrap);
        applied_v: the AO (as piezo volts) the sample reports in force over its tick.
        """
        self._applied(applied_v)
        self.newest = seq
        if not self.estop:
            inside = math.isfinite(displacement_m) and \
                self.estop_min <= displacement_m <= self.estop_max
            self._outside = 0 if inside else self._outside + 1
            if self._outside >= self.estop_samples:
                self.counts['estops'] += 1
                self.fired['estop'] = seq
                self.estop = (f'emergency stop: displacement {displacement_m * 1e6:.3f} um '
                              f'outside [{self.estop_min * 1e6:.3f}, '
                              f'{self.estop_max * 1e6:.3f}] um')
        since = self.fresh if self.fresh is not None else self.begin
        silent = since is not None and seq - since > self._limit(seq)
        if silent and not self.watchdog:
            self.watchdog = True
            self.counts['timeouts'] += 1
            self.fired['watchdog'] = seq
            if self.fresh is not None:
                self.fired['watchdog_answered'] = self.fresh
        if self.estop or self.watchdog:
            return self._let_through(self.safe_voltage)
        return None

    def _limit(self, seq):
        """Return how many samples a drive may lag (command_timeout_s; early: the grace)."""
        early = self.begin is not None and seq - self.begin <= self.grace_samples
        return self.grace_samples if early else self.timeout_samples

    def on_drive(self, seq, value):
        """Return what may be sent for the controller's drive answering sample seq, or None.

        A drive answering a sample more than command_timeout_s older than the newest is
        returned as None too (counted stale): a controller that lags that far is not
        controlling, and does not hold the watchdog off. A value no drive of this stack
        can mean (non-finite, or beyond limits.MAX_VOLTAGE_V) is refused, not clamped.
        """
        if not drive_plausible(value):
            self.counts['rejected_commands'] += 1
            return None
        if self.newest is not None and self.newest - seq > self._limit(self.newest):
            self.counts['stale_commands'] += 1
            return None
        self.fresh = seq if self.fresh is None else max(self.fresh, seq)
        self.watchdog = False
        if self.estop:
            self.counts['ignored_commands'] += 1
            return None
        return self._let_through(value)

    def latch(self, reason, kind):
        """Latch a fault like the emergency stop (safe ramp until estop_reset), counted."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if not self.estop:
            self.estop = reason
            if self.newest is not None:
                self.fired[kind] = self.newest

    def reset_estop(self):
        """Clear a latched emergency stop; return whether one was latched."""
        was = bool(self.estop)
        self.estop = ''
        self._outside = 0
        return was


class AoCheck:
    """Hold the AO each sample reports in force against what the bridge sent (no I/O).

    A sample's AO must be one the bridge sent for the sample it answers (1e-9 V: the wire
    carries float64 exactly), or, flagged slew-limited by the target, lie between the AO
    before it and such a command. Before the stream's first command it is the target's
    own (its safe voltage). Anything else is a target that applies what nobody asked for.
    """

    TOL_V = 1e-9

    def __init__(self):
        self.clear()

    def clear(self):
        self._sent = {}         # sample seq answered -> AO volts sent for it
        self._prev = None       # (seq, AO) of the newest sample checked

    def sent(self, answers, ao):
        self._sent.setdefault(answers, set()).add(ao)
        if len(self._sent) > 8192:
            self._sent = {a: v for a, v in self._sent.items()
                          if 0 <= P.seq_diff(answers, a) < 4096}

    def check(self, s):
        """Return why the AO sample s reports is not one the bridge sent, or ''."""
        ao, a = s.ao[0], s.applied_answers
        prev = self._prev[1] if self._prev is not None and \
            P.seq_diff(s.seq, self._prev[0]) == 1 else None
        self._prev = (s.seq, ao)
        if a == P.NO_SEQ:
            return ''
        sent = self._sent.get(a)
        tol = self.TOL_V
        if sent and any(abs(ao - c) <= tol for c in sent):
            return ''
        if sent and s.flags & P.FLAG_SLEW_LIMITED and (prev is None or any(
                min(prev, c) - tol <= ao <= max(prev, c) + tol for c in sent)):
            return ''
        what = ', '.join(f'{c:.6g}' for c in sorted(sent)) + ' V' if sent else 'no command'
        return (f'AO mismatch: the target applies {ao:.6g} V (AO) for sample {a}, the '
                f'bridge sent {what}: driving to safe_voltage')


def gate_from(values, period_s, gate=None):
    args = (values['v_min'], values['v_max'], values['slew_limit_v_per_s'],
            values['safe_voltage'], values['command_timeout_s'], values['estop_min_m'],
            values['estop_max_m'], values['estop_samples'])
    if gate is None:
        return SafetyGate(*args, period_s)
    gate.configure(*args)
    return gate

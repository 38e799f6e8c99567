"""The bridge ↔ real-time target wire protocol, version 1 (docs/protocol.md).

Every datagram is one packet: a 24-byte header, a payload whose layout depends on the
type, and a CRC-32 of everything before it. Little-endian throughout. Channel values
are float64 in the engineering units of the I/O modules (volts at the NI 9264 / NI 9239
terminals); `Scaling` turns them into the SI units the ROS side uses. No rclpy here:
the target emulator and the tests use this module on its own.
"""

from dataclasses import dataclass
import math
import struct
import zlib

from ..core import thesis

MAGIC = b'PFRB'
VERSION = 1

COMMAND = 1     # host -> target: the AO values answering one sample
SAMPLE = 2      # target -> host: one tick's AI values and the AO it applied
HEARTBEAT = 3   # both ways: liveness, state, rate, counters

# Header flags.
FLAG_STREAM_START = 0x0001   # SAMPLE: first sample of a stream (a new epoch for stamps)
FLAG_LATE = 0x0002           # SAMPLE: no command answered the previous sample in time: held
FLAG_TARGET_SAFE = 0x0004    # SAMPLE/HEARTBEAT: the target's own watchdog holds safe_voltage
FLAG_OVERRUN = 0x0008        # SAMPLE: the target skipped ticks just before this one

# Heartbeat states.
STATE_IDLE = 0        # host: do not stream; target: not streaming
STATE_RUN = 1         # host: stream samples to me; target: streaming
STATE_SAFE = 2        # target: host lost, AO at safe_voltage

NO_SEQ = 0xFFFFFFFF   # SAMPLE.applied_answers when no command has been applied yet

# AI channel order of SAMPLE in version 1 (NI 9239 ai0..ai2) and AO order (NI 9264 ao0).
AI_CHANNELS = ('laser', 'strain_gauge', 'amplifier_monitor')
AO_CHANNELS = ('amplifier_input',)

# Target counters carried by HEARTBEAT, in this order (version 1).
TARGET_COUNTERS = ('ticks', 'streamed', 'on_time', 'late', 'overruns', 'bad_packets',
                   'commands', 'commands_lost', 'commands_duplicated', 'commands_reordered',
                   'commands_too_late', 'injected_drop', 'injected_duplicate',
                   'injected_reorder', 'injected_command_drop', 'safe_events')

_HEADER = struct.Struct('<4sBBHIIQ')        # magic, version, type, flags, session, seq, t_ns
_COMMAND = struct.Struct('<IB3x')           # answers, n_ao
_SAMPLE = struct.Struct('<IIBB2x')          # applied_answers, latency_ns, n_ai, n_ao
_HEARTBEAT = struct.Struct('<Bxxxd H2x')    # state, rate_hz, n_counters
_CRC = struct.Struct('<I')
HEADER_SIZE = _HEADER.size
MAX_CHANNELS = 16


class ProtocolError(ValueError):
    """A datagram that is not a valid packet of this protocol version."""


class CrcError(ProtocolError):
    """The CRC-32 trailer does not match the bytes (a corrupted datagram)."""


@dataclass
class Command:
    """Host -> target: the AO volts to apply at the tick after sample `answers`."""

    seq: int
    t_ns: int
    answers: int
    ao: tuple
    session: int = 0
    flags: int = 0


@dataclass
class Sample:
    """Target -> host: AI volts sampled at tick `seq`, the AO volts in force over that tick.

    `applied_answers` is the sample the applied command answered (NO_SEQ if none yet),
    `latency_ns` the time from sending that sample to receiving its command, both on
    the target's clock (0 when held).
    """

    seq: int
    t_ns: int
    ai: tuple
    ao: tuple
    applied_answers: int = NO_SEQ
    latency_ns: int = 0
    session: int = 0
    flags: int = 0


@dataclass
class Heartbeat:
    """Either way: the sender's state, loop rate and (from the target) its counters."""

    seq: int
    t_ns: int
    state: int
    rate_hz: float
    counters: tuple = ()
    session: int = 0
    flags: int = 0

    def counter_dict(self):
        """Name the target's counters (TARGET_COUNTERS); extra ones are ignored."""
        return dict(zip(TARGET_COUNTERS, self.counters))


def _u32(x):
    return int(x) & 0xFFFFFFFF


def _values(values, what):
    values = tuple(float(v) for v in values)
    if len(values) > MAX_CHANNELS:
        raise ProtocolError(f'{what}: at most {MAX_CHANNELS} channels, got {len(values)}')
    return values


def _seal(kind, packet, payload):
    head = _HEADER.pack(MAGIC, VERSION, kind, packet.flags & 0xFFFF, _u32(packet.session),
                        _u32(packet.seq), int(packet.t_ns) & 0xFFFFFFFFFFFFFFFF)
    body = head + payload
    return body + _CRC.pack(zlib.crc32(body))


def encode(packet):
    """Serialise a Command, Sample or Heartbeat into one datagram."""
    if isinstance(packet, Command):
        ao = _values(packet.ao, 'ao')
        payload = _COMMAND.pack(_u32(packet.answers), len(ao)) + struct.pack(f'<{len(ao)}d', *ao)
        return _seal(COMMAND, packet, payload)
    if isinstance(packet, Sample):
        ai = _values(packet.ai, 'ai')
        ao = _values(packet.ao, 'ao')
        latency = min(max(int(packet.latency_ns), 0), 0xFFFFFFFF)
        payload = (_SAMPLE.pack(_u32(packet.applied_answers), latency, len(ai), len(ao))
                   + struct.pack(f'<{len(ai) + len(ao)}d', *ai, *ao))
        return _seal(SAMPLE, packet, payload)
    if isinstance(packet, Heartbeat):
        counters = tuple(_u32(c) for c in packet.counters)
        payload = (_HEARTBEAT.pack(packet.state & 0xFF, float(packet.rate_hz), len(counters))
                   + struct.pack(f'<{len(counters)}I', *counters))
        return _seal(HEARTBEAT, packet, payload)
    raise TypeError(f'cannot encode {type(packet).__name__}')


def decode(data):
    """Parse one datagram; raise ProtocolError (CrcError for a bad checksum)."""
    data = bytes(data)
    if len(data) < HEADER_SIZE + _CRC.size:
        raise ProtocolError(f'datagram of {len(data)} bytes is shorter than a header')
    body, (crc,) = data[:-_CRC.size], _CRC.unpack(data[-_CRC.size:])
    magic, version, kind, flags, session, seq, t_ns = _HEADER.unpack_from(body)
    if magic != MAGIC:
        raise ProtocolError(f'bad magic {magic!r}')
    if zlib.crc32(body) != crc:
        raise CrcError('CRC-32 mismatch')
    if version != VERSION:
        raise ProtocolError(f'protocol version {version}, this end speaks {VERSION}')
    rest = body[HEADER_SIZE:]
    common = dict(seq=seq, t_ns=t_ns, session=session, flags=flags)
    try:
        if kind == COMMAND:
            answers, n_ao = _COMMAND.unpack_from(rest)
            ao = _floats(rest, _COMMAND.size, n_ao)
            return Command(answers=answers, ao=ao, **common)
        if kind == SAMPLE:
            applied, latency, n_ai, n_ao = _SAMPLE.unpack_from(rest)
            values = _floats(rest, _SAMPLE.size, n_ai + n_ao)
            return Sample(ai=values[:n_ai], ao=values[n_ai:], applied_answers=applied,
                          latency_ns=latency, **common)
        if kind == HEARTBEAT:
            state, rate, n = _HEARTBEAT.unpack_from(rest)
            counters = struct.unpack_from(f'<{n}I', rest, _HEARTBEAT.size)
            if len(rest) != _HEARTBEAT.size + 4 * n:
                raise ProtocolError('heartbeat length does not match its counter count')
            return Heartbeat(state=state, rate_hz=rate, counters=counters, **common)
    except struct.error as e:
        raise ProtocolError(f'truncated packet of type {kind}: {e}') from None
    raise ProtocolError(f'unknown packet type {kind}')


def _floats(buf, offset, n):
    if n > 2 * MAX_CHANNELS:
        raise ProtocolError(f'{n} channels is more than a packet may carry')
    if len(buf) != offset + 8 * n:
        raise ProtocolError('payload length does not match its channel count')
    return struct.unpack_from(f'<{n}d', buf, offset)


def seq_diff(a, b):
    """Return a - b for 32-bit sequence numbers that may have wrapped (RFC 1982 style)."""
    return ((a - b + 0x80000000) & 0xFFFFFFFF) - 0x80000000


class SequenceTracker:
    """Count lost, duplicated and reordered packets of one stream by their sequence number.

    A gap is counted as lost when it opens; a packet that fills it later (within `window`
    of the newest) turns one lost into one reordered. accept() returns 'new' (newer than
    any so far), 'duplicate', 'reordered' or 'stale' (older than the window: dropped, its
    loss stays counted).
    """

    def __init__(self, window=1024):
        self.window = int(window)
        self.reset()

    def reset(self):
        self.newest = None
        self._seen = set()
        self.received = 0
        self.lost = 0
        self.duplicated = 0
        self.reordered = 0
        self.stale = 0

    def accept(self, seq):
        seq = _u32(seq)
        if self.newest is None:
            self.newest = seq
            self._seen = {seq}
            self.received += 1
            return 'new'
        d = seq_diff(seq, self.newest)
        if d > 0:
            self.lost += d - 1
            self.newest = seq
            self._seen.add(seq)
            self.received += 1
            if len(self._seen) > 2 * self.window:
                floor = self.newest
                self._seen = {s for s in self._seen if -self.window < seq_diff(s, floor) <= 0}
            return 'new'
        if seq in self._seen:
            self.duplicated += 1
            return 'duplicate'
        if -d >= self.window:
            self.stale += 1
            return 'stale'
        self._seen.add(seq)
        self.received += 1
        self.lost -= 1
        self.reordered += 1
        return 'reordered'


@dataclass(frozen=True)
class Scaling:
    """Engineering units on the wire <-> SI units in ROS (docs/protocol.md, "Scaling").

    AO0 (NI 9264, ±10 V) drives the LA75C input: piezo volts = amp_gain × AO volts, and the
    amplifier accepts −1…+7.5 V (Section 3.6), i.e. −20…+150 V at the piezo. AI0 (NI 9239,
    ±10 V) reads the ILD2300 laser, AI1 the SG75 strain-gauge conditioner (calibrated to
    flapper-point metres, like the simulator's strain gauge), AI2 the amplifier's voltage
    monitor. Each AI channel: volts = offset + gain × value.
    """

    # Section 4.2/4.3: "voltage amplifier with a gain of 20".
    amp_gain: float = thesis.AMP_GAIN
    # ILD2300-2: 2 mm range on a 0-10 V output (5 V/mm), flapper zero at mid-range.
    laser_gain_v_per_m: float = 10.0 / 2e-3
    laser_offset_v: float = 5.0
    # SG75 set so 10 V spans the APA60SM's 82 um free stroke (Table 6), at the flapper point.
    strain_gauge_gain_v_per_m: float = 10.0 / thesis.APA_FREE_STROKE_M
    strain_gauge_offset_v: float = 0.0
    # Amplifier voltage monitor: piezo volts / amp_gain, so 150 V reads 7.5 V.
    monitor_gain: float = 1.0 / thesis.AMP_GAIN
    module_range_v: float = 10.0     # NI 9264 / NI 9239: ±10 V

    def problems(self):
        """Return the reasons this scaling is unusable (empty when fine)."""
        out = []
        for name in ('amp_gain', 'laser_gain_v_per_m', 'strain_gauge_gain_v_per_m',
                     'monitor_gain', 'module_range_v'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                out.append(f'{name} must be a positive finite number')
        for name in ('laser_offset_v', 'strain_gauge_offset_v'):
            if not math.isfinite(getattr(self, name)):
                out.append(f'{name} must be finite')
        return out

    def clip(self, volts):
        """Clip to the ±10 V module range, as the modules do."""
        r = self.module_range_v
        return min(max(volts, -r), r)

    def ao_from_piezo(self, v_piezo):
        return self.clip(v_piezo / self.amp_gain)

    def piezo_from_ao(self, ao):
        return ao * self.amp_gain

    def ai_from_signals(self, laser_m, strain_gauge_m, v_piezo):
        """AI volts (AI_CHANNELS order) for the given physical values, clipped to ±10 V."""
        return (self.clip(self.laser_offset_v + self.laser_gain_v_per_m * laser_m),
                self.clip(self.strain_gauge_offset_v + self.strain_gauge_gain_v_per_m
                          * strain_gauge_m),
                self.clip(self.monitor_gain * v_piezo))

    def signals_from_ai(self, ai):
        """(laser m, strain gauge m, piezo V) from AI volts in AI_CHANNELS order."""
        return ((ai[0] - self.laser_offset_v) / self.laser_gain_v_per_m,
                (ai[1] - self.strain_gauge_offset_v) / self.strain_gauge_gain_v_per_m,
                ai[2] / self.monitor_gain)

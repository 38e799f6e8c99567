"""The bridge ↔ real-time target wire protocol, version 2 (docs/protocol.md).

Every datagram is one packet: a 40-byte header, a payload whose layout depends on the
type, and an HMAC-SHA256 tag of everything before it, under a key both ends read from a
file (one subkey per direction, so a packet cannot be reflected back to its sender).
Little-endian throughout. Channel values are float64 in the engineering units of the I/O
modules (volts at the NI 9264 / NI 9239 terminals); scaling.Scaling turns them into the
SI units the ROS side uses, keys.load_key reads the key. HostEnd and TargetEnd hold
each end's session, replay window and peer binding, without I/O. No rclpy here: the
target emulator and the tests use this module on its own.
"""

from dataclasses import dataclass
import hmac
import math
import secrets
import struct

MAGIC = b'PFRB'
VERSION = 2

COMMAND = 1     # host -> target: the AO values answering one sample
SAMPLE = 2      # target -> host: one tick's AI values and the AO it applied
HEARTBEAT = 3   # both ways: liveness, state, rate, counters

# Senders: each direction has its own subkey of the shared key.
HOST = 0
TARGET = 1

# Header flags.
FLAG_STREAM_START = 0x0001   # SAMPLE: first sample of a stream (a new epoch for stamps)
FLAG_LATE = 0x0002           # SAMPLE: no command answered the previous sample in time: held
FLAG_TARGET_SAFE = 0x0004    # SAMPLE/HEARTBEAT: the target's own watchdog holds safe_voltage
FLAG_OVERRUN = 0x0008        # SAMPLE: the target skipped ticks just before this one
FLAG_SLEW_LIMITED = 0x0010   # SAMPLE: the target's own slew limit held the AO short of it

# Heartbeat states.
STATE_IDLE = 0        # host: do not stream; target: not streaming
STATE_RUN = 1         # host: stream samples to me; target: streaming
STATE_SAFE = 2        # target: host lost, AO at safe_voltage

NO_SEQ = 0xFFFFFFFF   # SAMPLE.applied_answers when no command has been applied yet

# AI channel order of SAMPLE (NI 9239 ai0..ai2) and AO order (NI 9264 ao0).
AI_CHANNELS = ('laser', 'strain_gauge', 'amplifier_monitor')
AO_CHANNELS = ('amplifier_input',)

# What each end refuses before a packet reaches its logic, counted by these names.
HOST_REFUSALS = ('bad_packets', 'auth_failures', 'version_refused', 'non_finite_packets',
                 'foreign_packets', 'retired_sessions', 'replayed_packets')
TARGET_REFUSALS = ('bad_packets', 'auth_failures', 'version_refused', 'non_finite_packets',
                   'unbound_packets', 'session_busy', 'wrong_peer', 'replayed_packets')

# Target counters carried by HEARTBEAT, in this order (version 2).
TARGET_COUNTERS = ('ticks', 'streamed', 'on_time', 'late', 'overruns', 'bad_packets',
                   'commands', 'commands_lost', 'commands_duplicated', 'commands_reordered',
                   'commands_too_late', 'injected_drop', 'injected_duplicate',
                   'injected_reorder', 'injected_command_drop', 'safe_events',
                   'auth_failures', 'version_refused', 'non_finite_packets',
                   'unbound_packets', 'session_busy', 'wrong_peer', 'replayed_packets',
                   'sessions', 'commands_refused', 'slew_limited', 'ao_clamped',
                   'tick_errors')

# magic, version, type, flags, session, peer, seq, 4 pad, counter, t_ns
_HEADER = struct.Struct('<4sBBHIII4xQQ')
_COMMAND = struct.Struct('<IB3x')           # answers, n_ao
_SAMPLE = struct.Struct('<IIBB2x')          # applied_answers, latency_ns, n_ai, n_ao
_HEARTBEAT = struct.Struct('<BxxxdIH2x')    # state, rate_hz, challenge, n_counters
HEADER_SIZE = _HEADER.size
TAG_SIZE = 32
MAX_CHANNELS = 16


class ProtocolError(ValueError):
    """A datagram that is not a valid packet of this protocol version."""


class VersionError(ProtocolError):
    """A packet of another protocol version (version 1 has no authentication)."""


class AuthError(ProtocolError):
    """The tag does not match: not sent by a holder of the key, or altered on the way."""


class ValueRefused(ProtocolError):
    """An authentic packet carrying a non-finite channel value or rate."""


@dataclass
class Command:
    """Host -> target: the AO volts to apply at the tick after sample `answers`."""

    seq: int
    t_ns: int
    answers: int
    ao: tuple
    session: int = 0
    flags: int = 0
    peer: int = 0         # the target's challenge this packet answers
    counter: int = 0      # the sender's packet count in its session (replay window)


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
    peer: int = 0         # the host session it is for
    counter: int = 0


@dataclass
class Heartbeat:
    """Either way: the sender's state, loop rate, challenge and (from the target) counters."""

    seq: int
    t_ns: int
    state: int
    rate_hz: float
    counters: tuple = ()
    session: int = 0
    flags: int = 0
    peer: int = 0
    counter: int = 0
    challenge: int = 0    # target: what the host's packets must carry as `peer`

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


def _seal(kind, packet, payload, key, sender):
    head = _HEADER.pack(MAGIC, VERSION, kind, packet.flags & 0xFFFF, _u32(packet.session),
                        _u32(packet.peer), _u32(packet.seq),
                        int(packet.counter) & 0xFFFFFFFFFFFFFFFF,
                        int(packet.t_ns) & 0xFFFFFFFFFFFFFFFF)
    body = head + payload
    return body + key.tag(body, sender)


def encode(packet, key, sender):
    """Serialise a Command, Sample or Heartbeat into one datagram tagged as `sender`'s.

    The fields are sent as given (the ends' seal() fills session, peer and counter);
    a non-finite value is encoded too: refusing it is the receiver's job.
    """
    if isinstance(packet, Command):
        ao = _values(packet.ao, 'ao')
        payload = _COMMAND.pack(_u32(packet.answers), len(ao)) + struct.pack(f'<{len(ao)}d', *ao)
        return _seal(COMMAND, packet, payload, key, sender)
    if isinstance(packet, Sample):
        ai = _values(packet.ai, 'ai')
        ao = _values(packet.ao, 'ao')
        latency = min(max(int(packet.latency_ns), 0), 0xFFFFFFFF)
        payload = (_SAMPLE.pack(_u32(packet.applied_answers), latency, len(ai), len(ao))
                   + struct.pack(f'<{len(ai) + len(ao)}d', *ai, *ao))
        return _seal(SAMPLE, packet, payload, key, sender)
    if isinstance(packet, Heartbeat):
        counters = tuple(_u32(c) for c in packet.counters)
        payload = (_HEARTBEAT.pack(packet.state & 0xFF, float(packet.rate_hz),
                                   _u32(packet.challenge), len(counters))
                   + struct.pack(f'<{len(counters)}I', *counters))
        return _seal(HEARTBEAT, packet, payload, key, sender)
    raise TypeError(f'cannot encode {type(packet).__name__}')


def decode(data, key, sender):
    """Parse one datagram said to come from `sender`; raise ProtocolError if it is not one.

    VersionError for another version (checked before the tag: version 1 has none),
    AuthError for a tag that does not match, ValueRefused for a non-finite value.
    """
    data = bytes(data)
    if len(data) < 6 or data[:4] != MAGIC:
        raise ProtocolError('not a packet of this protocol (bad magic or too short)')
    if data[4] != VERSION:
        raise VersionError(f'protocol version {data[4]} refused, this end speaks {VERSION}')
    if len(data) < HEADER_SIZE + TAG_SIZE:
        raise ProtocolError(f'datagram of {len(data)} bytes is shorter than header and tag')
    body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    if not hmac.compare_digest(key.tag(body, sender), tag):
        raise AuthError('authentication tag mismatch')
    _, _, kind, flags, session, peer, seq, counter, t_ns = _HEADER.unpack_from(body)
    rest = body[HEADER_SIZE:]
    common = dict(seq=seq, t_ns=t_ns, session=session, flags=flags, peer=peer,
                  counter=counter)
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
            state, rate, challenge, n = _HEARTBEAT.unpack_from(rest)
            if len(rest) != _HEARTBEAT.size + 4 * n:
                raise ProtocolError('heartbeat length does not match its counter count')
            if not math.isfinite(rate):
                raise ValueRefused('non-finite rate in a heartbeat')
            counters = struct.unpack_from(f'<{n}I', rest, _HEARTBEAT.size)
            return Heartbeat(state=state, rate_hz=rate, counters=counters,
                             challenge=challenge, **common)
    except struct.error as e:
        raise ProtocolError(f'truncated packet of type {kind}: {e}') from None
    raise ProtocolError(f'unknown packet type {kind}')


def _floats(buf, offset, n):
    if n > 2 * MAX_CHANNELS:
        raise ProtocolError(f'{n} channels is more than a packet may carry')
    if len(buf) != offset + 8 * n:
        raise ProtocolError('payload length does not match its channel count')
    values = struct.unpack_from(f'<{n}d', buf, offset)
    if not all(math.isfinite(v) for v in values):
        raise ValueRefused('non-finite channel value')
    return values


def _nonzero_u32():
    return secrets.randbelow(0xFFFFFFFF) + 1


class ReplayWindow:
    """Accept each packet counter of one session once, and none `size` or more behind.

    Counters start at 1 and grow by one per packet sent; a packet the network reordered
    within the window is still accepted once (the sample sequence tracker counts it).
    """

    def __init__(self, size=1024):
        self.size = int(size)
        self.newest = 0
        self._mask = 0      # bit i: counter newest - i has been accepted

    def accept(self, counter):
        if counter <= 0:
            return False
        if counter > self.newest:
            shift = counter - self.newest
            self._mask = ((self._mask << shift) | 1) & ((1 << self.size) - 1) \
                if shift < self.size else 1
            self.newest = counter
            return True
        back = self.newest - counter
        if back >= self.size or self._mask >> back & 1:
            return False
        self._mask |= 1 << back
        return True


def _screen(key, data, sender, counts):
    try:
        return decode(data, key, sender)
    except VersionError:
        counts['version_refused'] += 1
    except AuthError:
        counts['auth_failures'] += 1
    except ValueRefused:
        counts['non_finite_packets'] += 1
    except ProtocolError:
        counts['bad_packets'] += 1
    return None


class HostEnd:
    """The bridge's end of the link, without I/O: seals what it sends, screens what it gets.

    A target packet is accepted when its tag is the target's, it is for this host session
    (`peer`), its target session is the current one or a new one never seen before (a
    restarted target; the sessions it replaced are refused from then on), and its
    counter is new in that session's replay window. Every refusal is counted by reason.
    """

    def __init__(self, key, session=None):
        self.key = key
        self.session = session or _nonzero_u32()
        self.counter = 0
        self.challenge = 0          # the target's newest, carried as `peer`
        self.target_session = None
        self.window = None
        self.retired = set()
        self.counts = dict.fromkeys(HOST_REFUSALS, 0)

    def seal(self, packet):
        self.counter += 1
        packet.session, packet.peer, packet.counter = self.session, self.challenge, self.counter
        return encode(packet, self.key, HOST)

    def open(self, data):
        """Return the packet if it is accepted, else None (counted)."""
        pkt = _screen(self.key, data, TARGET, self.counts)
        if pkt is None:
            return None
        if pkt.peer != self.session:
            self.counts['foreign_packets'] += 1      # for another (earlier) host session
            return None
        if pkt.session != self.target_session:
            if pkt.session in self.retired:
                self.counts['retired_sessions'] += 1
                return None
            if self.target_session is not None:
                if len(self.retired) >= 4096:
                    self.retired.pop()
                self.retired.add(self.target_session)
            self.target_session = pkt.session
            self.window = ReplayWindow()
        if not self.window.accept(pkt.counter):
            self.counts['replayed_packets'] += 1
            return None
        if isinstance(pkt, Heartbeat):
            self.challenge = pkt.challenge
        return pkt


class TargetEnd:
    """The target's end of the link, without I/O: one host session at a time.

    A host packet is accepted when its tag is the host's, it carries the target's current
    challenge as `peer`, it belongs to the bound host session and comes from the address
    that opened it, and its counter is new in that session's window. The first accepted
    packet while no session is bound opens one. A packet with a stale challenge is
    refused, and its sender owed a heartbeat carrying the current one (`challenge_due`),
    so that a host that holds the key can join. A bound session is released only when
    its host has been silent for the target's timeout and another one asks (`release`),
    and a release draws a new challenge: no packet recorded before it is accepted again.
    """

    def __init__(self, key, session=None):
        self.key = key
        self.session = session or _nonzero_u32()
        self.counter = 0
        self.challenge = _nonzero_u32()
        self.host = None            # (address, port) that opened the bound session
        self.host_session = None
        self.window = None
        self.challenge_due = None   # (address, host session) owed the current challenge
        self.counts = dict.fromkeys(TARGET_REFUSALS, 0)
        self.counts['sessions'] = 0

    def seal(self, packet, peer=None):
        self.counter += 1
        packet.session, packet.counter = self.session, self.counter
        packet.peer = self.host_session if peer is None else peer
        packet.peer = packet.peer or 0
        if isinstance(packet, Heartbeat):
            packet.challenge = self.challenge
        return encode(packet, self.key, TARGET)

    def release(self):
        self.host = self.host_session = self.window = None
        self.challenge = _nonzero_u32()

    def open(self, data, addr, host_silent=False):
        """Return the packet if accepted, else None (counted).

        host_silent: the bound host has said nothing for the target's timeout, so a new
        session may take its place.
        """
        pkt = _screen(self.key, data, HOST, self.counts)
        if pkt is None:
            return None
        if self.host_session is not None and pkt.session != self.host_session \
                and host_silent and pkt.peer == self.challenge:
            self.release()      # its packet now carries a stale challenge: it asks again
        if pkt.peer != self.challenge:
            self.counts['unbound_packets'] += 1
            self.challenge_due = (addr, pkt.session)
            return None
        if self.host_session is None:
            self.host_session, self.host = pkt.session, addr
            self.window = ReplayWindow()
            self.counts['sessions'] += 1
        elif pkt.session != self.host_session:
            self.counts['session_busy'] += 1
            return None
        elif addr != self.host:
            self.counts['wrong_peer'] += 1
            return None
        if not self.window.accept(pkt.counter):
            self.counts['replayed_packets'] += 1
            return None
        return pkt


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

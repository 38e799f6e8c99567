"""The message codec: JointState and Clock as CDR bytes, without rclpy or rosbags.

rclpy's Publisher.publish takes a serialised message (bytes) as well as a message
object. Building a JointState (its Header and Time, each field through a checking
setter) and converting it to C cost a loop publisher ~20 us of the ~30 us of a publish;
the bytes of a JointState whose names and array lengths do not change are one
struct.pack (docs/performance.md). `build` returns a Sample: the fields the nodes and
tests read (header.stamp, name, position, effort) and the CDR (`cdr`) to publish.

The CDR is what encode_joint_state writes (little-endian XCDR1, padding zeroed): every
subscriber, and the bag, reads the same values as from a message object. `decode` reads
any little-endian JointState (the nodes through ros/joint_state.py's `decoding`, the
offline analysis through `decode_joint_state`); `fast_reader` reads one layout faster.
This module imports neither rclpy nor rosbags: the nodes and the bag code share it.
"""

import math
import struct

_ENCAPSULATION = b'\x00\x01\x00\x00'    # CDR, little-endian (what every rmw here writes)
_U32 = struct.Struct('<I')
_LAYOUTS = {}


class _Stamp:
    __slots__ = ('sec', 'nanosec')

    def __init__(self, sec, nanosec):
        self.sec, self.nanosec = sec, nanosec


class _Header:
    __slots__ = ('stamp', 'frame_id')

    def __init__(self, stamp):
        self.stamp, self.frame_id = stamp, ''


class Sample:
    """A JointState as sent or received: its fields (read like a message's) and its CDR."""

    __slots__ = ('stamp_ns', 'name', 'position', 'effort', 'cdr')
    velocity = ()

    @property
    def header(self):
        sec, nanosec = divmod(self.stamp_ns, 1_000_000_000)
        return _Header(_Stamp(sec, nanosec))


def _chunks(names, n_position, n_effort):
    # XCDR1: each primitive aligned to its size from the payload's start (after the
    # encapsulation header). Everything between the stamp and the arrays is the same in
    # every message of these names and lengths: the constant chunks around the non-empty
    # arrays, with their offsets in the whole message.
    out = bytearray()

    def pad(n):
        out.extend(b'\x00' * (-len(out) % n))

    def u32(v):
        pad(4)
        out.extend(_U32.pack(v))

    out.extend(b'\x00' * 8)                # stamp: packed per message
    u32(1)                                  # frame_id '': length with its NUL
    out.extend(b'\x00')
    u32(len(names))
    for name in names:
        data = name.encode() + b'\x00'
        u32(len(data))
        out.extend(data)
    chunks, start = [], 8

    def array(n):
        nonlocal start
        u32(n)
        if n:
            pad(8)
            chunks.append((4 + start, bytes(out[start:])))
            out.extend(b'\x00' * 8 * n)
            start = len(out)

    array(n_position)
    u32(0)                                  # velocity: none
    array(n_effort)
    chunks.append((4 + start, bytes(out[start:])))
    return chunks, [n for n in (n_position, n_effort) if n], 4 + len(out)


def _layout(names, n_position, n_effort):
    # The packer of such messages: one struct.pack of the stamp, chunks and values.
    key = (names, n_position, n_effort)
    packer = _LAYOUTS.get(key)
    if packer is not None:
        return packer
    chunks, arrays, _ = _chunks(names, n_position, n_effort)
    chunks = [c for _, c in chunks]
    fmt = '<4siI' + ''.join(f'{len(c)}s{n}d' for c, n in zip(chunks, arrays)) \
        + f'{len(chunks[-1])}s'
    pack = struct.Struct(fmt).pack
    if len(arrays) == 2:
        def packer(sec, nanosec, position, effort):
            return pack(_ENCAPSULATION, sec, nanosec, chunks[0], *position, chunks[1],
                        *effort, chunks[2])
    elif arrays:
        def packer(sec, nanosec, position, effort):
            return pack(_ENCAPSULATION, sec, nanosec, chunks[0], *(position or effort),
                        chunks[1])
    else:
        def packer(sec, nanosec, position, effort):
            return pack(_ENCAPSULATION, sec, nanosec, chunks[0])
    _LAYOUTS[key] = packer
    return packer


class _Reader:
    """Read messages laid out exactly as `build` writes them for one names and lengths.

    A subscription gets one layout from its publisher: checking the message's length and
    constant chunks (names, counts, zeroed padding) and unpacking stamp and values in
    one call costs a fraction of the general decode, which every other message takes.
    """

    def __init__(self, names, n_position, n_effort):
        chunks, arrays, self.length = _chunks(names, n_position, n_effort)
        self.names = tuple(names)
        self.checks = [(at, at + len(c), c) for at, c in chunks if c]
        self.n_position = n_position
        self.unpack = struct.Struct(
            '<4xiI' + ''.join(f'{len(c)}x{n}d' for (_, c), n in zip(chunks, arrays))
            + f'{len(chunks[-1][1])}x').unpack_from

    def read(self, raw):
        """Return the Sample of raw, or None when it is not laid out this way."""
        if len(raw) != self.length:
            return None
        for a, b, chunk in self.checks:
            if raw[a:b] != chunk:
                return None
        v = self.unpack(raw)
        s = Sample()
        s.stamp_ns = v[0] * 1_000_000_000 + v[1]
        s.name = self.names
        n = 2 + self.n_position
        s.position = v[2:n]
        s.effort = v[n:]
        s.cdr = raw
        return s


_READERS = {}


def fast_reader(sample):
    """Return the reader of messages laid out as `sample` (as `build` writes them)."""
    key = (sample.name, len(sample.position), len(sample.effort))
    r = _READERS.get(key)
    if r is None:
        if len(_READERS) > 64:      # a publisher changing names all the time
            _READERS.clear()
        r = _READERS[key] = _Reader(*key)
    return r


def build(ns, names, position=(), effort=()):
    """Return the Sample of a stamped JointState (as ros.messages.joint_state builds one)."""
    names = tuple(names)
    position = tuple(float(x) for x in position)
    effort = tuple(float(x) for x in effort)
    s = Sample()
    s.stamp_ns = ns = int(ns)
    s.name = names
    s.position = position
    s.effort = effort
    sec, nanosec = divmod(ns, 1_000_000_000)
    s.cdr = _layout(names, len(position), len(effort))(sec, nanosec, position, effort)
    return s


_STAMP = struct.Struct('<iI').unpack_from
_DOUBLES = {}


def decode(raw):
    """Return the Sample of a JointState's CDR (`raw`, as a raw subscription hands it).

    None for big-endian CDR (the caller deserialises it with rclpy). Raises ValueError
    when the bytes are not a JointState: a hostile or broken publisher is refused like
    any malformed input, and never ends the node.
    """
    if raw[1] != 1:
        return None
    try:
        sec, nanosec = _STAMP(raw, 4)
        u32 = _U32.unpack_from
        # p: offset in the payload (after the 4-byte header), which alignment counts from.
        (n,) = u32(raw, 12)
        p = 12 + n                          # past frame_id
        p = (p + 3) & ~3
        (count,) = u32(raw, 4 + p)
        p += 4
        names = []
        for _ in range(count):
            p = (p + 3) & ~3
            (n,) = u32(raw, 4 + p)
            p += 4
            if 4 + p + n > len(raw):
                raise struct.error('a name runs past the end')
            names.append(bytes(raw[4 + p:4 + p + n - 1]).decode())
            p += n
        arrays = []
        for _ in range(3):                  # position, velocity, effort
            p = (p + 3) & ~3
            (n,) = u32(raw, 4 + p)
            p += 4
            if n:
                p = (p + 7) & ~7
                if 4 + p + 8 * n > len(raw):
                    raise struct.error('an array runs past the end')
                fmt = _DOUBLES.get(n)
                if fmt is None:
                    fmt = _DOUBLES[n] = struct.Struct(f'<{n}d').unpack_from
                arrays.append(fmt(raw, 4 + p))
                p += 8 * n
            else:
                arrays.append(())
    except (struct.error, UnicodeDecodeError) as e:
        raise ValueError(f'not a JointState: {e}') from None
    s = Sample()
    s.stamp_ns = sec * 1_000_000_000 + nanosec
    s.name = tuple(names)
    s.position = arrays[0]
    s.effort = arrays[2]
    s.cdr = raw
    return s


_CLOCK = struct.Struct('<4siI').pack


def clock_cdr(ns):
    """CDR of a rosgraph_msgs/Clock at ns (a Time: int32 sec, uint32 nanosec)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return _CLOCK(b'\x00\x01\x00\x00', sec, nanosec)


def stamp_ns(raw):
    """Return the header stamp (ns) of a little-endian JointState CDR buffer."""
    sec, nanosec = _STAMP(raw, 4)
    return sec * 1_000_000_000 + nanosec


def decode_joint_state(raw):
    """Return (stamp ns, names, position, effort) of a JointState CDR buffer.

    None for big-endian data (the caller decodes it with rosbags or rclpy); ValueError
    for bytes that are no JointState (`decode`).
    """
    s = decode(raw)
    if s is None:
        return None
    return s.stamp_ns, list(s.name), s.position, s.effort


def encode_joint_state(stamp_ns, names, position=(), effort=(), velocity=(), frame_id=''):
    """Little-endian CDR of a sensor_msgs/JointState (the inverse of decode_joint_state)."""
    out = bytearray(_ENCAPSULATION)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)

    def pad(n):
        out.extend(b'\x00' * ((-(len(out) - 4)) % n))

    def string(text):
        data = text.encode() + b'\x00'
        pad(4)
        out.extend(struct.pack('<I', len(data)))
        out.extend(data)

    out.extend(struct.pack('<iI', sec, nsec))
    string(frame_id)
    pad(4)
    out.extend(struct.pack('<I', len(names)))
    for name in names:
        string(name)
    for values in (position, velocity, effort):
        pad(4)
        out.extend(struct.pack('<I', len(values)))
        if len(values):
            pad(8)
            out.extend(struct.pack(f'<{len(values)}d', *values))
    return bytes(out)


def joint_state_entry(names, values, name):
    """values[index of name] as float, nan when absent or the arrays disagree."""
    try:
        i = names.index(name)
    except ValueError:
        return math.nan
    if len(values) != len(names):
        return math.nan
    return float(values[i])

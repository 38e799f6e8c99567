"""ros/joint_state.py: the loop's JointState as CDR bytes, against rclpy's own serialisation.

The loop publishes these bytes instead of message objects and the analyzer reads its
subscriptions raw, so the values must be the same doubles, bit for bit, both ways.
"""

import math
import struct

from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from piezo_flapper_ros.ros.messages import joint_state
from piezo_flapper_ros.ros.joint_state import decoding
from piezo_flapper_ros.schema.cdr import build, clock_cdr, decode

# Shapes the loop publishes (measurement, reference, feedforward, drive), an empty one,
# and values whose bits a conversion could change (nan, -0.0, the smallest subnormal).
CASES = [
    (('strain_gauge', 'laser', 'charge_drive', 'run_time'), (1e-6, 2e-6, 0.0, 0.0001),
     (12.5,) * 4),
    (('reference',), (7.5e-6,), ()),
    (('reference',), (), (30.0,)),
    (('feedforward',), (1.0e-5,), (42.0,)),
    (('drive',), (), (-3.25,)),
    ((), (), ()),
    (('a', 'bcdefgh'), (math.nan, -0.0), (5e-324, 1e308)),
]
STAMP_NS = 123_456_789_012


def _bits(values):
    return [struct.pack('<d', float(v)) for v in values]


def test_built_bytes_deserialise_to_the_same_message():
    for names, pos, eff in CASES:
        s = build(STAMP_NS, names, pos, eff)
        m = deserialize_message(s.cdr, JointState)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (123, 456_789_012)
        assert m.header.frame_id == '' and list(m.name) == list(names)
        assert _bits(m.position) == _bits(pos) and _bits(m.effort) == _bits(eff)
        assert len(m.velocity) == 0
        # The fields the nodes and tests read, as on a message.
        assert (s.header.stamp.sec, s.header.stamp.nanosec) == (123, 456_789_012)
        assert _bits(s.position) == _bits(pos) and _bits(s.effort) == _bits(eff)


def test_decode_reads_rclpys_serialisation_bit_for_bit():
    for names, pos, eff in CASES:
        raw = serialize_message(joint_state(STAMP_NS, names, pos, eff))
        s = decode(raw)
        assert s.stamp_ns == STAMP_NS and list(s.name) == list(names)
        assert _bits(s.position) == _bits(pos) and _bits(s.effort) == _bits(eff)
        assert decode(build(STAMP_NS, names, pos, eff).cdr).stamp_ns == STAMP_NS
    # A frame_id and a velocity move every offset after them.
    m = JointState(name=['x', 'yy'], position=[1.0, 2.0], velocity=[3.0], effort=[4.0, 5.0])
    m.header.frame_id = 'frame'
    s = decode(serialize_message(m))
    assert s.name == ('x', 'yy') and s.position == (1.0, 2.0) and s.effort == (4.0, 5.0)


def test_bytes_that_are_no_joint_state_raise_value_error_only():
    raw = build(STAMP_NS, *CASES[0]).cdr
    # Every truncation (the effort array ends the message: each cuts something), and a
    # name length pointing far past the end.
    for n in range(2, len(raw)):
        try:
            decode(raw[:n])
            raise AssertionError(f'{n} of {len(raw)} bytes decoded')
        except ValueError:
            pass
    huge = bytearray(raw)
    huge[20:24] = struct.pack('<I', 2**31)
    try:
        decode(bytes(huge))
        raise AssertionError('a name past the end was decoded')
    except ValueError:
        pass
    # Big-endian CDR (byte 1 = 0) is left to rclpy.
    assert decode(b'\x00\x00\x00\x00' + raw[4:]) is None


def test_decoding_callback_refuses_malformed_bytes_and_passes_samples_on():
    got, refused = [], []
    on = decoding(got.append, refused.append)
    on(build(STAMP_NS, ('drive',), (), (1.5,)).cdr)
    on(b'\x00\x01\x00\x00\x01')
    assert [s.effort for s in got] == [(1.5,)] and refused == ['malformed_message']
    with_info = []
    decoding(lambda m, info: with_info.append((m.stamp_ns, info)), refused.append,
             with_info=True)(build(5, ('x',), (1.0,)).cdr, {'source_timestamp': 7})
    assert with_info == [(5, {'source_timestamp': 7})]


def test_the_fast_reader_takes_only_its_own_layout():
    # After one message, a subscription reads the same layout with one unpack; anything
    # else (other names, lengths, rclpy's own bytes) must still decode exactly.
    got = []
    on = decoding(got.append, got.append)
    names = CASES[0][0]
    for k, (n, pos, eff) in enumerate([CASES[0], CASES[0], (names, (1.0, 2.0, 3.0, 4.0),
                                       (5.0,) * 4), CASES[1], CASES[0]]):
        on(build(STAMP_NS + k, n, pos, eff).cdr)
        on(serialize_message(joint_state(STAMP_NS + k, n, pos, eff)))
        for s in got[-2:]:
            assert s.stamp_ns == STAMP_NS + k and tuple(s.name) == tuple(n)
            assert _bits(s.position) == _bits(pos) and _bits(s.effort) == _bits(eff)
    assert len(got) == 10
    # Same length and layout, another name of as many letters: not taken as the first.
    on(build(1, ('reference',), (1.0,)).cdr)
    on(build(2, ('referencf',), (2.0,)).cdr)
    assert got[-1].name == ('referencf',) and got[-1].position == (2.0,)


def test_clock_bytes():
    from rosgraph_msgs.msg import Clock
    c = deserialize_message(clock_cdr(3_500_000_001), Clock)
    assert (c.clock.sec, c.clock.nanosec) == (3, 500_000_001)

"""The bridge protocol, the scaling, the safety gate and the target emulator, without ROS.

Everything here is deterministic: packets, sequence accounting and the safety rules are
checked exactly; the emulator runs in-process against a plain UDP socket, and what it
sends is compared with the core Plant stepped with the AO values it reports applying.
"""

import hmac
import math
import os
import socket
import threading
import time

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.bridge import protocol as P
from piezo_flapper_ros.bridge.keys import KeyFileError, LinkKey, load_key
from piezo_flapper_ros.bridge.safety import ESTOP_WINDOW_M, SafetyGate
from piezo_flapper_ros.bridge.scaling import Scaling
from piezo_flapper_ros.bridge.target import TargetEmulator
from piezo_flapper_ros.bridge.target_config import FaultInjection, TargetConfig
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.plant import Plant

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
u32 = st.integers(min_value=0, max_value=2**32 - 1)


# --------------------------------------------------------------------------- packets

KEY = LinkKey(b'example key: never use this one!')     # docs/protocol.md's example key


def test_docs_example_command_bytes():
    # docs/protocol.md, "Example": session 0x11223344, peer (challenge) 0x55667788, seq 7,
    # counter 9, t 1 ms, answers 41, 2.25 V, under the example key.
    doc = bytes.fromhex(
        '50 46 52 42 02 01 00 00 44 33 22 11 88 77 66 55 07 00 00 00 00 00 00 00'
        ' 09 00 00 00 00 00 00 00 40 42 0f 00 00 00 00 00 29 00 00 00 01 00 00 00'
        ' 00 00 00 00 00 00 02 40 9c 01 31 90 e9 4f e2 93 85 93 71 97 95 b3 61 b1'
        ' de 8e 01 ff 11 5a b0 80 51 d8 b5 00 0e 4a 59 63')
    pkt = P.Command(seq=7, t_ns=1_000_000, answers=41, ao=(2.25,), session=0x11223344,
                    peer=0x55667788, counter=9)
    assert P.encode(pkt, KEY, P.HOST) == doc
    assert P.decode(doc, KEY, P.HOST) == pkt
    # The tag is HMAC-SHA256 of the rest under the host-to-target subkey, as documented.
    sub = hmac.digest(b'example key: never use this one!', b'PFRB v2 host to target', 'sha256')
    assert doc[-32:] == hmac.digest(sub, doc[:-32], 'sha256')
    # 2.25 V at AO0 is 45 V at the piezo with the amplifier's gain 20 (Section 4.2).
    assert Scaling().piezo_from_ao(2.25) == pytest.approx(45.0)


def test_sizes_are_as_documented():
    assert P.HEADER_SIZE == 40 and P.TAG_SIZE == 32
    sample = P.Sample(seq=1, t_ns=2, ai=(0.0, 0.0, 0.0), ao=(0.0,))
    hb = P.Heartbeat(seq=1, t_ns=2, state=P.STATE_RUN, rate_hz=1e3,
                     counters=tuple(range(len(P.TARGET_COUNTERS))))
    assert len(P.encode(sample, KEY, P.TARGET)) == 116
    assert len(P.encode(hb, KEY, P.TARGET)) == 204       # 28 counters
    assert len(P.encode(P.Heartbeat(seq=1, t_ns=2, state=0, rate_hz=1e3), KEY, P.HOST)) == 92


@given(seq=u32, t=st.integers(0, 2**64 - 1), answers=u32, session=u32, peer=u32,
       counter=st.integers(0, 2**64 - 1), ao=st.lists(finite, min_size=0, max_size=4))
def test_command_round_trip(seq, t, answers, session, peer, counter, ao):
    pkt = P.Command(seq=seq, t_ns=t, answers=answers, ao=tuple(ao), session=session,
                    peer=peer, counter=counter)
    assert P.decode(P.encode(pkt, KEY, P.HOST), KEY, P.HOST) == pkt


@given(seq=u32, ai=st.lists(finite, min_size=3, max_size=3), ao=st.lists(finite, max_size=2),
       applied=u32, latency=st.integers(0, 2**32 - 1), flags=st.integers(0, 0xFFFF))
def test_sample_round_trip(seq, ai, ao, applied, latency, flags):
    pkt = P.Sample(seq=seq, t_ns=5, ai=tuple(ai), ao=tuple(ao), applied_answers=applied,
                   latency_ns=latency, flags=flags)
    assert P.decode(P.encode(pkt, KEY, P.TARGET), KEY, P.TARGET) == pkt


@given(counters=st.lists(u32, max_size=40), state=st.integers(0, 2),
       rate=st.floats(1.0, 1e5), challenge=u32)
def test_heartbeat_round_trip(counters, state, rate, challenge):
    pkt = P.Heartbeat(seq=3, t_ns=4, state=state, rate_hz=rate, counters=tuple(counters),
                      challenge=challenge)
    assert P.decode(P.encode(pkt, KEY, P.TARGET), KEY, P.TARGET) == pkt


def test_every_single_bit_flip_is_refused():
    # A flip in the magic or version is refused before the tag, any other by the tag.
    data = P.encode(P.Sample(seq=9, t_ns=10, ai=(5.0, 1.0, 2.0), ao=(1.5,)), KEY, P.TARGET)
    for i in range(len(data) * 8):
        bad = bytearray(data)
        bad[i // 8] ^= 1 << (i % 8)
        with pytest.raises(P.ProtocolError):
            P.decode(bytes(bad), KEY, P.TARGET)
    with pytest.raises(P.AuthError):
        P.decode(data[:-1] + bytes([data[-1] ^ 1]), KEY, P.TARGET)


def test_a_packet_is_authentic_under_its_own_key_and_direction_only():
    data = P.encode(P.Command(seq=1, t_ns=0, answers=0, ao=(1.0,)), KEY, P.HOST)
    with pytest.raises(P.AuthError):
        P.decode(data, LinkKey.generate(), P.HOST)       # another key
    with pytest.raises(P.AuthError):
        P.decode(data, KEY, P.TARGET)                      # reflected back to its sender


def test_bad_version_magic_length_and_type_are_refused():
    def sealed(body):
        return body + KEY.tag(body, P.HOST)

    good = P.encode(P.Command(seq=1, t_ns=0, answers=0, ao=(0.0,)), KEY, P.HOST)
    body = bytearray(good[:-32])
    body[5] = 9                                              # unknown type
    with pytest.raises(P.ProtocolError, match='unknown packet type'):
        P.decode(sealed(bytes(body)), KEY, P.HOST)
    with pytest.raises(P.ProtocolError, match='length'):
        P.decode(sealed(good[:-32] + b'\x00' * 8), KEY, P.HOST)   # an extra channel's worth
    with pytest.raises(P.ProtocolError):
        P.decode(good[:10], KEY, P.HOST)
    with pytest.raises(P.ProtocolError, match='magic'):
        P.decode(b'XXXX' + good[4:], KEY, P.HOST)
    # Version 1 (CRC-32 trailer, no tag): refused by its version byte, whatever follows.
    v1 = bytes.fromhex('50 46 52 42 01 01 00 00 44 33 22 11 07 00 00 00 40 42 0f 00 00 00 00'
                       ' 00 29 00 00 00 01 00 00 00 00 00 00 00 00 00 02 40 ca ca 66 56')
    with pytest.raises(P.VersionError, match='version 1'):
        P.decode(v1, KEY, P.HOST)


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused_by_the_decoder(value):
    for pkt, sender in ((P.Command(seq=1, t_ns=0, answers=0, ao=(value,)), P.HOST),
                        (P.Sample(seq=1, t_ns=0, ai=(value, 0.0, 0.0), ao=(0.0,)), P.TARGET),
                        (P.Heartbeat(seq=1, t_ns=0, state=1, rate_hz=value), P.HOST)):
        with pytest.raises(P.ValueRefused):
            P.decode(P.encode(pkt, KEY, sender), KEY, sender)


def test_replay_window_accepts_each_counter_once_and_none_too_old():
    w = P.ReplayWindow(size=64)
    assert not w.accept(0)                          # counters start at 1
    assert [w.accept(c) for c in (1, 3, 2, 3, 2)] == [True, True, True, False, False]
    assert w.accept(100) and w.accept(37) and not w.accept(36)   # 100 - 64 = 36: too old
    assert w.accept(1000) and not w.accept(100)     # a jump past the window forgets it all


def _key_path(tmp_path, content=None, mode=0o600):
    path = tmp_path / f'k{len(list(tmp_path.iterdir()))}.key'
    path.write_bytes(content if content is not None else b'ab' * 32 + b'\n')
    path.chmod(mode)
    return str(path)


def test_key_file_is_read_and_refused_when_unsafe(tmp_path):
    key = load_key(_key_path(tmp_path))
    # The trailing newline is not part of the key: the same packet tag as b'ab' * 32.
    assert key.tag(b'x', P.HOST) == LinkKey(b'ab' * 32).tag(b'x', P.HOST)
    assert 'ab' not in repr(key)                    # never printed
    cases = [('', 'no key file given'),
             (str(tmp_path / 'missing'), 'no such file'),
             (_key_path(tmp_path, mode=0o640), 'mode 0640'),
             (_key_path(tmp_path, mode=0o604), 'mode 0604'),
             (_key_path(tmp_path, b'short key\n'), 'holds 9 bytes'),
             (_key_path(tmp_path, b'x' * 5000), 'more than 4096 bytes'),
             (str(tmp_path), 'not a regular file')]
    for path, why in cases:
        with pytest.raises(KeyFileError, match=why):
            load_key(path)
    fifo = tmp_path / 'fifo'
    os.mkfifo(fifo, 0o600)
    with pytest.raises(KeyFileError, match='not a regular file'):
        load_key(str(fifo))                       # opened without blocking, refused
    if os.geteuid() != 0:                           # root reads anything
        with pytest.raises(KeyFileError, match='Permission denied'):
            load_key(_key_path(tmp_path, mode=0o000))


# --------------------------------------------------------------------------- sequences

def test_seq_diff_wraps():
    assert P.seq_diff(0, 2**32 - 1) == 1
    assert P.seq_diff(2**32 - 1, 0) == -1
    assert P.seq_diff(5, 3) == 2


@settings(max_examples=200)
@given(n=st.integers(10, 400), faults=st.lists(st.integers(0, 3), min_size=400, max_size=400),
       start=u32)
def test_tracker_counts_what_was_done_to_the_stream(n, faults, start):
    # Build the arrival order from a known fault per packet: 0 none, 1 drop, 2 duplicate,
    # 3 hold back until after the next packet sent (as the emulator injects them).
    arrivals, held = [], None
    dropped = duplicated = reordered = 0
    for i in range(n):
        seq = (start + i) & 0xFFFFFFFF
        f = faults[i] if 0 < i < n - 1 else 0     # the first and last arrive as sent
        if f == 1:
            dropped += 1
            continue
        if f == 3 and held is None:
            held = seq
            reordered += 1
            continue
        arrivals.append(seq)
        if f == 2:
            arrivals.append(seq)
            duplicated += 1
        if held is not None:
            arrivals.append(held)
            held = None
    tr = P.SequenceTracker()
    verdicts = [tr.accept(s) for s in arrivals]
    assert (tr.lost, tr.duplicated, tr.reordered) == (dropped, duplicated, reordered)
    assert verdicts.count('new') == n - dropped - reordered
    assert tr.received == n - dropped


def test_tracker_drops_packets_older_than_its_window():
    tr = P.SequenceTracker(window=16)
    for s in [0, 100, 50]:
        tr.accept(s)
    assert tr.stale == 1 and tr.lost == 99     # 50 is beyond the window: its loss stands


# --------------------------------------------------------------------------- scaling

def test_scaling_against_the_thesis_modules():
    s = Scaling()
    # Section 3.6: LA75C takes -1..+7.5 V in for -20..+150 V out, gain 20 (Section 4.2).
    assert s.ao_from_piezo(thesis.AMP_OUTPUT_MIN_V) == pytest.approx(thesis.AMP_INPUT_MIN_V)
    assert s.ao_from_piezo(thesis.AMP_OUTPUT_MAX_V) == pytest.approx(thesis.AMP_INPUT_MAX_V)
    # ±10 V modules clip.
    assert s.ao_from_piezo(1000.0) == 10.0 and s.ao_from_piezo(-1000.0) == -10.0
    laser, sg, mon = s.ai_from_signals(thesis.SPEC_STROKE_M, thesis.APA_FREE_STROKE_M, 150.0)
    assert laser == pytest.approx(5.075)        # 5 V + 15 um x 5 V/mm (ILD2300-2)
    assert sg == pytest.approx(10.0)            # 82 um free stroke (Table 6) = 10 V
    assert mon == pytest.approx(7.5)            # 150 V / 20
    # A dead laser (0 V) reads -1 mm: far outside any e-stop window.
    assert s.signals_from_ai((0.0, 0.0, 0.0))[0] == pytest.approx(-1e-3)


@given(x=st.floats(-1e-4, 1e-4), y=st.floats(-7e-5, 7e-5), v=st.floats(-20.0, 150.0))
def test_scaling_round_trip_is_exact_to_rounding(x, y, v):
    s = Scaling()
    back = s.signals_from_ai(s.ai_from_signals(x, y, v))
    assert back == pytest.approx((x, y, v), rel=1e-12, abs=1e-18)


# --------------------------------------------------------------------------- safety gate

def _gate(**kw):
    args = dict(v_min=-5.0, v_max=40.0, slew_v_per_s=1e4, safe_voltage=0.0,
                command_timeout_s=0.05, estop_min_m=-15e-6, estop_max_m=15e-6,
                estop_samples=3, period_s=1e-3)
    args.update(kw)
    g = SafetyGate(**args)
    g.start(0, 0.0)
    return g


def test_gate_clamps_slews_from_the_applied_ao_and_rejects_non_finite():
    g = _gate()
    assert g.on_drive(0, 3.0) == 3.0
    assert g.on_sample(1, 0.0, 3.0) is None            # the target applied it
    assert g.on_drive(1, 100.0) == pytest.approx(13.0)   # 1e4 V/s x 1 ms = 10 V
    assert g.counts['slew_limited_commands'] == 1 and g.counts['clamped_commands'] == 0
    # The 13 V command came too late: the target still holds 3 V, so the room is again
    # 10 V from 3 V, not from 13 V (no 20 V step at the amplifier).
    g.on_sample(2, 0.0, 3.0)
    assert g.on_drive(2, 100.0) == pytest.approx(13.0)
    g.on_sample(3, 0.0, 35.0)
    assert g.on_drive(3, 100.0) == pytest.approx(40.0)   # 45 V in reach, v_max 40 V
    assert g.counts['clamped_commands'] == 1
    assert g.on_drive(4, math.nan) is None
    assert g.on_drive(4, math.inf) is None
    assert g.counts['rejected_commands'] == 2
    g.on_sample(5, 0.0, -4.0)
    assert g.on_drive(5, -50.0) == pytest.approx(-5.0)   # floor v_min
    assert g.last == pytest.approx(-5.0)


def test_gate_watchdog_counts_samples_and_ramps_to_safe():
    g = _gate(safe_voltage=2.0)                # 0.05 s at 1 ms = 50 samples
    g.start(0, 25.0)                           # the target applies 25 V
    # The first START_GRACE_S (1 s = 1000 samples) of a stream: a cold graph may lag
    # that far, neither the watchdog nor the staleness limit is 50 samples yet.
    assert g.on_sample(999, 0.0, 25.0) is None and not g.watchdog
    assert g.on_drive(100, 25.0) == 25.0       # 899 samples behind: still fresh
    s0 = 1100                                  # past the grace
    assert g.on_drive(s0 + 10, 25.0) == 25.0   # answers sample s0 + 10
    assert g.on_sample(s0 + 60, 0.0, 25.0) is None          # 50 samples on: still fine
    assert g.on_sample(s0 + 61, 0.0, 25.0) == pytest.approx(15.0)   # 10 V a sample
    assert g.watchdog and 'command timeout' in g.fault
    assert g.on_sample(s0 + 62, 0.0, 15.0) == pytest.approx(5.0)
    assert g.on_sample(s0 + 63, 0.0, 5.0) == pytest.approx(2.0)
    assert g.counts['timeouts'] == 1
    # A lagging controller answering sample s0 + 12 now (51 samples old) is not fresh.
    assert g.on_drive(s0 + 12, 4.0) is None and g.counts['stale_commands'] == 1
    assert g.watchdog
    assert g.on_drive(s0 + 40, 4.0) == pytest.approx(4.0) and not g.watchdog


def test_gate_watchdog_fires_after_the_grace_when_no_drive_ever_comes():
    g = _gate()
    assert g.on_sample(1000, 0.0, 0.0) is None          # 1000 samples: the grace
    assert g.on_sample(1001, 0.0, 0.0) == 0.0 and g.watchdog
    assert g.counts['timeouts'] == 1 and 'watchdog_answered' not in g.fired


def test_gate_default_estop_window_is_the_stroke_plus_the_allowed_overshoot():
    # Table 5: +-15 um stroke; Table 7: 10 % overshoot -> +-16.5 um; 3 samples latch.
    assert ESTOP_WINDOW_M == pytest.approx(16.5e-6, rel=1e-12)
    for sign in (1.0, -1.0):
        g = _gate(estop_min_m=-ESTOP_WINDOW_M, estop_max_m=ESTOP_WINDOW_M)
        g.on_drive(0, 10.0)
        for k in range(1, 200):       # a 0-15 um run's peak with noise (15.1 um) and more
            assert g.on_sample(k, sign * 16.49e-6, 10.0) is None
        assert not g.estop
        for k in (200, 201):
            g.on_sample(k, sign * 16.51e-6, 10.0)
        assert not g.estop
        g.on_sample(202, sign * 16.51e-6, 10.0)
        assert g.estop and g.counts['estops'] == 1


def test_gate_estop_latches_after_consecutive_samples_and_needs_a_reset():
    g = _gate()
    g.on_drive(0, 10.0)
    assert g.on_sample(1, 16e-6, 10.0) is None
    assert g.on_sample(2, 16e-6, 10.0) is None
    assert g.on_sample(3, 0.0, 10.0) is None           # back inside: count restarts
    for k in (4, 5):
        assert g.on_sample(k, -20e-6, 10.0) is None
    assert g.on_sample(6, math.nan, 10.0) == pytest.approx(0.0)   # a dead sensor counts
    assert 'emergency stop' in g.fault and g.counts['estops'] == 1
    assert g.on_drive(6, 10.0) is None                  # the controller is ignored
    assert g.on_sample(7, 0.0, 0.0) == 0.0              # latched though back inside
    assert g.counts['ignored_commands'] == 1
    assert g.reset_estop() and not g.fault
    assert g.on_drive(8, 5.0) == 5.0


@settings(max_examples=100)
@given(events=st.lists(st.tuples(st.booleans(), st.one_of(finite, st.just(math.nan)),
                                 st.floats(-20.0, 150.0), st.integers(0, 80)),
                       min_size=1, max_size=60))
def test_gate_never_lets_out_of_window_or_too_fast_values_through(events):
    g = _gate(safe_voltage=3.0, estop_samples=1)
    seq = 0
    for is_sample, value, applied, step in events:
        seq += step
        if is_sample:
            out = g.on_sample(seq, value * 1e-10, applied)
        else:
            out = g.on_drive(seq - step // 2, value)
        if out is not None:
            # Always inside the window; never more than one slew step (10 V) from an AO
            # in force that was itself inside it.
            assert -5.0 <= out <= 40.0
            if -5.0 <= g.applied <= 40.0:
                assert abs(out - g.applied) <= 1e4 * 1e-3 + 1e-9


# --------------------------------------------------------------------------- emulator

class _Host:
    """A bare host end: heartbeats RUN, answers each new sample with a fixed AO."""

    def __init__(self, port, ao=None, key=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # As the bridge's: a test process starved for a few hundred ms on a loaded host
        # must not lose samples in its receive buffer.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.settimeout(0.5)
        self.addr = ('127.0.0.1', port)
        self.end = P.HostEnd(key or KEY)
        self.ao = ao
        self.samples = []
        self.heartbeats = []
        self.seq = 0

    def send(self, pkt):
        self.sock.sendto(self.end.seal(pkt), self.addr)

    def heartbeat(self, state=P.STATE_RUN):
        self.send(P.Heartbeat(seq=0, t_ns=0, state=state, rate_hz=1e3))

    def receive(self):
        """The next packet the host end accepts, or None after the socket's timeout."""
        try:
            data = self.sock.recv(2048)
        except socket.timeout:
            return None
        challenge = self.end.challenge
        pkt = self.end.open(data)
        if pkt is not None and self.end.challenge != challenge:
            self.heartbeat()        # answer the target's challenge at once
        return pkt

    def run(self, n, answer=True):
        self.heartbeat()
        last_hb = time.monotonic()
        deadline = time.monotonic() + 30.0
        while len(self.samples) < n and time.monotonic() < deadline:
            if time.monotonic() - last_hb > 0.05:
                self.heartbeat()
                last_hb = time.monotonic()
            pkt = self.receive()
            if pkt is None:
                continue
            if isinstance(pkt, P.Heartbeat):
                self.heartbeats.append(pkt)
                continue
            self.samples.append(pkt)
            if answer and self.ao is not None:
                self.seq += 1
                self.send(P.Command(seq=self.seq, t_ns=0, answers=pkt.seq,
                                    ao=(self.ao(pkt.seq),)))


def _emulator(**kw):
    emu = TargetEmulator(TargetConfig(port=0, key=KEY, **kw))
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    return emu, th


def _stop(emu, th):
    emu.stop()
    th.join(5.0)
    emu.close()


def test_emulator_samples_are_the_core_plant_under_the_ao_it_applied():
    emu, th = _emulator()
    try:
        host = _Host(emu.port, ao=lambda k: 1.0 + 0.5 * math.sin(k / 20.0))
        host.run(300)
    finally:
        _stop(emu, th)
    s = host.samples
    assert s[0].flags & P.FLAG_STREAM_START
    assert [x.seq for x in s] == list(range(s[0].seq, s[0].seq + len(s)))
    # Sample 0 is the stack at rest (0 V), before any stepping.
    plant = Plant()
    sc = Scaling()
    assert sc.signals_from_ai(s[0].ai) == pytest.approx(
        (plant.output.laser, plant.output.strain_gauge, 0.0), abs=1e-15)
    on_time = 0
    for prev, cur in zip(s, s[1:]):
        # The AO in force over tick k is what the sample reports; the command answering
        # k - 1 when it came in time, else the one before (held).
        if cur.applied_answers == prev.seq:
            on_time += 1
            assert cur.ao[0] == pytest.approx(1.0 + 0.5 * math.sin(prev.seq / 20.0))
            assert not cur.flags & P.FLAG_LATE
        else:
            # Late: the command before is held, or (the emulator applies the newest
            # command received) a late one takes over: then it is the one for the
            # sample it answers.
            assert cur.flags & P.FLAG_LATE
            assert cur.ao == prev.ao or cur.ao[0] == pytest.approx(
                1.0 + 0.5 * math.sin(cur.applied_answers / 20.0))
        o = plant.step(sc.piezo_from_ao(cur.ao[0]), 1e-3)
        laser, sg, v = sc.signals_from_ai(cur.ai)
        assert laser == pytest.approx(o.laser, abs=1e-15)     # rounding of the volts only
        assert sg == pytest.approx(o.strain_gauge, abs=1e-15)
        assert v == pytest.approx(o.v_piezo, rel=1e-12)
    assert on_time > 0


def test_emulator_injected_faults_are_seeded_and_counted_exactly():
    counts = []
    for _ in range(2):
        emu, th = _emulator(faults=FaultInjection(drop=0.05, duplicate=0.03, reorder=0.05,
                                                  seed=11))
        try:
            host = _Host(emu.port)
            host.run(400, answer=False)
            host.heartbeat(P.STATE_IDLE)
            time.sleep(0.05)
        finally:
            _stop(emu, th)
        tr = P.SequenceTracker()
        for x in host.samples:
            tr.accept(x.seq)
        c = emu.counts
        # What arrived over loopback is what the emulator says it did to the stream.
        assert (tr.lost, tr.duplicated, tr.reordered) == (
            c['injected_drop'], c['injected_duplicate'], c['injected_reorder'])
        assert c['injected_drop'] > 0 and c['injected_reorder'] > 0
        counts.append([x.seq - host.samples[0].seq for x in host.samples[:300]])
    # The same seed, the same faults at the same samples.
    assert counts[0] == counts[1]


def test_emulator_goes_safe_when_the_host_goes_silent():
    emu, th = _emulator(host_timeout_s=0.05, safe_voltage=5.0)
    try:
        host = _Host(emu.port, ao=lambda k: 2.0)
        host.run(50)
        t_silent = time.monotonic()
        deadline = t_silent + 5.0
        safe = None
        while safe is None and time.monotonic() < deadline:
            pkt = host.receive()
            if isinstance(pkt, P.Heartbeat) and pkt.state == P.STATE_SAFE:
                safe = pkt
    finally:
        _stop(emu, th)
    assert safe is not None and safe.flags & P.FLAG_TARGET_SAFE
    assert safe.counter_dict()['safe_events'] == 1
    assert emu.ao == pytest.approx(Scaling().ao_from_piezo(5.0))
    assert emu.plant.output.v_piezo == pytest.approx(5.0, abs=1e-6)


def test_emulator_refuses_bad_configuration_in_one_line(capsys, tmp_path):
    from piezo_flapper_ros.cli.target_emulator import main
    key = _key_path(tmp_path)
    for argv, why in ((['--drop', '0.7', '--reorder', '0.6'], 'must not exceed 1'),
                      ([], 'no key file given'),
                      (['--v-max', 'nan'], 'v_min < v_max'),
                      (['--safe-voltage', '-30'], 'safe_voltage -30.0 V must lie'),
                      (['--slew-limit', '0'], 'slew limit')):
        if argv:
            argv = ['--key-file', key] + argv
        assert main(['--port', '0'] + argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and why in err, (argv, err)
    os.chmod(key, 0o644)
    assert main(['--port', '0', '--key-file', key]) == 2
    assert 'group or others may access it' in capsys.readouterr().err


def test_bad_datagrams_are_counted_and_the_emulator_keeps_going():
    emu, th = _emulator()
    try:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        good = P.encode(P.Command(seq=1, t_ns=0, answers=0, ao=(0.0,)), KEY, P.HOST)
        for junk in (b'', b'PFRB', b'x' * 100, good[:-1] + bytes([good[-1] ^ 1])):
            s.sendto(junk, ('127.0.0.1', emu.port))
        host = _Host(emu.port, ao=lambda k: 0.5)
        host.run(20)
    finally:
        _stop(emu, th)
    assert emu.counts['bad_packets'] == 3 and emu.counts['auth_failures'] == 1
    assert len(host.samples) == 20
    assert np.all(np.diff([x.seq for x in host.samples]) == 1)

"""A third party on the link between hardware_bridge and the real-time target (issue 22).

The attacker is any local process with a socket on 127.0.0.1, without the key: it forges
packets, replays and reorders the ones it has seen (a sniffer's copies: the tests take
them from the real host's socket), sends non-finite values and version-1 packets, and
takes the target's port once the target is gone. Each case must be refused and counted,
the stack voltage must not move, the target must go on serving the real host, and the
bridge must reach its safe state. Most of it is checked on the protocol ends and the
emulator in this process (no rclpy); a few graph tests run the bridge and the emulator
as processes. Waits have generous deadlines and nothing asserts wall-clock timing.
"""

import math
import socket
import struct
import threading
import time
import zlib

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from piezo_flapper_ros.bridge import protocol as P
from piezo_flapper_ros.bridge.keys import LinkKey
from piezo_flapper_ros.bridge.safety import AoCheck
from piezo_flapper_ros.bridge.target import TargetConfig, TargetEmulator

# The emulator's tick and watchdog run on the wall clock (one test also runs the SCHED_FIFO
# loop of test_hardware_bridge.py): none of the suite's own tests beside them. Beside a
# second worker, the target's watchdog once dropped the AO to 0 V in the slew test and
# commands were still in flight at the end of the third-socket test.
pytestmark = pytest.mark.alone

KEY = LinkKey.generate()
WRONG = LinkKey.generate()        # what an attacker without the key signs with
ADDR = ('127.0.0.1', 40001)
OTHER = ('127.0.0.1', 40002)


def v1_command(ao, seq=0xFFFFFFF0, answers=0, session=1):
    """A version-1 COMMAND (CRC-32 trailer, no tag): what the old protocol accepted."""
    body = (struct.pack('<4sBBHIIQ', b'PFRB', 1, P.COMMAND, 0, session, seq, 0)
            + struct.pack('<IB3x', answers, 1) + struct.pack('<d', ao))
    return body + struct.pack('<I', zlib.crc32(body))


def _hb(state=P.STATE_RUN):
    return P.Heartbeat(seq=0, t_ns=0, state=state, rate_hz=1e3)


def _bound_pair():
    """A host and a target end that have done the challenge round trip (ADDR bound)."""
    host, target = P.HostEnd(KEY), P.TargetEnd(KEY)
    assert target.open(host.seal(_hb()), ADDR) is None       # no challenge yet
    assert target.counts['unbound_packets'] == 1 and target.challenge_due[0] == ADDR
    reply = target.seal(_hb(), peer=target.challenge_due[1])
    assert isinstance(host.open(reply), P.Heartbeat) and host.challenge == target.challenge
    assert isinstance(target.open(host.seal(_hb()), ADDR), P.Heartbeat)
    assert target.host == ADDR and target.host_session == host.session
    return host, target


# --------------------------------------------------------------------------- the ends

def test_forged_packets_are_refused_by_both_ends_and_counted():
    host, target = _bound_pair()
    before = dict(target.counts)
    # Whatever a forger fills in, its tag is not the key's: refused before anything is
    # read, one count each.
    for pkt in (P.Command(seq=2**32 - 1, t_ns=0, answers=0, ao=(10.0,),
                          session=host.session, peer=target.challenge, counter=2**60),
                _hb(P.STATE_IDLE), _hb(P.STATE_RUN)):
        pkt.session, pkt.peer = host.session, target.challenge
        assert target.open(P.encode(pkt, WRONG, P.HOST), ADDR) is None
    assert target.counts['auth_failures'] == before['auth_failures'] + 3
    forged_sample = P.Sample(seq=1, t_ns=0, ai=(0.0, 0.0, 0.0), ao=(7.5,),
                             session=target.session, peer=host.session, counter=2**40)
    assert host.open(P.encode(forged_sample, WRONG, P.TARGET)) is None
    assert host.counts['auth_failures'] == 1
    # The forged high counter moved no window: the real packets still pass.
    assert isinstance(target.open(host.seal(_hb()), ADDR), P.Heartbeat)
    assert isinstance(host.open(target.seal(_hb())), P.Heartbeat)


def test_replayed_and_reordered_packets_are_accepted_once_at_most():
    host, target = _bound_pair()
    seen = [host.seal(P.Command(seq=i, t_ns=0, answers=i, ao=(1.0,))) for i in range(1, 6)]
    # Reordered by the network within the window: each accepted once (the command
    # sequence tracker then counts the order).
    order = [2, 0, 1, 4, 3]
    assert all(target.open(seen[i], ADDR) is not None for i in order)
    # Every replay, in any order, afterwards: refused and counted.
    for i in (4, 0, 2, 2, 1, 3):
        assert target.open(seen[i], ADDR) is None
    assert target.counts['replayed_packets'] == 6
    # Older than the window (1024 packets): refused even if never seen.
    late = host.seal(P.Command(seq=9, t_ns=0, answers=9, ao=(1.0,)))
    for _ in range(1100):
        target.open(host.seal(_hb()), ADDR)
    assert target.open(late, ADDR) is None and target.counts['replayed_packets'] == 7
    # The same from the target: a replayed sample is refused by the host.
    s = target.seal(P.Sample(seq=1, t_ns=0, ai=(5.0, 0.0, 0.0), ao=(1.0,)))
    assert host.open(s) is not None and host.open(s) is None
    assert host.counts['replayed_packets'] == 1


def test_version_1_and_non_finite_packets_are_refused_and_counted():
    host, target = _bound_pair()
    assert target.open(v1_command(10.0), ADDR) is None
    assert target.counts['version_refused'] == 1
    # Non-finite values, even sealed with the key (a broken host): refused by the decoder.
    for v in (math.nan, math.inf, -math.inf):
        assert target.open(host.seal(P.Command(seq=1, t_ns=0, answers=0, ao=(v,))),
                           ADDR) is None
    assert target.counts['non_finite_packets'] == 3
    bad_rate = host.seal(P.Heartbeat(seq=0, t_ns=0, state=P.STATE_RUN, rate_hz=math.nan))
    assert target.open(bad_rate, ADDR) is None and target.counts['non_finite_packets'] == 4
    s = target.seal(P.Sample(seq=1, t_ns=0, ai=(math.nan, 0.0, 0.0), ao=(1.0,)))
    assert host.open(s) is None and host.counts['non_finite_packets'] == 1


def test_the_target_session_is_bound_to_the_address_and_session_that_opened_it():
    host, target = _bound_pair()
    # A sniffed packet of the bound session, sent from another address: refused.
    assert target.open(host.seal(_hb(P.STATE_IDLE)), OTHER) is None
    assert target.counts['wrong_peer'] == 1
    # A second key holder while the first is alive: refused, the binding stays.
    other = P.HostEnd(KEY)
    other.challenge = target.challenge
    assert target.open(other.seal(_hb()), OTHER, host_silent=False) is None
    assert target.counts['session_busy'] == 1 and target.host == ADDR
    # Recorded packets of the first session (its challenge)...
    recorded = [host.seal(_hb()) for _ in range(3)]
    assert target.open(recorded[0], ADDR) is not None
    # ...and the first host silent: the second takes over through a new challenge.
    old = target.challenge
    assert target.open(other.seal(_hb()), OTHER, host_silent=True) is None
    assert target.challenge != old and target.host is None
    assert target.challenge_due == (OTHER, other.session)
    other.open(target.seal(_hb(), peer=other.session))
    assert target.open(other.seal(_hb()), OTHER) is not None and target.host == OTHER
    # What was recorded before the release is never accepted again, from anywhere.
    for data in recorded[1:]:
        for addr in (ADDR, OTHER):
            assert target.open(data, addr, host_silent=True) is None
    assert target.host == OTHER and target.counts['sessions'] == 2


def test_the_host_refuses_other_sessions_and_retired_targets():
    host, target = _bound_pair()
    # A sample meant for an earlier bridge session (a replay from an old run).
    assert host.open(target.seal(P.Sample(seq=1, t_ns=0, ai=(0.0,) * 3, ao=(0.0,)),
                                 peer=host.session ^ 1)) is None
    assert host.counts['foreign_packets'] == 1
    old_hb = target.seal(_hb())
    restarted = P.TargetEnd(KEY)                        # the target process restarted
    assert host.open(restarted.seal(_hb(), peer=host.session)) is not None
    assert host.target_session == restarted.session
    # Packets of the target it replaced are refused from then on, though authentic.
    assert host.open(old_hb) is None and host.counts['retired_sessions'] == 1


def test_ao_check_names_a_target_applying_what_the_bridge_did_not_send():
    c = AoCheck()
    c.sent(10, 1.0)
    c.sent(11, 1.5)

    def sample(seq, ao, answers, flags=0):
        return P.Sample(seq=seq, t_ns=0, ai=(0.0,) * 3, ao=(ao,), applied_answers=answers,
                        flags=flags)
    assert c.check(sample(10, 0.0, P.NO_SEQ)) == ''      # the stream's own AO, at first
    assert c.check(sample(11, 1.0, 10)) == ''
    assert c.check(sample(12, 1.5, 11)) == ''
    assert 'sent 1.5 V' in c.check(sample(13, 7.5, 11))  # 150 V nobody asked for
    assert 'no command' in c.check(sample(14, 1.0, 99))
    # Slew-limited by the target: between the AO before and the command, not beyond.
    c.clear()
    c.sent(20, 5.0)
    c.check(sample(20, 1.0, P.NO_SEQ))
    assert c.check(sample(21, 2.0, 20, P.FLAG_SLEW_LIMITED)) == ''
    assert 'AO mismatch' in c.check(sample(22, 6.0, 20, P.FLAG_SLEW_LIMITED))
    assert 'AO mismatch' in c.check(sample(23, 2.0, 20))  # held short without the flag


def test_hostile_drive_values_are_refused_not_clamped_and_do_not_feed_the_watchdog():
    from piezo_flapper_ros.bridge.safety import SafetyGate
    g = SafetyGate(v_min=-20.0, v_max=150.0, slew_v_per_s=1e5, safe_voltage=0.0,
                   command_timeout_s=0.05, estop_min_m=-1e-5, estop_max_m=1e-5,
                   estop_samples=3, period_s=1e-3)
    g.start(0, 0.0)
    assert g.on_drive(0, 30.0) == 30.0
    # A publisher's 1e9 V (issue 22) and non-finite values: data no drive of this stack
    # means, refused and counted, the drive let through last stays 30 V.
    for v in (1e9, -1e9, 1000.001, math.nan, math.inf):
        assert g.on_drive(1, v) is None
    assert g.counts['rejected_commands'] == 5 and g.last == 30.0
    # Up to 1 kV it is a drive beyond the window: slew-limited from the AO in force (0 V:
    # no sample has reported the 30 V yet; 1e5 V/s x 1 ms = 100 V), then clamped to 150 V.
    assert g.on_drive(1, 1000.0) == 100.0 and g.counts['slew_limited_commands'] == 1
    g.on_sample(2, 0.0, 130.0)
    assert g.on_drive(2, 1000.0) == 150.0 and g.counts['clamped_commands'] == 1
    # Refused drives are not fresh, however many arrive: the last fresh one answered
    # sample 2, so the watchdog fires at the first sample past the start grace (1 s =
    # 1000 samples), 1001, where the 50-sample command timeout applies again.
    for k in range(3, 1100):
        g.on_drive(k, 1e9)
        g.on_sample(k, 0.0, 150.0)
    assert g.watchdog and g.counts['timeouts'] == 1 and g.fired['watchdog'] == 1001


def test_the_bridge_socket_is_connected_to_the_target_and_hears_no_one_else():
    from piezo_flapper_ros.bridge.udp import UdpLink
    target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target.bind(('127.0.0.1', 0))
    got = []
    link = UdpLink('127.0.0.1', target.getsockname()[1], 0,
                   lambda pkt, rx: got.append(pkt), KEY)
    link.start()
    evil = _attacker()
    try:
        # Bound to the address of the interface that routes to the target (loopback
        # here), never 0.0.0.0, and connected to the target.
        assert link.sock.getsockname()[0] == '127.0.0.1'
        assert link.sock.getpeername() == target.getsockname()
        # The bridge's heartbeat reaches the target; answer it, and from elsewhere.
        link.send_heartbeat(P.STATE_IDLE, 1e3)
        target.settimeout(30.0)
        data, bridge_addr = target.recvfrom(2048)
        hb = P.decode(data, KEY, P.HOST)
        end = P.TargetEnd(KEY)
        replies = [end.seal(P.Heartbeat(seq=k, t_ns=0, state=P.STATE_IDLE, rate_hz=1e3),
                            peer=hb.session) for k in range(2)]
        evil.sendto(replies[0], bridge_addr)     # authentic, but not from the target
        target.sendto(replies[1], bridge_addr)
        deadline = time.monotonic() + 30.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
    finally:
        link.close()
        evil.close()
        target.close()
    # Only the target's came through (both would pass the link's checks): the kernel
    # dropped the other unread.
    assert len(got) == 1 and isinstance(got[0], P.Heartbeat) and got[0].seq == 1
    assert link.end.challenge == end.challenge and not any(link.counts.values())


# --------------------------------------------------------------------------- the emulator

class Host:
    """The real host end over a socket; keeps every datagram it sent (a sniffer's view)."""

    def __init__(self, port, ao=1.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.connect(('127.0.0.1', port))
        self.sock.settimeout(0.2)
        self.end = P.HostEnd(KEY)
        self.ao = ao
        self.sent = []
        self.samples = []
        self.heartbeats = []
        self.seq = 0
        self._last_hb = -math.inf

    def send(self, pkt):
        data = self.end.seal(pkt)
        self.sent.append(data)
        self.sock.send(data)

    def run(self, until, answer=True, heartbeat=True, timeout=60.0):
        """Stream until until(self) is true; answer each new sample with self.ao."""
        deadline = time.monotonic() + timeout
        while not until(self):
            assert time.monotonic() < deadline, 'the target stopped serving the host'
            if heartbeat and time.monotonic() - self._last_hb > 0.05:
                self.send(_hb())
                self._last_hb = time.monotonic()
            try:
                data = self.sock.recv(2048)
            except (socket.timeout, ConnectionRefusedError):
                continue
            challenge = self.end.challenge
            pkt = self.end.open(data)
            if pkt is not None and self.end.challenge != challenge and heartbeat:
                self.send(_hb())
            if isinstance(pkt, P.Heartbeat):
                self.heartbeats.append(pkt)
            elif isinstance(pkt, P.Sample):
                self.samples.append(pkt)
                if answer:
                    self.seq += 1
                    self.send(P.Command(seq=self.seq, t_ns=0, answers=pkt.seq, ao=(self.ao,)))


class Emulator:
    def __init__(self, **kw):
        self.emu = TargetEmulator(TargetConfig(port=0, key=KEY, **kw))
        self.thread = threading.Thread(target=self.emu.run, daemon=True)
        self.thread.start()
        self.addr = ('127.0.0.1', self.emu.port)

    def close(self):
        self.emu.stop()
        self.thread.join(10.0)
        self.emu.close()


def _attacker():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(('127.0.0.1', 0))
    return s


def test_a_third_socket_cannot_move_the_stack_or_keep_the_target_from_its_host():
    e = Emulator(safe_voltage=0.0)
    evil = _attacker()
    try:
        host = Host(e.emu.port, ao=1.0)          # 20 V at the piezo
        host.run(lambda h: len(h.samples) >= 100)
        n0 = len(host.samples)
        seen = list(host.sent)                   # what a sniffer has seen so far
        unbound0 = e.emu.counts['unbound_packets']
        # The attack: AO 10 V (200 V) with a high sequence number, forged,
        # in version 1, and every packet the host sent replayed in reverse order.
        sent = {'forged': 0, 'v1': 0, 'replay': 0}
        for i in range(50):
            for state in (P.STATE_RUN, P.STATE_IDLE):
                hb = _hb(state)
                hb.session, hb.peer, hb.counter = host.end.session, e.emu.link.challenge, 2**62
                evil.sendto(P.encode(hb, WRONG, P.HOST), e.addr)
                sent['forged'] += 1
            cmd = P.Command(seq=2**32 - 2, t_ns=0, answers=(host.samples[-1].seq + i),
                            ao=(10.0,), session=host.end.session, peer=e.emu.link.challenge,
                            counter=2**62 + i)
            evil.sendto(P.encode(cmd, WRONG, P.HOST), e.addr)
            evil.sendto(v1_command(10.0, answers=host.samples[-1].seq + i), e.addr)
            sent['forged'] += 1
            sent['v1'] += 1
        for data in reversed(seen):
            evil.sendto(data, e.addr)
            sent['replay'] += 1
        # The host keeps streaming through it all.
        c = e.emu.counts

        def replays():
            return c['wrong_peer'] + c['unbound_packets'] - unbound0
        host.run(lambda h: c['auth_failures'] >= sent['forged']
                 and c['version_refused'] >= sent['v1']
                 and replays() >= sent['replay'] and len(h.samples) >= n0 + 200)
        # The forged high sequence numbers (issue 22: they made the target drop the
        # bridge's commands, the ramp to safe included) moved nothing: the host's next
        # command, 0.5 V (10 V), is the one in force.
        n1 = len(host.samples)
        host.ao = 0.5
        host.run(lambda h: len(h.samples) >= n1 + 100)
        alive = e.thread.is_alive()
    finally:
        evil.close()
        e.close()
    # Each case refused and counted, exactly: nothing from the attacker got further.
    assert alive
    assert c['auth_failures'] == sent['forged'] and c['version_refused'] == sent['v1']
    # Sniffed packets from another address: of the bound session (wrong peer), or sent
    # before the host had the challenge (unbound); none reached the replay window.
    assert replays() == sent['replay'] and c['wrong_peer'] > 0
    assert c['replayed_packets'] == 0
    assert c['sessions'] == 1 and c['commands_refused'] == 0 and c['tick_errors'] == 0
    # The stack voltage never moved: every AO in force was the host's 1.0 V (20 V), and
    # the amplifier monitor (AI2, piezo V / 20) never read more than that; then its
    # 0.5 V took over (a command or two in flight still at 1.0 V).
    s = host.samples
    applied = [x.ao[0] for x in s[:n1] if x.applied_answers != P.NO_SEQ]
    assert applied and set(applied) == {1.0}
    assert max(x.ai[2] for x in s) <= 1.0 + 1e-9
    assert all(x.ao[0] == 0.5 for x in s[-50:]) and c['commands_lost'] == 0
    # One stream, every sample in order: the forged stream ends never reached it.
    assert all(not x.flags & P.FLAG_STREAM_START for x in s[1:])
    assert np.all(np.diff([x.seq for x in s]) == 1)


def test_replayed_run_heartbeats_cannot_keep_the_target_from_its_watchdog():
    e = Emulator(safe_voltage=0.0, host_timeout_s=0.05)
    evil = _attacker()
    try:
        host = Host(e.emu.port, ao=2.0)          # 40 V
        host.run(lambda h: len(h.samples) >= 50)
        seen = list(host.sent)
        host.sock.close()                        # the host dies
        # The attacker replays the host's RUN heartbeats, from its own address and
        # spoofing nothing: the target must still fall back to the safe voltage.
        deadline = time.monotonic() + 60.0
        while e.emu.counts['safe_events'] == 0 and time.monotonic() < deadline:
            for data in seen[-20:]:
                evil.sendto(data, e.addr)
            time.sleep(0.01)
        # Keep replaying a while longer: the target stays safe.
        for data in seen:
            evil.sendto(data, e.addr)
        while e.emu.counts['wrong_peer'] + e.emu.counts['unbound_packets'] < 20 \
                and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        evil.close()
        e.close()
    c = e.emu.counts
    assert c['safe_events'] == 1 and not e.emu.streaming
    assert e.emu.ao == pytest.approx(0.0, abs=1e-12)
    assert e.emu.plant.output.v_piezo == pytest.approx(0.0, abs=1e-6)
    assert c['wrong_peer'] > 0 and c['sessions'] == 1


def test_the_target_refuses_out_of_window_values_and_slew_limits_its_own_ao():
    # The bound host itself misbehaves (a broken or compromised bridge with the key).
    e = Emulator(slew_v_per_s=1.0e3, v_max=100.0)     # 1 V per 1 ms tick at the piezo
    try:
        host = Host(e.emu.port, ao=2.0)                # 40 V asked at once
        host.run(lambda h: len(h.samples) >= 30)
        host.ao = 7.5                                  # 150 V: above v_max = 100 V
        n = len(host.samples)
        host.run(lambda h: e.emu.counts['commands_refused'] >= 20 and len(h.samples) > n + 20)
    finally:
        e.close()
    c = e.emu.counts
    s = host.samples
    ao = np.array([x.ao[0] for x in s])
    # Never more than the target's own slew limit per tick (1e3 V/s x 1 ms / 20 = 0.05 V
    # at AO0), whatever the command asked; flagged where it held the AO short.
    assert np.max(np.abs(np.diff(ao))) <= 0.05 * (1 + 1e-6)
    assert any(x.flags & P.FLAG_SLEW_LIMITED for x in s) and c['slew_limited'] > 0
    # 150 V commands are refused (not clamped): the AO stays at most 40 V.
    assert ao.max() <= 2.0 + 1e-12 and c['commands_refused'] >= 20


def test_an_error_in_the_tick_is_counted_and_the_loop_keeps_serving():
    e = Emulator()
    try:
        host = Host(e.emu.port, ao=1.0)
        host.run(lambda h: len(h.samples) >= 30)
        real_step = e.emu.plant.step
        fail = {'left': 3}

        def step(*a, **kw):
            if fail['left']:
                fail['left'] -= 1
                raise FloatingPointError('injected')
            return real_step(*a, **kw)
        e.emu.plant.step = step
        host.run(lambda h: e.emu.counts['tick_errors'] >= 3)
        n = len(host.samples)
        host.run(lambda h: len(h.samples) >= n + 100)
        alive = e.thread.is_alive()
    finally:
        e.close()
    # Three ticks failed, each counted; each ended the stream with the AO safe; the
    # host's next heartbeat started a new one and it is served again at 1.0 V.
    assert alive and e.emu.counts['tick_errors'] == 3
    starts = [x for x in host.samples if x.flags & P.FLAG_STREAM_START]
    assert 2 <= len(starts) <= 4         # the first stream, and one after each error
    tail = host.samples[-50:]
    assert all(x.ao[0] == 1.0 for x in tail)


# --------------------------------------------------------------------------- the graph

def _graph_helpers():
    # The bridge and emulator process helpers of the graph tests (their key fixture too).
    import bridge_rig as hb
    return hb


def test_bridge_and_target_under_attack_hold_the_stack_and_reach_the_safe_state(tmp_path):
    """Bridge + emulator processes; an attacker socket forges, in version 1 and 2.

    No controller: the bridge's watchdog holds safe_voltage (10 V here, so that the
    stack is visibly held) from 1 s into the stream. The attacker wants 200 V.
    """
    safe_v = 10.0
    hb = _graph_helpers()
    bridge_port = hb.free_port()
    loop = hb.Loop(tmp_path, bridge={'safe_voltage': safe_v, 'local_port': bridge_port})
    evil = _attacker()
    sent = {'to_target': 0, 'v1': 0, 'to_bridge': 0, 'as_target': 0}
    try:
        loop.start()
        loop.wait(lambda: loop.diag.count('samples') > 1000 and loop.diag.count('timeouts')
                  == 1, 60.0, 'no stream or no watchdog')
        target = ('127.0.0.1', loop.target.port)
        for i in range(100):
            for state in (P.STATE_RUN, P.STATE_IDLE):
                evil.sendto(P.encode(_hb(state), WRONG, P.HOST), target)
                sent['to_target'] += 1
            evil.sendto(P.encode(P.Command(seq=2**32 - 1, t_ns=0, answers=i, ao=(10.0,),
                                           counter=2**62), WRONG, P.HOST), target)
            sent['to_target'] += 1
            evil.sendto(v1_command(10.0, answers=i), target)
            sent['v1'] += 1
            # Samples of a dead laser (-1 mm: would latch the e-stop) to the bridge.
            forged = P.Sample(seq=2**31 + i, t_ns=0, ai=(0.0, 0.0, 0.0), ao=(7.5,),
                              flags=P.FLAG_STREAM_START, counter=2**62)
            evil.sendto(P.encode(forged, WRONG, P.TARGET), ('127.0.0.1', bridge_port))
            sent['to_bridge'] += 1
        # The target's counters come back in its heartbeats, republished by the bridge.
        loop.wait(lambda: loop.diag.count('target_auth_failures') == sent['to_target']
                  and loop.diag.count('target_version_refused') == sent['v1'], 60.0,
                  'target counts')
        during = loop.diag.last
        # This process lags the SCHED_FIFO loop: have every sample published so far.
        loop.wait(lambda: len(loop.collector.messages.get('measurement', ()))
                  >= int(during['samples']), 60.0, 'samples not all received')
        # Now the target dies and the attacker takes its address (its port is free):
        # the bridge's connected socket reads it, and must still call the target lost.
        loop.target.kill()
        evil.close()
        evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        evil.bind(target)
        lost = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not lost:
            for k in range(10):
                hb_ = P.Heartbeat(seq=k, t_ns=0, state=P.STATE_RUN, rate_hz=hb.RATE,
                                  counter=2**62 + k)
                evil.sendto(P.encode(hb_, WRONG, P.TARGET), ('127.0.0.1', bridge_port))
                evil.sendto(P.encode(forged, WRONG, P.TARGET), ('127.0.0.1', bridge_port))
                sent['as_target'] += 2
            loop.client.spin_until(lambda: False, 0.02)
            lost = [d for d in loop.diag.statuses[-5:]
                    if 'real-time target lost' in d['_message']]
        loop.wait(lambda: loop.diag.count('auth_failures') == sent['as_target'], 60.0,
                  'bridge auth failures')
    finally:
        evil.close()
        loop.close()
    # While the target lived: forged packets to the bridge's port from another address
    # never reached it (its socket is connected to the target): nothing counted, no
    # e-stop from the dead-laser samples, one stream.
    assert int(during['auth_failures']) == 0 and int(during['bad_packets']) == 0
    assert int(during['estops']) == 0 and int(during['streams']) == 1
    assert int(during['target_sessions']) == 1 and int(during['target_wrong_peer']) == 0
    # The stack held the bridge's safe voltage: its monitor never read above it.
    eff = np.array([m.effort[0] for m in loop.collector.messages['measurement']])
    assert eff.size >= int(during['samples']) > 1000 and eff.max() <= safe_v + 1e-6
    assert eff[-100:] == pytest.approx(safe_v, abs=1e-6)
    # Once the attacker spoke from the target's address: every packet refused and
    # counted, and the bridge reported the target lost (ERROR) all the same.
    assert lost and lost[0]['_level'] == 2
    d = loop.diag.last
    assert int(d['auth_failures']) == sent['as_target'] and int(d['target_restarts']) == 0


# --------------------------------------------------------------------------- fuzzing

@pytest.fixture(scope='module')
def idle_target():
    """An emulator that is never run: its packet handling is called directly."""
    emu = TargetEmulator(TargetConfig(port=0, key=KEY))
    yield emu
    emu.close()


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(st.binary(max_size=300),
                      st.tuples(st.integers(0, 87), st.integers(0, 255)),
                      st.tuples(st.integers(0, 80), st.binary(max_size=40))))
def test_no_datagram_raises_in_either_end_or_in_the_target(idle_target, data):
    """Random bytes, single-byte edits and splices of an authentic COMMAND, to both ends."""
    emu = idle_target
    good = P.HostEnd(KEY).seal(P.Command(seq=1, t_ns=0, answers=0, ao=(1.0,)))
    if isinstance(data, bytes):
        dgram = data
    elif isinstance(data[1], int):
        i, b = data
        dgram = good[:i] + bytes([b]) + good[i + 1:]
    else:
        i, tail = data
        dgram = good[:i] + tail
    before = (emu.ao, emu.streaming, dict(emu.counts))
    emu._on_datagram(dgram, OTHER)           # not through _guarded: it must not raise
    # A host end never accepts it either: no host packet verifies as the target's.
    assert P.HostEnd(KEY).open(dgram) is None
    # None of it carries the target's challenge: no state changed, and each datagram
    # was counted exactly once, under one reason.
    assert (emu.ao, emu.streaming, emu.link.host) == before[:2] + (None,)
    changed = {k: emu.counts[k] - before[2][k] for k in emu.counts
               if emu.counts[k] != before[2][k]}
    assert list(changed.values()) == [1], changed

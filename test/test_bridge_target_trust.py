"""What hardware_bridge does when its key file or its own target cannot be trusted (issue 22).

A key file that is missing or readable by others ends the start in one line; a target
that holds the key but reports an AO the bridge never sent latches a fault and gets
only safe commands from then on. Processes from test/bridge_rig.py; the attacks from a
third socket are test_bridge_adversarial.py's.
"""

import socket
import subprocess
import sys
import threading
import time

import pytest
import yaml

from piezo_flapper_ros.bridge import protocol as P
from piezo_flapper_ros.bridge.keys import load_key
from piezo_flapper_ros.runner.graph import Client

from bridge_rig import Bridge, bridge_params, Diagnostics, key_file_for, process_env, RATE

# The bridge's watchdog runs on the wall clock: none of the suite's own tests beside it,
# as in test_bridge_adversarial.py.
pytestmark = pytest.mark.alone


def test_bridge_refuses_to_start_without_a_safe_key_file(tmp_path):
    key = tmp_path / 'open.key'
    key.write_text('k' * 64)
    key.chmod(0o644)
    for path, why in (('', 'no key file given'), (str(tmp_path / 'none'), 'no such file'),
                      (str(key), 'group or others may access it')):
        pfile = tmp_path / 'p.yaml'
        with open(pfile, 'w') as f:
            yaml.safe_dump({'/hardware_bridge': {'ros__parameters': {'key_file': path}}}, f)
        r = subprocess.run([sys.executable, '-m', 'piezo_flapper_ros.nodes.hardware_bridge',
                            '--ros-args', '--params-file', str(pfile)], env=process_env(),
                           capture_output=True, text=True, timeout=120)
        err = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(err) == 1 and why in err[0], r.stderr
        assert 'Traceback' not in r.stderr and 'k' * 64 not in r.stderr


class RogueTarget:
    """A target with the key that reports what it was sent until `lie` is set."""

    def __init__(self, key, rate):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.settimeout(0.001)
        self.port = self.sock.getsockname()[1]
        self.end = P.TargetEnd(key)
        self.rate = rate
        self.lie = False
        self.seq = 0
        self.commands = 0
        self.rogue_samples = 0
        self.received = []          # AO of every command, in arrival order
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _hb(self, peer=None):
        return self.end.seal(P.Heartbeat(seq=0, t_ns=0, state=P.STATE_RUN, rate_hz=self.rate),
                             peer=peer)

    def _run(self):
        streaming, cmd, last_hb = False, None, 0.0
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
                pkt = self.end.open(data, addr)
                if self.end.challenge_due is not None:
                    a, session = self.end.challenge_due
                    self.end.challenge_due = None
                    self.sock.sendto(self._hb(peer=session), a)
                if isinstance(pkt, P.Heartbeat):
                    streaming = pkt.state == P.STATE_RUN
                elif isinstance(pkt, P.Command):
                    cmd = (pkt.answers, pkt.ao[0])
                    self.commands += 1
                    self.received.append(pkt.ao[0])
                continue
            except socket.timeout:
                pass
            if self.end.host is None:
                continue
            if time.monotonic() - last_hb > 0.05:
                self.sock.sendto(self._hb(), self.end.host)
                last_hb = time.monotonic()
            if streaming:
                answers, ao = cmd if cmd is not None else (P.NO_SEQ, 0.0)
                if cmd is not None and self.lie:
                    ao = 7.5                      # 150 V the bridge never sent
                    self.rogue_samples += 1
                s = P.Sample(seq=self.seq, t_ns=time.monotonic_ns(), ai=(5.0, 0.0, 0.0),
                             ao=(ao,), applied_answers=answers,
                             flags=P.FLAG_STREAM_START if self.seq == 0 else 0)
                self.sock.sendto(self.end.seal(s), self.end.host)
                self.seq += 1

    def close(self):
        self._stop.set()
        self.thread.join(10.0)
        self.sock.close()


def test_bridge_latches_a_fault_when_the_target_applies_what_it_did_not_send(tmp_path):
    rogue = RogueTarget(load_key(key_file_for(tmp_path)), RATE)
    client = Client()
    # No controller: the bridge's watchdog sends the safe commands (0 V) the target
    # answers, honestly at first, then reporting 7.5 V (150 V) in force.
    bridge = Bridge(tmp_path, bridge_params(rogue.port, running=True, min_subscribers=0))
    diag = Diagnostics(client)
    try:
        assert client.spin_until(lambda: rogue.commands >= 20, 120.0), diag.last
        # A diagnostics message that covers the honest samples after 20 commands.
        seq = rogue.seq
        assert client.spin_until(lambda: int(diag.last.get('samples', -1)) >= seq, 60.0)
        honest = dict(diag.last)
        rogue.lie = True
        assert client.spin_until(lambda: 'AO mismatch' in diag.last.get('_message', ''),
                                 60.0), diag.last
        n = rogue.commands
        assert client.spin_until(lambda: rogue.commands >= n + 20, 60.0)
        after = list(rogue.received[n:])
        latched = dict(diag.last)
    finally:
        bridge.stop()
        rogue.close()
        client.close()
    # While the target applied what it was sent, no mismatch (the watchdog's own fault
    # is the only one: no controller runs).
    assert int(honest['ao_mismatches']) == 0
    # Once it reported an AO nobody sent: an ERROR latched like the e-stop (it still
    # holds 20 commands later), counted, and every command since is the safe voltage
    # (0 V at the piezo = 0 V at AO0), never the 150 V the target claims.
    assert latched['_level'] == 2 and latched['estop'].startswith('AO mismatch')
    assert int(latched['ao_mismatches']) >= 1 and rogue.rogue_samples >= 1
    assert after and all(ao == 0.0 for ao in after)

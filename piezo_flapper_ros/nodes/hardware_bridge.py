"""hardware_bridge: the plant_simulator's topics, served by a real-time I/O target.

A drop-in for plant_simulator in real time: it publishes `measurement` (JointState
[strain_gauge, laser], position in metres at the nozzle point, effort = piezo volts),
takes `drive` (JointState [drive], effort = piezo volts) and publishes `diagnostics`.
Behind it is either a target speaking the UDP protocol of docs/protocol.md (a CompactRIO
loop as in Section 3.6, or bridge.target's emulator), or an NI-DAQmx device on this host.

The target owns the clock: each sample it sends is stamped epoch + seq × period, so stamps
sit on the control grid (the reference generator's one-step lookahead and the controller's
dt rely on that), and a lost sample leaves a gap of exactly one period.

The link is protocol version 2: every packet carries an HMAC-SHA256 tag under a key read
from `key_file` (never a parameter itself), a replay window and the peer's session, and
the socket is connected to the target and bound to the one interface that routes to it,
so nothing from another address is read (docs/protocol.md, "Threat model"). Each sample
reports the AO the target holds; one that is not what the bridge sent latches a fault.

Safety is enforced here whatever the controller sends (SafetyGate): the drive is clamped
to the amplifier's −20…+150 V and to [v_min, v_max], slew-limited, replaced by a ramp to
safe_voltage when no fresh drive came within command_timeout_s, and an emergency stop
latches when the displacement leaves [estop_min_m, estop_max_m]; only `estop_reset`
(or the ~/reset_estop Trigger service, where std_srvs is installed) clears it.
"""

import collections
import math
import socket
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from .common import (LOCKSTEP_QOS, lockstep_publisher, MAX_VOLTAGE_V, ns_to_stamp, Param,
                     ParameterSet, run_node, RUN_TIME)
from ..bag.reader import decode_joint_state, encode_joint_state, joint_state_entry
from ..bridge import protocol as P
from ..bridge.target import set_realtime_priority
from ..core import thesis

BACKENDS = ('udp', 'nidaqmx')
# The default e-stop window: Table 5's +-15 um stroke plus the 10 % overshoot Table 7
# allows a loop that meets the spec, i.e. +-16.5 um. A 0-15 um run (Table 16) uses the
# whole + half of the stroke and its PI tracking error and laser noise take the laser to
# ~15.1 um (core loop at 500 Hz): inside, with 1.4 um to spare; a loop that overshoots
# the full stroke by more than Table 7 allows is stopped.
ESTOP_WINDOW_M = thesis.SPEC_STROKE_M * (1.0 + thesis.SPEC_OVERSHOOT_PERCENT / 100.0)
_MEAS_NAMES = ('strain_gauge', 'laser', RUN_TIME)
_S = P.Scaling()

SPECS = [
    Param('backend', 'udp', "I/O behind the bridge: 'udp' (real-time target, docs/protocol.md) "
          "or 'nidaqmx' (a DAQ on this host)", '', 'Section 3.6', choices=BACKENDS,
          read_only=True),
    Param('target_host', '127.0.0.1', 'Address of the real-time target', '', '',
          read_only=True),
    Param('key_file', '', 'Path of the file holding the key shared with the target (mode '
          '0600, at least 32 bytes; the key itself is never a parameter); udp backend',
          '', 'docs/protocol.md, Key handling', read_only=True),
    Param('target_port', 15230, 'UDP port of the real-time target', '', 'docs/protocol.md',
          min=1, max=65535, read_only=True),
    Param('local_port', 0, 'UDP port the bridge binds, on the interface that routes to '
          'target_host only (0: any free port)', '', '', min=0, max=65535, read_only=True),
    Param('control_rate_hz', 1000.0, "Sample rate of the target's loop (must match it)", 'Hz',
          'Section 1.4: laser at 1 kHz', min=10.0, max=1e5, read_only=True),
    Param('running', True, 'Ask the target to stream (false: target idles at safe_voltage)',
          '', ''),
    Param('min_subscribers', 1, 'Start only when this many subscribers see `measurement`',
          '', '', min=0, max=100),
    Param('duration_s', 0.0, 'Stop the stream after this much target time (0: never)', 's',
          '', min=0.0, max=1e6),
    Param('command_timeout_s', 0.05, 'No fresh drive for this long ramps the drive to '
          'safe_voltage and raises a fault', 's', 'Section 3.6 emergency stop', min=1e-4,
          max=10.0),
    Param('safe_voltage', 0.0, 'Piezo voltage driven to on a fault', 'V', '', min=-20.0,
          max=150.0),
    Param('v_min', thesis.AMP_OUTPUT_MIN_V, 'Lowest drive (piezo) voltage let through', 'V',
          'Section 3.6: -20 V, or tighter', min=thesis.AMP_OUTPUT_MIN_V,
          max=thesis.AMP_OUTPUT_MAX_V),
    Param('v_max', thesis.AMP_OUTPUT_MAX_V, 'Highest drive (piezo) voltage let through', 'V',
          'Section 3.6: +150 V, or tighter', min=thesis.AMP_OUTPUT_MIN_V,
          max=thesis.AMP_OUTPUT_MAX_V),
    Param('slew_limit_v_per_s', 1.0e5, 'Largest drive change per second let through', 'V/s',
          'Table 7: a 2 ms rise to 15 um needs ~45 V/2 ms = 2.3e4 V/s; amplifier 1.55e6 V/s',
          min=1.0, max=thesis.AMP_SLEW_V_PER_S),
    Param('estop_signal', 'laser', 'Displacement the emergency stop watches', '',
          'Section 3.6: the laser sees the flapper', choices=('laser', 'strain_gauge')),
    Param('estop_min_m', -ESTOP_WINDOW_M, 'Lowest flapper displacement allowed', 'm',
          'Table 5: +-15 um stroke, + Table 7: 10 % overshoot', min=-1e-3, max=1e-3),
    Param('estop_max_m', ESTOP_WINDOW_M, 'Highest flapper displacement allowed', 'm',
          'Table 5: +-15 um stroke, + Table 7: 10 % overshoot', min=-1e-3, max=1e-3),
    Param('estop_samples', 3, 'Consecutive samples outside the window that latch the stop '
          '(1: the first one)', '', 'a single noisy laser sample must not trip it', min=1,
          max=1000),
    Param('estop_reset', False, 'Set true to clear a latched emergency stop (reads back '
          'false once done)', '', ''),
    Param('target_timeout_s', 0.1, 'No packet from the target for this long raises a fault',
          's', '', min=1e-3, max=60.0),
    Param('heartbeat_period_s', 0.05, 'Period of the heartbeat to the target', 's', '',
          min=1e-3, max=10.0),
    Param('realtime_priority', 0, 'SCHED_FIFO priority of all bridge threads (0: normal '
          'scheduling; needs root or CAP_SYS_NICE)', '', 'docs/protocol.md', min=0, max=99,
          read_only=True),
    Param('diagnostics_period_s', 0.1, 'Period of the diagnostics message (wall time)', 's',
          '', min=1e-3, max=100.0),
    Param('amp_gain', _S.amp_gain, 'Piezo volts per AO volt (LA75C)', 'V/V',
          'Section 4.2: gain 20', min=1e-3, max=1e3, read_only=True),
    Param('laser_gain_v_per_m', _S.laser_gain_v_per_m, 'Laser AI volts per metre', 'V/m',
          'ILD2300-2: 10 V over 2 mm', min=1e-3, max=1e9, read_only=True),
    Param('laser_offset_v', _S.laser_offset_v, 'Laser AI volts at flapper zero', 'V',
          'mid-range mounting', min=-10.0, max=10.0, read_only=True),
    Param('strain_gauge_gain_v_per_m', _S.strain_gauge_gain_v_per_m,
          'Strain-gauge AI volts per metre at the flapper point', 'V/m',
          'SG75: 10 V over the 82 um free stroke (Table 6)', min=1e-3, max=1e9,
          read_only=True),
    Param('strain_gauge_offset_v', _S.strain_gauge_offset_v, 'Strain-gauge AI volts at zero',
          'V', '', min=-10.0, max=10.0, read_only=True),
    Param('monitor_gain', _S.monitor_gain, 'Amplifier monitor AI volts per piezo volt', 'V/V',
          'LA75C monitor: 1/20', min=1e-6, max=1e3, read_only=True),
    Param('daqmx_ao_channel', 'cDAQ1Mod1/ao0', 'nidaqmx backend: AO channel to the amplifier',
          '', 'NI 9264', read_only=True),
    Param('daqmx_ai_channels', 'cDAQ1Mod2/ai0:2', 'nidaqmx backend: AI channels laser, strain '
          'gauge, amplifier monitor', '', 'NI 9239', read_only=True),
]


class BackendUnavailable(ValueError):
    """The chosen I/O backend cannot run on this host (said in one sentence)."""


# --------------------------------------------------------------------------- safety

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
        can mean (non-finite, or beyond common.MAX_VOLTAGE_V) is refused, not clamped.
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


def scaling_from(values):
    return P.Scaling(amp_gain=values['amp_gain'], laser_gain_v_per_m=values['laser_gain_v_per_m'],
                     laser_offset_v=values['laser_offset_v'],
                     strain_gauge_gain_v_per_m=values['strain_gauge_gain_v_per_m'],
                     strain_gauge_offset_v=values['strain_gauge_offset_v'],
                     monitor_gain=values['monitor_gain'])


# --------------------------------------------------------------------------- backends

class UdpLink:
    """The host end of docs/protocol.md: one connected socket, a receive thread.

    The socket is bound to the address of the interface that routes to the target (never
    0.0.0.0) and connected to (host, port): the kernel hands it datagrams from the
    target's address only. protocol.HostEnd seals what goes out and screens what comes
    in; on_packet sees only packets it accepted.
    """

    hardware_id = 'udp'

    def __init__(self, host, port, local_port, on_packet, key):
        try:
            ip = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except (OSError, UnicodeError, ValueError) as e:
            raise ValueError(f'target_host {host!r} does not resolve to an IPv4 address: '
                             f'{getattr(e, "strerror", None) or e}') from None
        self.addr = (ip, port)
        self.hardware_id = f'udp://{host}:{port}'
        self.on_packet = on_packet
        self.end = P.HostEnd(key)
        self.session = self.end.session
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.local_ip = route_source(ip, port)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind((self.local_ip, local_port))
            self.sock.connect(self.addr)
        except OSError as e:
            self.sock.close()
            raise ValueError(f'cannot open the link to {ip}:{port} from local port '
                             f'{local_port}: {e.strerror}') from None
        self.local_port = self.sock.getsockname()[1]
        self.sock.settimeout(0.05)
        self._hb_seq = 0
        self._seq = 0
        self._last_hb = None        # (state, rate) of the newest heartbeat sent
        self._send_lock = threading.Lock()
        self._closed = threading.Event()
        self.errors = 0
        self.thread = threading.Thread(target=self._receive, name='bridge_rx', daemon=True)

    @property
    def counts(self):
        return self.end.counts

    def start(self):
        self.thread.start()

    def close(self):
        self._closed.set()
        self.thread.join(1.0)
        self.sock.close()

    def _send(self, pkt):
        try:
            self.sock.send(self.end.seal(pkt))
        except OSError:
            # No target listening (ICMP refused) or no route: the liveness check reports it.
            self.errors += 1

    def send_command(self, answers, ao):
        with self._send_lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            self._send(P.Command(seq=self._seq, t_ns=time.monotonic_ns(), answers=answers,
                                 ao=(ao,)))

    def send_heartbeat(self, state, rate_hz):
        with self._send_lock:
            self._last_hb = (state, rate_hz)
            self._hb_seq = (self._hb_seq + 1) & 0xFFFFFFFF
            self._send(P.Heartbeat(seq=self._hb_seq, t_ns=time.monotonic_ns(), state=state,
                                   rate_hz=rate_hz))

    def _receive(self):
        while not self._closed.is_set():
            try:
                data = self.sock.recv(2048)
            except socket.timeout:
                continue
            except OSError:
                # ICMP port unreachable from a dead target arrives as an error on the
                # next receive; nothing else to do but go on listening.
                if self._closed.is_set():
                    return
                self.errors += 1
                time.sleep(0.001)
                continue
            rx_ns = time.monotonic_ns()
            challenge = self.end.challenge
            pkt = self.end.open(data)
            if pkt is None:
                continue
            if self.end.challenge != challenge and self._last_hb is not None:
                # A (re)started target's challenge: say again what we want, carrying it,
                # rather than wait a heartbeat period.
                self.send_heartbeat(*self._last_hb)
            self.on_packet(pkt, rx_ns)


def route_source(ip, port):
    """Return the local address the kernel would send to (ip, port) from."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((ip, port))       # a route lookup; UDP sends nothing
        return probe.getsockname()[0]
    finally:
        probe.close()


def _first_sentence(error):
    text = ' '.join(str(error).split()) or type(error).__name__
    return text.split('. ')[0].rstrip('.')


class DaqmxLink:
    """NI-DAQmx on this host: a software-timed loop with the target's semantics.

    Each tick writes the AO command answering the previous sample (or holds the last),
    reads the AI channels and hands a protocol Sample to the bridge, exactly as a UDP
    target would. Software timing on a general-purpose OS jitters far more than the
    cRIO's FPGA loop: use it for bench checks, the UDP target for control.
    """

    def __init__(self, ao_channel, ai_channels, rate_hz, on_packet, scaling, safe_voltage):
        try:
            import nidaqmx
            from nidaqmx.system import System
        except ImportError:
            raise BackendUnavailable('backend nidaqmx needs the nidaqmx Python package, which '
                                     'is not installed (pip install nidaqmx).') from None
        try:
            System.local().driver_version
        except Exception as e:   # noqa: BLE001 - DaqNotFoundError and kin, any platform
            raise BackendUnavailable(f'backend nidaqmx cannot reach the NI-DAQmx driver: '
                                     f'{_first_sentence(e)}.') from None
        self.hardware_id = f'nidaqmx:{ao_channel},{ai_channels}'
        self.counts = {}
        self.nidaqmx = nidaqmx
        self.on_packet = on_packet
        self.scaling = scaling
        self.period_ns = int(round(1e9 / rate_hz))
        self.rate_hz = rate_hz
        self.safe_ao = scaling.ao_from_piezo(safe_voltage)
        r = scaling.module_range_v
        try:
            self.ao_task = nidaqmx.Task()
            self.ao_task.ao_channels.add_ao_voltage_chan(ao_channel, min_val=-r, max_val=r)
            self.ai_task = nidaqmx.Task()
            self.ai_task.ai_channels.add_ai_voltage_chan(ai_channels, min_val=-r, max_val=r)
        except Exception as e:   # noqa: BLE001
            raise BackendUnavailable(f'backend nidaqmx could not open {ao_channel} / '
                                     f'{ai_channels}: {_first_sentence(e)}.') from None
        self.session = 1
        self.commands = {}
        self.streaming = False
        self._start = False
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.thread = threading.Thread(target=self._loop, name='bridge_daqmx', daemon=True)

    def start(self):
        self.thread.start()

    def close(self):
        self._closed.set()
        self.thread.join(1.0)
        try:
            self.ao_task.write(self.safe_ao)
        finally:
            self.ao_task.close()
            self.ai_task.close()

    def send_command(self, answers, ao):
        with self._lock:
            self.commands[answers] = (ao, time.monotonic_ns())

    def send_heartbeat(self, state, rate_hz):
        with self._lock:
            start = state == P.STATE_RUN and not self.streaming
            self.streaming = state == P.STATE_RUN
            if start:
                self._start = True

    def _loop(self):
        seq = 0
        ao = self.safe_ao
        applied = P.NO_SEQ
        sent = {}
        next_t = time.monotonic_ns()
        while not self._closed.is_set():
            next_t += self.period_ns
            delay = next_t - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            now = time.monotonic_ns()
            flags = 0
            latency = 0
            with self._lock:
                streaming, start = self.streaming, self._start
                self._start = False
                cmd = self.commands.pop(seq - 1, None)
                self.commands = {a: c for a, c in self.commands.items() if a >= seq}
            if not streaming:
                ao = self.safe_ao
            elif start:
                flags |= P.FLAG_STREAM_START
            elif cmd is not None:
                ao, applied = cmd[0], seq - 1
                latency = cmd[1] - sent.get(seq - 1, cmd[1])
            else:
                flags |= P.FLAG_LATE
            self.ao_task.write(ao)
            ai = tuple(float(v) for v in self.ai_task.read())
            if streaming:
                sent = {seq: now}
                self.on_packet(P.Sample(seq=seq, t_ns=now, ai=ai, ao=(ao,),
                                        applied_answers=applied, latency_ns=latency,
                                        session=self.session, flags=flags), now)
            seq += 1


# --------------------------------------------------------------------------- the node

class HardwareBridge(Node):

    def __init__(self, **kwargs):
        super().__init__('hardware_bridge', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        # First, before anything is created: a missing or unsafe key file ends the
        # start in one line (exit status 2).
        self.key = P.load_key(self.params['key_file']) \
            if self.params['backend'] == 'udp' else None
        self.rate = self.params['control_rate_hz']
        self.dt_ns = int(round(1e9 / self.rate))
        self.scaling = scaling_from(self.params.values)
        self.lock = threading.Lock()
        self.gate = gate_from(self.params.values, self.dt_ns * 1e-9)
        self.samples = P.SequenceTracker()
        # Keys as plant_simulator's where they mean the same: `steps` target periods
        # stepped in the streams, `samples` published, `in_time_commands` +
        # `late_commands` = samples judged (all but each stream's first).
        self.counts = {'steps': 0, 'samples': 0, 'late_commands': 0, 'in_time_commands': 0,
                       'drives': 0, 'unmatched_commands': 0, 'lost_samples': 0,
                       'duplicated_samples': 0, 'reordered_samples': 0, 'stale_samples': 0,
                       'late_samples': 0, 'bad_packets': 0, 'target_losses': 0,
                       'target_restarts': 0, 'streams': 0}
        self.ao_check = AoCheck()
        self.latencies = collections.deque(maxlen=5000)    # command round trips, ns
        self.transits = collections.deque(maxlen=5000)     # sample transit beyond the least
        self.target = {}            # the target's counters from its last heartbeat
        self.target_state = None
        self.target_session = None
        self.target_rate = None
        self.last_rx_s = None
        self.target_lost = False
        self.rate_problem = ''
        self.stream = None          # (base_seq, base_stamp_ns) of the current stream
        self.first_stamp_ns = None
        self.last_stamp_ns = None
        self.last_seq = None
        self.answered_seq = None
        self.min_transit_ns = None
        self.finished = False
        self._steps_before = 0       # periods stepped in the streams before this one
        self._drive_range = (math.inf, -math.inf)   # extremes of the drives let through
        self._fault_shown = ''
        self._reset_pending = False
        self.meas_pub = lockstep_publisher(self, JointState, 'measurement')
        self.diag_pub = self.create_publisher(DiagnosticArray, 'diagnostics', 10)
        # Raw CDR both ways: at 1 kHz the message objects cost more than the loop's work.
        self.create_subscription(JointState, 'drive', self._on_drive, LOCKSTEP_QOS, raw=True,
                                 event_callbacks=SubscriptionEventCallbacks(
                                     use_default_callbacks=False))
        self.link = self._make_link()
        self.hardware_id = self.link.hardware_id
        self._make_reset_service()
        self.create_timer(self.params['heartbeat_period_s'], self._housekeeping)
        self.create_timer(self.params['diagnostics_period_s'], self._publish_diagnostics)
        self.link.start()
        refused = set_realtime_priority(self.params['realtime_priority'])
        if refused:
            self.get_logger().warning(refused + '; running with normal scheduling')
        self._housekeeping()

    def _make_link(self):
        v = self.params.values
        if v['backend'] == 'nidaqmx':
            return DaqmxLink(v['daqmx_ao_channel'], v['daqmx_ai_channels'], self.rate,
                             self._on_packet, self.scaling, v['safe_voltage'])
        return UdpLink(v['target_host'], v['target_port'], v['local_port'], self._on_packet,
                       self.key)

    def _make_reset_service(self):
        try:
            from std_srvs.srv import Trigger
        except ImportError:
            return      # the estop_reset parameter does the same
        self.create_service(Trigger, '~/reset_estop', self._on_reset_service)

    def _on_reset_service(self, request, response):
        with self.lock:
            was = self.gate.reset_estop()
        self._on_estop_cleared(was, 'service')
        response.success = True
        response.message = 'emergency stop cleared' if was else 'no emergency stop latched'
        return response

    def destroy_node(self):
        try:
            self.link.send_heartbeat(P.STATE_IDLE, self.rate)
            self.link.close()
        except Exception:   # noqa: BLE001 - shutting down: nothing left to report to
            pass
        return super().destroy_node()

    # -- parameters -------------------------------------------------------------------
    def _validate(self, merged):
        if merged['v_min'] >= merged['v_max']:
            return f'v_min must be below v_max (got {merged["v_min"]} and {merged["v_max"]})'
        if not merged['v_min'] <= merged['safe_voltage'] <= merged['v_max']:
            return (f'safe_voltage {merged["safe_voltage"]} V must lie in [v_min, v_max] = '
                    f'[{merged["v_min"]}, {merged["v_max"]}] V')
        if merged['estop_min_m'] >= merged['estop_max_m']:
            return 'estop_min_m must be below estop_max_m'
        return '; '.join(scaling_from(merged).problems())

    def _apply(self, changed):
        with self.lock:
            gate_from(self.params.values, self.dt_ns * 1e-9, self.gate)
        if changed.get('estop_reset'):
            with self.lock:
                was = self.gate.reset_estop()
            self._on_estop_cleared(was, 'parameter')
            self._reset_pending = True
        if 'running' in changed or 'min_subscribers' in changed:
            self._housekeeping()

    def _on_estop_cleared(self, was, how):
        if was:
            self.get_logger().warning(f'emergency stop cleared by {how}')
            self._publish_diagnostics()

    # -- stream control ---------------------------------------------------------------
    def _want_run(self):
        # Only a target whose heartbeat showed the expected rate is asked to stream.
        return (self.params['running'] and not self.finished and not self.rate_problem
                and (self.target_rate is not None or self.params['backend'] == 'nidaqmx')
                and self.meas_pub.get_subscription_count() >= self.params['min_subscribers'])

    def _housekeeping(self):
        if self._reset_pending:
            self._reset_pending = False
            self.set_parameters([Parameter('estop_reset', value=False)])
        run = self._want_run()
        self.link.send_heartbeat(P.STATE_RUN if run else P.STATE_IDLE, self.rate)
        now = time.monotonic()
        with self.lock:
            silent = self.last_rx_s is None or now - self.last_rx_s > \
                self.params['target_timeout_s']
            newly_lost = run and silent and self.last_rx_s is not None and not self.target_lost
            if newly_lost:
                self.target_lost = True
                self.counts['target_losses'] += 1
        if newly_lost:
            self.get_logger().error('real-time target silent for more than target_timeout_s')
            self._publish_diagnostics()

    # -- from the target --------------------------------------------------------------
    def _on_packet(self, pkt, rx_ns):
        # Only packets the link accepted (authentic, fresh, for this session) come here.
        with self.lock:
            self.last_rx_s = rx_ns * 1e-9
            back = self.target_lost
            self.target_lost = False
            if self.target_session is not None and pkt.session != self.target_session:
                self.counts['target_restarts'] += 1
                self.stream = None
            self.target_session = pkt.session
        if back:
            self.get_logger().warning('real-time target answering again')
        if isinstance(pkt, P.Heartbeat):
            self._on_heartbeat(pkt)
        elif isinstance(pkt, P.Sample):
            self._on_sample(pkt, rx_ns)
        else:
            with self.lock:
                self.counts['bad_packets'] += 1

    def _on_heartbeat(self, hb):
        with self.lock:
            self.target = hb.counter_dict()
            self.target_state = hb.state
            self.target_rate = hb.rate_hz
            if abs(hb.rate_hz - self.rate) > 1e-6 * self.rate:
                problem = (f'target runs at {hb.rate_hz:g} Hz, control_rate_hz is '
                           f'{self.rate:g} Hz')
            else:
                problem = ''
            new = problem and problem != self.rate_problem
            self.rate_problem = problem
        if new:
            self.get_logger().error(problem + ': not starting')

    def _on_sample(self, s, rx_ns):
        to_send = None
        with self.lock:
            if self.finished or self.rate_problem or len(s.ai) < 3 or not s.ao:
                if not self.finished and not self.rate_problem:
                    self.counts['bad_packets'] += 1
                return
            if self.stream is None or s.flags & P.FLAG_STREAM_START:
                self._new_stream(s)
            verdict = self.samples.accept(s.seq)
            self.counts['lost_samples'] = max(self.samples.lost, 0)
            self.counts['duplicated_samples'] = self.samples.duplicated
            self.counts['reordered_samples'] = self.samples.reordered
            self.counts['stale_samples'] = self.samples.stale
            if verdict != 'new':
                return      # older than a sample already published: useless downstream
            mismatch = self.ao_check.check(s)
            if mismatch:
                self.gate.latch(mismatch, 'ao_mismatches')
            base_seq, base_stamp = self.stream
            stamp = base_stamp + P.seq_diff(s.seq, base_seq) * self.dt_ns
            if self.first_stamp_ns is None:
                self.first_stamp_ns = stamp
            laser, sg, v_piezo = self.scaling.signals_from_ai(s.ai)
            index = P.seq_diff(s.seq, base_seq)     # samples since the stream start
            self.counts['samples'] += 1
            self.counts['steps'] = self._steps_before + index
            if s.flags & P.FLAG_LATE:
                self.counts['late_commands'] += 1
            elif not s.flags & P.FLAG_STREAM_START:
                self.counts['in_time_commands'] += 1
            if s.latency_ns > 0:
                self.latencies.append(s.latency_ns)    # a newly applied command
            transit = rx_ns - s.t_ns
            if self.min_transit_ns is None or transit < self.min_transit_ns:
                self.min_transit_ns = transit
            extra = transit - self.min_transit_ns
            self.transits.append(extra)
            if extra > self.dt_ns:
                self.counts['late_samples'] += 1
            shown = laser if self.params['estop_signal'] == 'laser' else sg
            safe = self.gate.on_sample(index, shown, self.scaling.piezo_from_ao(s.ao[0]))
            if safe is not None:
                to_send = (s.seq, self.scaling.ao_from_piezo(safe))
                self.ao_check.sent(*to_send)
                self._note_drive(safe)
            fault = self.gate.fault
            self.last_seq = s.seq
            self.last_stamp_ns = stamp
            d = self.params['duration_s']
            if d > 0.0 and stamp - self.first_stamp_ns >= round(d * 1e9) - self.dt_ns // 2:
                self.finished = True
        if to_send is not None:
            self.link.send_command(*to_send)    # the time-critical part first
        self.meas_pub.publish(encode_joint_state(
            stamp, _MEAS_NAMES, (sg, laser, (stamp - self.first_stamp_ns) * 1e-9),
            (v_piezo,) * 3))
        if fault != self._fault_shown:
            self._fault_shown = fault
            if fault:
                self.get_logger().error(fault)
            self._publish_diagnostics()
        if self.finished:
            self.link.send_heartbeat(P.STATE_IDLE, self.rate)

    def _new_stream(self, s):
        # Stamps never go back and stay on one grid: a new stream starts at the first
        # grid point after both the last stamp and now.
        now_ns = self.get_clock().now().nanoseconds
        last = self.last_stamp_ns
        start = now_ns if last is None else \
            last + self.dt_ns * max(1, -(-(now_ns - last) // self.dt_ns))
        self.stream = (s.seq, start)
        self._steps_before = self.counts['steps']
        self.samples.reset()
        self.min_transit_ns = None
        self.answered_seq = None
        self.counts['streams'] += 1
        self.gate.start(0, self.scaling.piezo_from_ao(s.ao[0]))
        self.ao_check.clear()

    # -- from the controller ----------------------------------------------------------
    def _seq_of(self, stamp_ns):
        """Return the sample a drive stamped stamp_ns answers, or None if none we sent."""
        if self.stream is None or self.last_seq is None:
            return None
        base_seq, base_stamp = self.stream
        off, rem = divmod(stamp_ns - base_stamp, self.dt_ns)
        if rem or off < 0:
            return None
        seq = (base_seq + off) & 0xFFFFFFFF
        if P.seq_diff(seq, self.last_seq) > 0:
            return None
        if self.answered_seq is not None and P.seq_diff(seq, self.answered_seq) <= 0:
            return None
        return seq

    def _on_drive(self, raw):
        decoded = decode_joint_state(raw)
        if decoded is None:     # big-endian CDR: let rclpy decode it
            from rclpy.serialization import deserialize_message
            m = deserialize_message(raw, JointState)
            decoded = (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, m.name,
                       m.position, m.effort)
        stamp, names, _, effort = decoded
        v = joint_state_entry(list(names), effort, 'drive')
        with self.lock:
            self.counts['drives'] += 1
            seq = self._seq_of(stamp) if not self.finished else None
            if seq is None:
                if drive_plausible(v):
                    self.counts['unmatched_commands'] += 1
                else:
                    self.gate.counts['rejected_commands'] += 1
                return
            u = self.gate.on_drive(P.seq_diff(seq, self.stream[0]), v)
            if u is None:
                return
            self.answered_seq = seq
            self.ao_check.sent(seq, self.scaling.ao_from_piezo(u))
            self._note_drive(u)
            fault = self.gate.fault
        self.link.send_command(seq, self.scaling.ao_from_piezo(u))
        if fault != self._fault_shown:
            self._fault_shown = fault
            self._publish_diagnostics()

    def _note_drive(self, v):
        self._drive_range = (min(self._drive_range[0], v), max(self._drive_range[1], v))

    # -- diagnostics ------------------------------------------------------------------
    def _publish_diagnostics(self):
        with self.lock:
            counts = dict(self.counts)
            counts.update(self.gate.counts)
            for k, v in self.link.counts.items():
                counts[k] = counts.get(k, 0) + v
            fault = self.gate.fault
            lat = np.array(self.latencies, dtype=float)
            tr = np.array(self.transits, dtype=float)
            target = dict(self.target)
            lost = self.target_lost
            drive_v = self.gate.last
            drive_range = self._drive_range
            estop = self.gate.estop
            watchdog = self.gate.watchdog
            base = self.stream[1] if self.stream is not None else None
            fired = {k: base + i * self.dt_ns for k, i in self.gate.fired.items()
                     if base is not None}
        faults = [f for f in (fault, 'real-time target lost' if lost else '',
                              self.rate_problem) if f]
        arr = DiagnosticArray()
        ns_to_stamp(arr.header.stamp, self.get_clock().now().nanoseconds)
        st = DiagnosticStatus(name=self.get_fully_qualified_name(), hardware_id=self.hardware_id)
        if faults:
            st.level = DiagnosticStatus.ERROR
        elif self.last_rx_s is None:
            st.level = DiagnosticStatus.WARN
            faults = ['waiting for the real-time target']
        else:
            st.level = DiagnosticStatus.OK
        st.message = '; '.join(faults) or 'ok'
        values = [(k, v) for k, v in counts.items()]
        # Grid points the target's loop skipped (it does not integrate them: its time is
        # its tick count), from its last heartbeat.
        values += [('missed_ticks', target.get('overruns', 0)),
                   ('control_rate_hz', repr(float(self.rate)))]
        values += [('estop', estop or 'clear'), ('watchdog', str(watchdog).lower()),
                   ('drive_v', repr(float(drive_v))),
                   ('drive_min_v', repr(float(drive_range[0]))),
                   ('drive_max_v', repr(float(drive_range[1])))]
        values += [(f'{k}_stamp_ns', v) for k, v in sorted(fired.items())]
        for name, data in (('latency', lat), ('transit_jitter', tr)):
            qs = np.percentile(data, (50, 90, 99, 100)) * 1e-9 if data.size else [math.nan] * 4
            for q, v in zip(('p50', 'p90', 'p99', 'max'), qs):
                values.append((f'{name}_{q}_s', repr(float(v))))
        values += [(f'target_{k}', v) for k, v in target.items()]
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values]
        arr.status = [st]
        self.diag_pub.publish(arr)


def main(args=None):
    import sys
    # Two Python threads share the GIL (UDP receive, executor): hand it over within
    # 0.1 ms instead of the default 5 ms, or a sample can wait a whole period for it.
    sys.setswitchinterval(1e-4)
    run_node(HardwareBridge, args)


if __name__ == '__main__':
    main()

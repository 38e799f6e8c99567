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

Safety is enforced here whatever the controller sends (bridge/safety.py's SafetyGate; the
I/O back-ends are bridge/udp.py and bridge/daqmx.py): the drive is clamped to the
amplifier's −20…+150 V and to [v_min, v_max], slew-limited, replaced by a ramp to
safe_voltage when no fresh drive came within command_timeout_s, and an emergency stop
latches when the displacement leaves [estop_min_m, estop_max_m]; only `estop_reset`
(or the ~/reset_estop Trigger service, where std_srvs is installed) clears it.
"""

import collections
import math
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from ..bridge import protocol as P
from ..bridge.daqmx import DaqmxLink
from ..bridge.keys import load_key
from ..bridge.realtime import set_realtime_priority
from ..bridge.safety import AoCheck, drive_plausible, gate_from
from ..bridge.scaling import scaling_from
from ..bridge.udp import UdpLink
from ..ros.diagnostics import ERROR, OK, status_array, WARN
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..ros.qos import LOCKSTEP_QOS, lockstep_publisher
from ..schema.cdr import decode_joint_state, encode_joint_state, joint_state_entry
from ..schema.hardware_bridge import SPECS
from ..schema.timing import stamp_to_ns
from ..schema.topics import BRIDGE_MEASUREMENT_NAMES, DIAGNOSTICS, DRIVE, MEASUREMENT


# --------------------------------------------------------------------------- the node

class HardwareBridge(Node):

    def __init__(self, **kwargs):
        super().__init__('hardware_bridge', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate, self._apply)
        # First, before anything is created: a missing or unsafe key file ends the
        # start in one line (exit status 2).
        self.key = load_key(self.params['key_file']) \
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
        self.meas_pub = lockstep_publisher(self, JointState, MEASUREMENT)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        # Raw CDR both ways: at 1 kHz the message objects cost more than the loop's work.
        self.create_subscription(JointState, DRIVE, self._on_drive, LOCKSTEP_QOS, raw=True,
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
            stamp, BRIDGE_MEASUREMENT_NAMES, (sg, laser, (stamp - self.first_stamp_ns) * 1e-9),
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
            decoded = (stamp_to_ns(m.header.stamp), m.name, m.position, m.effort)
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
        if faults:
            level = ERROR
        elif self.last_rx_s is None:
            level = WARN
            faults = ['waiting for the real-time target']
        else:
            level = OK
        now_ns = self.get_clock().now().nanoseconds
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
        self.diag_pub.publish(status_array(now_ns, self.get_fully_qualified_name(), level,
                                           '; '.join(faults) or 'ok', values,
                                           self.hardware_id))


def main(args=None):
    import sys
    # Two Python threads share the GIL (UDP receive, executor): hand it over within
    # 0.1 ms instead of the default 5 ms, or a sample can wait a whole period for it.
    sys.setswitchinterval(1e-4)
    run_node(HardwareBridge, args)


if __name__ == '__main__':
    main()

"""The plant node's two time modes, each a stepper: when a step is taken and what it answers.

LockstepStepper (simulated time): the plant owns /clock; a step is taken when the drive
stamped with the current step arrives (held while `running` is false, then taken by the
poll), a wall-clock poll starts the run, re-sends a stalled step and runs the watchdog
(safe steps at `safe_voltage`). RealtimeStepper: a
wall timer steps the plant up to the latest grid point, the command in force over each
interval being the newest drive received by its end. Both drive the node
(nodes/plant_simulator.py) through its plant, counts and `publish_step`.
"""

import collections
import math
import time

import numpy as np
from rclpy.timer import TimerInfo
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from ..schema.cdr import clock_cdr
from ..schema.timing import stamp_to_ns
from ..schema.topics import CLOCK, DRIVE
from .guards import shared_clock
from .joint_state import decoding
from .qos import lockstep_subscription

# Lockstep: look for a second publisher on the clock topic this often (wall time, s).
CLOCK_CHECK_PERIOD_S = 1.0
# Lockstep: the wall-clock poll's period (start, re-send, watchdog, safe steps) [s].
POLL_PERIOD_S = 0.01
# Real-time figures (latency, tick lag) are percentiles over this many recent samples.
WINDOW = 5000


def _monotonic():
    return time.monotonic()


class LockstepStepper:
    """Simulated time: one step per drive stamped with the current step's time."""

    def __init__(self, node):
        self.node = node
        self.clock_pub = node.create_publisher(Clock, CLOCK, 10)
        self.clock_every = max(1, int(round(node.params['clock_period_s'] / node.dt)))
        self.next_clock_k = 0
        self.last_progress = _monotonic()
        # Watchdog: wall time the current step was first published, and the first step
        # the plant took on its own in the running fault (None: no fault).
        self.step_wall = _monotonic()
        self.held_drive = None       # the drive that came while held
        self.fault_k = None
        self.next_clock_check = 0.0
        self.clock_shared = False

    def attach(self):
        node = self.node
        # Raw: read from the CDR without building a JointState (ros/joint_state.py).
        lockstep_subscription(node, JointState, DRIVE,
                              decoding(self.on_drive, node.refuse), raw=True)
        # Wall-clock poll: start once the graph is up, re-publish if a step stalls.
        node.create_timer(POLL_PERIOD_S, self.poll)

    def t_ns(self):
        """Return the simulated time this node publishes (ns)."""
        return self.node.k * self.node.dt_ns

    def before_sample(self, t_ns, force_clock):
        # A re-sent or safe step carries /clock too: a node that joined late (a restarted
        # controller) refuses stamps far ahead of its clock until the clock catches up.
        node = self.node
        if force_clock or node.k >= self.next_clock_k:
            self.next_clock_k = node.k + self.clock_every
            self.clock_pub.publish(clock_cdr(t_ns))

    def poll(self):
        node = self.node
        now = _monotonic()
        if now >= self.next_clock_check:
            self.next_clock_check = now + CLOCK_CHECK_PERIOD_S
            self.check_clock()
        if not node.params['running']:
            # A hold is no silence of the controller: the watchdog and the re-send count
            # from the restart.
            self.step_wall = self.last_progress = _monotonic()
            return
        if self.held_drive is not None:
            v, self.held_drive = self.held_drive, None
            self.step(v)
            return
        if not node.started:
            if node.graph_ready():
                node.started = True
                node.publish_step()
                self.last_progress = self.step_wall = _monotonic()
            return
        if node.finished():
            return
        now = _monotonic()
        watchdog = node.params['lockstep_watchdog_s']
        if self.fault_k is None and watchdog > 0.0 and now - self.step_wall > watchdog:
            self.raise_timeout()
        if self.fault_k is not None:
            # Simulated time goes on at safe_voltage, one step a poll, so the bag shows
            # the stack discharging and the controller keeps getting fresh samples.
            node.command = node.params['safe_voltage']
            node.record_applied(self.t_ns(), None)
            node.plant_step(node.command)
            node.k += 1
            node.counts['steps'] += 1
            node.counts['safe_steps'] += 1
            node.publish_step(force_clock=True)
            self.last_progress = now
        elif now - self.last_progress > node.params['lockstep_timeout_s']:
            node.counts['republished'] += 1
            node.publish_step(force_clock=True)
            self.last_progress = now

    def check_clock(self):
        why = shared_clock(self.node)
        if why and not self.clock_shared:
            self.node.get_logger().error(why)
        self.clock_shared = bool(why)

    def raise_timeout(self):
        node = self.node
        self.fault_k = node.k
        node.fault = 'command timeout'
        node.counts['timeouts'] += 1
        node.get_logger().error(
            f'lockstep: no drive for t = {self.t_ns() * 1e-9:.6f} s within '
            f'lockstep_watchdog_s = {node.params["lockstep_watchdog_s"]} s: stepping at '
            f'safe_voltage = {node.params["safe_voltage"]} V until drives come back')
        node.publish_diagnostics(self.t_ns())

    def clear_timeout(self):
        node = self.node
        node.get_logger().info(
            f'lockstep: drives back after {node.k - self.fault_k} safe step(s)')
        self.fault_k = None
        node.fault = ''
        self.step_wall = _monotonic()
        node.publish_diagnostics(self.t_ns())

    def on_drive(self, msg):
        node = self.node
        v = node.drive_value(msg)
        if v is None:
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        current = self.t_ns()
        if (self.fault_k is not None and not node.finished()
                and self.fault_k * node.dt_ns <= t_ns <= current):
            # An answer to a sample published in the fault: the controller is back.
            self.clear_timeout()
        if not node.started or t_ns != current or node.finished():
            node.counts['stale_commands'] += 1
            return
        if not node.params['running']:
            # Held (a runner pacing the loop to its recorder): the step waits.
            self.held_drive = v
            return
        self.step(v)

    def step(self, v):
        """Take the current step with drive v and publish the next sample."""
        node = self.node
        current = self.t_ns()
        node.command = v
        node.record_applied(current, current)
        node.plant_step(v)
        node.k += 1
        node.counts['steps'] += 1
        self.last_progress = self.step_wall = _monotonic()
        node.publish_step()

    def diagnostic_values(self):
        # Wall time since the step awaiting its drive was first published (in a fault:
        # the step that stalled), by the plant's own clock: the bag shows the watchdog's
        # reason without the recorder's arrival times.
        return [('stalled_s', repr(_monotonic() - self.step_wall))]


class RealtimeStepper:
    """Real time: a wall timer steps the plant to the latest grid point of the clock."""

    def __init__(self, node):
        self.node = node
        node.counts.update({'samples': 0, 'in_time_commands': 0, 'missed_ticks': 0})
        self.pending = {}            # stamp ns -> (drive V, received ns)
        self.latencies = collections.deque(maxlen=WINDOW)   # ns, sample -> drive
        self.tick_lags = collections.deque(maxlen=WINDOW)   # ns after the grid point
        self.pub_ns = {}             # stamp ns -> system time it was published
        self.cmd_stamp = -1          # stamp of the sample the command answers
        self.drive_range = (math.inf, -math.inf)   # extremes of the drives taken
        self.last_applied = 0.0
        self.applied_step_max = 0.0
        self.stamp_ns = 0
        self.last_command_ns = 0

    def attach(self):
        node = self.node
        # With the message info: a drive is judged by when the middleware received it,
        # not by when this executor got round to it.
        self.drive_cb = decoding(self.on_drive, node.refuse, True)
        self.drive_sub = lockstep_subscription(node, JointState, DRIVE, self.drive_cb,
                                               raw=True)
        node.create_timer(node.dt, self.tick)

    def t_ns(self):
        """Return the node clock at the tick that made the current measurement (ns)."""
        return self.stamp_ns

    def before_sample(self, t_ns, force_clock):
        self.pub_ns[t_ns] = time.time_ns()
        self.node.counts['samples'] += 1

    def on_drive(self, msg, info):
        node = self.node
        v = node.drive_value(msg)
        if v is None:
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        rx = info.get('received_timestamp') or time.time_ns()
        if not node.started or t_ns not in self.pub_ns or t_ns <= self.cmd_stamp:
            # Not a sample this plant published, or older than the command in force.
            node.counts['stale_commands'] += 1
            return
        self.pending[t_ns] = (v, rx)
        self.drive_range = (min(self.drive_range[0], v), max(self.drive_range[1], v))

    def drain_drives(self):
        # The executor serves a node's timers before its subscriptions: a drive that came
        # in with the tick would wait behind it, so the tick takes what has arrived.
        sub = self.drive_sub
        while True:
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:   # noqa: BLE001 - destroyed at shutdown: nothing to take
                return
            if taken is None:
                return
            self.drive_cb(*taken)

    def start(self, info, now):
        node = self.node
        node.started = True
        due = info.expected_call_time.nanoseconds if info is not None else 0
        node.t0_ns = due if 0 < due <= now else now
        self.last_command_ns = now
        node.k = 0
        self.stamp_ns = node.t0_ns
        node.publish_step()

    def tick(self, info: TimerInfo = None):
        """Step the plant up to the latest grid point of the wall clock (docs/performance.md).

        Grid: t_j = t0 + j/rate on the system clock, t0 the timer's first due time; the
        sample published at t_j is stamped t_j. The command in force over [t_j, t_j+1]
        is the newest drive the middleware received by t_j+1: so the drive answering the
        sample t_k is on time when received within one period, and then acts over
        [t_k, t_k+1] exactly as in lockstep (the target emulator's semantics); a later
        one is counted late, the command before it is held over that interval, and it
        takes over from the next one. A tick that runs more than a period late integrates
        every interval since the last (held command), publishes only the newest sample
        and counts the grid points it skipped (`missed_ticks`).
        """
        node = self.node
        if not node.params['running'] or node.finished():
            return
        now = time.time_ns()
        if not node.started:
            if node.graph_ready():
                self.start(info, now)
            return
        self.drain_drives()
        dt_ns = node.dt_ns
        j = (now - node.t0_ns) // dt_ns
        d = node.params['duration_s']
        if d > 0.0:
            j = min(j, int(math.ceil(d / node.dt - 1e-9)))
        if j <= node.k:
            return
        # How long after the grid point it was due the tick ran (a period or more: missed).
        self.tick_lags.append(now - (node.t0_ns + (node.k + 1) * dt_ns))
        prev = self.stamp_ns
        answer = self.pending.get(prev)
        if answer is not None and answer[1] <= prev + dt_ns:
            node.counts['in_time_commands'] += 1
        else:
            node.counts['late_commands'] += 1
        node.counts['missed_ticks'] += j - node.k - 1
        timeout_ns = int(node.params['command_timeout_s'] * 1e9)
        while node.k < j:
            deadline = node.t0_ns + (node.k + 1) * dt_ns
            answered = self.command_for(deadline, timeout_ns)
            if node.fault:
                node.counts['safe_steps'] += 1
            # The largest change of the applied command between two intervals, per
            # diagnostics message: a restart or a fault's voltage step shows here.
            self.applied_step_max = max(self.applied_step_max,
                                        abs(node.command - self.last_applied))
            self.last_applied = node.command
            start = deadline - dt_ns
            node.record_applied(start, answered, start == prev)
            node.plant_step(node.command)
            node.k += 1
            node.counts['steps'] += 1
        self.stamp_ns = node.t0_ns + node.k * dt_ns
        if node.finished():
            # The last figures of the run, whatever the diagnostics period.
            node.next_diag = -math.inf
        # A drive answering a sample older than command_timeout_s is stale: its sample's
        # publish time can go (so can every one the command in force supersedes).
        oldest = max(self.cmd_stamp, self.stamp_ns - timeout_ns)
        for t in [t for t in self.pub_ns if t < oldest]:
            del self.pub_ns[t]
        node.publish_step()

    def command_for(self, deadline, timeout_ns):
        """Set the node's command for the interval ending at deadline; return its answer.

        The newest drive received by the deadline takes over (leaving a fault); none for
        command_timeout_s drives to safe_voltage. Returns the stamp of the sample the
        command answers (None for the safe voltage or before any drive).
        """
        node = self.node
        ready = [t for t, (_, rx) in self.pending.items() if rx <= deadline]
        if ready:
            t = max(ready)
            v, rx = self.pending[t]
            sent = self.pub_ns.get(t)
            if sent is not None:
                self.latencies.append(rx - sent)
            node.command, self.cmd_stamp = v, t
            self.last_command_ns = rx
            self.pending = {s: e for s, e in self.pending.items() if s > t}
            if node.fault:
                node.fault = ''
                node.get_logger().info('drives back: leaving the safe state')
                node.publish_diagnostics(self.stamp_ns)
        answered = self.cmd_stamp if self.cmd_stamp >= 0 else None
        if deadline - self.last_command_ns > timeout_ns:
            answered = None
            if not node.fault:
                node.counts['timeouts'] += 1
                node.fault = 'command timeout'
                node.get_logger().error('no drive command within command_timeout_s: '
                                        'driving to safe_voltage')
                node.publish_diagnostics(self.stamp_ns)
            node.command = node.params['safe_voltage']
        return answered

    def diagnostic_values(self):
        node = self.node
        values = [('control_rate_hz', repr(node.rate_hz)),
                  ('drive_v', repr(float(node.command))),
                  ('drive_min_v', repr(float(self.drive_range[0]))),
                  ('drive_max_v', repr(float(self.drive_range[1]))),
                  ('applied_step_max_v', repr(float(self.applied_step_max)))]
        self.applied_step_max = 0.0
        for name, data in (('latency', self.latencies), ('tick_lag', self.tick_lags)):
            a = np.array(data, dtype=float) * 1e-9
            qs = np.percentile(a, (50, 90, 99, 100)) if a.size else [math.nan] * 4
            values += [(f'{name}_{q}_s', repr(float(v)))
                       for q, v in zip(('p50', 'p90', 'p99', 'max'), qs)]
        return values

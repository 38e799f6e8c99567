"""What every node shares: one way to declare, validate and apply parameters, messages, QoS.

Parameters are declared from `Param` specs with a full ParameterDescriptor (description
with unit and source, range, read_only). The on-set callback checks only the parameters
this node owns, merges the proposed batch with the current values and asks the node's
`validate(merged)` for cross-parameter rules; the post-set callback hands the applied
values to the node's `apply(changed)`. Nothing is applied in on-set, so a refused set
leaves every value as it was.
"""

from dataclasses import dataclass
import math

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.context import Context
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from ..core.limits import MAX_DISPLACEMENT_M, MAX_VOLTAGE_V  # noqa: F401 - the nodes' guards
from ..runner.run_time import RUN_TIME, run_origin_ns as _run_origin_ns

# control_rate_hz = 0 resolves to these, in every node alike (docs/performance.md, real
# time). Here, not in plant_simulator: the other nodes need them without the plant model's
# imports (a restarted controller is back in the loop that much sooner).
LOCKSTEP_RATE_HZ = 10000.0
REALTIME_RATE_HZ = 1000.0

# Lockstep topics: reliable (a drop would stall the loop), keep-last deep enough (1 s at
# 10 kHz) that a recorder or analyzer running behind the loop loses nothing.
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


def lockstep_publisher(node, msg_type, topic):
    """Create a reliable publisher without the default QoS-event handlers.

    Each event handler is one more entity (and one more check) in every wake-up of the
    executor; on the lockstep path SingleThreadedExecutor paid more for it than for the
    message itself (docs/performance.md).
    """
    return node.create_publisher(msg_type, topic, LOCKSTEP_QOS,
                                 event_callbacks=PublisherEventCallbacks(
                                     use_default_callbacks=False))


def lockstep_subscription(node, msg_type, topic, callback, raw=False):
    """Create a reliable subscription without the default QoS-event handlers.

    raw=True hands the callback the serialised message (bytes).
    """
    return node.create_subscription(msg_type, topic, callback, LOCKSTEP_QOS, raw=raw,
                                    event_callbacks=SubscriptionEventCallbacks(
                                        use_default_callbacks=False))


@dataclass(frozen=True)
class Param:
    """One declared parameter: default, unit, source and the limits a set must respect."""

    name: str
    default: object
    description: str
    unit: str = ''
    source: str = ''
    min: float = None
    max: float = None
    read_only: bool = False
    choices: tuple = ()

    def descriptor(self):
        text = self.description
        if self.unit:
            text += f' [{self.unit}]'
        constraints = []
        if self.source:
            constraints.append(f'source: {self.source}')
        if self.choices:
            constraints.append('one of: ' + ', '.join(map(str, self.choices)))
        d = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only,
                                additional_constraints='; '.join(constraints))
        if self.min is not None or self.max is not None:
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [IntegerRange(
                    from_value=int(self.min if self.min is not None else -2**63),
                    to_value=int(self.max if self.max is not None else 2**63 - 1), step=0)]
            else:
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(self.min if self.min is not None else -math.inf),
                    to_value=float(self.max if self.max is not None else math.inf), step=0.0)]
        return d


class ParameterSet:
    """Declare `specs` on `node`, validate through `validate`, apply through `apply`.

    validate(merged: dict) -> str (a reason to refuse, '' to accept);
    apply(changed: dict) -> None, called after the values are stored.
    check: a params_file.Check the specs' values in the node's --params-file files are
    checked against before they are declared (rclpy would refuse a wrong type or range
    without naming the file); None takes the one of the node's context (CheckedContext),
    if any.
    """

    def __init__(self, node, specs, validate=None, apply=None, check=None):
        if check is None:
            check = getattr(node.context, 'params_check', None)
        if check is not None:
            # A refused file ends construction half way: run_node then leaves without
            # rclpy's teardown (tearing a half-built node down crashed the process).
            check.check_specs(node.get_fully_qualified_name(), list(specs))
        self.node = node
        self.specs = {s.name: s for s in specs}
        self._validate = validate
        self._apply = apply
        self._ready = False
        for s in specs:
            node.declare_parameter(s.name, s.default, s.descriptor())
        self.values = {name: node.get_parameter(name).value for name in self.specs}
        problem = self._validate(dict(self.values)) if self._validate else ''
        if problem:
            raise ValueError(f'{node.get_name()}: invalid parameters at start: {problem}')
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        self._ready = True

    def __getitem__(self, name):
        return self.values[name]

    def _on_set(self, params):
        mine = [p for p in params if p.name in self.specs]
        if not mine:
            return SetParametersResult(successful=True)
        merged = dict(self.values)
        for p in mine:
            spec = self.specs[p.name]
            value = p.value
            if isinstance(value, float) and not math.isfinite(value):
                return SetParametersResult(successful=False,
                                           reason=f'{p.name}: value must be finite')
            if spec.choices and value not in spec.choices:
                allowed = ', '.join(map(str, spec.choices))
                return SetParametersResult(
                    successful=False, reason=f'{p.name}: {value!r} is not one of {allowed}')
            merged[p.name] = value
        problem = self._validate(merged) if self._validate else ''
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _post_set(self, params):
        changed = {p.name: p.value for p in params if p.name in self.specs}
        if not changed:
            return
        self.values.update(changed)
        if self._apply and self._ready:
            self._apply(changed)


# A stamp this far ahead of the node's clock is refused (one bad message must not make
# every later, correct one look stale). Only until the node knows the plant's time from
# accepted stamps; then StampBound's lead applies (docs/faults.md, "Stamps ahead").
MAX_FUTURE_NS = 1_000_000_000
# Default of max_stamp_lead_s: above the lockstep plant's /clock period (1 ms), the
# reference generator's lookahead (2 steps) and a real-time sample's delivery jitter.
STAMP_LEAD_S = 0.01
# Real time: fastest the stamps' lead over their publication time may grow (1000 ppm;
# a crystal's drift is below 100 ppm), however many forged stamps try to push it.
STAMP_DRIFT = 1e-3
# Real time: how long (publication time) the largest lead is kept. Longer than a loaded
# host's publisher stalls (a 1.9 s backlog measured, docs/faults.md); a target that falls
# behind (its overruns) is followed within it.
STAMP_HORIZON_S = 2.0


class StampBound:
    """Refuse stamps ahead of what this node knows of the plant's time.

    Lockstep (simulated time): the plant owns /clock and publishes it with its samples,
    so a stamp may lead the node's clock by at most ``lead_ns`` (its /clock period, the
    lookahead). Real time: the bridge stamps on the target's clock, which drifts from the
    host's, so the bound is not the host clock but the lead of a stamp over the time its
    message was published (the middleware's source timestamp, the publisher's own clock):
    the largest lead of the accepted samples published in the last ``horizon_s``, each
    taken in no faster than STAMP_DRIFT allows, plus ``lead_ns``. A forger can push that
    reference at 1 ms per second at most, and a forgery more than ``lead_ns`` ahead is
    refused at once. A horizon in time, not in samples: a stalled publisher's backlog
    (every sample late, a lower lead) must not push the true lead out of it, or every
    sample after the catch-up would be refused (issue 22's 64-sample window did). In real
    time before the first accepted stamp, and for a message without a publication time
    (handed over in process), the node's clock + MAX_FUTURE_NS holds (a restarted node,
    a target that drifted during a long run).
    """

    def __init__(self, node, sim_time, lead_s=STAMP_LEAD_S, horizon_s=STAMP_HORIZON_S):
        import collections
        self.node = node
        self.sim_time = sim_time
        self.lead_ns = int(round(lead_s * 1e9))
        self.horizon_ns = int(round(horizon_s * 1e9))
        # (publication ns, lead ns), leads strictly falling: the first is the largest.
        self.leads = collections.deque()
        self.last_src = None
        self.clock_max = 0

    def excess(self, t_ns, src_ns=None):
        """Return how far (ns) t_ns is beyond the bound: > 0 means refuse it."""
        now = self.node.get_clock().now().nanoseconds
        if self.sim_time:
            # From the first message on: before the first /clock the clock reads 0, where
            # a run starts, and the plant sends /clock with every re-sent step (a node
            # that joins late). The latest time the clock showed, not the clock now: a
            # second plant on the same /clock (a misconfiguration, named in the log)
            # drags it back and forth, and must not make our own samples look early.
            self.clock_max = max(self.clock_max, now)
            return t_ns - (self.clock_max + self.lead_ns)
        if not src_ns or not self.leads:
            # No publication time (a message handed over in process): the clock's bound.
            return t_ns - (now + MAX_FUTURE_NS)
        return (t_ns - src_ns) - (self.leads[0][1] + self.lead_ns)

    def observe(self, t_ns, src_ns=None):
        """Take an accepted stamp as the plant's time (real time: its lead, rate-limited)."""
        if self.sim_time or not src_ns:
            return
        src = src_ns
        lead = t_ns - src
        leads = self.leads
        if leads:
            grow = STAMP_DRIFT * max(0, src - self.last_src)
            lead = min(lead, leads[0][1] + int(grow))
        while leads and leads[-1][1] <= lead:
            leads.pop()
        leads.append((src, lead))
        # Aged by publication time, never past this node's clock: a forged publication
        # time ahead must not push the true lead out of the horizon.
        edge = min(src, self.node.get_clock().now().nanoseconds) - self.horizon_ns
        while leads[0][0] < edge and len(leads) > 1:
            leads.popleft()
        self.last_src = src if self.last_src is None else max(self.last_src, src)


class StampBuffer:
    """Values by stamp (int ns) waiting to be paired: O(log n) to add, at most ``size``.

    Stamps mostly come in order, so the sorted key list grows at its end. Full, it drops
    its oldest entry (a step that can no longer complete) and counts it.
    """

    def __init__(self, size=1024):
        self.size = size
        self.values = {}
        self.keys = []
        self.dropped = 0

    def __contains__(self, t_ns):
        return t_ns in self.values

    def __len__(self):
        return len(self.keys)

    def get(self, t_ns, default=None):
        return self.values.get(t_ns, default)

    def put(self, t_ns, value):
        """Hold value for t_ns; return True when the oldest entry was dropped for it."""
        import bisect
        dropped = False
        if t_ns not in self.values:
            if len(self.keys) >= self.size:
                del self.values[self.keys.pop(0)]
                self.dropped += 1
                dropped = True
            if not self.keys or t_ns > self.keys[-1]:
                self.keys.append(t_ns)
            else:
                bisect.insort(self.keys, t_ns)
        self.values[t_ns] = value
        return dropped

    def count_before(self, t_ns):
        """Return how many stamps below t_ns are held."""
        import bisect
        return bisect.bisect_left(self.keys, t_ns)

    def drop_through(self, t_ns):
        """Remove every stamp at or before t_ns."""
        import bisect
        n = bisect.bisect_right(self.keys, t_ns)
        for k in self.keys[:n]:
            del self.values[k]
        del self.keys[:n]

    def clear(self):
        self.values.clear()
        self.keys.clear()


def shared_clock(node, prefix=''):
    """Return why this node's clock topic is not one plant's ('' when it is).

    Two plants on one clock topic interleave two plant times: each actuator's nodes then
    refuse their own samples as stamped in the future (issue 21). The plant counts itself.
    """
    topic = node.resolve_topic_name('/clock')
    n = node.count_publishers(topic)
    if n <= 1:
        return ''
    return (f'{prefix}{n} publishers on {topic}: a second actuator shares this clock; '
            'start every node of each actuator with -r /clock:=<namespace>/clock')


class InputGuard:
    """Count what a node refuses, by kind, and log each kind at most every few seconds."""

    def __init__(self, node, log_period_s=5.0, diagnostics=False):
        self.node = node
        self.counts = {}
        self._last_log = {}
        self._period = log_period_s
        self.fault = ''
        self.diag_pub = None
        if diagnostics:
            # Each logged refusal also goes on `diagnostics` (WARN, every count so far),
            # a fault (fail()) as ERROR: what a monitor of the graph sees, not a log.
            from diagnostic_msgs.msg import DiagnosticArray
            self.diag_pub = node.create_publisher(DiagnosticArray, 'diagnostics', 10)

    def reject(self, kind, detail=''):
        self.counts[kind] = self.counts.get(kind, 0) + 1
        import time
        now = time.monotonic()
        if now - self._last_log.get(kind, -math.inf) >= self._period:
            self._last_log[kind] = now
            # A callable detail costs only when logged (e.g. a graph query).
            detail = detail() if callable(detail) else detail
            more = f': {detail}' if detail else ''
            line = f'refused input ({kind}, {self.counts[kind]} so far){more}'
            self.node.get_logger().warning(line)
            self.publish_diagnostics(line)

    def fail(self, kind, message):
        """Count kind and raise (or repeat, rate-limited) a fault on diagnostics (ERROR)."""
        # Logged and published as reject() is (rate-limited), at ERROR while it lasts.
        self.fault = message
        self.reject(kind, message)

    def clear_fault(self):
        if self.fault:
            self.fault = ''
            self.publish_diagnostics('inputs accepted again')

    def publish_diagnostics(self, message):
        if self.diag_pub is None:
            return
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        arr = DiagnosticArray()
        ns_to_stamp(arr.header.stamp, self.node.get_clock().now().nanoseconds)
        st = DiagnosticStatus()
        st.level = DiagnosticStatus.ERROR if self.fault else DiagnosticStatus.WARN
        st.name = self.node.get_fully_qualified_name()
        st.message = self.fault or message
        st.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(self.counts.items())]
        arr.status = [st]
        self.diag_pub.publish(arr)

    def count(self, kind):
        """Count an input dropped as expected (not a fault): no log line."""
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def stamp(self, t_ns, last_ns, bound=None, src_ns=None):
        """Return True when t_ns may follow last_ns; count and refuse otherwise.

        With a StampBound, a stamp ahead of the plant's time as the node knows it is
        refused (``src_ns``: when the message was published, real time); without one, a
        stamp more than MAX_FUTURE_NS ahead of the node's clock.
        """
        if last_ns is not None and t_ns <= last_ns:
            self.reject('stamp_not_after_last')
            return False
        # Before the first /clock a simulated clock reads 0, which is also where a run
        # starts: the bound holds from the first message on.
        if bound is not None:
            ahead = bound.excess(t_ns, src_ns)
        else:
            ahead = t_ns - (self.node.get_clock().now().nanoseconds + MAX_FUTURE_NS)
        if ahead > 0:
            now = self.node.get_clock().now().nanoseconds
            self.reject('stamp_in_future', lambda: f'{t_ns * 1e-9:.6f} s, {ahead * 1e-6:.3f} '
                        f'ms beyond the plant time known (clock {now * 1e-9:.6f} s)'
                        + shared_clock(self.node, '; '))
            return False
        return True

    def value(self, x, limit, kind):
        """Return x when finite and within +-limit, else count it and return nan."""
        if not math.isfinite(x):
            self.reject(f'{kind}_missing_or_non_finite')
            return math.nan
        if abs(x) > limit:
            self.reject(f'{kind}_out_of_range', f'{x!r}')
            return math.nan
        return x


def stamp_to_ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(msg_stamp, ns):
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), 1_000_000_000)
    return msg_stamp


def joint_state(ns, names, position=(), effort=()):
    """Build a stamped JointState with one named entry per signal (metres / volts)."""
    m = JointState()
    ns_to_stamp(m.header.stamp, ns)
    m.name = list(names)
    m.position = [float(x) for x in position]
    m.effort = [float(x) for x in effort]
    return m


def entry(msg, name, field):
    """Return msg.<field>[index of name], or nan when absent or malformed."""
    try:
        i = msg.name.index(name)
        values = getattr(msg, field)
        if len(values) != len(msg.name):
            return math.nan
        return float(values[i])
    except (ValueError, IndexError):
        return math.nan


def run_origin_ns(msg, t_ns, sim_time):
    """Return the stamp (ns) of the run's first sample, as the measurement msg tells it.

    Simulated time counts from 0 with the run; on the wall clock the sample's `run_time`
    entry gives it (bag.reader.run_origin_ns), else t_ns itself is the origin.
    """
    return 0 if sim_time else _run_origin_ns(t_ns, entry(msg, RUN_TIME, 'position'))


def make_executor(context=None):
    """Return the executor nodes spin in, chosen by PFR_EXECUTOR (default lean).

    lean: ros/executor.py's LeanExecutor (wait set gathered once, subscriptions before
    timers; docs/performance.md). single: rclpy's SingleThreadedExecutor, kept for
    comparison. events: rclpy.experimental.EventsExecutor, topic-only benchmarks: with
    rclpy 9.1.2 a node it spins does not answer its parameter services. Never
    MultiThreadedExecutor: it stalls on this kind of machine
    (shared/notes/rclpy-performance.md).
    """
    import os
    choice = os.environ.get('PFR_EXECUTOR', 'lean')
    if choice == 'events':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:
            pass
    if choice == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    from ..ros.executor import LeanExecutor
    return LeanExecutor(context=context)


class CheckedContext(Context):
    """A context carrying the parameter-file check of the arguments it is initialised with.

    Every ParameterSet of a node built in it checks its specs against those files; a
    node built in another context (graph.py's, a test's) is not checked.
    """

    def __init__(self, params_check):
        super().__init__()
        self.params_check = params_check


def run_node(node_cls, args=None):
    """Run a node as main(): init, spin, shut down cleanly on Ctrl-C or SIGTERM.

    Its --params-file files are checked first (nodes/params_file.py): a missing or
    unparsable file, or a key, type, range or choice the node does not declare, ends the
    process before it spins with one line on stderr and exit status 2 (docs/faults.md).
    SIGINT and SIGTERM end the spin through nodes/shutdown.py, not rclpy's handlers,
    whose shutdown from another thread could raise or be lost mid-wait.
    """
    import os
    import sys
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from .params_file import Check, ParamsFileError
    from .shutdown import ShutdownSignals
    label = node_cls.__module__.rsplit('.', 1)[-1]
    if label == '__main__':     # python -m piezo_flapper_ros.nodes.<node>
        label = os.path.splitext(os.path.basename(sys.argv[0]))[0]
    signals = ShutdownSignals()
    try:
        context = CheckedContext(Check(sys.argv if args is None else args))
        rclpy.init(args=args, context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
    except ParamsFileError as e:
        print(f'{label}: {e}', file=sys.stderr)
        sys.exit(2)
    except Exception as e:   # noqa: BLE001 - rcl refused the arguments: one line too
        print(f'{label}: {str(e).splitlines()[0]}', file=sys.stderr)
        sys.exit(2)
    node = executor = None
    spinning = False
    try:
        node = node_cls(context=context)
        context.params_check.finish(node)
        signals.attach(node)
        executor = make_executor(context)
        executor.add_node(node)
        spinning = True
        signals.spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as e:
        # A bad parameter file or --ros-args value: one line, no traceback.
        text = str(e) if isinstance(e, ParamsFileError) else f'{node_cls.__name__}: {e}'
        print(' '.join(text.split()), file=sys.stderr)
        if not spinning:
            # Refused before it ever ran: leave now, status 2 for certain. rclpy's
            # teardown of a node (or half a node) built a moment earlier crashed the
            # process with SIGSEGV inside Node.destroy_node in 1 of 300 refused starts
            # on a loaded host (measured; once in CI, status -11 instead of 2). Nothing
            # ran, so nothing is lost; peers drop the participant at its lease's end.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        sys.exit(2)
    finally:
        if executor is not None:
            # Lets go of the node's handles first (LeanExecutor keeps them entered).
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        signals.close()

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
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from ..run_time import RUN_TIME, run_origin_ns as _run_origin_ns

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
    """

    def __init__(self, node, specs, validate=None, apply=None):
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


# Magnitudes no real signal of this actuator reaches: a value beyond them is refused as
# data, never passed on (the stroke is tens of um, the amplifier -20...+150 V).
MAX_DISPLACEMENT_M = 1e-3
MAX_VOLTAGE_V = 1e3
# A stamp this far ahead of the node's clock is refused (one bad message must not make
# every later, correct one look stale).
MAX_FUTURE_NS = 1_000_000_000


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

    def __init__(self, node, log_period_s=5.0):
        self.node = node
        self.counts = {}
        self._last_log = {}
        self._period = log_period_s

    def reject(self, kind, detail=''):
        self.counts[kind] = self.counts.get(kind, 0) + 1
        import time
        now = time.monotonic()
        if now - self._last_log.get(kind, -math.inf) >= self._period:
            self._last_log[kind] = now
            # A callable detail costs only when logged (e.g. a graph query).
            detail = detail() if callable(detail) else detail
            more = f': {detail}' if detail else ''
            self.node.get_logger().warning(
                f'refused input ({kind}, {self.counts[kind]} so far){more}')

    def count(self, kind):
        """Count an input dropped as expected (not a fault): no log line."""
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def stamp(self, t_ns, last_ns):
        """Return True when t_ns may follow last_ns; count and refuse otherwise."""
        if last_ns is not None and t_ns <= last_ns:
            self.reject('stamp_not_after_last')
            return False
        # Before the first /clock a simulated clock reads 0, which is also where a run
        # starts: the bound holds from the first message on.
        now = self.node.get_clock().now().nanoseconds
        if t_ns > now + MAX_FUTURE_NS:
            self.reject('stamp_in_future', lambda: f'{t_ns * 1e-9:.6f} s vs clock '
                        f'{now * 1e-9:.6f} s' + shared_clock(self.node, '; '))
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
        check = Check(sys.argv if args is None else args)
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except ParamsFileError as e:
        print(f'{label}: {e}', file=sys.stderr)
        sys.exit(2)
    except Exception as e:   # noqa: BLE001 - rcl refused the arguments: one line too
        print(f'{label}: {str(e).splitlines()[0]}', file=sys.stderr)
        sys.exit(2)
    node = executor = None
    spinning = False
    try:
        with check.constructing():
            node = node_cls()
        check.finish(node)
        signals.attach(node)
        executor = make_executor()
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
        rclpy.try_shutdown()
        signals.close()

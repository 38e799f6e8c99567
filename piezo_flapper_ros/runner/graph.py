"""Start the five nodes without launch files, composed in one process or as processes.

Used by the experiment runner and the integration tests. The runner talks to the nodes
the way ros2cli does: parameter services for set/get and topics for data. Composed,
the nodes share one context and one executor on a background thread; as processes,
each node is `python -m piezo_flapper_ros.nodes.<node> --ros-args --params-file ...`.
"""

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

import rclpy
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.context import Context
from rclpy.parameter import Parameter
import yaml

from .. import config_path
from ..executables import GRAPH_NODES, node_class
from ..ros.node_runner import make_executor
from ..schema.timing import stamp_to_ns
from .children import die_with_parent

# A service request unanswered this long is sent again, on the same client (Client.call).
RESEND_AFTER_S = 5.0
NODES = tuple(GRAPH_NODES)


def graph_parameters(node_params, rate_hz, time_mode='lockstep', listeners=1,
                     reference_listeners=0):
    """Complete per-node parameter dicts: shared rate, sim time, a held plant.

    `listeners` counts the subscribers to `measurement` outside the five nodes (the
    runner's recorder): the plant starts only once its publisher has matched them all,
    so nobody misses the first samples. `reference_listeners` counts those of them that
    subscribe to `reference` too (a bag recorder of the default topics): in lockstep the
    generator's first reference waits for them and the three nodes.
    """
    out = {name: dict(node_params.get(name, {})) for name in NODES}
    lockstep = time_mode == 'lockstep'
    for name in NODES:
        if name != 'plant_simulator':
            out[name].setdefault('use_sim_time', lockstep)
        # One service fewer in every wait set of the lockstep path (docs/performance.md).
        out[name].setdefault('start_type_description_service', False)
    for name in ('plant_simulator', 'reference_generator', 'pi_controller'):
        out[name]['control_rate_hz'] = float(rate_hz)
    out['plant_simulator']['time_mode'] = time_mode
    # Held until the runner has seen the whole graph, then started over its service.
    out['plant_simulator']['running'] = False
    # reference_generator, pi_controller, hysteresis_analyzer (+ an adaptive compensator)
    # + the listeners.
    adaptive = bool(out['bouc_wen_compensator'].get('adaptive', False))
    out['plant_simulator'].setdefault('min_subscribers', 3 + adaptive + listeners)
    # bouc_wen_compensator, pi_controller, hysteresis_analyzer (+ the listeners): the
    # first reference waits for all of them (the runner's view of the graph is not the
    # generator's). Lockstep only: there the plant re-sends the unanswered first sample;
    # in real time a withheld reference would only turn into late commands.
    if lockstep:
        out['reference_generator'].setdefault('min_subscribers', 3 + reference_listeners)
    # The bound on stamps ahead of the plant (docs/faults.md) must clear the reference
    # lookahead and the plant's /clock period: at a slow rate 2 steps exceed its 10 ms.
    from ..schema.timing import STAMP_LEAD_S
    ahead = (int(out['reference_generator'].get('lookahead_steps', 2)) + 2) / float(rate_hz)
    ahead += float(out['plant_simulator'].get('clock_period_s', 1e-3))
    for name in ('reference_generator', 'bouc_wen_compensator', 'pi_controller'):
        out[name].setdefault('max_stamp_lead_s', min(1.0, max(STAMP_LEAD_S, ahead)))
    return out


def clock_remap(namespace):
    """Return the remap rule that gives a namespaced actuator its own simulated clock.

    The plant publishes the absolute /clock, the other nodes' time sources read it: two
    actuators on one /clock interleave two plant times (issue 21). README gives users the
    same rule for nodes started by hand.
    """
    return f'/clock:={namespace.rstrip("/")}/clock'


def fastdds_profile():
    """Path of config/fastdds_profile.xml (0.1 s writer heartbeats: why in the file), or None.

    The node processes a Graph starts use it unless FASTDDS_DEFAULT_PROFILES_FILE is set.
    """
    try:
        path = config_path('fastdds_profile.xml')
    except FileNotFoundError:   # neither a source tree nor an installed share/
        return None
    return path if os.path.isfile(path) else None


class Graph:
    """The node graph of one actuator, under an optional namespace."""

    def __init__(self, node_params, namespace='', processes=False, nodes=NODES, log_dir=None):
        self.node_params = node_params
        self.namespace = namespace.rstrip('/')
        self.processes = processes
        self.nodes = tuple(nodes)
        self.log_dir = log_dir
        self.procs = {}
        self._ctx = None
        self._executor = None
        self._thread = None
        self._tmp = None
        self._logs = {}
        self.composed = {}

    # -- lifecycle --------------------------------------------------------------------
    def start(self):
        if self.processes:
            self._start_processes()
        else:
            self._start_composed()
        return self

    def _start_composed(self):
        self._ctx = Context()
        rclpy.init(context=self._ctx, domain_id=_domain_id())
        ns = self.namespace or None
        for name in self.nodes:
            params = [Parameter(k, value=v) for k, v in self.node_params.get(name, {}).items()]
            kwargs = {'context': self._ctx, 'parameter_overrides': params}
            if ns:
                kwargs['namespace'] = ns
                kwargs['cli_args'] = ['--ros-args', '-r', clock_remap(ns)]
            self.composed[name] = node_class(name)(**kwargs)
        self._executor = make_executor(self._ctx)
        for node in self.composed.values():
            self._executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        try:
            self._executor.spin()
        except Exception:   # noqa: BLE001 - shutdown races end the thread quietly
            pass

    def _start_processes(self):
        self._tmp = tempfile.TemporaryDirectory(prefix='pfr_graph_')
        for name in self.nodes:
            fq = self.fq(name)
            pfile = os.path.join(self._tmp.name, f'{name}.yaml')
            with open(pfile, 'w') as f:
                yaml.safe_dump({fq: {'ros__parameters': self.node_params.get(name, {})}}, f)
            self._spawn(name)

    def _spawn(self, name):
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
        profile = fastdds_profile()
        if profile:
            env.setdefault('FASTDDS_DEFAULT_PROFILES_FILE', profile)
        pfile = os.path.join(self._tmp.name, f'{name}.yaml')
        cmd = [sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}', '--ros-args',
               '--params-file', pfile]
        if self.namespace:
            cmd += ['-r', f'__ns:={self.namespace}', '-r', clock_remap(self.namespace)]
        # A runner killed by a timeout must not leave nodes spinning.
        cmd = die_with_parent(cmd)
        # Without a log folder the output still goes to a file: a node that dies says
        # why in its last line, which the runner reports (deaths()).
        log = os.path.join(self.log_dir or self._tmp.name, f'{name}.log')
        out = open(log, 'a')
        self._logs[name] = log
        try:
            self.procs[name] = subprocess.Popen(cmd, env=env, stdout=out, stderr=out,
                                                start_new_session=True)
        finally:
            out.close()
        return self.procs[name].pid

    def restart(self, name):
        """Start a node process again with the same parameter file (after it died); pid."""
        p = self.procs.get(name)
        if p is None:
            raise ValueError(f'{name} is not a node process of this graph')
        if p.poll() is None:
            raise RuntimeError(f'{name} (pid {p.pid}) is still running')
        return self._spawn(name)

    def stop(self, timeout=10.0):
        """Stop every node (SIGINT, SIGKILL after `timeout` s); never waits longer."""
        for name, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        if self._ctx is not None:
            # A composed start that raised part way may have no executor or thread yet:
            # stopping must not hide its error behind one of its own.
            if self._executor is not None:
                self._executor.shutdown(timeout_sec=timeout)
            rclpy.try_shutdown(context=self._ctx)
            if self._thread is not None:
                self._thread.join(timeout)
            for node in self.composed.values():
                node.destroy_node()
            self._ctx = self._executor = self._thread = None
        if getattr(self, '_tmp', None):
            self._tmp.cleanup()
            self._tmp = None

    def dead(self):
        """Names of node processes that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def deaths(self):
        """Return the node processes that have exited, as Death records (name, pid, how, why)."""
        out = []
        for name, p in self.procs.items():
            rc = p.poll()
            if rc is not None:
                out.append(Death(name, p.pid, rc, _last_line(self._logs.get(name))))
        return out

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def fq(self, name):
        return f'{self.namespace}/{name}' if self.namespace else f'/{name}'


class Death:
    """One node process that exited: name, pid, exit status or signal, its last log line."""

    def __init__(self, name, pid, returncode, last_line=''):
        self.name, self.pid, self.returncode = name, pid, returncode
        self.last_line = last_line
        self.signal = signal.Signals(-returncode).name if returncode < 0 else None

    def __str__(self):
        how = (f'killed by {self.signal}' if self.signal else
               f'exited with status {self.returncode}')
        why = f' ({self.last_line})' if self.last_line and not self.signal else ''
        return f'{self.name} (pid {self.pid}) {how}{why}'


class NodeDied(RuntimeError):
    """A node process of the graph exited while the runner needed it.

    `deaths` lists the Death records; `t_sim_s` is the plant time the runner had seen
    (None before the run started). The runner that catches it may add `bag` and
    `recorder` (its status counters) before reporting.
    """

    def __init__(self, deaths, t_sim_s=None, during='the run'):
        self.deaths = list(deaths)
        self.t_sim_s = t_sim_s
        self.during = during
        self.bag = None
        self.recorder = None
        super().__init__(self.line())

    def line(self):
        """Return the one-line report: which node, pid, signal or status, when."""
        at = f' at t = {self.t_sim_s:.6g} s plant time' if self.t_sim_s is not None else ''
        text = (f'node process died during {self.during}: '
                + '; '.join(map(str, self.deaths)) + at)
        if self.bag is not None:
            text += f'; bag {self.bag} closed'
            if self.recorder is not None:
                text += f' with {self.recorder["written"]} messages'
        return text

    def __str__(self):
        return self.line()


def _last_line(path):
    # The last non-empty line of a node's log, one line, for the death report.
    if not path:
        return ''
    try:
        with open(path, 'rb') as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            lines = [ln.strip() for ln in f.read().decode(errors='replace').splitlines()]
    except OSError:
        return ''
    lines = [ln for ln in lines if ln]
    return lines[-1][:300] if lines else ''


def _domain_id():
    return int(os.environ.get('ROS_DOMAIN_ID', '0'))


class Client:
    """The runner's side: a node in its own context that sees the graph as ros2cli would."""

    def __init__(self, name='pfr_runner'):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=_domain_id())
        self.node = rclpy.create_node(name, context=self.ctx)
        # Spun in short bursts by spin_until; it also takes every message the runner
        # collects or records, so it is the nodes' executor (make_executor).
        self.executor = make_executor(self.ctx)
        self.executor.add_node(self.node)
        self._clients = {}

    def close(self):
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    def spin_until(self, predicate, timeout, poll=0.01):
        """Spin until predicate() is true; return False on timeout (never waits forever)."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=poll)
        return True

    def call(self, srv_type, service, request, timeout):
        """Call a service; its response, or TimeoutError after `timeout` s (re-sent every 5 s)."""
        deadline = time.monotonic() + timeout
        key = (srv_type, service)
        cli = self._clients.get(key)
        if cli is None:
            cli = self._clients[key] = self.node.create_client(srv_type, service)
        if not self.spin_until(cli.service_is_ready, timeout):
            raise TimeoutError(f'service {service} not available within {timeout} s')
        # One client per service, the request re-sent on it: a new client per attempt
        # invites rmw_fastrtps's dropped response (docs/faults.md, "Runner limits").
        # The services used here are idempotent; the first answer wins.
        futures = []
        try:
            while True:
                futures.append(cli.call_async(request))
                left = deadline - time.monotonic()
                if self.spin_until(lambda: any(f.done() for f in futures),
                                   min(left, RESEND_AFTER_S)):
                    return next(f for f in futures if f.done()).result()
                if time.monotonic() >= deadline:
                    raise TimeoutError(f'service {service} did not answer within {timeout} s')
                self.spin_until(cli.service_is_ready, max(0.0, deadline - time.monotonic()))
        finally:
            for f in futures:
                if not f.done():
                    cli.remove_pending_request(f)

    def set_parameters(self, node_fq, values, timeout=10.0):
        """Set parameters like `ros2 param set`: returns [(successful, reason)] per value."""
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        res = self.call(SetParameters, f'{node_fq}/set_parameters', req, timeout)
        return [(r.successful, r.reason) for r in res.results]

    def set_parameters_atomically(self, node_fq, values, timeout=10.0):
        """Set several parameters all-or-nothing: returns (successful, reason)."""
        req = SetParametersAtomically.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        res = self.call(SetParametersAtomically, f'{node_fq}/set_parameters_atomically', req,
                        timeout)
        return res.result.successful, res.result.reason

    def get_parameters(self, node_fq, names, timeout=10.0):
        """Get parameters like `ros2 param get`: returns {name: python value}."""
        req = GetParameters.Request()
        req.names = list(names)
        res = self.call(GetParameters, f'{node_fq}/get_parameters', req, timeout)
        return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                for n, v in zip(names, res.values)}

    def wait_for_graph(self, graph, timeout=30.0):
        """Wait until every node's parameter service is up and the topics are connected."""
        ns = graph.namespace
        expect_subs = {'measurement': 3, 'reference': 3, 'drive': 1, 'feedforward': 1}
        expect_pubs = {'measurement': 1, 'reference': 1, 'drive': 1, 'feedforward': 1}

        def ready():
            names = {(n, s or '/') for n, s in self.node.get_node_names_and_namespaces()}
            for name in graph.nodes:
                if (name, ns or '/') not in names:
                    return False
            for topic, n in expect_subs.items():
                if self.node.count_subscribers(f'{ns}/{topic}') < n:
                    return False
            for topic, n in expect_pubs.items():
                if self.node.count_publishers(f'{ns}/{topic}') < n:
                    return False
            return True

        # A node that exits at start (a bad parameter file: exit 2) ends the wait at once.
        if not self.spin_until(lambda: ready() or bool(graph.dead()), timeout, poll=0.05):
            raise TimeoutError(f'graph {ns or "/"} not complete within {timeout} s')
        if graph.dead():
            raise NodeDied(graph.deaths(), during='start-up')


class Collector:
    """Keep the messages of some topics of one actuator, by topic, as they arrive.

    raw=True keeps them serialised and deserialises on reading `messages`: a runner
    beside a real-time graph then costs the loop's CPU only the copies.
    """

    def __init__(self, client, namespace='', topics=('measurement',), end_ns=None,
                 raw=False):
        from sensor_msgs.msg import JointState
        from ..ros.qos import lockstep_subscription
        self._messages = {t: [] for t in topics}
        self._raw = {t: [] for t in topics} if raw else None
        self.last_stamp_ns = -1
        self.steps_seen = 0         # measurements with a new stamp (a re-sent step is not)
        # A stamp past the run's end is nobody's real sample: it must not end the wait.
        self.end_ns = end_ns
        if raw:
            from ..schema.cdr import stamp_ns as joint_state_stamp_ns
            self._stamp_of = joint_state_stamp_ns
        on = self._on_raw if raw else self._on
        self.subscriptions = [
            lockstep_subscription(client.node, JointState, f'{namespace}/{topic}',
                                  lambda m, t=topic: on(t, m), raw=raw)
            for topic in topics]

    @property
    def messages(self):
        """{topic: [message]} in arrival order."""
        if self._raw is not None:
            from rclpy.serialization import deserialize_message
            from sensor_msgs.msg import JointState
            for topic, chunks in self._raw.items():
                self._messages[topic].extend(deserialize_message(c, JointState)
                                             for c in chunks)
                chunks.clear()
        return self._messages

    def matched(self):
        """Return True once every subscription has met its publisher (nothing is missed)."""
        return all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def _on(self, topic, msg):
        self._messages[topic].append(msg)
        if topic == 'measurement':
            self._saw(stamp_to_ns(msg.header.stamp))

    def _on_raw(self, topic, data):
        self._raw[topic].append(data)
        if topic == 'measurement':
            # The bag reader's stamp decoder (little-endian CDR, what every rmw here
            # writes): the stamp without deserialising the message.
            self._saw(self._stamp_of(data))

    def _saw(self, t):
        if self.end_ns is None or t <= self.end_ns:
            if t > self.last_stamp_ns:
                self.steps_seen += 1
            self.last_stamp_ns = max(self.last_stamp_ns, t)

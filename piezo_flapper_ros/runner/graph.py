"""Start the five nodes without launch files, composed in one process or as processes.

Used by the experiment runner and the integration tests. The runner talks to the nodes
the way ros2cli does: parameter services for set/get and topics for data. Composed,
the nodes share one context and one executor on a background thread; as processes,
each node is `python -m piezo_flapper_ros.nodes.<node> --ros-args --params-file ...`.
"""

import math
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
from ..nodes.common import make_executor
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
    from ..nodes.common import STAMP_LEAD_S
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
        # One client per service, the request re-sent on it: rmw_fastrtps drops a
        # response ("client will not receive response") when the server has not matched
        # the client's response reader shortly after the request came, which a new
        # client invites at every attempt on a loaded host (a 60 s unanswered
        # get_parameters). The same client's reader is matched by the next attempt; its
        # writer reaches a server started again under the same name as soon as it is
        # discovered. The services used here are idempotent; the first answer wins.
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
        from ..nodes.common import lockstep_subscription
        self._messages = {t: [] for t in topics}
        self._raw = {t: [] for t in topics} if raw else None
        self.last_stamp_ns = -1
        self.steps_seen = 0         # measurements with a new stamp (a re-sent step is not)
        # A stamp past the run's end is nobody's real sample: it must not end the wait.
        self.end_ns = end_ns
        if raw:
            from ..bag.reader import joint_state_stamp_ns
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
            s = msg.header.stamp
            self._saw(s.sec * 1_000_000_000 + s.nanosec)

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


def run_lockstep(client, graph, end_ns, collector, timeout, on_progress=None, linger_s=None,
                 behind=None):
    """Start the held plant and spin until the measurement stamped end_ns has arrived.

    behind(plant_ns) (optional) says how many steps the slowest listener outside the loop
    (the recorder, the runner's collector) is behind the plant, whose time plant_ns is
    the stamp of its latest diagnostics: beyond PACE_HIGH_STEPS the plant is held
    (`running` false, a lockstep pause that changes no result) until the listeners are
    within PACE_LOW_STEPS, so their queues never outgrow the publishers' history
    (LOCKSTEP_QOS depth) and they lose nothing. TimeoutError when they make no progress
    for `timeout` s while it is held.

    on_progress(t_sim_s) is called about twice a second. Raises TimeoutError when no
    new step has arrived for `timeout` s (a stall, not a slow host: a loaded machine
    only makes a run take longer), or NodeDied (a RuntimeError naming the node, its
    pid and signal) as soon as a node process exits, instead of waiting forever. Before
    raising NodeDied it goes on spinning while the plant is alive, for at most
    `linger_s` s of wall time (default: the plant's lockstep_watchdog_s + LINGER_MARGIN_S),
    until the plant has raised its fault and
    its piezo voltage has reached safe_voltage: the safe state lands in what is
    recorded (docs/faults.md).
    """
    from diagnostic_msgs.msg import DiagnosticArray
    faults = []
    plant_ns = [0]

    def on_diagnostics(msg):
        # rclpy gives the byte field as bytes (ERROR is 2).
        faults.extend(st.message for st in msg.status
                      if int.from_bytes(bytes(st.level), 'little') >= 2)
        s = msg.header.stamp
        plant_ns[0] = max(plant_ns[0], s.sec * 1_000_000_000 + s.nanosec)

    diag_sub = client.node.create_subscription(
        DiagnosticArray, f'{graph.namespace}/diagnostics', on_diagnostics, 100)
    try:
        lag = None if behind is None else (lambda: behind(plant_ns[0]))
        _run_lockstep(client, graph, end_ns, collector, timeout, on_progress, linger_s,
                      faults, lag)
    finally:
        client.node.destroy_subscription(diag_sub)


def _run_lockstep(client, graph, end_ns, collector, timeout, on_progress, linger_s, faults,
                  behind=None):
    if not client.spin_until(lambda: collector.matched() or bool(graph.dead()), 30.0):
        raise TimeoutError('the runner\'s subscriptions did not meet their publishers in 30 s')
    if graph.dead():
        raise NodeDied(graph.deaths(), during='start-up')
    ok = client.set_parameters(graph.fq('plant_simulator'), {'running': True})
    if not ok[0][0]:
        raise RuntimeError(f'could not start the plant: {ok[0][1]}')
    next_report = [time.monotonic()]
    seen = [collector.last_stamp_ns, time.monotonic()]
    next_pace = [time.monotonic()]
    lagging = [False]

    def finished():
        now = time.monotonic()
        if on_progress is not None and now >= next_report[0]:
            next_report[0] += 0.5
            on_progress(max(collector.last_stamp_ns, 0) * 1e-9)
        if collector.last_stamp_ns != seen[0]:
            seen[:] = [collector.last_stamp_ns, now]
        if behind is not None and now >= next_pace[0]:
            next_pace[0] = now + PACE_CHECK_S
            lagging[0] = behind() > PACE_HIGH_STEPS
        return (collector.last_stamp_ns >= end_ns or bool(graph.dead())
                or now - seen[1] > timeout or lagging[0])

    while True:
        client.spin_until(finished, math.inf)
        if not lagging[0] or collector.last_stamp_ns >= end_ns or graph.dead():
            break
        _hold_for(client, graph, behind, timeout)
        lagging[0] = False
        seen[1] = time.monotonic()
    done = collector.last_stamp_ns >= end_ns
    if graph.dead():
        deaths = graph.deaths()
        t_sim = max(collector.last_stamp_ns, 0) * 1e-9
        _linger(client, graph, collector, linger_s, faults)
        raise NodeDied(deaths, t_sim)
    if not done:
        raise TimeoutError(f'run stalled: no step for {timeout} s before t = '
                           f'{end_ns * 1e-9:.6g} s (last step '
                           f'{collector.last_stamp_ns * 1e-9:.6g} s)')


# Pacing of the lockstep loop to the listeners outside it (run_lockstep's `behind`): well
# inside the publishers' keep-last depth of 10,000 (LOCKSTEP_QOS) with the plant's
# diagnostics period (up to 1,000 steps at 10 kHz) on top, checked this often.
PACE_HIGH_STEPS = 3000
PACE_LOW_STEPS = 200
PACE_CHECK_S = 0.02


def _hold_for(client, graph, behind, timeout):
    # Hold the plant until the listeners have caught up (or a node has died: the caller
    # reports it), then let it go again.
    plant = graph.fq('plant_simulator')
    ok = client.set_parameters(plant, {'running': False})
    if not ok[0][0]:
        raise RuntimeError(f'could not hold the plant: {ok[0][1]}')
    progress = [behind(), time.monotonic()]

    def caught_up():
        lag, now = behind(), time.monotonic()
        if lag != progress[0]:
            progress[:] = [lag, now]
        return lag <= PACE_LOW_STEPS or now - progress[1] > timeout or bool(graph.dead())

    client.spin_until(caught_up, math.inf)
    if 'plant_simulator' in graph.dead():
        return
    client.set_parameters(plant, {'running': True})
    if behind() > PACE_LOW_STEPS and not graph.dead():
        raise TimeoutError(f'the listeners outside the loop made no progress for '
                           f'{timeout} s, {behind()} steps behind the plant')


def _linger(client, graph, collector, linger_s, faults):
    # After a death, keep the rest of the graph (and the recorder) going until the plant
    # has reached its safe state, or has died too, or linger_s has passed.
    plant = graph.node_params.get('plant_simulator', {})
    watchdog = float(plant.get('lockstep_watchdog_s', 5.0))
    if linger_s is None:
        linger_s = watchdog + LINGER_MARGIN_S
    safe = float(plant.get('safe_voltage', 0.0))

    def safe_state():
        if 'plant_simulator' in graph.dead() or 'plant_simulator' not in graph.nodes:
            return True
        msgs = collector.messages.get('measurement') or []
        return bool(faults) and bool(msgs) and all(
            abs(v - safe) <= SAFE_VOLTAGE_TOL_V for v in msgs[-1].effort)

    t0 = time.monotonic()
    progress = [collector.last_stamp_ns, t0]

    def done():
        if safe_state():
            return True
        now = time.monotonic()
        if collector.last_stamp_ns != progress[0]:
            progress[:] = [collector.last_stamp_ns, now]
        # Still stepping after the watchdog's time: a node outside the loop died, and no
        # fault will come (the old 1 s margin, for that case only).
        return now - t0 > watchdog + 1.0 and now - progress[1] < 1.0

    client.spin_until(done, linger_s)


# A bound for a plant that never reaches its safe state, not a wait: the linger ends as
# soon as it does, or once the loop is seen stepping past the watchdog's time. A
# fresh-clone run at load ~12 saw the fault miss a 1 s margin twice (test_faults).
LINGER_MARGIN_S = 30.0

# The piezo voltage counts as at safe_voltage within this (the drive's noise-free
# amplifier settles to well below it within a few steps; docs/faults.md).
SAFE_VOLTAGE_TOL_V = 0.1

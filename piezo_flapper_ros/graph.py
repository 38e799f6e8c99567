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
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
import yaml

from .nodes.common import make_executor

NODES = ('plant_simulator', 'reference_generator', 'bouc_wen_compensator', 'pi_controller',
         'hysteresis_analyzer')


def _node_class(name):
    if name == 'plant_simulator':
        from .nodes.plant_simulator import PlantSimulator
        return PlantSimulator
    if name == 'reference_generator':
        from .nodes.reference_generator import ReferenceGenerator
        return ReferenceGenerator
    if name == 'bouc_wen_compensator':
        from .nodes.bouc_wen_compensator import BoucWenCompensator
        return BoucWenCompensator
    if name == 'pi_controller':
        from .nodes.pi_controller import PIControllerNode
        return PIControllerNode
    if name == 'hysteresis_analyzer':
        from .nodes.hysteresis_analyzer import HysteresisAnalyzer
        return HysteresisAnalyzer
    raise ValueError(f'unknown node {name!r}')


def graph_parameters(node_params, rate_hz, time_mode='lockstep', listeners=1):
    """Complete per-node parameter dicts: shared rate, sim time, a held plant.

    `listeners` counts the subscribers to `measurement` outside the five nodes (the
    runner's recorder): the plant starts only once its publisher has matched them all,
    so nobody misses the first samples.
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
    # reference_generator, pi_controller, hysteresis_analyzer + the listeners.
    out['plant_simulator'].setdefault('min_subscribers', 3 + listeners)
    return out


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
            self.composed[name] = _node_class(name)(**kwargs)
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
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
        for name in self.nodes:
            fq = f'{self.namespace}/{name}' if self.namespace else f'/{name}'
            pfile = os.path.join(self._tmp.name, f'{name}.yaml')
            with open(pfile, 'w') as f:
                yaml.safe_dump({fq: {'ros__parameters': self.node_params.get(name, {})}}, f)
            cmd = [sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}', '--ros-args',
                   '--params-file', pfile]
            if self.namespace:
                cmd += ['-r', f'__ns:={self.namespace}']
            out = subprocess.DEVNULL
            if self.log_dir:
                out = open(os.path.join(self.log_dir, f'{name}.log'), 'w')
            self.procs[name] = subprocess.Popen(cmd, env=env, stdout=out, stderr=out,
                                                start_new_session=True,
                                                preexec_fn=_die_with_parent)

    def stop(self, timeout=10.0):
        for name, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self._ctx is not None:
            self._executor.shutdown(timeout_sec=timeout)
            rclpy.try_shutdown(context=self._ctx)
            self._thread.join(timeout)
            for node in self.composed.values():
                node.destroy_node()
            self._ctx = None
        if getattr(self, '_tmp', None):
            self._tmp.cleanup()
            self._tmp = None

    def dead(self):
        """Names of node processes that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def fq(self, name):
        return f'{self.namespace}/{name}' if self.namespace else f'/{name}'


def _die_with_parent():
    # A runner killed by a timeout must not leave nodes spinning (Linux prctl).
    import ctypes
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL('libc.so.6', use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _domain_id():
    return int(os.environ.get('ROS_DOMAIN_ID', '0'))


class Client:
    """The runner's side: a node in its own context that sees the graph as ros2cli would."""

    def __init__(self, name='pfr_runner'):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=_domain_id())
        self.node = rclpy.create_node(name, context=self.ctx)
        # Control plane only: spun in short bursts by spin_until, where the
        # SingleThreadedExecutor's spin_once is the dependable one.
        self.executor = SingleThreadedExecutor(context=self.ctx)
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

    def _call(self, srv_type, service, request, timeout):
        key = (srv_type, service)
        cli = self._clients.get(key)
        if cli is None:
            cli = self._clients[key] = self.node.create_client(srv_type, service)
        if not self.spin_until(cli.service_is_ready, timeout):
            raise TimeoutError(f'service {service} not available within {timeout} s')
        future = cli.call_async(request)
        if not self.spin_until(future.done, timeout):
            raise TimeoutError(f'service {service} did not answer within {timeout} s')
        return future.result()

    def set_parameters(self, node_fq, values, timeout=10.0):
        """Set parameters like `ros2 param set`: returns [(successful, reason)] per value."""
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        res = self._call(SetParameters, f'{node_fq}/set_parameters', req, timeout)
        return [(r.successful, r.reason) for r in res.results]

    def set_parameters_atomically(self, node_fq, values, timeout=10.0):
        """Set several parameters all-or-nothing: returns (successful, reason)."""
        req = SetParametersAtomically.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        res = self._call(SetParametersAtomically, f'{node_fq}/set_parameters_atomically', req,
                         timeout)
        return res.result.successful, res.result.reason

    def get_parameters(self, node_fq, names, timeout=10.0):
        """Get parameters like `ros2 param get`: returns {name: python value}."""
        req = GetParameters.Request()
        req.names = list(names)
        res = self._call(GetParameters, f'{node_fq}/get_parameters', req, timeout)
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

        if not self.spin_until(ready, timeout, poll=0.05):
            raise TimeoutError(f'graph {ns or "/"} not complete within {timeout} s '
                               f'(dead processes: {graph.dead() or "none"})')


class Collector:
    """Keep the messages of some topics of one actuator, by topic, as they arrive."""

    def __init__(self, client, namespace='', topics=('measurement',), end_ns=None):
        from sensor_msgs.msg import JointState
        from .nodes.common import lockstep_subscription
        self.messages = {t: [] for t in topics}
        self.last_stamp_ns = -1
        # A stamp past the run's end is nobody's real sample: it must not end the wait.
        self.end_ns = end_ns
        self.subscriptions = [
            lockstep_subscription(client.node, JointState, f'{namespace}/{topic}',
                                  lambda m, t=topic: self._on(t, m))
            for topic in topics]

    def matched(self):
        """Return True once every subscription has met its publisher (nothing is missed)."""
        return all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def _on(self, topic, msg):
        self.messages[topic].append(msg)
        if topic == 'measurement':
            s = msg.header.stamp
            t = s.sec * 1_000_000_000 + s.nanosec
            if self.end_ns is None or t <= self.end_ns:
                self.last_stamp_ns = max(self.last_stamp_ns, t)


def run_lockstep(client, graph, end_ns, collector, timeout, on_progress=None):
    """Start the held plant and spin until the measurement stamped end_ns has arrived.

    on_progress(t_sim_s) is called about twice a second. Raises TimeoutError (or
    RuntimeError naming a dead node process) instead of waiting forever.
    """
    if not client.spin_until(collector.matched, 30.0):
        raise TimeoutError('the runner\'s subscriptions did not meet their publishers in 30 s')
    ok = client.set_parameters(graph.fq('plant_simulator'), {'running': True})
    if not ok[0][0]:
        raise RuntimeError(f'could not start the plant: {ok[0][1]}')
    next_report = [time.monotonic()]

    def finished():
        if on_progress is not None and time.monotonic() >= next_report[0]:
            next_report[0] += 0.5
            on_progress(max(collector.last_stamp_ns, 0) * 1e-9)
        return collector.last_stamp_ns >= end_ns or bool(graph.dead())

    done = client.spin_until(finished, timeout)
    if graph.dead():
        raise RuntimeError(f'node process(es) died during the run: {", ".join(graph.dead())}')
    if not done:
        raise TimeoutError(f'run did not reach t = {end_ns * 1e-9:.6g} s within {timeout} s '
                           f'(last step {collector.last_stamp_ns * 1e-9:.6g} s)')

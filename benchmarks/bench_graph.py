"""Lockstep steps per second, each executor, next to the bare wait-set ping-pong, one run.

    python benchmarks/bench_graph.py [--steps 3000] [--pings 3000] [--rounds 3]
                                     [--json out.json]

Measured in one run, sensor_msgs/JointState, reliable (the lockstep QoS):

- the anchor: a bare loop over an rclpy wait set built once (the subscriptions re-added
  at each wake-up, take_message, the callback), ping-pong between two nodes in one
  process (one loop) and in two processes;
- the same ping-pong spun by the package's executor (LeanExecutor, ros/executor.py) and
  by rclpy's SingleThreadedExecutor;
- the five-node lockstep loop (PI + compensator, 10 kHz), composed and as five processes,
  with each executor, and with the recorder of an experiment (a BagRecorder on its own
  node, context and thread, as experiment.run does) beside the composed and process loops.

A lockstep step needs two hops (plant -> controller -> plant): the goals (issue 20) are
the composed loop >= 0.5 of the 1-process bare ping-pong, the process loop >= 0.5 of
the 2-process bare ping-pong, and the loop with its recorder >= 0.8 of the loop without.
Each figure is the best of a few interleaved rounds (the host is shared; the other
tenants' load comes and goes), and the CPU each costs is printed with the goals restated
in CPU. Prints a table and the ratios; not a test. ~4-6 minutes on a 2-core host.
"""

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from sensor_msgs.msg import JointState

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters  # noqa: E402
from piezo_flapper_ros.runner.lockstep import run_lockstep  # noqa: E402
from piezo_flapper_ros.ros.messages import joint_state  # noqa: E402
from piezo_flapper_ros.ros.node_runner import make_executor  # noqa: E402
from piezo_flapper_ros.ros.qos import lockstep_publisher, lockstep_subscription  # noqa: E402

EXECUTORS = ('lean', 'single')


@contextlib.contextmanager
def executor_choice(name):
    """PFR_EXECUTOR=name for make_executor here and in the node processes started."""
    old = os.environ.get('PFR_EXECUTOR')
    os.environ['PFR_EXECUTOR'] = name
    try:
        yield
    finally:
        if old is None:
            os.environ.pop('PFR_EXECUTOR', None)
        else:
            os.environ['PFR_EXECUTOR'] = old


class BareLoop:
    """The anchor: one rclpy wait set built once over `subs`; re-add, wait, take, call."""

    def __init__(self, ctx, subs):
        self.subs = list(subs)
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(ctx.handle)
        for s in self.subs:
            self._stack.enter_context(s.handle)
        self.ws = _rclpy.WaitSet(len(self.subs), 0, 0, 0, 0, 0, ctx.handle)
        self.by_pointer = {s.handle.pointer: s for s in self.subs}

    def spin_once(self, timeout_sec=1.0):
        ws = self.ws
        ws.clear_entities()
        for s in self.subs:
            ws.add_subscription(s.handle)
        ws.wait(int(timeout_sec * 1e9))
        for p in ws.get_ready_entities('subscription'):
            s = self.by_pointer[p]
            got = s.handle.take_message(s.msg_type, s.raw)
            if got is not None:
                s.callback(got[0])

    def close(self):
        self.ws.destroy_when_not_in_use()
        self._stack.close()


def _echo_node(ctx):
    node = rclpy.create_node('bench_echo', context=ctx)
    pub = lockstep_publisher(node, JointState, 'pong')
    lockstep_subscription(node, JointState, 'ping', pub.publish)
    return node


def echo_main(bare):
    """Run the echo side of the ping-pong in its own process (until SIGTERM)."""
    rclpy.init()
    node = _echo_node(None)
    try:
        if bare:
            loop = BareLoop(rclpy.get_default_context(), node.subscriptions)
            while rclpy.ok():
                try:
                    loop.spin_once()
                except Exception:   # noqa: BLE001 - SIGTERM shut the context mid-callback
                    if rclpy.ok():
                        raise
        else:
            ex = make_executor()
            ex.add_node(node)
            ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass        # proc.terminate(): rclpy's SIGTERM handler shuts the context down
    finally:
        rclpy.try_shutdown()


def ping_pong(n, separate, kind):
    """Round trips per second between two nodes (one process, or two); kind bare/lean/single."""
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_ping', context=ctx)
    pub = lockstep_publisher(node, JointState, 'ping')
    got = []
    lockstep_subscription(node, JointState, 'pong', lambda m: got.append(1))
    proc = echo = None
    if separate:
        cmd = [sys.executable, __file__, '--echo'] + (['--bare'] if kind == 'bare' else [])
        proc = subprocess.Popen(cmd, env=dict(os.environ, PYTHONPATH=ROOT))
    else:
        # Both nodes in one context, spun by one loop (one thread): what composed means.
        echo = _echo_node(ctx)
    if kind == 'bare':
        ex = BareLoop(ctx, [*node.subscriptions, *(echo.subscriptions if echo else ())])
    else:
        with executor_choice(kind):
            ex = make_executor(ctx)
        ex.add_node(node)
        if echo:
            ex.add_node(echo)
    try:
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() < 1 or node.count_publishers('pong') < 1:
            ex.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise TimeoutError('ping-pong peers did not meet')
        # Warm up until the echo answers (discovery both ways).
        while not got:
            pub.publish(joint_state(0, ('x',), (0.0,)))
            ex.spin_once(timeout_sec=0.1)
        got.clear()
        cpu0 = time.process_time() + (_cpu_s(proc.pid) if proc else 0.0)
        t0 = time.perf_counter()
        for k in range(n):
            pub.publish(joint_state(k, ('x',), (float(k),)))
            while len(got) <= k:
                ex.spin_once(timeout_sec=1.0)
        rate = n / (time.perf_counter() - t0)
        cpu = time.process_time() + (_cpu_s(proc.pid) if proc else 0.0) - cpu0
        CPU_PER_RT[(kind, separate)] = min(CPU_PER_RT.get((kind, separate), 1.0), cpu / n)
        return rate
    finally:
        if proc:
            proc.terminate()
            proc.wait(10)
        if kind == 'bare':
            ex.close()
        else:
            ex.shutdown()
        rclpy.try_shutdown(context=ctx)


def lockstep(steps, processes, kind, record=False):
    """Closed-loop lockstep steps per second of the five-node graph (PI + compensator).

    record=True: with the recorder of an experiment (experiment.run's arrangement).
    """
    f = 10.0
    with executor_choice(kind):
        params = graph_parameters({
            'reference_generator': {'frequency_hz': f, 'cycles': 1000},
            'hysteresis_analyzer': {'period_s': 1.0 / f}}, 10000.0,
            listeners=2 if record else 1, reference_listeners=1 if record else 0)
        client = Client('bench_runner')
        graph = Graph(params, processes=processes)
        rec = Client('bench_recorder') if record else None
        tmp = tempfile.TemporaryDirectory(prefix='pfr_bench_graph_')
        recorder = thread = None
        try:
            graph.start()
            col = Collector(client, '', ('measurement',), raw=True)     # as experiment.run
            client.wait_for_graph(graph, 60.0)
            if record:
                from piezo_flapper_ros.bag.recorder import BagRecorder
                recorder = BagRecorder(rec.node, os.path.join(tmp.name, 'bag'),
                                       run_info={'bench': 'bench_graph'}, parameters={})
                thread = threading.Thread(target=_spin_quietly, args=(rec.executor,),
                                          daemon=True)
                thread.start()
                if not client.spin_until(lambda: all(s.get_publisher_count() > 0
                                                     for s in recorder._subs), 30.0):
                    raise TimeoutError('the recorder did not meet the publishers')
            pids = {name: p.pid for name, p in graph.procs.items()}
            cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
            own0 = time.process_time()
            t0 = time.perf_counter()
            run_lockstep(client, graph, steps * 100_000, col, 600.0)
            rate = steps / (time.perf_counter() - t0)
            # Where the CPU goes, per step: each node process, and this one (the runner,
            # plus the composed nodes or the recorder when they live here).
            cpu = {name: (_cpu_s(pid) - cpu0[name]) / steps for name, pid in pids.items()}
            cpu['this process'] = (time.process_time() - own0) / steps
            old = CPU_PER_STEP.get((kind, processes, record))
            if old is None or sum(cpu.values()) < sum(old.values()):
                CPU_PER_STEP[(kind, processes, record)] = cpu
            return rate
        finally:
            graph.stop()
            if rec is not None:
                rec.executor.shutdown(timeout_sec=5.0)
                if thread is not None:
                    thread.join(5.0)
                if recorder is not None:
                    recorder.close()
                rec.close()
            client.close()
            tmp.cleanup()


CPU_PER_STEP = {}
CPU_PER_RT = {}


def _cpu_s(pid):
    """User + system CPU seconds of a process (Linux /proc), all its threads."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _spin_quietly(executor):
    try:
        executor.spin()
    except Exception:   # noqa: BLE001 - shutdown races end the thread quietly
        pass


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--pings', type=int, default=3000)
    ap.add_argument('--rounds', type=int, default=3, help='ping-pong rounds (best kept)')
    ap.add_argument('--lockstep-rounds', type=int, default=2,
                    help='lockstep rounds (best kept)')
    ap.add_argument('--json', default='', help='write the figures here')
    ap.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--bare', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        return echo_main(args.bare)
    os.environ.setdefault('ROS_DOMAIN_ID', '91')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    rows = {}

    def measure(key, fn, *a):
        rows[key] = fn(*a)
        print(f'  {key:48s} {rows[key]:9.0f}', flush=True)

    print(f'{args.pings} round trips (best of {args.rounds}, interleaved), {args.steps} '
          'lockstep steps (JointState, reliable)')
    for separate in (False, True):
        where = '2 processes' if separate else '1 process'
        best = {}
        for _ in range(args.rounds):
            # Interleaved, best of a few: the other tenants' load comes and goes within
            # seconds, and a ping-pong takes about one.
            for kind in ('bare', *EXECUTORS):
                best[kind] = max(best.get(kind, 0.0), ping_pong(args.pings, separate, kind))
        for kind in ('bare', *EXECUTORS):
            measure(f'ping-pong {kind}, {where} (rt/s)', lambda v: v, best[kind])
    loops = [(kind, processes, False) for processes in (False, True) for kind in EXECUTORS]
    loops += [('lean', False, True), ('lean', True, True)]
    best = {}
    for _ in range(args.lockstep_rounds):
        for key in loops:
            kind, processes, record = key
            best[key] = max(best.get(key, 0.0), lockstep(args.steps, processes, kind, record))
    for (kind, processes, record), v in best.items():
        measure(f'lockstep {kind}, {"5 processes" if processes else "composed"}'
                + (' + recorder' if record else '') + ' (steps/s)', lambda x: x, v)
    bare1 = rows['ping-pong bare, 1 process (rt/s)']
    bare2 = rows['ping-pong bare, 2 processes (rt/s)']
    ratios = {}
    for kind in EXECUTORS:
        ratios[f'{kind} ping-pong / bare, 1 process'] = \
            rows[f'ping-pong {kind}, 1 process (rt/s)'] / bare1
        ratios[f'{kind} ping-pong / bare, 2 processes'] = \
            rows[f'ping-pong {kind}, 2 processes (rt/s)'] / bare2
        ratios[f'{kind} composed lockstep / bare 1-process (goal >= 0.5)'] = \
            rows[f'lockstep {kind}, composed (steps/s)'] / bare1
        ratios[f'{kind} process lockstep / bare 2-process (goal >= 0.5)'] = \
            rows[f'lockstep {kind}, 5 processes (steps/s)'] / bare2
    ratios['lean composed + recorder / without (goal >= 0.8)'] = \
        rows['lockstep lean, composed + recorder (steps/s)'] / \
        rows['lockstep lean, composed (steps/s)']
    ratios['lean processes + recorder / without (goal >= 0.8)'] = \
        rows['lockstep lean, 5 processes + recorder (steps/s)'] / \
        rows['lockstep lean, 5 processes (steps/s)']
    ratios['lean / single, composed lockstep'] = \
        rows['lockstep lean, composed (steps/s)'] / rows['lockstep single, composed (steps/s)']
    ratios['lean / single, process lockstep'] = \
        rows['lockstep lean, 5 processes (steps/s)'] / \
        rows['lockstep single, 5 processes (steps/s)']
    print('ratios (same run):')
    for k, v in ratios.items():
        print(f'  {k:60s} {v:6.2f}')
    print('CPU per ping-pong round trip (us, both sides; least of the rounds):')
    for (kind, separate), v in CPU_PER_RT.items():
        print(f'  {kind}, {"2 processes" if separate else "1 process"}: {v * 1e6:.0f}')
    print('CPU per lockstep step (us), by process (least of the rounds):')
    for (kind, processes, record), cpu in CPU_PER_STEP.items():
        label = f'{kind}, {"5 processes" if processes else "composed"}' + \
            (' + recorder' if record else '')
        print(f'  {label:34s} ' + ', '.join(f'{k} {v * 1e6:.0f}' for k, v in cpu.items())
              + f'; total {sum(cpu.values()) * 1e6:.0f}')
    # The same goals in CPU: a step may cost at most twice a bare round trip's CPU
    # (2 hops per step); less sensitive to the other tenants than the rates.
    cpu_ratios = {}
    for kind in EXECUTORS:
        for processes, separate in ((False, False), (True, True)):
            step = CPU_PER_STEP.get((kind, processes, False))
            if step:
                cpu_ratios[f'{kind} {"processes" if processes else "composed"}: bare rt CPU'
                           ' / step CPU (goal >= 0.5)'] = \
                    CPU_PER_RT[('bare', separate)] / sum(step.values())
    print('ratios in CPU (same run):')
    for k, v in cpu_ratios.items():
        print(f'  {k:60s} {v:6.2f}')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'rows': rows, 'ratios': ratios, 'cpu_ratios': cpu_ratios,
                       'cpu_per_rt_s': {repr(k): v for k, v in CPU_PER_RT.items()},
                       'cpu_per_step_s': {repr(k): v for k, v in CPU_PER_STEP.items()}},
                      f, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())

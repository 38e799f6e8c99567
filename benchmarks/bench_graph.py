"""Lockstep closed-loop steps per second, composed and multi-process, next to a ping-pong.

    python benchmarks/bench_graph.py [--steps 3000] [--pings 3000]

A lockstep step needs two hops (plant → controller → plant), so the goal is at least half
the ping-pong round-trip rate measured in the same run with the same executor and message
type (sensor_msgs/JointState, reliable). Prints a table and the ratios; not a test.
"""

import argparse
import os
import subprocess
import sys
import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from piezo_flapper_ros.graph import (Client, Collector, Graph, graph_parameters,  # noqa: E402
                                     run_lockstep)
from piezo_flapper_ros.nodes.common import (joint_state, lockstep_publisher,  # noqa: E402
                                            lockstep_subscription, make_executor)


def _echo_node(ctx):
    node = rclpy.create_node('bench_echo', context=ctx)
    pub = lockstep_publisher(node, JointState, 'pong')
    lockstep_subscription(node, JointState, 'ping', pub.publish)
    return node


def echo_main():
    """Run the echo side of the ping-pong in its own process."""
    rclpy.init()
    node = _echo_node(None)
    ex = make_executor()
    ex.add_node(node)
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass        # proc.terminate(): rclpy's SIGTERM handler shuts the context down
    finally:
        rclpy.try_shutdown()


def ping_pong(n, separate):
    """Round trips per second between two nodes (one process, or two)."""
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_ping', context=ctx)
    pub = lockstep_publisher(node, JointState, 'ping')
    got = []
    lockstep_subscription(node, JointState, 'pong', lambda m: got.append(1))
    ex = make_executor(ctx)
    ex.add_node(node)
    proc = thread = None
    if separate:
        proc = subprocess.Popen([sys.executable, __file__, '--echo'],
                                env=dict(os.environ, PYTHONPATH=ROOT))
    else:
        ctx2 = Context()
        rclpy.init(context=ctx2)
        echo = _echo_node(ctx2)
        ex2 = make_executor(ctx2)
        ex2.add_node(echo)
        thread = threading.Thread(target=ex2.spin, daemon=True)
        thread.start()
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
        t0 = time.perf_counter()
        for k in range(n):
            pub.publish(joint_state(k, ('x',), (float(k),)))
            while len(got) <= k:
                ex.spin_once(timeout_sec=1.0)
        return n / (time.perf_counter() - t0)
    finally:
        if proc:
            proc.terminate()
            proc.wait(10)
        else:
            ex2.shutdown()
            rclpy.try_shutdown(context=ctx2)
        rclpy.try_shutdown(context=ctx)


def lockstep(steps, processes, rate=10000.0):
    """Closed-loop lockstep steps per second of the five-node graph (PI + compensator)."""
    f = 10.0
    params = graph_parameters({
        'reference_generator': {'frequency_hz': f, 'cycles': 1000},
        'hysteresis_analyzer': {'period_s': 1.0 / f}}, rate)
    client = Client('bench_runner')
    graph = Graph(params, processes=processes)
    try:
        graph.start()
        col = Collector(client, '', ('measurement',))
        client.wait_for_graph(graph, 60.0)
        t0 = time.perf_counter()
        run_lockstep(client, graph, steps * int(round(1e9 / rate)), col, 600.0)
        return steps / (time.perf_counter() - t0)
    finally:
        graph.stop()
        client.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--pings', type=int, default=3000)
    ap.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        return echo_main()
    os.environ.setdefault('ROS_DOMAIN_ID', '91')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    executor = os.environ.get('PFR_EXECUTOR', 'single')
    rows = {
        'ping-pong, 1 process (rt/s)': ping_pong(args.pings, False),
        'ping-pong, 2 processes (rt/s)': ping_pong(args.pings, True),
        'lockstep, 5 nodes composed (steps/s)': lockstep(args.steps, False),
        'lockstep, 5 processes (steps/s)': lockstep(args.steps, True),
    }
    print(f'executor: {executor}; {args.pings} round trips, {args.steps} lockstep steps')
    for k, v in rows.items():
        print(f'  {k:40s} {v:9.0f}')
    r1 = rows['lockstep, 5 nodes composed (steps/s)'] / rows['ping-pong, 1 process (rt/s)']
    r2 = rows['lockstep, 5 processes (steps/s)'] / rows['ping-pong, 2 processes (rt/s)']
    print(f'  ratio composed lockstep / 1-process ping-pong   {r1:.2f} (goal >= 0.5)')
    print(f'  ratio process lockstep / 2-process ping-pong    {r2:.2f} (goal >= 0.5)')
    return 0


if __name__ == '__main__':
    sys.exit(main())

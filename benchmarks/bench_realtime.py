"""Timing of the real-time loops on this machine, each executor, 500 Hz to 2 kHz, one run.

    python benchmarks/bench_realtime.py [--seconds 3] [--rates 500,1000,2000]
                                        [--executors lean,single] [--loops bridge,graph]
                                        [--analyzer] [--rt-priority 20] [--json out.json]

Two loops, each with each executor (PFR_EXECUTOR, ros/executor.py) at each rate:

- graph: the five nodes with plant_simulator in real time (time_mode realtime), composed
  and as processes, the Table 16 1 Hz PI + feedforward point; figures from the plant's
  own counters: commands in time / control steps (a missed tick counts as not in time;
  issue 20's goal at 1 kHz: >= 99 %), and in time / judged samples;
- bridge: the target emulator (bridge.target, with per-tick records), hardware_bridge,
  reference_generator and pi_controller (+ the hysteresis_analyzer with --analyzer),
  each its own process over loopback, the Table 16 1 Hz PI point (goals: >= 99.9 % in
  time at 1 kHz, >= 99 % at 2 kHz), reported from the emulator's own records (its
  clock, no clock sync needed):

- achieved rate: streamed samples / (last tick time − first tick time), and the tick
  interval percentiles (the emulator's loop jitter);
- the share of samples whose command arrived in time (answering the previous sample
  before the next tick: the loop's deadline is one period);
- command latency percentiles: sample sent → its command received at the target, i.e.
  UDP → bridge → DDS → controller → DDS → bridge → UDP;
- the bridge's own counters (lost/late samples, one-way transit jitter) from its last
  diagnostics message.

The machine is shared: run it a few times; each run prints its own figures.
~3 minutes with the defaults.
"""

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
sys.path.insert(0, ROOT)

from piezo_flapper_ros.core import thesis  # noqa: E402

QUANTILES = (50, 90, 99, 99.9)


def _env():
    env = dict(os.environ)
    env['PYTHONPATH'] = os.path.abspath(ROOT) + os.pathsep + env.get('PYTHONPATH', '')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return env


RT_PRIORITY = [0]   # set from --rt-priority


def _popen(cmd, **kw):
    if RT_PRIORITY[0] > 0:
        # SCHED_FIFO for every loop process, all at one priority (root or CAP_SYS_NICE):
        # what a real-time host would do; compare with the time-sharing run.
        cmd = ['chrt', '-f', str(RT_PRIORITY[0]), *cmd]
    return subprocess.Popen(cmd, env=_env(), start_new_session=True, **kw)


def _node(name, params, tmp):
    import yaml
    pfile = os.path.join(tmp, f'{name}.yaml')
    with open(pfile, 'w') as f:
        yaml.safe_dump({f'/{name}': {'ros__parameters': params}}, f)
    log = open(os.path.join(tmp, f'{name}.log'), 'w')
    return _popen([sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}', '--ros-args',
                   '--params-file', pfile], stdout=log, stderr=log)


def _stop(p, timeout=10.0):
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _cpu_s(pid):
    """User + system CPU seconds of a process (Linux /proc), all its threads."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _percentiles(values_s):
    if len(values_s) == 0:
        return {f'p{q}': float('nan') for q in QUANTILES} | {'max': float('nan')}
    a = np.asarray(values_s, dtype=float)
    out = {f'p{q}': float(np.percentile(a, q)) for q in QUANTILES}
    out['max'] = float(a.max())
    return out


def run(seconds, rate, analyzer, tmp):
    """Run the loop once; return the figures as a dict."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from piezo_flapper_ros.ros.node_runner import make_executor

    stats = os.path.join(tmp, 'target_stats.json')
    key_file = os.path.join(tmp, 'bridge.key')      # protocol version 2: a shared key
    if not os.path.exists(key_file):
        from piezo_flapper_ros.bridge.keys import write_key_file
        write_key_file(key_file)
    target = _popen([sys.executable, '-m', 'piezo_flapper_ros.cli.target_emulator', '--port', '0',
                     '--key-file', key_file,
                     '--rate', str(rate), '--stats', stats, '--record-ticks'],
                    stdout=subprocess.PIPE, text=True)
    procs = [target]
    ready, _, _ = select.select([target.stdout], [], [], 30.0)
    line = target.stdout.readline() if ready else ''
    if 'listening on' not in line:
        raise RuntimeError(f'emulator did not start: {line!r}')
    port = int(line.split(':')[1].split()[0])
    stroke = thesis.CLOSED_LOOP_STROKE_M
    listeners = 3 if analyzer else 2
    nodes = {
        'hardware_bridge': {'target_port': port, 'key_file': key_file,
                            'control_rate_hz': rate, 'running': False,
                            'min_subscribers': listeners, 'estop_min_m': -20e-6,
                            'estop_max_m': 20e-6},
        'reference_generator': {'kind': 'sine', 'amplitude': stroke / 2,
                                'offset': stroke / 2, 'frequency_hz': 1.0,
                                'cycles': int(seconds) + 2, 'control_rate_hz': rate,
                                'use_sim_time': False},
        # ki for 1 kHz (test_hardware_bridge.py): the 10 kHz default is unstable there.
        'pi_controller': {'mode': 'pi', 'ki': 1.0e9, 'control_rate_hz': rate,
                          'use_sim_time': False},
    }
    if analyzer:
        nodes['hysteresis_analyzer'] = {'period_s': 1.0, 'sample_rate_hz': 0.0,
                                        'use_sim_time': False}
    procs += [_node(name, p, tmp) for name, p in nodes.items()]
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0')))
    node = rclpy.create_node('bench_realtime', context=ctx)
    ex = make_executor(ctx)
    ex.add_node(node)
    last = {}

    def on_diag(msg):
        for st in msg.status:
            if st.name == '/hardware_bridge':
                last.clear()
                last.update({kv.key: kv.value for kv in st.values})
                last['message'] = st.message

    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)

    def spin_until(pred, timeout):
        end = time.monotonic() + timeout
        while not pred() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.02)
        return pred()

    try:
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        if not spin_until(lambda: node.count_subscribers('/measurement') >= listeners
                          and node.count_publishers('/drive') >= 1, 60.0):
            raise RuntimeError('graph did not come up within 60 s')
        cli = node.create_client(SetParameters, '/hardware_bridge/set_parameters')
        if not spin_until(cli.service_is_ready, 30.0):
            raise RuntimeError('hardware_bridge parameter service missing')
        req = SetParameters.Request()
        req.parameters = [Parameter('running', value=True).to_parameter_msg()]
        fut = cli.call_async(req)
        spin_until(fut.done, 10.0)
        cpu0 = {p.pid: _cpu_s(p.pid) for p in procs}
        w0 = time.monotonic()
        spin_until(lambda: False, seconds)
        wall = time.monotonic() - w0
        cpu = {name: (_cpu_s(p.pid) - cpu0[p.pid]) / wall
               for name, p in zip(['target_emulator', *nodes], procs)}
        fut = cli.call_async(SetParameters.Request(parameters=[
            Parameter('running', value=False).to_parameter_msg()]))
        spin_until(fut.done, 10.0)
        spin_until(lambda: False, 0.3)
    finally:
        for p in procs[1:]:
            _stop(p)
        _stop(target)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    with open(stats) as f:
        s = json.load(f)
    ticks = np.array(s['ticks'], dtype=float).reshape(-1, 5)
    if ticks.shape[0] < 3:
        raise RuntimeError('the emulator streamed fewer than 3 samples')
    t = ticks[:, 1] * 1e-9
    intervals = np.diff(t)
    c = s['counts']
    return {
        'rt_priority': RT_PRIORITY[0],
        'rate_hz': rate,
        'seconds': seconds,
        'samples': int(ticks.shape[0]),
        'achieved_rate_hz': float((ticks.shape[0] - 1) / (t[-1] - t[0])),
        'tick_interval_s': _percentiles(intervals),
        'on_time_share': float(ticks[1:, 2].mean()),
        'command_latency_s': _percentiles(np.array(s['command_latencies_ns']) * 1e-9),
        'target_overruns': c['overruns'],
        'cpu_share': cpu,
        'bridge': {k: last.get(k) for k in ('steps', 'late_commands', 'lost_samples',
                                            'late_samples', 'transit_jitter_p50_s',
                                            'transit_jitter_p99_s', 'message')},
    }


def run_graph(seconds, rate, processes):
    """Run the five nodes in real time (plant_simulator clock); return its counters."""
    from diagnostic_msgs.msg import DiagnosticArray
    from piezo_flapper_ros.runner.graph import Client, Graph, graph_parameters
    from piezo_flapper_ros.schema.pi_controller import REALTIME_GAINS
    stroke = thesis.CLOSED_LOOP_STROKE_M
    gains = REALTIME_GAINS[500.0 if rate <= 500.0 else 1000.0]
    params = graph_parameters({
        'reference_generator': {'kind': 'sine', 'amplitude': stroke / 2,
                                'offset': stroke / 2, 'frequency_hz': 1.0,
                                'cycles': int(seconds) + 2},
        'pi_controller': {'mode': 'pi_feedforward', **gains},
        'hysteresis_analyzer': {'period_s': 1.0, 'sample_rate_hz': 0.0},
        # 20 kHz internal steps, as test/test_realtime.py (the integration is on the
        # loop's critical path; the figure is the same as at 100 kHz).
        'plant_simulator': {'duration_s': seconds, 'internal_rate_hz': 20000.0},
    }, rate, 'realtime', listeners=0)
    client = Client('bench_realtime')
    graph = Graph(params, processes=processes)
    last = {}

    def on_diag(msg):
        for st in msg.status:
            if st.name == '/plant_simulator':
                last.clear()
                last.update({kv.key: kv.value for kv in st.values})

    interval = sys.getswitchinterval()
    if not processes:
        sys.setswitchinterval(1e-4)     # as test_realtime: the runner hands the GIL fast
    try:
        graph.start()
        pids = [p.pid for p in graph.procs.values()] or [os.getpid()]
        if RT_PRIORITY[0] > 0:
            for pid in pids:
                subprocess.run(['chrt', '-a', '-f', '-p', str(RT_PRIORITY[0]), str(pid)],
                               capture_output=True, timeout=10, check=False)
        client.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 100)
        client.wait_for_graph(graph, 60.0)
        ok = client.set_parameters('/plant_simulator', {'running': True})
        if not ok[0][0]:
            raise RuntimeError(f'could not start the plant: {ok[0][1]}')
        steps = int(round(seconds * rate))
        cpu0 = {pid: _cpu_s(pid) for pid in pids}
        w0 = time.monotonic()
        if not client.spin_until(lambda: int(last.get('steps', -1)) >= steps, seconds + 90):
            raise RuntimeError(f'run did not finish: {last}')
        wall = time.monotonic() - w0
        cpu = sum(_cpu_s(pid) - cpu0[pid] for pid in pids) / wall
    finally:
        if not processes and RT_PRIORITY[0] > 0:
            subprocess.run(['chrt', '-a', '-o', '-p', '0', str(os.getpid())],
                           capture_output=True, timeout=10, check=False)
        sys.setswitchinterval(interval)
        graph.stop()
        client.close()
    c = {k: int(last[k]) for k in ('steps', 'samples', 'missed_ticks', 'in_time_commands',
                                   'late_commands')}
    return {'loop': 'graph processes' if processes else 'graph composed', 'rate_hz': rate,
            'in_time_share': c['in_time_commands'] / c['steps'],
            'in_time_of_judged': c['in_time_commands'] / max(1, c['samples'] - 1),
            'counts': c, 'latency_p50_s': float(last.get('latency_p50_s', 'nan')),
            'latency_p99_s': float(last.get('latency_p99_s', 'nan')), 'cpu_cores': cpu}


def report(r):
    def row(name, d):
        return (f'| {name} | ' + ' | '.join(f'{d[f"p{q}"] * 1e3:.3f}' for q in QUANTILES)
                + f' | {d["max"] * 1e3:.3f} |')
    print(f'\n{r["samples"]} samples at {r["rate_hz"]:g} Hz asked: achieved '
          f'{r["achieved_rate_hz"]:.1f} Hz; commands in time: {100 * r["on_time_share"]:.2f} %; '
          f'target overruns: {r["target_overruns"]}\n')
    print('| ms | ' + ' | '.join(f'p{q}' for q in QUANTILES) + ' | max |')
    print('|---|' + '---|' * (len(QUANTILES) + 1))
    print(row('tick interval', r['tick_interval_s']))
    print(row('command latency', r['command_latency_s']))
    print('\nCPU share of one core during the run: ' + ', '.join(
        f'{k} {100 * v:.0f} %' for k, v in r['cpu_share'].items()))
    print(f'bridge: {r["bridge"]}')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=3.0)
    ap.add_argument('--rates', default='500,1000,2000', help='Hz, comma-separated')
    ap.add_argument('--executors', default='lean,single', help='PFR_EXECUTOR values')
    ap.add_argument('--loops', default='bridge,graph',
                    help='bridge (emulator + hardware_bridge), graph (five nodes)')
    ap.add_argument('--analyzer', action='store_true', help='run the hysteresis_analyzer too')
    ap.add_argument('--rt-priority', type=int, default=0,
                    help='run every loop process under SCHED_FIFO at this priority')
    ap.add_argument('--verbose', action='store_true', help='print each bridge run in full')
    ap.add_argument('--json', default='', help='write the figures here')
    args = ap.parse_args(argv)
    RT_PRIORITY[0] = args.rt_priority
    rates = [float(x) for x in args.rates.split(',')]
    loops = args.loops.split(',')
    results = []
    print('| loop | executor | rate Hz | in time % | detail |')
    print('|---|---|---|---|---|')
    for executor in args.executors.split(','):
        os.environ['PFR_EXECUTOR'] = executor
        for rate in rates:
            if 'bridge' in loops:
                with tempfile.TemporaryDirectory(prefix='pfr_bench_rt_') as tmp:
                    r = run(args.seconds, rate, args.analyzer, tmp)
                r.update(loop='bridge', executor=executor)
                results.append(r)
                lat = r['command_latency_s']
                print(f'| bridge | {executor} | {rate:g} | {100 * r["on_time_share"]:.2f} | '
                      f'achieved {r["achieved_rate_hz"]:.1f} Hz, latency p50/p99 '
                      f'{lat["p50"] * 1e3:.2f}/{lat["p99"] * 1e3:.2f} ms, CPU '
                      f'{sum(r["cpu_share"].values()):.2f} cores |', flush=True)
                if args.verbose:
                    report(r)
            if 'graph' in loops:
                for processes in (False, True):
                    r = run_graph(args.seconds, rate, processes)
                    r['executor'] = executor
                    results.append(r)
                    c = r['counts']
                    print(f'| {r["loop"]} | {executor} | {rate:g} | '
                          f'{100 * r["in_time_share"]:.2f} | {c["missed_ticks"]} missed '
                          f'ticks of {c["steps"]}, {100 * r["in_time_of_judged"]:.2f} % of '
                          f'judged, latency p50/p99 {r["latency_p50_s"] * 1e3:.2f}/'
                          f'{r["latency_p99_s"] * 1e3:.2f} ms, CPU {r["cpu_cores"]:.2f} '
                          'cores |', flush=True)
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())

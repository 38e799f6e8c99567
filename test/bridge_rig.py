"""The hardware-bridge test rig: the target emulator, the bridge and a control loop as processes.

Shared by test_hardware_bridge.py (the side-by-side Table 16 point),
test_hardware_bridge_faults.py and test_bridge_adversarial.py; not a test module. Loop
rates, gains and SCHED_FIFO priorities are test_hardware_bridge.py's (its docstring).
"""

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import yaml

from piezo_flapper_ros.bridge.keys import write_key_file
from piezo_flapper_ros.bridge.safety import START_GRACE_S
from piezo_flapper_ros.runner.children import die_with_parent
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.runner.graph import Client, Collector, Graph
from piezo_flapper_ros.schema import pi_controller, reference_generator
from piezo_flapper_ros.schema.timing import stamp_to_ns
from piezo_flapper_ros.schema.pi_controller import REALTIME_GAINS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RATE = 500.0           # Hz, module docstring
DT_NS = 2_000_000
DT = DT_NS * 1e-9
F = 1.0                # Hz, Table 16's middle point
STROKE = thesis.CLOSED_LOOP_STROKE_M
GAINS = REALTIME_GAINS[RATE]
CYCLES = 4
# The settle period before the sine (reference_generator and analyzer start_s): the
# graph's first round trips lag (measured here: 50-276 ms on a cold graph) while the
# reference holds 0 m, so the PI winds up nothing and cycle 0 is a Table 16 cycle too.
# As long as the bridge's start grace, so that the watchdog guards the whole sine.
START_S = START_GRACE_S
START_N = int(round(START_S * RATE))
PERIOD_N = int(round(RATE / F))


def spec_default(specs, name):
    return next(p.default for p in specs if p.name == name)


# The nodes' defaults the core replay of a run follows (_core_loop).
JOIN_RAMP_S = spec_default(pi_controller.SPECS, 'join_ramp_s')
LOOKAHEAD = spec_default(reference_generator.SPECS, 'lookahead_steps')
# The plant model's internal rate, plant_simulator's and the emulator's alike: its
# integration is on the loop's critical path (test_realtime.py: the figure moves by
# 1e-4 points from 100 kHz).
INTERNAL_RATE_HZ = 20000.0
# SCHED_FIFO priorities of the target, the plant (bridge or plant_simulator) and the other
# nodes (0: normal scheduling); see realtime_nodes. Measured here under a load average of 5-6:
# 8 % of commands in time with none, 22 % with 30/20/10, 40-63 % with 30/20/20 at 1 kHz
# (a bridge above the controller preempts the very process it waits for).
TARGET_PRIO, PLANT_PRIO, NODE_PRIO = (
    int(x) for x in os.environ.get('PFR_TEST_RT_PRIORITIES', '30,20,20').split(','))


def process_env():
    env = dict(os.environ)
    env['PYTHONPATH'] = ROOT + os.pathsep + env.get('PYTHONPATH', '')
    return env


def start_process(cmd, **kw):
    return subprocess.Popen(die_with_parent(cmd), env=process_env(), start_new_session=True, **kw)


def stop_process(proc, timeout=10.0):
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def key_file_for(tmp_path):
    """Return the key file the test's target and bridge share (protocol version 2), made once."""
    path = tmp_path / 'bridge.key'
    if not path.exists():
        write_key_file(path)
    return path


class Target:
    """The emulator as a plain (non-ROS) process; the port is read from its first line."""

    def __init__(self, tmp_path, *args, port=0, name='target'):
        self.stats_path = tmp_path / f'{name}_stats.json'
        cmd = [sys.executable, '-m', 'piezo_flapper_ros.cli.target_emulator', '--port', str(port),
               '--rate', str(RATE), '--internal-rate', str(INTERNAL_RATE_HZ),
               '--stats', str(self.stats_path), '--key-file', str(key_file_for(tmp_path)), *args]
        self.proc = start_process(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        line = self.proc.stdout.readline() if ready else ''
        assert 'listening on' in line, f'emulator did not start: {line!r}'
        self.port = int(line.split(':')[1].split()[0])

    def stop(self):
        stop_process(self.proc)

    def kill(self):
        self.proc.kill()
        self.proc.wait()

    def stats(self):
        import json
        with open(self.stats_path) as f:
            return json.load(f)


def bridge_params(port, **over):
    # The default e-stop window (Table 5's stroke + Table 7's overshoot) throughout.
    p = {'target_port': port, 'control_rate_hz': RATE, 'running': False,
         'min_subscribers': 4, 'diagnostics_period_s': 0.05}
    p.update(over)
    return p


class Bridge:
    """hardware_bridge as its own process, parameters from a YAML file."""

    def __init__(self, tmp_path, params, name='hardware_bridge', log=True):
        params = {'key_file': str(key_file_for(tmp_path)), **params}
        pfile = tmp_path / f'{name}.yaml'
        with open(pfile, 'w') as f:
            yaml.safe_dump({f'/{name}': {'ros__parameters': params}}, f)
        self.log_path = tmp_path / f'{name}.log'
        self._log = open(self.log_path, 'w') if log else subprocess.DEVNULL
        cmd = [sys.executable, '-m', 'piezo_flapper_ros.nodes.hardware_bridge', '--ros-args',
               '--params-file', str(pfile)]
        self.proc = start_process(cmd, stdout=self._log, stderr=self._log)

    def stop(self):
        stop_process(self.proc)


class Diagnostics:
    """Keep the bridge's diagnostics as {key: value} dicts, in arrival order."""

    def __init__(self, client, name='/hardware_bridge'):
        self.name = name
        self.statuses = []
        client.node.create_subscription(DiagnosticArray, '/diagnostics', self._on, 100)

    def _on(self, msg):
        for st in msg.status:
            if st.name == self.name:
                d = {kv.key: kv.value for kv in st.values}
                d['_level'] = int.from_bytes(st.level, 'little') if isinstance(
                    st.level, bytes) else int(st.level)
                d['_message'] = st.message
                d['_t'] = time.monotonic()
                d['_stamp_ns'] = stamp_to_ns(msg.header.stamp)
                self.statuses.append(d)

    @property
    def last(self):
        return self.statuses[-1] if self.statuses else {}

    def count(self, key):
        return int(self.last.get(key, -1))


def realtime_nodes(graph, priority=None, names=None):
    """Run the graph's node processes under SCHED_FIFO too, below the target.

    The loop's deadline is one period across four or five processes; under time sharing
    on a busy 2-core machine a node that loses the CPU for tens of ms makes a burst of
    late commands. Refused without root: the run goes on under normal scheduling.
    """
    priority = NODE_PRIO if priority is None else priority
    for name, p in graph.procs.items():
        if priority > 0 and (names is None or name in names):
            subprocess.run(['chrt', '-a', '-f', '-p', str(priority), str(p.pid)],
                           capture_output=True, timeout=10, check=False)


def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(('127.0.0.1', 0))
    port = s.getsockname()[1]
    s.close()
    return port


def controller_params(peak=STROKE):
    """reference_generator + pi_controller (PI alone): a 0-peak sine at 1 Hz, 20 cycles."""
    return {
        'reference_generator': {'kind': 'sine', 'amplitude': peak / 2, 'offset': peak / 2,
                                'frequency_hz': F, 'cycles': 20, 'control_rate_hz': RATE,
                                'use_sim_time': False},
        'pi_controller': {'mode': 'pi', **GAINS, 'control_rate_hz': RATE,
                          'use_sim_time': False},
    }


class Loop:
    """Emulator + bridge (+ reference_generator and pi_controller processes) + a client."""

    def __init__(self, tmp_path, target_args=(), bridge=None, controller=False, port=0,
                 bag_topics=None, collect=('measurement',), peak=STROKE):
        self.tmp_path = tmp_path
        self.client = Client()
        self.target = Target(tmp_path, '--rt-priority', str(TARGET_PRIO), *target_args,
                             port=port)
        listeners = (2 if controller else 0) + (1 if bag_topics else 0) + \
            (1 if 'measurement' in collect else 0)
        params = bridge_params(self.target.port, min_subscribers=listeners,
                               realtime_priority=PLANT_PRIO, **(bridge or {}))
        self.bridge_params = params
        self.bridge = Bridge(tmp_path, params)
        self.graph = None
        if controller:
            self.graph = Graph(controller_params(peak), processes=True,
                               nodes=('reference_generator', 'pi_controller'))
            self.graph.start()
            realtime_nodes(self.graph)
        # Serialised until read (Collector raw): this runner shares the 2 cores.
        self.collector = Collector(self.client, '', collect, raw=True) if collect else None
        self.diag = Diagnostics(self.client)
        assert self.client.spin_until(
            lambda: self.client.node.count_subscribers('/measurement') >= listeners
            - (1 if bag_topics else 0) and self.client.node.count_publishers('/measurement')
            and (not controller or self.client.node.count_publishers('/drive')), 60.0)
        self.bag = None
        if bag_topics:
            from piezo_flapper_ros.bag.recorder import BagRecorder
            self.bag_path = tmp_path / 'bag'
            self.bag = BagRecorder(self.client.node, self.bag_path, topics=bag_topics,
                                   run_info={'test': 'hardware_bridge'}, wait_s=30.0)

    def start(self):
        ok = self.client.set_parameters('/hardware_bridge', {'running': True})
        assert ok[0][0], ok

    def finish(self, timeout=60.0):
        """Stop the stream, then wait until the test process has every sample published.

        The test process runs under normal scheduling beside SCHED_FIFO nodes and lags
        behind them: the count it must reach is the bridge's final `steps`.
        """
        ok = self.client.set_parameters('/hardware_bridge', {'running': False})
        assert ok[0][0], ok
        self.client.spin_until(lambda: False, 0.2)

        def have_all():
            n = len(self.diag.statuses)
            if n < 2 or self.diag.statuses[-2]['samples'] != \
                    self.diag.statuses[-1]['samples']:
                return False
            steps = int(self.diag.last['samples'])
            if self.bag is not None:
                return self.bag.status()['received'].get('/measurement', steps) >= steps
            return len(self.collector.messages.get('measurement', ())) >= steps
        self.wait(have_all, timeout, 'samples not all received')
        if self.bag is not None:
            # Drives of a killed controller cannot all arrive: wait until they stop.
            seen = [-1, time.monotonic()]

            def settled():
                n = self.bag.status()['received'].get('/drive', 0)
                if n != seen[0]:
                    seen[:] = [n, time.monotonic()]
                return time.monotonic() - seen[1] > 0.5
            self.wait(settled, timeout, 'drives still arriving')

    def wait(self, predicate, timeout, what):
        assert self.client.spin_until(predicate, timeout), \
            f'{what} within {timeout} s; last diagnostics {self.diag.last}'

    def close(self):
        # Every step runs even if one before it failed or timed out: a SCHED_FIFO process
        # left running would slow every later real-time test (ExitStack: last in, first run).
        with contextlib.ExitStack() as stack:
            stack.callback(self.client.close)
            stack.callback(self.target.stop)
            stack.callback(self.bridge.stop)
            if self.graph is not None:
                stack.callback(self.graph.stop)
            if self.bag is not None:
                bag, self.bag = self.bag, None
                stack.callback(bag.close)


def measurements_from_bag(path):
    """Measurement {stamp, laser, v}, drive {stamp, v} (numpy, stamps int64 ns), diagnostics."""
    from piezo_flapper_ros.bag.reader import decode_joint_state, open_bag
    meas, drives, diags = [], [], []
    with open_bag(path) as bag:
        for topic, msgtype, t_ns, raw in bag.messages():
            if topic == '/measurement':
                stamp, _, pos, eff = decode_joint_state(raw)
                meas.append((stamp, pos[1], eff[0]))
            elif topic == '/drive':
                stamp, _, _, eff = decode_joint_state(raw)
                drives.append((stamp, eff[0]))
            elif topic == '/diagnostics':
                for st in bag.deserialize(raw, msgtype).status:
                    if st.name == '/hardware_bridge':
                        diags.append((t_ns, int(st.level), st.message,
                                      {kv.key: kv.value for kv in st.values}))
    m = {'stamp': np.array([x[0] for x in meas], dtype=np.int64),
         'laser': np.array([x[1] for x in meas]), 'v': np.array([x[2] for x in meas])}
    d = {'stamp': np.array([x[0] for x in drives], dtype=np.int64),
         'v': np.array([x[1] for x in drives])}
    return m, d, diags


def stamps_of(msgs):
    """Return the header stamps (int64 ns) of JointState messages."""
    return np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)

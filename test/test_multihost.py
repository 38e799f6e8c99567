"""The graph split over two hosts made of network namespaces (docs/multihost.md).

Host A runs plant_simulator and the runner (graph.Client, Collector and a BagRecorder,
so the bag is written where the plant is); host B runs reference_generator,
bouc_wen_compensator, pi_controller and hysteresis_analyzer. Every node is a process
inside its host, started with the environment a user would set on that host
(Host.ros_env): the fixture's ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE and, where
the test says so, ROS_STATIC_PEERS. The hosts reach each other only over their veths to
a bridge in a namespace of its own, so nothing of this leaves the namespaces.

The runner is this file run as a script inside host A (``python test_multihost.py
runner spec.json``); it reports to the test as JSON lines on stdout, each with its
time.monotonic() (one clock for every namespace of the machine). Every wait has a
timeout.
"""

import json
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.loop import simulate
from piezo_flapper_ros.core.signals import make_reference
from netns import Hosts, unavailable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RATE = 10000.0     # Hz, the control rate the default gains are tuned for (docs/model.md)
DT_NS = 100_000
F = 10.0           # Hz, Table 16's fastest point
STROKE = thesis.CLOSED_LOOP_STROKE_M
HOST_A = ('plant_simulator',)
HOST_B = ('reference_generator', 'bouc_wen_compensator', 'pi_controller',
          'hysteresis_analyzer')
# Watchdog settings of the link-cut test: re-send after 0.2 s, fault after 1 s, the 5:1
# ratio plant_simulator's defaults keep (lockstep_watchdog_s description).
LOCKSTEP_TIMEOUT_S = 0.2
WATCHDOG_S = 1.0
SAFE_V = 0.0
# |v_piezo - safe_voltage| below which the stack counts as discharged (1 % of the
# 0..100 V the 15 um stroke needs at 0.6 um/V, Table 12 d).
SAFE_TOL_V = 1.0

_WHY = unavailable() if sys.platform.startswith('linux') else 'not Linux'
pytestmark = pytest.mark.skipif(bool(_WHY), reason=f'no network namespaces here: {_WHY}')


def _params(cycles, plant=None):
    from piezo_flapper_ros.runner.graph import graph_parameters
    node_params = {
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': F, 'cycles': cycles},
        'plant_simulator': {'duration_s': cycles / F, **(plant or {})},
        'hysteresis_analyzer': {'period_s': 1.0 / F},
    }
    # Two listeners on host A: the runner's Collector and its bag recorder (which records
    # `reference` too).
    return graph_parameters(node_params, RATE, listeners=2, reference_listeners=1)


class _Run:
    """One split run: the nodes on hosts A and B, the runner on A, its events in a queue."""

    def __init__(self, a, b, params, domain, tmp_path, end_ns, timeout, marks_ns=(),
                 safe_voltage=SAFE_V, static_peers=False, discovery_range='SUBNET',
                 lease_s=None):
        self.tmp = tmp_path
        self.events = queue.Queue()
        self.seen = {}      # the first event of each name, as the reader got it
        self.log = {}
        self.bag = str(tmp_path / 'bag')
        env = {}
        for host, other in ((a, b), (b, a)):
            e = host.ros_env(domain, discovery_range, [other] if static_peers else ())
            e['PYTHONPATH'] = ROOT + os.pathsep + e.get('PYTHONPATH', '')
            if lease_s is not None:
                e['FASTDDS_DEFAULT_PROFILES_FILE'] = _lease_profile(tmp_path, lease_s)
            env[host.netns] = e
        import yaml
        for host, names in ((a, HOST_A), (b, HOST_B)):
            for name in names:
                pfile = tmp_path / f'{name}.yaml'
                pfile.write_text(yaml.safe_dump({f'/{name}': {'ros__parameters': params[name]}}))
                self._start(host, name, [sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}',
                                         '--ros-args', '--params-file', str(pfile)],
                            env[host.netns])
        spec = tmp_path / 'runner.json'
        spec.write_text(json.dumps({'params': params, 'bag': self.bag, 'end_ns': end_ns,
                                    'timeout': timeout, 'marks_ns': list(marks_ns),
                                    'safe_voltage': safe_voltage,
                                    'safe_tol_v': SAFE_TOL_V}))
        self.runner = self._start(a, 'runner', [sys.executable, os.path.abspath(__file__),
                                                'runner', str(spec)],
                                  env[a.netns], stdout=subprocess.PIPE)
        threading.Thread(target=self._read, daemon=True).start()

    def _start(self, host, name, argv, env, stdout=None):
        path = self.tmp / f'{name}.log'
        self.log[name] = path
        f = open(path, 'w')
        p = host.popen(argv, env=env, stdout=stdout or f, stderr=f, text=True)
        f.close()
        return p

    def _read(self):
        for line in self.runner.stdout:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            self.seen.setdefault(ev['event'], ev)
            self.events.put(ev)
        self.events.put({'event': 'exit'})

    def expect(self, name, timeout):
        """Return the runner's next event called ``name``; fail on timeout or its exit."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                ev = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f'no {name!r} event from the runner within {timeout} s'
                            + self.tails())
            if ev['event'] == name:
                return ev
            if ev['event'] in ('exit', 'error', 'done'):
                pytest.fail(f'runner ended before {name!r}: {ev}' + self.tails())
            if ev['event'] == 'fault' and name != 'fault':
                pytest.fail(f'unexpected fault before {name!r}: {ev}' + self.tails())

    def finish(self, timeout=30.0):
        """Wait for the runner to close its bag and exit (the nodes are stopped after)."""
        try:
            self.runner.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f'the runner did not exit within {timeout} s' + self.tails())

    def tails(self):
        out = []
        for name, path in self.log.items():
            text = path.read_text() if path.exists() else ''
            out.append(f'\n--- {name} ---\n' + '\n'.join(text.splitlines()[-15:]))
        return ''.join(out)


def _lease_profile(tmp_path, lease_s):
    """A Fast DDS XML profile: every participant's lease `lease_s`, announced 4 times in it."""
    path = tmp_path / 'lease.xml'

    def duration(s):
        sec = int(s)
        return f'<sec>{sec}</sec><nanosec>{int(round((s - sec) * 1e9))}</nanosec>'

    path.write_text(f'''<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="pfr_test_lease" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseDuration>{duration(lease_s)}</leaseDuration>
            <leaseAnnouncement>{duration(lease_s / 4)}</leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
''')
    return str(path)


def _bag_topics(path):
    """Measurements {stamp: (laser, v_piezo)}, plant diagnostics [(stamp, level, msg, values)]."""
    from piezo_flapper_ros.bag.reader import decode_joint_state, open_bag
    meas, diags = {}, []
    with open_bag(path) as bag:
        topics = ['/measurement', '/diagnostics', '/drive']
        for topic, msgtype, _, raw in bag.messages(topics):
            if topic == '/drive':
                # Every drive command that crossed the link: inside the amplifier's
                # window (Section 3.6), before, during and after a cut.
                v = decode_joint_state(raw)[3][0]
                assert -20.0 <= v <= 150.0, v
            elif topic == '/measurement':
                stamp, names, position, effort = decode_joint_state(raw)
                # A re-sent step (lockstep_timeout_s) carries the same sample: keep one.
                meas.setdefault(stamp, (position[names.index('laser')], effort[0]))
            else:
                m = bag.deserialize(raw, msgtype)
                t = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                # The plant's own status (the analyzer publishes on diagnostics too).
                diags += [(t, int(s.level), s.message, {v.key: v.value for v in s.values})
                          for s in m.status if s.name == '/plant_simulator']
    return meas, diags


def test_split_lockstep_run_equals_the_one_host_run(ros_isolation, tmp_path):
    cycles = 1
    steps = int(round(cycles / F * RATE))
    params = _params(cycles)
    t0 = time.monotonic()
    # Multicast discovery only (SUBNET, no static peers): what a user on a switched lab
    # network sets (docs/multihost.md).
    with Hosts(2) as hosts:
        a, b = hosts
        run = _Run(a, b, params, ros_isolation, tmp_path, steps * DT_NS, timeout=120.0)
        started = run.expect('started', 90.0)
        done = run.expect('done', 150.0)
        tx_b = b.counters()['tx_packets']
        run.finish()
    assert hosts.namespaces() == []
    assert run.runner.returncode == 0, run.tails()
    meas, diags = _bag_topics(run.bag)
    stamps = sorted(meas)
    # Every step from t = 0 to the end, once: the lockstep lost nothing across hosts.
    assert stamps == [k * DT_NS for k in range(steps + 1)]
    laser = np.array([meas[k][0] for k in stamps])
    # The same loop in one process (test_graph compares that to a one-host graph run).
    core = simulate(make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2,
                                   frequency_hz=F, cycles=cycles), RATE, mode='pi_feedforward')
    assert np.array_equal(laser, core.laser)
    assert diags and all(level == 0 for _, level, _, _ in diags)
    # Each step's drive left host B on its veth: one datagram at least per step, so the
    # loop was closed over the link, not through shared memory.
    assert tx_b >= steps
    print(f'\nsplit run: {steps} steps in {done["wall"] - started["wall"]:.2f} s wall '
          f'({steps / (done["wall"] - started["wall"]):.0f} steps/s), '
          f'{time.monotonic() - t0:.1f} s with set-up; B sent {tx_b} packets')


_ECHO_SERVER = '''
import socket
s = socket.create_server(('0.0.0.0', 7413))
s.settimeout(10.0)
print('ready', flush=True)
conn, _ = s.accept()
print(conn.recv(100).decode())
'''
_SEND = '''
import socket
socket.create_connection(('{}', 7413), timeout=10.0).sendall(b'hello from a')
'''


def test_hosts_tear_down_and_clean_a_crashed_runs_leftovers():
    import netns
    # A creator that no longer runs: a finished child's pid.
    child = subprocess.Popen(['true'])
    child.wait(10.0)
    stale = f'{netns.PREFIX}-{child.pid}-abcdef-h0'
    subprocess.run(['ip', 'netns', 'add', stale], check=True, timeout=10.0)
    try:
        with Hosts(3, subnet='192.168.213.0/29') as hosts:
            assert stale not in netns._list_netns()
            # A switch and three hosts, each host with one address of the subnet.
            assert len(hosts.namespaces()) == 4
            assert [h.address for h in hosts] == ['192.168.213.1', '192.168.213.2',
                                                  '192.168.213.3']
            a, b, c = hosts
            # One TCP message from A to C across the bridge.
            server = c.popen([sys.executable, '-c', _ECHO_SERVER], stdout=subprocess.PIPE,
                             text=True)
            assert server.stdout.readline().strip() == 'ready'
            sent = a.run([sys.executable, '-c', _SEND.format(c.address)])
            assert sent.returncode == 0, sent.stderr
            assert server.communicate(timeout=10.0)[0].strip() == 'hello from a'
            c.cut()
            assert not c.carrier() and a.carrier()
            c.restore()
            assert c.carrier()
            sleeper = b.popen(['sleep', '600'])
        # Torn down: processes stopped, namespaces gone.
        assert sleeper.poll() is not None
        assert hosts.namespaces() == []
    finally:
        subprocess.run(['ip', 'netns', 'del', stale], capture_output=True, timeout=10.0)


def _has_watchdog():
    from piezo_flapper_ros.schema.plant_simulator import RUN_SPECS
    return any(p.name == 'lockstep_watchdog_s' for p in RUN_SPECS)


# A short cut (Fast DDS's default participant lease, 20 s), and one longer than the
# participants' lease, after which the hosts have dropped each other and must discover
# each other again. That one shortens the lease to PAST_LEASE_S (an XML profile on both
# hosts, as a user would set it): a 20 s lease made it a 25 s cut, 70 s of the suite.
# The runner reports when B's controller left A's graph, which shows the lease ran out.
# The plant keeps stepping at safe_voltage all along, 100 steps a second: the steps
# after the cut must outlast the cut and the rediscovery (4 cycles leave ~30 s, ~23 s
# after the restore; drives came back 1.1-3.1 s after it; with 5 s left, one CI run
# here ended at safe_voltage before the rediscovered controller drove again).
PAST_LEASE_S = 4.0


@pytest.mark.alone          # the link cut's wall times are the host's
@pytest.mark.parametrize('cut_s,cycles,lease_s', [(0.0, 1, None), (2 * PAST_LEASE_S, 4,
                                                                   PAST_LEASE_S)],
                         ids=['short', 'past_lease'])
def test_cut_link_trips_the_watchdog_and_the_run_resumes(ros_isolation, tmp_path, cut_s,
                                                         cycles, lease_s):
    if not _has_watchdog():
        pytest.skip('plant_simulator has no lockstep_watchdog_s')
    steps = int(round(cycles / F * RATE))
    cut_k = steps // 4
    params = _params(cycles, {'lockstep_watchdog_s': WATCHDOG_S,
                              'lockstep_timeout_s': LOCKSTEP_TIMEOUT_S,
                              'safe_voltage': SAFE_V})
    with Hosts(2) as (a, b):
        # No multicast at all here: loopback discovery plus the other host as a static
        # peer, the multicast-free setup of docs/multihost.md.
        run = _Run(a, b, params, ros_isolation, tmp_path, steps * DT_NS,
                   timeout=120.0 + 2 * cut_s, marks_ns=[cut_k * DT_NS], static_peers=True,
                   discovery_range='LOCALHOST', lease_s=lease_s)
        run.expect('started', 90.0)
        run.expect('mark', 60.0)
        b.cut()                          # host B (the controller) leaves the network
        t_cut = time.monotonic()
        assert not b.carrier()
        fault = run.expect('fault', WATCHDOG_S + 30.0)
        safe = run.expect('safe', 30.0)
        # The link stays down for cut_s: a fault of that length, not a synchronisation.
        time.sleep(max(0.0, cut_s - (time.monotonic() - t_cut)))
        b.restore()
        t_restore = time.monotonic()
        recovered = run.expect('recovered', 60.0 + cut_s)
        done = run.expect('done', 120.0)
        run.finish()
    assert run.runner.returncode == 0, run.tails()
    link_to_fault = fault['wall'] - t_cut
    # The plant counts from the last step it published, at most one step (a few ms)
    # before the cut: the fault cannot come much earlier than the watchdog time...
    assert link_to_fault > WATCHDOG_S - 0.1
    assert done['ok']
    # Past the lease, A had dropped B's participant (its controller's publisher left the
    # graph) before the link came back; a short cut leaves it in the graph.
    lost = run.seen.get('lost')
    if lease_s is not None:
        assert lost is not None and lost['wall'] < t_restore, (lost, t_restore - t_cut)
    else:
        assert lost is None, lost

    meas, diags = _bag_topics(run.bag)
    # The voltage the stack saw stays in the amplifier's window (Section 3.6) throughout.
    assert all(-20.0 <= v <= 150.0 for _, v in meas.values())
    faults = [(t, m, v) for t, lvl, m, v in diags if lvl == 2]
    # The fault is in the bag recorded on host A, stamped at the step the loop stopped.
    assert faults and faults[0][1] == 'command timeout'
    # How long that step waited, by the plant's own clock: the watchdog's time, not less.
    # (How soon after it the runner heard of the fault is the host's: printed, not
    # asserted; one CI run at load 15 heard it 0.5 s after the watchdog.)
    stalled_s = float(faults[0][2]['stalled_s'])
    assert WATCHDOG_S <= stalled_s, stalled_s
    t_fault = faults[0][0]
    assert t_fault >= cut_k * DT_NS
    # ...and cleared once B's drives were back (an 'ok' after it), then the run went on
    # to the end: every stamp once, the safe steps included.
    assert any(lvl == 0 and t > t_fault for t, lvl, _, _ in diags)
    # The plant's own count: some steps at safe_voltage, then B's drives again (the
    # steps after the fault were not all safe ones). After the restore the loop has
    # been seen to stall once or twice more before it runs on (docs/multihost.md), so
    # the number of timeouts is reported, not fixed.
    last = diags[-1][3]
    safe_steps = int(last['safe_steps'])
    assert int(last['timeouts']) >= 1 and 0 < safe_steps < steps - cut_k
    stamps = sorted(meas)
    assert stamps == [k * DT_NS for k in range(steps + 1)]
    # In the fault the plant steps at safe_voltage: the stack's voltage falls to it.
    v_safe = [meas[t][1] for t in stamps if t_fault < t <= safe['t_ns']]
    assert v_safe and abs(v_safe[-1] - SAFE_V) <= SAFE_TOL_V
    assert abs(meas[t_fault][1] - SAFE_V) > SAFE_TOL_V   # it was driven before
    print(f'\nlink cut at step {cut_k}: fault after {link_to_fault:.3f} s, stalled '
          f'{stalled_s:.3f} s by the plant (watchdog {WATCHDOG_S} s), v_piezo within '
          f'{SAFE_TOL_V} V of safe after '
          f'{safe["wall"] - t_cut:.3f} s ({(safe["t_ns"] - t_fault) // DT_NS} safe steps); '
          f'restore -> drives back after {recovered["wall"] - t_restore:.3f} s; '
          f'run finished {done["wall"] - recovered["wall"]:.2f} s later; '
          f'{safe_steps} safe steps, {last["timeouts"]} timeout(s) in all')


# ------------------------------------------------------------------------ the runner

def _runner(spec_path):
    """Run inside host A: wait for the graph, record a bag, start the plant, report."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from piezo_flapper_ros.bag.recorder import BagRecorder
    from piezo_flapper_ros.runner.graph import Client, Collector, Graph

    with open(spec_path) as f:
        spec = json.load(f)

    def say(event, **kw):
        print(json.dumps({'event': event, 'wall': time.monotonic(), **kw}), flush=True)

    client = Client('multihost_runner')
    # The recorder spins in a thread of its own, as experiment.run does.
    rec = Client('multihost_recorder')
    rec_thread = None
    recorder = None
    # The node processes run on both hosts; the Graph only names them for the waits.
    graph = Graph(spec['params'], processes=True)
    state = {'fault_ns': None, 'safe': False, 'recovered': False, 'seen': 0, 'lost': False}
    try:
        collector = Collector(client, '', ('measurement',))

        def on_diag(msg):
            t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            for st in msg.status:
                if st.name != '/plant_simulator':     # the analyzer reports here too
                    continue
                # A byte field: rclpy gives it as bytes of length 1.
                if st.level == DiagnosticStatus.ERROR and state['fault_ns'] is None:
                    state['fault_ns'] = t
                    say('fault', t_ns=t, message=st.message)
                elif (st.level == DiagnosticStatus.OK and state['fault_ns'] is not None
                      and not state['recovered']):
                    state['recovered'] = True
                    say('recovered', t_ns=t)

        client.node.create_subscription(DiagnosticArray, 'diagnostics', on_diag, 100)
        client.wait_for_graph(graph, timeout=60.0)
        recorder = BagRecorder(rec.node, spec['bag'], run_info={'test': 'multihost'})
        rec_thread = threading.Thread(target=rec.executor.spin, daemon=True)
        rec_thread.start()
        if not client.spin_until(lambda: all(s.get_publisher_count() > 0
                                             for s in recorder._subs), 30.0):
            raise TimeoutError('the recorder did not meet the publishers within 30 s')
        if not client.spin_until(collector.matched, 30.0):
            raise TimeoutError('the collector did not meet the plant within 30 s')
        ok = client.set_parameters('/plant_simulator', {'running': True})
        if not ok[0][0]:
            raise RuntimeError(f'could not start the plant: {ok[0][1]}')
        say('started')
        marks = sorted(spec['marks_ns'])
        end_ns = spec['end_ns']
        msgs = collector.messages['measurement']

        def watch():
            while marks and collector.last_stamp_ns >= marks[0]:
                say('mark', t_ns=marks.pop(0))
            if state['fault_ns'] is not None and not state['recovered'] \
                    and not state['lost'] and client.node.count_publishers('drive') == 0:
                # B's participant is gone from A's graph: its lease ran out.
                state['lost'] = True
                say('lost')
            if state['fault_ns'] is not None and not state['safe']:
                for m in msgs[state['seen']:]:
                    t = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                    if t > state['fault_ns'] and \
                            abs(m.effort[0] - spec['safe_voltage']) <= spec['safe_tol_v']:
                        state['safe'] = True
                        say('safe', t_ns=t)
                        break
                state['seen'] = len(msgs)
            return collector.last_stamp_ns >= end_ns

        done = client.spin_until(watch, spec['timeout'])
        # The bag's own subscription may trail the collector's by a few messages.
        client.spin_until(lambda: recorder.status()['received']['/measurement'] >= len(msgs)
                          and (state['fault_ns'] is None or state['recovered']), 10.0)
        say('done', ok=done, last_ns=collector.last_stamp_ns, received=len(msgs))
    except Exception as e:   # noqa: BLE001 - reported to the test, then re-raised
        say('error', error=f'{type(e).__name__}: {e}')
        raise
    finally:
        if rec_thread is not None:
            rec.executor.shutdown(timeout_sec=5.0)
            rec_thread.join(5.0)
        if recorder is not None:
            recorder.close()
        rec.close()
        client.close()


if __name__ == '__main__' and len(sys.argv) == 3 and sys.argv[1] == 'runner':
    _runner(sys.argv[2])

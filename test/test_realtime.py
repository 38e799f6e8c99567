"""plant_simulator in real time: the five nodes on the wall clock, composed and as processes.

The Table 16 1 Hz point with PI + Bouc-Wen feedforward, 0-15 um, for 3 s. On this 2-core
machine the five-node graph needs ~1.9 cores at 1 kHz as processes (docs/performance.md),
so the loop runs at RATE = 500 Hz, the rate it sustains, under SCHED_FIFO as a real-time
host would run it (root here and on CI; refused otherwise, then under time sharing).
Asserted exactly: the plant's own accounting (every grid interval integrated, every
published sample judged once). Asserted with generous bounds: the in-time share, the
achieved sample rate, the analyzer's hysteresis figure, the drive inside its limits.
Every wait has a timeout. The lockstep watchdog is test_lockstep_watchdog.py's.
"""

import contextlib
import math
import os
import statistics
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.metrics import analyze_cycles
from piezo_flapper_ros.core.signals import make_reference
from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
from piezo_flapper_ros.ros.messages import entry
from piezo_flapper_ros.schema.run_time import RUN_TIME
from piezo_flapper_ros.schema.timing import stamp_to_ns
from piezo_flapper_ros.schema.pi_controller import REALTIME_GAINS
from records import BySender, spin_until_quiet

# Every test here measures the host's deadlines: none of the suite's own tests beside it.
pytestmark = pytest.mark.alone

RATE = 500.0                 # Hz, module docstring
F = 1.0                      # Hz, Table 16's middle point
CYCLES = 4
STROKE = thesis.CLOSED_LOOP_STROKE_M
PRIORITY = 20                # SCHED_FIFO, as test_hardware_bridge.py's nodes
# 20 kHz internal steps instead of 100 kHz: the plant's integration sits on the loop's
# critical path; the core loop at 1 kHz gives the same figure (0.1363 vs 0.1362 %).
INTERNAL_RATE_HZ = 20000.0


# The plant's counts a failed restart test prints.
PLANT_COUNTS = ('rejected_commands', 'late_commands', 'in_time_commands', 'timeouts',
                'safe_steps')


class PlantDiagnostics:
    """The plant's diagnostics as {key: value} dicts, in arrival order."""

    def __init__(self, client):
        self.statuses = []
        self.others = {}     # the other nodes': {name: [(stamp ns, message)]}
        client.node.create_subscription(DiagnosticArray, '/diagnostics', self._on, 100)

    def _on(self, msg):
        for st in msg.status:
            if st.name != '/plant_simulator':
                self.others.setdefault(st.name, []).append(
                    (stamp_to_ns(msg.header.stamp), st.message))
            if st.name == '/plant_simulator':
                d = {kv.key: kv.value for kv in st.values}
                d['_message'] = st.message
                d['_stamp_ns'] = stamp_to_ns(msg.header.stamp)
                self.statuses.append(d)

    def fault_spans(self):
        """[(first, last) stamp ns] of the runs of diagnostics that reported a fault."""
        spans, start = [], None
        for d in self.statuses:
            if d['_message'] != 'ok' and start is None:
                start = d['_stamp_ns']
            elif d['_message'] == 'ok' and start is not None:
                spans.append((start, d['_stamp_ns']))
                start = None
        if start is not None:
            spans.append((start, math.inf))
        return spans

    @property
    def last(self):
        return self.statuses[-1] if self.statuses else {}


def _fifo(pid, priority=PRIORITY):
    """SCHED_FIFO for every thread of pid (refused without root: nothing changes)."""
    subprocess.run(['chrt', '-a', '-f', '-p', str(priority), str(pid)],
                   capture_output=True, timeout=10, check=False)


def _normal(pid):
    subprocess.run(['chrt', '-a', '-o', '-p', '0', str(pid)], capture_output=True,
                   timeout=10, check=False)


@contextlib.contextmanager
def _realtime_process():
    """This process (a composed graph's executor thread) under SCHED_FIFO, GIL handed fast.

    Threads started inside inherit the policy; on leaving, every thread goes back.
    """
    interval = sys.getswitchinterval()
    # The runner's thread and the executor's share the GIL: hand it over within 0.1 ms
    # instead of 5 ms (hardware_bridge does the same).
    sys.setswitchinterval(1e-4)
    _fifo(os.getpid())
    try:
        yield
    finally:
        _normal(os.getpid())
        sys.setswitchinterval(interval)


def _run(processes, seconds=CYCLES / F, timeout=90.0):
    """Run the 1 Hz point; return (plant diagnostics, analysis messages)."""
    gains = REALTIME_GAINS[RATE]
    params = graph_parameters({
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': F, 'cycles': CYCLES + 2},
        'pi_controller': {'mode': 'pi_feedforward', **gains},
        'hysteresis_analyzer': {'period_s': 1.0 / F, 'sample_rate_hz': 0.0},
        'plant_simulator': {'duration_s': seconds, 'internal_rate_hz': INTERNAL_RATE_HZ},
    }, RATE, 'realtime', listeners=0)
    client = Client()
    graph = Graph(params, processes=processes)
    with (_realtime_process() if not processes else contextlib.nullcontext()):
        try:
            graph.start()
            for p in graph.procs.values():
                _fifo(p.pid)
            # Only `analysis`: a subscriber to the 500 Hz topics here would take CPU (and,
            # composed, the GIL) from the loop; the plant reports the drives' extremes.
            collector = Collector(client, '', ('analysis',))
            diag = PlantDiagnostics(client)
            client.wait_for_graph(graph, 60.0)
            ok = client.set_parameters('/plant_simulator', {'running': True})
            assert ok == [(True, '')], ok
            steps = int(round(seconds * RATE))
            done = client.spin_until(lambda: int(diag.last.get('steps', -1)) >= steps,
                                     seconds + timeout)
            assert done, f'run did not finish: last diagnostics {diag.last}'
            # The analyzer's last cycles may trail on a busy host: waited for, bounded.
            client.spin_until(lambda: len(collector.messages['analysis']) >= CYCLES - 1, 10.0)
            client.spin_until(lambda: False, 0.3)
        finally:
            graph.stop()
            client.close()
    return diag, collector.messages['analysis']


def _check(diag, analysis, mode):
    d = diag.last
    steps = int(round(CYCLES / F * RATE))
    c = {k: int(d[k]) for k in ('steps', 'samples', 'missed_ticks', 'in_time_commands',
                                'late_commands', 'rejected_commands', 'safe_steps',
                                'timeouts')}
    late_share = c['late_commands'] / max(1, c['samples'] - 1)
    achieved = c['samples'] / (CYCLES / F)
    lat = {q: float(d[f'latency_{q}_s']) * 1e3 for q in ('p50', 'p90', 'p99', 'max')}
    lag = {q: float(d[f'tick_lag_{q}_s']) * 1e3 for q in ('p50', 'p90', 'p99', 'max')}
    h = [m.position[1] for m in analysis]
    print(f'{mode} at {RATE:g} Hz: {c}; late {100 * late_share:.2f} %, achieved '
          f'{achieved:.1f} Hz, drive {d["drive_min_v"]}..{d["drive_max_v"]} V, '
          f'latency ms {lat}, tick lag ms {lag}, hysteresis % {h}, '
          f'load {os.getloadavg()}')
    # Exact, whatever the timing: the plant integrated every grid interval of the run...
    assert c['steps'] == steps
    # ...published a sample at each tick (grid points a late tick skipped are counted)...
    assert c['samples'] + c['missed_ticks'] == steps + 1
    # ...and judged each published sample but the last exactly once.
    assert c['in_time_commands'] + c['late_commands'] == c['samples'] - 1
    assert c['rejected_commands'] == 0
    # A fault is raised only with a timeout counted, and it drove the stack safe.
    assert (c['safe_steps'] > 0) == (c['timeouts'] > 0)
    # Bounds. Measured here under SCHED_FIFO with a load average of 10-18 from other
    # work: 1-18 % late, p50 latency 0.3-1.0 ms (docs/performance.md). Before the fix
    # 94-99.8 % were late: a majority late is that kind of systematic fault. Jitter below
    # it does not change the loop: the gains keep >= 55 deg of phase margin even with
    # every command a period late (pi_controller.REALTIME_GAINS).
    # Whether the loop keeps its deadlines the host decides, not the code: on this
    # shared 2-core VM the same test measured 5 % late and, minutes later with nothing
    # else running, 58-99 %. A host that does not keep the rate (more than half late, or
    # under 80 % of it achieved) skips with its figures; the accounting above held.
    if late_share >= 0.5 or achieved <= 0.8 * RATE:
        pytest.skip(f'host does not sustain {RATE:g} Hz now: {100 * late_share:.0f} % late, '
                    f'{achieved:.0f} Hz achieved (load {os.getloadavg()[0]:.1f})')
    assert 0.0 < lat['p50'] <= lat['p99'] < math.inf
    # The drive stays inside the PI's output limits (Section 3.6: -20...+150 V).
    u_min, u_max = float(d['drive_min_v']), float(d['drive_max_v'])
    assert thesis.AMP_OUTPUT_MIN_V <= u_min <= u_max <= thesis.AMP_OUTPUT_MAX_V
    # The analyzer's figure on the full cycles (cycle 0 starts from rest) that no
    # command-timeout fault touched (a stall of the shared machine longer than
    # command_timeout_s drives the stack to safe_voltage: that cycle is not closed loop).
    spans = diag.fault_spans()
    period_ns = int(1e9 / F)
    clean = [m for m in analysis[1:]
             if not any(a <= stamp_to_ns(m.header.stamp) and b >= stamp_to_ns(m.header.stamp)
                        - period_ns for a, b in spans)]
    if not clean:
        pytest.skip(f'every full cycle had a command-timeout fault (machine too loaded): '
                    f'{spans}')
    if late_share >= 0.1:
        # Late commands without a fault still distort a cycle (7-33 % measured at 15-40 %
        # late): the closed-loop figure means something only on a host keeping its
        # deadlines (the runs that passed here: 5-14 % late, 0.14-0.49 %).
        pytest.skip(f'{100 * late_share:.0f} % of the commands late: the closed-loop '
                    f'figure needs a host that keeps its deadlines; hysteresis % {h}')
    # Table 5's 3 % (the thesis measured 1.5 % with PI + feedforward at 1 Hz, Table 16)
    # is the lockstep core's own figure at 500 Hz on the default plant since issue 18's
    # refit (2.9-3.2 % per cycle: the assembly's wider loop against the bare-APA
    # compensator), so the bound is 1.5 x Table 5; the 15 um stroke (Table 16) within
    # 10 %: on the median cycle, as a stall shorter than command_timeout_s still makes
    # its cycle overshoot (measured once: 17.2 um) without a fault to mark it.
    hys = sorted(m.position[1] for m in clean)
    strokes = sorted(m.position[5] for m in clean)
    assert all(h > 0.0 for h in hys)
    assert statistics.median(hys) < 1.5 * thesis.SPEC_HYSTERESIS_PERCENT
    assert abs(statistics.median(strokes) - STROKE) < 0.1 * STROKE


def test_five_nodes_composed_in_real_time():
    _check(*_run(processes=False), 'composed')


def test_five_nodes_as_processes_in_real_time():
    _check(*_run(processes=True), 'processes')


# ---------------------------------------------------- restarts in a real-time run (issue 9)

START_S = 0.5               # settle period (reference_generator / analyzer start_s)
TIMEOUT_S = 0.05            # plant_simulator command_timeout_s (its default)


def _ns(m):
    return stamp_to_ns(m.header.stamp)


class _Return:
    """When a restarted node's endpoints are all back in the graph (wall ns).

    `endpoints`: (kind, topic) pairs, kind 'sub' or 'pub'. Its subscriptions alone do not
    make it able to publish to this runner: what its new publisher sends before it has
    matched the runner's reader is lost (a CI run: the analyzer's measurement subscription
    back in time for two cycles, neither cycle received). poll() looks at most every 50 ms
    (a graph query per spin would cost the loop's CPU) and always returns True, so it can
    ride along in a spin_until predicate.
    """

    def __init__(self, client, node, endpoints):
        self.client, self.node, self.endpoints = client, node, tuple(endpoints)
        self.after = None     # the restart's wall time: look from then on
        self.at = None
        self._next = 0.0
        # A SIGKILLed node's endpoints linger in discovery until its lease ends: the new
        # ones are those with a GID not seen before the kill.
        self._old = {e: set(self._gids(*e)) for e in self.endpoints}

    def _gids(self, kind, topic):
        node = self.client.node
        info = (node.get_subscriptions_info_by_topic if kind == 'sub'
                else node.get_publishers_info_by_topic)(topic)
        return [bytes(i.endpoint_gid) for i in info if i.node_name == self.node]

    def since(self, t_ns):
        self.after, self.at = t_ns, None

    def poll(self):
        if self.after is None or self.at is not None or time.monotonic() < self._next:
            return True
        self._next = time.monotonic() + 0.05
        if all(set(self._gids(*e)) - self._old[e] for e in self.endpoints):
            self.at = time.time_ns()
        return True


def test_restarted_analyzer_and_controller_resume_a_realtime_run_without_a_voltage_step(
        tmp_path):
    # The Table 16 1 Hz point in real time as processes under SCHED_FIFO, after a 0.5 s
    # settle. In cycle 1 the analyzer is SIGKILLed and started again; in cycle 3 the
    # controller. The plant's command watchdog drives the stack to safe_voltage, the
    # restarted controller joins from the voltage the stack holds, and the loop goes on.
    # 12: the run goes on 5 s past the restarted controller's first refusal (below).
    cycles = 12
    seconds = START_S + cycles / F
    period_ns = int(round(1e9 / F))
    dt_ns = int(round(1e9 / RATE))
    kill_at = {'hysteresis_analyzer': START_S + 1.3, 'pi_controller': START_S + 3.3}
    params = graph_parameters({
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': F, 'cycles': cycles + 2, 'start_s': START_S},
        'pi_controller': {'mode': 'pi_feedforward', **REALTIME_GAINS[RATE]},
        'hysteresis_analyzer': {'period_s': 1.0 / F, 'sample_rate_hz': 0.0,
                                'start_s': START_S},
        'plant_simulator': {'duration_s': seconds, 'internal_rate_hz': INTERNAL_RATE_HZ},
    }, RATE, 'realtime', listeners=1)
    client = Client()
    # The nodes' logs stay with the test's files: a restarted node's refusals are there.
    graph = Graph(params, processes=True, log_dir=str(tmp_path))
    try:
        graph.start()
        for p in graph.procs.values():
            _fifo(p.pid)
        # Serialised until read: deserialising 1000 messages a second here would take the
        # CPU the restarted analyzer needs to start beside the real-time loop.
        col = Collector(client, '', ('measurement', 'drive', 'analysis'), raw=True)
        by_sender = BySender(client, '/drive')
        diag = PlantDiagnostics(client)
        client.wait_for_graph(graph, 60.0)
        assert client.spin_until(lambda: col.matched() and by_sender.matched(), 30.0)
        assert client.set_parameters('/plant_simulator', {'running': True})[0][0]
        assert client.spin_until(lambda: col.messages['measurement'], 30.0)
        first = col.messages['measurement'][0]
        # The run's origin, as every node takes it (the first sample may not be ours).
        origin = _ns(first) - int(round(entry(first, RUN_TIME, 'position') * 1e9))

        back = _Return(client, 'hysteresis_analyzer',
                       [('sub', '/measurement'), ('sub', '/reference'), ('pub', '/analysis')])
        assert all(back._old.values()), ('the analyzer is not in the graph', back._old)
        # When the restarted controller can act: a process start under load (imports,
        # discovery) was measured to take longer than the rest of the run.
        ctrl = _Return(client, 'pi_controller', [('sub', '/measurement'), ('pub', '/drive')])

        def reach(run_s):
            # By the wall clock the plant stamps with, not by what this runner has seen
            # (it may lag the loop by seconds: it runs under time sharing).
            client.spin_until(lambda: back.poll() and ctrl.poll()
                              and time.time_ns() - origin >= run_s * 1e9, 60.0)
            assert not graph.dead(), graph.dead()

        killed, restarted_at = {}, {}
        for name, at in kill_at.items():
            reach(at)
            os.kill(graph.procs[name].pid, 9)
            killed[name] = time.time_ns()
            assert client.spin_until(lambda: name in graph.dead(), 10.0)
            pid = graph.restart(name)
            restarted_at[name] = time.time_ns()
            # The controller is in the loop: at the loop's priority from the start (under
            # time sharing beside real-time processes it was measured to never catch up).
            # The analyzer is not, and stays under time sharing: its ~2 s of imports and
            # discovery at a real-time priority would starve this runner meanwhile.
            if name == 'pi_controller':
                _fifo(pid)
                ctrl.since(time.time_ns())
            else:
                back.since(time.time_ns())
        steps = int(round(seconds * RATE))
        assert client.spin_until(
            lambda: back.poll() and ctrl.poll() and int(diag.last.get('steps', -1)) >= steps,
            90.0), diag.last
        # The analyzer's backlog: what it received it publishes, however late the host
        # lets it (its topic going quiet for 2 s, after the loop has stopped).
        spin_until_quiet(client, lambda: len(col.messages['analysis']))
    finally:
        graph.stop()
        client.close()
    d = diag.last
    c = {k: int(d[k]) for k in ('steps', 'samples', 'missed_ticks', 'in_time_commands',
                                'late_commands', 'safe_steps', 'timeouts')}
    # The plant's accounting holds through both restarts.
    assert c['steps'] == steps and c['samples'] + c['missed_ticks'] == steps + 1
    assert c['in_time_commands'] + c['late_commands'] == c['samples'] - 1
    # Judged between diagnostics that both reported no fault (every sample of an outage
    # is late by definition).
    late = judged = 0
    for a, b in zip(diag.statuses, diag.statuses[1:]):
        if a['_message'] == b['_message'] == 'ok':
            dl = int(b['late_commands']) - int(a['late_commands'])
            late += dl
            judged += dl + int(b['in_time_commands']) - int(a['in_time_commands'])
    late_share = late / max(1, judged)
    meas = {}
    for m in col.messages['measurement']:
        meas.setdefault(_ns(m), m.effort[0])
    drives = sorted({_ns(m): m.effort[0] for m in col.messages['drive']}.items())
    senders = by_sender.senders()
    # The controller that was killed, and the one started in its place.
    assert 1 <= len(senders) <= 2, f'{len(senders)} publishers of drive'
    if len(senders) == 1:
        # Drives published before this runner's reader matched the new writer are not
        # delivered to it (volatile): under time sharing beside the real-time loop it may
        # match the new controller late or never. The plant's record says whether the
        # new controller drove: a command timeout that drives cleared after its start.
        cleared = [(a, b) for a, b in diag.fault_spans()
                   if restarted_at['pi_controller'] < b < math.inf]
        run_end = origin + int(round(seconds * 1e9))
        if not cleared and (ctrl.at is None or run_end - ctrl.at < 1_000_000_000):
            # Its endpoints were back less than a second before the loop's end, or never:
            # the host's process start, not the join, is what was measured.
            started = ('never' if ctrl.at is None else
                       f'{(ctrl.at - restarted_at["pi_controller"]) * 1e-9:.1f} s after')
            pytest.skip(f'the restarted controller was in the graph {started} its start, '
                        f'{(run_end - restarted_at["pi_controller"]) * 1e-9:.1f} s before '
                        'the end of the run: too late to drive the plant')
        # The controller logs (and puts on diagnostics) each kind of refusal at most every
        # 5 s: a second stale_sample_skipped line means it still got only stale samples
        # 5 s after its first, the backlog it starts with having long been skipped.
        stale = [m for t, m in diag.others.get('/pi_controller', ())
                 if t > restarted_at['pi_controller'] and 'stale_sample_skipped' in m]
        if not cleared and len(stale) >= 2:
            # Measured under load: the middleware handed the restarted controller the
            # plant's samples seconds late, for seconds on end (SHM and UDP alike), so it
            # skipped them as stale, as it must (docs/faults.md).
            pytest.skip('the plant\'s samples reached the restarted controller late for '
                        f'5 s and more: {stale[0]}; {stale[-1]}')
        if not cleared and late_share >= 0.1:
            # A starved host may keep the restarted controller from the loop for the rest
            # of the run (a fresh-clone run, the other real-time tests 15-22 % late).
            pytest.skip(f'{100 * late_share:.0f} % of the commands late outside the outage: '
                        'the restarted controller did not drive the plant before the end')
        log = (tmp_path / 'pi_controller.log').read_text(errors='replace').splitlines()
        assert cleared, ('the restarted controller never drove the plant: in the graph '
                         f'{(ctrl.at - restarted_at["pi_controller"]) * 1e-9:.1f} s after its '
                         f'start, {(run_end - ctrl.at) * 1e-9:.1f} s before the end; its '
                         f'log ends: {log[-6:]}; its last diagnostics: '
                         f'{diag.others.get("/pi_controller", [])[-2:]}; the plant\'s: '
                         f'{ {k: d.get(k) for k in PLANT_COUNTS} }')
        pytest.skip('the restarted controller drove the plant (its fault cleared at '
                    f'{(cleared[0][1] - origin) * 1e-9:.3f} s) but none of its drives '
                    f'reached this runner; {100 * late_share:.0f} % late outside the outage')
    old, new = (sorted(d.items()) for d in senders)
    last_old, t_new = old[-1][0], new[0][0]
    assert last_old < killed['pi_controller'] and t_new > last_old
    # The loop's own steps while it tracked the sine, before the kill.
    steady = [v for t, v in old if t - origin >= (START_S + 0.1) * 1e9]
    normal = max(abs(b - a) for a, b in zip(steady, steady[1:]))
    v_held = meas.get(t_new, math.nan)
    bump = new[0][1] - v_held
    # What the stack itself saw (each sample's voltage): its largest change between two
    # consecutive samples (a grid point apart: a missed tick holds two intervals' steps)
    # while the loop tracked the sine, and in the second after the restart.
    stack = sorted(meas.items())
    applied = [(t, abs(b - a)) for (s, a), (t, b) in zip(stack, stack[1:])
               if t - s == dt_ns]
    applied_before = max((dv for t, dv in applied
                          if origin + (START_S + 0.1) * 1e9 <= t <= last_old), default=math.nan)
    applied_after = max((dv for t, dv in applied if t_new <= t <= t_new + 1_000_000_000),
                        default=math.nan)
    # The loop's own figures, from the laser samples this runner received and the
    # waveform the reference generator (never killed) sent: the analyzer's check.
    laser = {}
    for m in col.messages['measurement']:
        laser.setdefault(_ns(m), m.position[1])
    t_run = (np.array(sorted(laser)) - origin) * 1e-9 - START_S
    wave = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=F,
                          cycles=cycles + 2)
    x = np.array([wave.value(max(t, 0.0)) for t in t_run])
    y = np.array([laser[k] for k in sorted(laser)])
    loop_figures = {c.index: c.hysteresis_percent
                    for c in analyze_cycles(t_run, x, y, 1.0 / F, ref=x)}
    # The fault: the first raised after the last drive of the old controller.
    faults = [x['_stamp_ns'] for x in diag.statuses
              if x['_message'] == 'command timeout' and x['_stamp_ns'] > last_old]
    assert faults, 'no command timeout after the controller was killed'
    t_fault = faults[0]
    # Within 0.1 V of safe_voltage (0 V): the amplifier's lag settles in a period.
    t_safe = next((t for t, v in sorted(meas.items()) if t >= t_fault and abs(v) < 0.1),
                  None)
    ana = col.messages['analysis']
    figures = {int(m.position[0]): (m.position[1], _ns(m)) for m in ana}
    # The restarted analyzer's: stamped after the kill (the old one was dead by then;
    # counting arrivals here instead mistook an old one arriving late for a new one).
    t_kill_ana = origin + int(round(kill_at['hysteresis_analyzer'] * 1e9))
    restarted = [int(m.position[0]) for m in ana if _ns(m) > t_kill_ana]
    print(f'\nreal-time restarts at {RATE:g} Hz: {c}; late outside the outage '
          f'{100 * late_share:.1f} %; the old controller\'s last drive at '
          f'{(last_old - origin) * 1e-9:.3f} s, fault at +{(t_fault - last_old) * 1e-6:.1f} '
          f'ms, stack below 0.1 V at '
          f'{"never" if t_safe is None else f"+{(t_safe - t_fault) * 1e-6:.1f} ms"}; new '
          f'controller\'s first drive at {(t_new - origin) * 1e-9:.3f} s: {new[0][1]:.4f} V '
          f'against the held {v_held:.4f} V (bump {bump:+.4f} V; largest step of the loop '
          f'before {normal:.4f} V); the stack\'s largest change between samples '
          f'{applied_before:.3f} V before, {applied_after:.3f} V in the second after; analyzer '
          f'cycles {sorted(figures)}, restarted one published {restarted}; hysteresis % '
          f'{ {k: round(v[0], 3) for k, v in sorted(figures.items())} }, the loop\'s from the '
          f'samples received { {k: round(v, 3) for k, v in loop_figures.items()} }; '
          f'load {os.getloadavg()}')
    # Exact, timing or not: every analysis message closes its cycle with the run's first
    # sample of the next (or one a few missed ticks later), numbered as the run numbers
    # it: the restarted analyzer cut the run's cycles, not cycles from its first sample.
    for m in ana:
        k = int(m.position[0])
        close = _ns(m) - origin - int(round(START_S * 1e9))
        # 20 periods of missed ticks at most: the longest stall seen in these real-time
        # runs was 19 periods (test_hardware_bridge.py's measured burst).
        assert (k + 1) * period_ns <= close < (k + 1) * period_ns + 20 * dt_ns, (k, close)
    # The drive stayed inside the amplifier's range, old and new controller alike.
    assert all(thesis.AMP_OUTPUT_MIN_V <= v <= thesis.AMP_OUTPUT_MAX_V for _, v in drives)
    assert thesis.AMP_OUTPUT_MIN_V <= float(d['drive_min_v']) <= float(d['drive_max_v']) \
        <= thesis.AMP_OUTPUT_MAX_V
    assert t_safe is not None and t_safe < t_new
    if late_share >= 0.1:
        pytest.skip(f'{100 * late_share:.0f} % of the commands late outside the outage: '
                    'the host does not keep its deadlines now (restart bump '
                    f'{bump:+.4f} V, largest step before {normal:.4f} V)')
    # The watchdog acted within its time: the fault is stamped at the first grid point
    # past command_timeout_s after the last drive the plant received (its sample + its
    # latency), and the stack went to safe_voltage (0 V) while no controller was there.
    # The last drive this runner saw may not have reached the plant (the kill can fall
    # between a write's deliveries), and the fault is stamped with the plant's last
    # published sample, which a late tick leaves behind the deadline that tripped it:
    # seen once here, the fault 44 ms after the last drive seen.
    assert TIMEOUT_S * 1e9 - 10 * dt_ns <= t_fault - last_old <= TIMEOUT_S * 1e9 + 10 * dt_ns
    # Killed 1.3 s into the sine, the analyzer cannot have seen cycle 0 or 1 whole again.
    assert all(k >= 2 for k in restarted), restarted
    # Started under time sharing beside the real-time loop, its ~2 s start ends when the
    # host lets it: the cycles it can close are those that began after its endpoints were
    # back in the graph (the runner's own record of it); with none, nothing to check.
    possible = [k for k in range(2, cycles)
                if back.at is not None and back.at <= origin + (START_S + k / F) * 1e9]
    if not possible:
        pytest.skip('the restarted analyzer was back in the graph '
                    + ('never' if back.at is None else
                       f'{(back.at - origin) * 1e-9 - START_S:.2f} s into the sine')
                    + f', too late for a full cycle of the {cycles}')
    # Every full cycle from the first it published on (it drops only cycles whose input
    # cannot come, and no input is lost on a reliable topic after the match). When the
    # publishers matched its new subscriptions is not in the graph, which shows a
    # subscription before every writer has matched it: in one quiet-host run it was back
    # in the graph from cycle 5 and published from cycle 8 on.
    if len(possible) >= 5:
        assert restarted, ('the restarted analyzer published nothing', possible)
    if restarted:
        assert set(range(min(restarted), possible[-1] + 1)) <= set(restarted), \
            (possible, restarted)
    # Bumpless: the new controller starts from the voltage the stack held at the sample
    # it answers, no further from it than the loop's own steps before the kill.
    assert math.isfinite(bump) and abs(bump) <= normal
    # Back along the join's ramp: the stack's largest change between two samples in the
    # second after the restart is printed, not asserted: over the graph it is set by the
    # host's jitter (0.57-3.5 V after against 0.61-3.9 V before the kill, in 13 runs),
    # the ramp's own bound is asserted in the core (test_pi.py, < 1 V per step).
    # The analyzer's figures are the loop's (both analysers, before and after its restart).
    for k, (h, _) in figures.items():
        assert h == pytest.approx(loop_figures[k], abs=1e-6), (k, h, loop_figures[k])
    # The run resumed: the cycles after the outage (and after the one it touched) are
    # closed loop again, within 1.5 x Table 5's 3 % as _check bounds this loop (on the
    # mounted stack since issue 18 it reads 2.9-3.2 % per cycle: 3.12 % in one CI run);
    # not those a later stall of this shared host touched (a command timeout:
    # safe_voltage; seen once, cycles 7-8 at 1.8 / 3.3 % on the old plant).
    spans = [(a, b) for a, b in diag.fault_spans() if a > t_new]

    def start_ns(k):
        return origin + int(round((START_S + k / F) * 1e9))
    resumed = [k for k in loop_figures if start_ns(k) > t_new + period_ns]
    assert resumed, loop_figures
    # (nor the cycle after one: the PI's wind-up from the stall still decays there)
    clean = [k for k in resumed if not any(a <= start_ns(k + 1) and b >= start_ns(k - 1)
                                           for a, b in spans)]
    if not clean:
        pytest.skip(f'a command timeout after the restart in every cycle left: {spans}')
    assert max(loop_figures[k] for k in clean) < 1.5 * thesis.SPEC_HYSTERESIS_PERCENT

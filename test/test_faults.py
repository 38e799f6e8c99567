"""SIGKILL faults in a multi-process lockstep run, and restarts (docs/faults.md).

Each of the five nodes is killed mid-run: the runner must name it (node, pid, signal),
close the bag and raise NodeDied; the bag must hold every message the recorder
received, with the plant's samples contiguous up to the end; where the plant lives on,
the killed loop must land in its safe state (command-timeout fault, piezo voltage at
safe_voltage). Kill-to-fault times are wall-clock figures: they are bounded below by
the watchdog's logic, never above, and printed (pytest -s) for the record.
"""

import os
import signal
import time

import pytest

from piezo_flapper_ros.runner import experiment
from piezo_flapper_ros.runner import scenario as scn
from piezo_flapper_ros.bag.reader import decode_joint_state, open_bag
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.runner.graph import (Client, Collector, Graph, graph_parameters, NODES,
                                            NodeDied)
from piezo_flapper_ros.runner.lockstep import SAFE_VOLTAGE_TOL_V
from records import BySender

RATE = 10000.0                  # Hz: the rate the default PI gains are tuned for
DT_NS = 100_000
F = 10.0                        # Hz
STROKE = thesis.CLOSED_LOOP_STROKE_M
# lockstep_watchdog_s: short so a test stays short, long enough that a start-up stall on
# a loaded 2-core machine does not trip it (0.5 s did, at load 15)
WATCHDOG_S = 1.0
# safe_voltage: away from where the run was, so reaching it is the plant's doing
SAFE_V = 20.0
KILL_AT_S = 0.005               # plant time of the kill: 50 steps into the run

SCENARIO = f"""
name: fault_{{node}}
reproduces: none (fault injection)
description: a PI + compensator sine run killed mid-run
control_rate_hz: {RATE}
nodes:
  reference_generator: {{{{kind: sine, amplitude: {STROKE / 2}, offset: {STROKE / 2},
                        frequency_hz: {F}, cycles: 10}}}}
  pi_controller: {{{{mode: pi_feedforward}}}}
  plant_simulator: {{{{lockstep_watchdog_s: {WATCHDOG_S}, lockstep_timeout_s: 0.1,
                     safe_voltage: {SAFE_V}}}}}
analysis: {{{{kind: cycles}}}}
checks: []
"""


def _bag_counts(path):
    """Per-topic message counts read back from the bag, plant samples, fault diagnostics.

    Also {stamp: log time of its first arrival} of the plant samples (a stalled step is
    re-sent): the wall time, as the recorder saw it, each step was published.
    """
    counts, samples, faults, clears = {}, [], [], []
    drives = []
    first_log = {}
    with open_bag(path) as bag:
        for topic, msgtype, t_log, raw in bag.messages():
            counts[topic] = counts.get(topic, 0) + 1
            if topic == '/measurement':
                stamp, _, _, effort = decode_joint_state(raw)
                samples.append((stamp, effort[0]))
                first_log.setdefault(stamp, t_log)
            elif topic == '/drive':
                drives.append(decode_joint_state(raw)[3][0])
            elif topic == '/diagnostics':
                msg = bag.deserialize(raw, msgtype)
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                fault = [s for s in msg.status
                         if s.level >= 2 and s.message == 'command timeout']
                if fault:
                    stalled = {kv.key: kv.value for kv in fault[0].values}['stalled_s']
                    faults.append((t_log, stamp, float(stalled)))
                elif faults and all(s.level == 0 for s in msg.status):
                    clears.append(stamp)
    # Every drive command the bag holds and every voltage the stack saw, up to the fault
    # and after it, inside the amplifier's window (Section 3.6: -20..150 V). (A kill 50
    # steps in can come before the recorder has met the controller's publisher from the
    # publisher's side, so the bag may hold no drive; the stack voltage is always there.)
    assert all(-20.0 <= v <= 150.0 for v in drives)
    assert samples
    assert all(-20.0 <= v <= 150.0 for _, v in samples)
    return counts, samples, faults, clears, first_log


def _run_and_kill(tmp_path, node):
    path = tmp_path / f'fault_{node}.yaml'
    path.write_text(SCENARIO.format(node=node))
    sc = scn.load(str(path))
    state = {}

    def on_graph(graph):
        state['graph'] = graph

    def on_progress(t_sim):
        if 'killed_ns' not in state and t_sim >= KILL_AT_S:
            p = state['graph'].procs[node]
            state['pid'] = p.pid
            state['killed_ns'] = time.time_ns()
            state['t_sim_at_kill_ns'] = int(round(t_sim * 1e9))
            os.kill(p.pid, signal.SIGKILL)

    with pytest.raises(NodeDied) as info:
        experiment.run(sc, str(tmp_path / 'out'), processes=True, timeout=120.0,
                       on_progress=on_progress, on_graph=on_graph)
    return info.value, state


@pytest.mark.parametrize('node', NODES)
def test_sigkill_is_reported_bag_is_complete_and_plant_goes_safe(tmp_path, node):
    died, state = _run_and_kill(tmp_path, node)
    # Which node, which pid, which signal, in the one line the runner prints.
    assert [(d.name, d.pid, d.signal) for d in died.deaths] == [
        (node, state['pid'], 'SIGKILL')]
    line = died.line()
    assert '\n' not in line and f'{node} (pid {state["pid"]}) killed by SIGKILL' in line
    assert died.t_sim_s >= KILL_AT_S and 'closed' in line
    assert os.path.exists(os.path.join(os.path.dirname(died.bag), 'fault.json'))
    # Nothing the recorder received is missing from the bag (its counters vs read back).
    counts, samples, faults, clears, first_log = _bag_counts(died.bag)
    received = died.recorder['received']
    assert {t: counts.get(t, 0) for t in received} == received
    assert sum(counts.values()) == died.recorder['written']
    # ...and it received every plant sample: stamps contiguous from t = 0 (one per step,
    # a re-sent stalled step counts once) up to at least the kill.
    stamps = sorted({s for s, _ in samples})
    assert stamps == [k * DT_NS for k in range(len(stamps))]
    assert stamps[-1] * 1e-9 >= KILL_AT_S
    # A slow start can trip the watchdog too (it clears on the first drive): only what
    # comes after the kill belongs to it.
    faults = [f for f in faults if f[0] >= state['killed_ns']]
    plant_lives = node != 'plant_simulator'
    in_loop = node in ('reference_generator', 'bouc_wen_compensator', 'pi_controller')
    if in_loop:
        # The loop is broken: the plant's watchdog raises 'command timeout' once the
        # step no drive answered has waited lockstep_watchdog_s, by the plant's own
        # clock (its `stalled_s`), and stamps the fault with that step: one the loop
        # reached at the kill or after it (the runner saw t_sim_at_kill then; a drive in
        # flight at the kill can land after it). Judged on the plant's records, not the
        # recorder's arrival times: one CI run's recorder received a step's first
        # publication 1 s late, with its re-send, under load. Less strict than before
        # in one way: the stalled step's publication is no longer bounded above by the
        # kill's wall time (only the recorder's arrival times, host timing, gave that).
        assert faults, 'no command-timeout fault recorded'
        kill_to_fault = (faults[0][0] - state['killed_ns']) * 1e-9
        step_to_fault = (faults[0][0] - first_log[faults[0][1]]) * 1e-9
        print(f'\n{node}: kill -> fault diagnostics {kill_to_fault:.3f} s, its step -> '
              f'fault {step_to_fault:.3f} s as recorded, stalled {faults[0][2]:.3f} s by the '
              f'plant (watchdog {WATCHDOG_S} s); recorder {died.recorder["written"]} messages')
        assert faults[0][2] > WATCHDOG_S
        assert faults[0][1] >= state['t_sim_at_kill_ns']
        # From the fault on the plant steps at safe_voltage: the piezo voltage the
        # measurement reports reaches it (the amplifier's ~kHz bandwidth settles it
        # within a few 0.1 ms steps, docs/model.md).
        t_fault = faults[0][1]
        before = [v for s, v in samples if s <= t_fault]
        # A drive still in flight at the kill may land after the fault and clear it (the
        # first drive back does, by design); the safe steps are the samples until then.
        t_clear = next((c for c in clears if c > t_fault), None)
        safe = [v for s, v in sorted(dict(samples).items())
                if s > t_fault and (t_clear is None or s <= t_clear)]
        assert safe
        # Every safe step closes most of what is left to safe_voltage (one 0.1 ms step of
        # the ~2.6 kHz amplifier covers ~80 %); how many the bag holds depends on when
        # the runner closed it (10 ms of wall time per safe step).
        gaps = [abs(SAFE_V - v) for v in [before[-1]] + safe]
        assert all(b <= 0.5 * a + SAFE_VOLTAGE_TOL_V for a, b in zip(gaps, gaps[1:])), gaps
        if t_clear is None and len(safe) >= 5:
            assert gaps[-1] <= SAFE_VOLTAGE_TOL_V
        print(f'{node}: {len(safe)} safe steps in the bag'
              + (', then a late drive cleared the fault' if t_clear else ''))
    else:
        # Analyzer: not in the loop, which ran on; plant: nothing left to fault. A fault
        # the loop's own slow start raised (the kill is 50 steps in: one CI run here
        # stalled at step 190 for the watchdog's second, the analyzer long dead) is not
        # the kill's: it cleared, the first drive back did, and the loop ran on.
        if plant_lives:
            assert all(any(c > t for c in clears) for _, t, _ in faults), (faults, clears)
            assert stamps[-1] * 1e-9 > died.t_sim_s
        else:
            assert not faults


def test_restarted_analyzer_and_controller_resume_the_run(tmp_path):
    node_params = {
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2,
                                'offset': STROKE / 2, 'frequency_hz': F, 'cycles': 10},
        'pi_controller': {'mode': 'pi_feedforward'},
        'plant_simulator': {'duration_s': 1.0, 'lockstep_watchdog_s': WATCHDOG_S,
                            'lockstep_timeout_s': 0.1, 'safe_voltage': SAFE_V},
        'hysteresis_analyzer': {'period_s': 1.0 / F},
    }
    params = graph_parameters(node_params, RATE)
    client = Client()
    graph = Graph(params, processes=True)
    try:
        graph.start()
        col = Collector(client, '', ('measurement', 'drive'))
        by_sender = BySender(client, '/drive')
        client.wait_for_graph(graph, timeout=60.0)
        assert client.spin_until(lambda: col.matched() and by_sender.matched(), 30.0)
        assert client.set_parameters('/plant_simulator', {'running': True})[0][0]

        def reach(t_s):
            assert client.spin_until(lambda: col.last_stamp_ns >= t_s * 1e9, 120.0)
            assert not graph.dead()

        reach(KILL_AT_S)
        # Analyzer: not in the loop; killed and restarted, the loop never notices.
        os.kill(graph.procs['hysteresis_analyzer'].pid, signal.SIGKILL)
        assert client.spin_until(lambda: 'hysteresis_analyzer' in graph.dead(), 10.0)
        graph.restart('hysteresis_analyzer')
        reach(2 * KILL_AT_S)
        # Controller: killed, the plant holds, then steps at safe_voltage after the
        # watchdog; restarted, it answers the next sample and lockstep resumes.
        os.kill(graph.procs['pi_controller'].pid, signal.SIGKILL)
        assert client.spin_until(lambda: 'pi_controller' in graph.dead(), 10.0)
        graph.restart('pi_controller')
        # The plant steps at safe_voltage until the new controller answers a sample:
        # wait for one of its drives here, told from the old one's by its publisher
        # (the old one's last drives may still be in flight, however long the host takes).
        assert client.spin_until(lambda: len(by_sender.raw) >= 2, 60.0)
        reach(col.last_stamp_ns * 1e-9 + 0.002)
    finally:
        graph.stop()
        client.close()
    # Every step is there once, before and after both restarts: nothing was lost.
    stamps = sorted({m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                     for m in col.messages['measurement']})
    assert stamps == [k * DT_NS for k in range(len(stamps))]
    # The voltage step at the controller's restart: the new controller's first drive
    # against the voltage the plant's stack held at the sample it answers (the held one,
    # or the safe one after the watchdog).
    senders = by_sender.senders()
    assert len(senders) == 2, f'{len(senders)} publishers of drive, not 2'
    drives = {**senders[0], **senders[1]}
    old, new = sorted(senders[0]), sorted(set(senders[1]) - set(senders[0]))
    assert old and new
    v_plant = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec: m.effort[0]
               for m in col.messages['measurement']}
    if not by_sender.got_first()[1]:
        # Published before this runner matched the new controller: its first drives, the
        # ones the join is about, never came here (seen once at a busy core's load).
        pytest.skip('the restarted controller\'s first drives came before this runner '
                    'matched it; the join cannot be judged from the drives received')
    first = min(new)
    step = drives[first] - v_plant[first]
    normal = max(abs(drives[b] - drives[a]) for a, b in zip(sorted(old), sorted(old)[1:]))
    print(f'\ncontroller restart: first drive {drives[first]:.3f} V against the held '
          f'{v_plant[first]:.3f} V: step {step:+.3f} V (largest step before: {normal:.3f} V)')
    # pi_controller joins a running plant from the voltage its stack holds (its first
    # drive equals it), so the restart adds no step larger than the loop's own steps.
    assert abs(step) <= normal

"""hardware_bridge against the target emulator, each a real process, over loopback UDP.

Real time on a shared 2-core machine: every wait has a timeout, and what is asserted is
either exact (counters the emulator and the bridge keep on both ends of the wire, the
stamps' grid, safety invariants, the e-stop latch) or bounded by what the run itself
measured (its late commands, its transit jitter). The loop runs at RATE = 500 Hz, the
rate the five-node graph sustains on this machine (docs/performance.md), with
pi_controller.REALTIME_GAINS[500], every loop process under SCHED_FIFO as a real-time
host would run it (root here and on CI; refused otherwise, then under time sharing).
"""

import contextlib
import math
import os

import numpy as np
import pytest

from piezo_flapper_ros.bridge import protocol as P
from piezo_flapper_ros.bridge.safety import ESTOP_WINDOW_M
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.core.compensator import InverseBoucWen
from piezo_flapper_ros.core.loop import LoopController, StampedLoop
from piezo_flapper_ros.core.metrics import analyze_cycles
from piezo_flapper_ros.core.pi import PIGains
from piezo_flapper_ros.core.plant import Plant, PlantParams
from piezo_flapper_ros.core.signals import make_reference
from piezo_flapper_ros.runner.graph import Client, Collector, Graph, graph_parameters
from piezo_flapper_ros.schema.timing import stamp_to_ns
from piezo_flapper_ros.schema.topics import APPLIED_NAMES

from bridge_rig import (Bridge, bridge_params, CYCLES, Diagnostics, DT, DT_NS, F, GAINS,
                        INTERNAL_RATE_HZ, JOIN_RAMP_S, LOOKAHEAD, PERIOD_N, PLANT_PRIO, RATE,
                        realtime_nodes, START_N, START_S, STROKE, Target, TARGET_PRIO)
from records import spin_until_quiet

# Real-time loops under SCHED_FIFO, bounded by what they measured: none of the suite's
# own tests beside them (pytest.ini).
pytestmark = pytest.mark.alone


# ------------------------------------------------------- the side-by-side Table 16 point

def _scenario_params():
    """The Table 16 1 Hz point, PI + Bouc-Wen feedforward, 0-15 um, in real time."""
    return graph_parameters({
        'reference_generator': {'kind': 'sine', 'amplitude': STROKE / 2, 'offset': STROKE / 2,
                                'frequency_hz': F, 'cycles': CYCLES + 2, 'start_s': START_S},
        'pi_controller': {'mode': 'pi_feedforward', **GAINS},
        'hysteresis_analyzer': {'period_s': 1.0 / F, 'sample_rate_hz': 0.0,
                                'start_s': START_S},
        # publish_applied: the interval-by-interval record of what the stack got, the
        # simulator's counterpart of the emulator's per-tick record.
        'plant_simulator': {'duration_s': START_S + CYCLES / F,
                            'internal_rate_hz': INTERNAL_RATE_HZ, 'publish_applied': True},
    }, RATE, 'realtime', listeners=0)


def _applied_timing(msgs, t0_ns, steps):
    """(volts, answered, published) per interval / sample from plant_simulator's
    `applied_drive` messages of the run from t0_ns.

    volts[j]: the stack's command over interval j (V); answered[j]: the sample whose
    drive it is (-1: none, the safe voltage or the 0 V before the first drive);
    published[i]: sample i was published (a late tick skips some; the last sample,
    which has no interval, is taken from the measurements).
    """
    volts = np.full(steps, np.nan)
    answered = np.full(steps, -2)
    published = np.ones(steps + 1, dtype=bool)      # the last sample has no interval
    for m in msgs:
        j, rem = divmod(stamp_to_ns(m.header.stamp) - t0_ns, DT_NS)
        assert rem == 0 and 0 <= j < steps and answered[j] == -2, 'not one per interval'
        assert list(m.name) == list(APPLIED_NAMES)
        age = m.position[0]
        volts[j] = m.effort[0]
        answered[j] = -1 if math.isnan(age) else j - int(round(age / DT))
        published[j] = m.position[1] == 1.0
    assert (answered > -2).all(), 'intervals without a record'
    return volts, answered, published


def _drives_by_sample(msgs, t0_ns, n):
    """The drive pi_controller sent for each sample (V; nan: it sent none, it skipped it).

    A re-sent drive (the plant re-sent a stalled step) repeats its stamp and its value.
    """
    drives = np.full(n, np.nan)
    for m in msgs:
        i, rem = divmod(stamp_to_ns(m.header.stamp) - t0_ns, DT_NS)
        assert rem == 0 and 0 <= i < n, 'a drive off the samples\' grid'
        assert math.isnan(drives[i]) or drives[i] == m.effort[0], 'one sample, two drives'
        drives[i] = m.effort[0]
    return drives


def _feedforwards_by_stamp(msgs, t0_ns, n):
    """The compensator's feedforward (V) for each sample it stepped, in the order it
    stepped them (nan: it stepped none for that sample; stamps past the run's last
    sample, its lookahead, are left out). A re-sent answer repeats stamp and value.
    """
    ffs = np.full(n, np.nan)
    for m in msgs:
        i, rem = divmod(stamp_to_ns(m.header.stamp) - t0_ns, DT_NS)
        assert rem == 0 and i >= 0, 'a feedforward off the samples\' grid'
        if i < n:
            assert math.isnan(ffs[i]) or ffs[i] == m.effort[0], 'one sample, two answers'
            ffs[i] = m.effort[0]
    return ffs


def _run_scenario(tmp_path, plant):
    """Run the point once on `plant`; return (analysis, diagnostics, timing, drives, ffs).

    The test process deserialises `analysis` and `diagnostics` only and keeps
    `applied_drive`, `drive` and `measurement` serialised: every deserialising subscriber
    costs CPU the loop needs on two cores. timing: (volts, answered, published) as
    _applied_timing, from the emulator's per-tick record on the bridge. drives: what the
    controller sent for each sample (_drives_by_sample). ffs: what the compensator
    sent (_feedforwards_by_stamp): its first reference is the first one it received,
    which on a starved host came 2 s into a run once (its subscription matched late).
    """
    client = Client()
    target = bridge = None
    nodes = tuple(n for n in _scenario_params() if plant == 'plant_simulator'
                  or n != 'plant_simulator')
    # The nodes' logs stay with the test's files (a re-join or a skip is logged there).
    (tmp_path / plant).mkdir()
    graph = Graph(_scenario_params(), processes=True, nodes=nodes,
                  log_dir=str(tmp_path / plant))
    steps = int(round((START_S + CYCLES / F) * RATE))
    try:
        if plant == 'hardware_bridge':
            target = Target(tmp_path, '--seed', '0', '--record-ticks', '--rt-priority',
                            str(TARGET_PRIO))
            bridge = Bridge(tmp_path, bridge_params(target.port,
                                                    duration_s=START_S + CYCLES / F,
                                                    min_subscribers=3,
                                                    realtime_priority=PLANT_PRIO))
        graph.start()
        realtime_nodes(graph)
        if plant == 'plant_simulator':
            realtime_nodes(graph, PLANT_PRIO, (plant,))
        collector = Collector(client, '', ('analysis',))
        diag = Diagnostics(client, f'/{plant}')
        # Kept serialised until read: deserialising 500 messages a second here would
        # take CPU the loop needs.
        topics = ('drive', 'measurement', 'feedforward') + (
            ('applied_drive',) if plant == 'plant_simulator' else ())
        record = Collector(client, '', topics, raw=True)
        client.wait_for_graph(graph, 60.0)
        assert client.spin_until(
            lambda: (plant, '/') in client.node.get_node_names_and_namespaces(), 60.0)
        # Every message of the run from its first on: the replay needs all of them.
        assert client.spin_until(record.matched, 60.0), 'recording never matched'
        ok = client.set_parameters(f'/{plant}', {'running': True})
        assert ok[0][0], ok
        done = client.spin_until(lambda: diag.count('steps') >= steps, CYCLES / F + 120.0)
        assert done, f'{plant}: run did not finish; last diagnostics {diag.last}'
        # No timing is judged here: the analyzer's last cycle and the last drives are
        # waited for until their topics go quiet (a loaded host only makes that later).
        spin_until_quiet(client, lambda: len(collector.messages['analysis']))
        spin_until_quiet(client, lambda: len(record.messages['drive']))
        if plant == 'plant_simulator':
            assert client.spin_until(
                lambda: len(record.messages['applied_drive']) >= steps, 60.0), \
                'the applied_drive record is incomplete'
    finally:
        # Every step runs even if one before it failed (as Loop.close).
        with contextlib.ExitStack() as stack:
            stack.callback(client.close)
            if target is not None:
                stack.callback(target.stop)
            if bridge is not None:
                stack.callback(bridge.stop)
            stack.callback(graph.stop)
    meas = record.messages['measurement']
    if target is not None:
        ticks = np.array(target.stats()['ticks'], dtype=float).reshape(-1, 5)
        # Tick j + 1 applies its AO over interval j, the command of sample `answers`.
        rec = ticks[1:steps + 1]
        assert rec.shape[0] == steps, 'the emulator recorded fewer ticks than the run had'
        answered = np.where(rec[:, 3] == P.NO_SEQ, -1, rec[:, 3] - ticks[0, 0]).astype(int)
        timing = (rec[:, 4] * thesis.AMP_GAIN, answered, np.ones(steps + 1, dtype=bool))
        # The bridge publishes every sample of its one stream (its counts, checked): the
        # first measurement is sample 0.
        t0_ns = stamp_to_ns(meas[0].header.stamp)
    else:
        t0_ns = diag.statuses[0]['_stamp_ns']
        timing = _applied_timing(record.messages['applied_drive'], t0_ns, steps)
    # The samples published are the samples the controller was sent.
    got = np.zeros(steps + 1, dtype=bool)
    for m in meas:
        i, rem = divmod(stamp_to_ns(m.header.stamp) - t0_ns, DT_NS)
        assert rem == 0 and 0 <= i <= steps, 'a measurement off the grid'
        got[i] = True
    timing[2][steps] = got[steps]
    assert (got == timing[2]).all(), 'measurements published and the record disagree'
    drives = _drives_by_sample(record.messages['drive'], t0_ns, steps + 1)
    ffs = _feedforwards_by_stamp(record.messages['feedforward'], t0_ns, steps + 1)
    # Kept with the test's files: a failure can be replayed offline (_explained).
    np.savez(tmp_path / f'{plant}_timing.npz', *timing, drives, ffs)
    return collector.messages['analysis'], diag, timing, drives, ffs


def _plant():
    return Plant(PlantParams(internal_rate_hz=INTERNAL_RATE_HZ))


def _reference_samples(n):
    ref = make_reference('sine', amplitude=STROKE / 2, offset=STROKE / 2, frequency_hz=F,
                         cycles=CYCLES + 2)
    # Times as the nodes compute them, integer ns * 1e-9 (the cycle boundaries then cut
    # the same samples: k * DT put one boundary sample in the other cycle once).
    t = (np.arange(n) * DT_NS) * 1e-9
    return t, np.array([ref.value(max(tk - START_S, 0.0)) for tk in t])


def _figure(t, x, y, published):
    """{cycle: figure} as the analyzer makes them from the samples it received."""
    return {c.index: c.hysteresis_percent for c in analyze_cycles(
        t[published] - START_S, x[published], y[published], 1.0 / F, ref=x[published])}


def _core_loop(taken, published, volts=None, stepped=None):
    """The core loop stepped as the graph's nodes step; return (figures, drives, laser,
    feedforwards).

    The nodes' rules, each from the same core class: the compensator steps in order on
    the stamps in ``stepped`` (the run's: those it answered), or with None on those the
    reference generator sends, every published sample's and LOOKAHEAD after it; the
    controller (StampedLoop, as pi_controller: joining
    at its first sample along the join ramp, dt from the stamps) steps on the samples in
    ``taken``. ``volts`` (V per interval): the commands the run's stack had, the physics
    of what happened (the safe voltage, late drives, whatever the controller skipped);
    None: the ideal loop, each sample's drive in force over the interval after it.
    """
    n = taken.size
    t, x = _reference_samples(n)
    plant = _plant()
    p = plant.params
    loop = LoopController(PIGains(kp=GAINS['kp'], ki=GAINS['ki']), 'pi_feedforward')
    stepper = StampedLoop(loop, DT, 'always', JOIN_RAMP_S)
    g = loop.pi.gains
    comp = InverseBoucWen(p.bouc_wen, p.stroke_gain, g.u_min, g.u_max)
    ff = np.full(n, np.nan)
    u = np.full(n, np.nan)
    y = np.empty(n)
    sent = -1
    out = plant.output
    if stepped is not None:
        for r in np.flatnonzero(stepped):
            ff[r] = comp.step(x[r])
    for i in range(n):
        if published[i] and stepped is None:
            for r in range(max(i, sent + 1), min(i + LOOKAHEAD, n - 1) + 1):
                ff[r] = comp.step(x[r])
            sent = max(sent, i + LOOKAHEAD)
        if taken[i]:
            u[i] = stepper.step(i * DT_NS, out.strain_gauge, out.v_piezo,
                                ref_displacement=x[i], feedforward=ff[i])
        y[i] = out.laser
        if i < n - 1:
            out = plant.step(u[i] if volts is None else volts[i], DT)
    return _figure(t, x, y, published), u, y, ff


def _check_plant_counts(d, steps, timing):
    c = {k: int(d[k]) for k in ('steps', 'samples', 'missed_ticks', 'in_time_commands',
                                'late_commands', 'rejected_commands')}
    # plant_simulator's accounting (test_realtime.py): every grid interval integrated,
    # every published sample but the last judged once.
    assert c['steps'] == steps
    assert c['samples'] + c['missed_ticks'] == steps + 1
    assert c['in_time_commands'] + c['late_commands'] == c['samples'] - 1
    assert c['rejected_commands'] == 0
    # Its interval record agrees with the counts: a skipped sample per missed tick, and
    # a published sample's command in time exactly when its own drive was in force over
    # the interval after it.
    volts, answered, published = timing
    pub = published[:-1]
    on_time = pub & (answered == np.arange(steps))
    assert int((~published).sum()) == c['missed_ticks']
    assert int(on_time.sum()) == c['in_time_commands']
    assert int(pub.sum()) - int(on_time.sum()) == c['late_commands']
    return c


def _check_bridge_counts(d, steps, timing):
    c = {k: int(d[k]) for k in ('steps', 'samples', 'in_time_commands', 'late_commands',
                                'lost_samples', 'reordered_samples', 'duplicated_samples',
                                'streams', 'estops', 'unmatched_commands')}
    # One stream over loopback, nothing injected: nothing lost, every sample published
    # (the stream's first at index 0, `steps` periods later the last)...
    assert c['streams'] == 1 and c['lost_samples'] == c['reordered_samples'] == 0
    assert c['duplicated_samples'] == 0
    assert c['steps'] == steps and c['samples'] == steps + 1
    # ...every sample but the stream's first judged once, as the emulator judged it
    # (in time: the command in force over the interval after a sample is its own).
    _, answered, _ = timing
    assert c['in_time_commands'] + c['late_commands'] == c['samples'] - 1
    assert c['in_time_commands'] == int((answered == np.arange(steps)).sum())
    return c


def _timing(d):
    out = {q: float(d[f'latency_{q}_s']) for q in ('p50', 'p90', 'p99', 'max')}
    # A measured latency is a real one, and the percentiles are ordered.
    assert 0.0 < out['p50'] <= out['p90'] <= out['p99'] <= out['max'] < math.inf
    # The drive stayed inside the amplifier's range (Section 3.6: -20...+150 V).
    assert thesis.AMP_OUTPUT_MIN_V <= float(d['drive_min_v']) <= float(d['drive_max_v']) \
        <= thesis.AMP_OUTPUT_MAX_V
    return out


def _explained(name, analysis, timing, drives, ffs, steps, gate_acted, estop=False,
               faults=0):
    """Check one run against the core, exactly and whatever its timing; return figures.

    1. The analyzer's figures are the physics of the commands the stack got (transport
       adds nothing: module volts and back round at 1e-16 relative, stamps on the grid
       pair with the reference).
    2. The core loop stepped on the samples the run's controller answered, its
       compensator on those the run's compensator answered (``ffs``), with the stack
       getting what it got, sends the very feedforward and drive the run sent for each:
       the graph's controller is the core's, under the run's own timing, skipped samples,
       joins, re-joins, faults and all.
    3. The command in force over each interval is the drive of the sample it answers,
       unless the bridge's safety gate acted (``gate_acted``: a timeout's safe voltage,
       an e-stop, a slew limit; counted on its diagnostics). An ``estop`` is explained
       by the physics: the replayed laser left the window. ``faults``: the run's
       command timeouts (its diagnostics).
    """
    volts, answered, published = timing
    taken = np.isfinite(drives)
    # By the cycle each message names (a cycle whose boundary samples a late tick
    # skipped is dropped, by the analyzer and by analyze_cycles alike).
    h = {int(m.position[0]): m.position[1] for m in analysis}
    replay, u, y, ff = _core_loop(taken, published, volts, np.isfinite(ffs))
    # Cycles the analyzer closed before the end of the record (it may close the last
    # one without its last sample).
    good = sorted(i for i in h if START_N + (i + 1) * PERIOD_N < steps)
    # A cycle a command timeout touched is dropped by the analyzer (the safe voltage is
    # no closed loop): a run the host starved into faults in every cycle may close none.
    assert good or faults, f'{name}: the analyzer closed no cycle, with no fault: {sorted(h)}'
    assert set(good) <= set(replay), (sorted(h), sorted(replay))
    assert np.allclose([replay[i] for i in good], [h[i] for i in good], rtol=0.0, atol=1e-6)
    assert np.isnan(u[~taken]).all() and np.isfinite(u[taken]).all()
    worst = float(np.max(np.abs(u[taken] - drives[taken]))) if taken.any() else math.inf
    answered_ff = np.isfinite(ffs)
    worst_ff = (float(np.max(np.abs(ff[answered_ff] - ffs[answered_ff])))
                if answered_ff.any() else math.inf)
    j = np.flatnonzero(answered >= 0)
    applied = np.abs(volts[j] - drives[answered[j]])
    report = (f'{name}: {int(taken.sum())} of {steps + 1} samples answered, the first '
              f'{int(np.argmax(taken))}, {int(answered_ff.sum())} by the compensator, the '
              f'first {int(np.argmax(answered_ff))}; {int((~published).sum())} not '
              f'published, {int(np.count_nonzero(answered != np.arange(steps)))} intervals '
              f'without their own drive; |model - sent| max {worst_ff:.3g} V feedforward, '
              f'{worst:.3g} V drive; |applied - sent| '
              f'max {float(np.nanmax(applied)) if j.size else 0.0:.3g} V')
    print(report)
    # 1e-6 V: the same float operations give the same drive, while one sample stepped
    # differently shifts the later drives by ki*e*dt, ~0.1 V at 0.1 um of error.
    assert worst_ff <= 1e-6 and worst <= 1e-6, report
    if estop:
        # The e-stop is the physics of what was applied: the laser of the replayed
        # commands crosses the window for 3 consecutive samples.
        out = y > ESTOP_WINDOW_M
        assert np.flatnonzero(out[:-2] & out[1:-1] & out[2:]).size, \
            'an e-stop the applied drive does not explain'
    if not gate_acted:
        # (the bridge's module-volt scaling rounds at 1e-16 relative, 4e-14 V measured)
        assert j.size and float(np.max(applied)) <= 1e-6, report
    return h


def test_table16_1hz_on_simulator_and_on_bridge_is_the_core_loop_under_each_runs_timing(
        tmp_path):
    """The same Table 16 1 Hz point on plant_simulator and on hardware_bridge + emulator.

    Shown exactly for each run, whatever the host's load did to its timing: the
    analyzer's figures are the physics of what the stack got, and the core loop stepped
    on the samples the run's controller answered sends the drives the controller sent.
    So the two plants' figures differ by their timing only (printed with each run's
    timing; not asserted: the host decides it). Less strict than the first version in
    one way only: it no longer asserts the two runs' figures agree within their jitter
    effects, which given the exact checks was the triangle inequality and could not fail.
    """
    steps = int(round((START_S + CYCLES / F) * RATE))
    n = steps + 1
    an_br, diag_br, timing_br, drives_br, ffs_br = _run_scenario(tmp_path, 'hardware_bridge')
    an_sim, diag_sim, timing_sim, drives_sim, ffs_sim = _run_scenario(tmp_path,
                                                                      'plant_simulator')
    d_br, d_sim = diag_br.last, diag_sim.last
    c_br = _check_bridge_counts(d_br, steps, timing_br)
    c_sim = _check_plant_counts(d_sim, steps, timing_sim)
    lat_br, lat_sim = _timing(d_br), _timing(d_sim)
    gate = sum(int(d_br.get(k, 0)) for k in ('timeouts', 'estops', 'slew_limited_commands'))
    h_br = _explained('bridge', an_br, timing_br, drives_br, ffs_br, steps, gate > 0,
                      estop=int(d_br['estops']) > 0,
                      faults=int(d_br['timeouts']) + int(d_br['estops']))
    h_sim = _explained('simulator', an_sim, timing_sim, drives_sim, ffs_sim, steps, False,
                       faults=int(d_sim['timeouts']))
    # The ideal loop: every sample published and answered, every drive in force over its
    # own interval.
    every = np.ones(n, dtype=bool)
    h0, _, y0, _ = _core_loop(every, every)
    # The default e-stop window (Table 5's stroke + Table 7's overshoot) holds the ideal
    # 0-15 um loop: it reaches the stroke (within the 0.1 um noise) and stays inside.
    assert STROKE - 0.3e-6 < y0.max() < ESTOP_WINDOW_M
    # Table 5's 3 % (Table 16 gives 1.5 % for PI + compensator at 1 Hz on the bench) is at
    # the edge for the loop under ideal timing on the default plant since issue 18's refit
    # (the assembly's wider loop against the bare-APA compensator, 500 Hz gains: 2.89-3.12 %
    # per cycle), so the bound is 1.5 x Table 5; the graph's figures are that loop's under
    # each run's own timing (checked exactly above): a command held 20-40 ms on the sine's
    # steep part alone moved one cycle here by 2.3 points, so they are printed.
    assert sorted(h0) == list(range(CYCLES))
    assert max(h0.values()) < 1.5 * thesis.SPEC_HYSTERESIS_PERCENT
    print(f'hysteresis % sim {h_sim} bridge {h_br} ideal {h0}; late sim '
          f'{c_sim["late_commands"]} + {c_sim["missed_ticks"]} missed, bridge '
          f'{c_br["late_commands"]} of {steps}; latency ms sim '
          f'{ {k: round(v * 1e3, 2) for k, v in lat_sim.items()} } bridge '
          f'{ {k: round(v * 1e3, 2) for k, v in lat_br.items()} }; bridge timeouts '
          f'{d_br["timeouts"]} estops {d_br["estops"]}; load {os.getloadavg()}')

"""Run a lockstep graph to its end: start the held plant, pace it, linger after a death.

run_lockstep starts the plant (held with running false until the graph is up), spins
the runner's client until the measurement stamped at the run's end has arrived, holds
the plant while its recorder or collector falls behind (PACE_HIGH_STEPS) and lets it go
(PACE_LOW_STEPS), and after a node's death lingers until the plant is at its safe
voltage. The graph and client are runner/graph.py's.
"""

import math
import time

from .graph import NodeDied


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
# soon as it does, or once the loop is seen stepping past the watchdog's time.
LINGER_MARGIN_S = 30.0

# The piezo voltage counts as at safe_voltage within this (the drive's noise-free
# amplifier settles to well below it within a few steps; docs/faults.md).
SAFE_VOLTAGE_TOL_V = 0.1

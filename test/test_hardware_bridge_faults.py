"""hardware_bridge's fault handling against the target emulator, each a real process.

Injected loss, duplication and reordering; a killed emulator or controller; the e-stop
window; hostile drives; a rate mismatch; the nidaqmx backend's one-line refusals; the
target_emulator node. Waits and bounds as in test_hardware_bridge.py (its docstring);
the processes come from test/bridge_rig.py.
"""

import math
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from sensor_msgs.msg import JointState
import yaml

from piezo_flapper_ros.bridge import protocol as P
from piezo_flapper_ros.bridge.keys import load_key
from piezo_flapper_ros.bridge.safety import ESTOP_WINDOW_M, START_GRACE_S
from piezo_flapper_ros.runner.graph import Client
from piezo_flapper_ros.schema.timing import stamp_to_ns

from bridge_rig import (Bridge, bridge_params, Diagnostics, DT, DT_NS, free_port, key_file_for,
                        Loop, measurements_from_bag, process_env, RATE, stamps_of, start_process,
                        stop_process, Target, TARGET_PRIO)

# Real-time loops under SCHED_FIFO, bounded by what they measured: none of the suite's
# own tests beside them (pytest.ini).
pytestmark = pytest.mark.alone


def test_injected_loss_duplication_and_reordering_are_counted_exactly(tmp_path):
    loop = Loop(tmp_path, ('--drop', '0.02', '--duplicate', '0.02', '--reorder', '0.02',
                           '--fault-seed', '3'), bridge={'duration_s': 2.0})
    try:
        loop.start()
        loop.wait(lambda: loop.collector.last_stamp_ns > 0 and loop.diag.count('steps') > 0
                  and loop.bridge.proc.poll() is None, 30.0, 'no samples')
        first = loop.collector.messages['measurement'][0]
        end = stamp_to_ns(first.header.stamp) + 2 * 10**9
        loop.wait(lambda: loop.collector.last_stamp_ns >= end, 30.0, 'run not finished')
        assert loop.bridge.proc.poll() is None, 'the bridge died'
        # The emulator first, so that nothing is injected after the bridge's last
        # diagnostics (it streams until stopped; stopping the bridge first lost the race
        # by one reordered sample once); then the bridge's next diagnostics hold it all.
        loop.target.stop()
        n = len(loop.diag.statuses)
        loop.client.spin_until(lambda: len(loop.diag.statuses) >= n + 3, 5.0)
    finally:
        loop.close()
    d = loop.diag.last
    c = loop.target.stats()['counts']
    # Loopback loses nothing itself: the bridge's counts are what the emulator injected.
    assert c['injected_drop'] > 0 and c['injected_duplicate'] > 0 and c['injected_reorder'] > 0
    assert int(d['lost_samples']) == c['injected_drop']
    assert int(d['duplicated_samples']) == c['injected_duplicate']
    assert int(d['reordered_samples']) == c['injected_reorder']
    # Published stamps: increasing, on the 2 ms grid; a dropped or reordered sample (one
    # older than a sample already out is not published) leaves one missing grid point.
    st = stamps_of(loop.collector.messages['measurement'])
    gaps = np.diff(st)
    assert np.all(gaps > 0) and np.all(gaps % DT_NS == 0)
    assert int(np.sum(gaps // DT_NS - 1)) == \
        int(d['lost_samples']) + int(d['reordered_samples'])


def test_emulator_killed_mid_run_is_a_fault_and_a_new_one_is_picked_up(tmp_path):
    port = free_port()
    loop = Loop(tmp_path, port=port, bridge={'target_timeout_s': 0.1})
    second = None
    try:
        loop.start()
        loop.wait(lambda: loop.diag.count('samples') > 300, 30.0, 'no samples')
        loop.target.kill()
        t_kill = time.monotonic()
        before = loop.collector.last_stamp_ns
        loop.wait(lambda: 'real-time target lost' in loop.diag.last.get('_message', ''),
                  10.0, 'no target-lost fault')
        lost_after = loop.diag.last['_t'] - t_kill
        assert loop.diag.last['_level'] == 2          # ERROR
        assert loop.bridge.proc.poll() is None, 'the bridge died with its target'
        second = Target(tmp_path, '--rt-priority', str(TARGET_PRIO), port=port,
                        name='target2')
        loop.wait(lambda: int(loop.diag.last.get('streams', 0)) == 2
                  and loop.collector.last_stamp_ns > before + 200 * DT_NS, 30.0,
                  'no second stream')
    finally:
        loop.close()
        if second is not None:
            second.stop()
    d = loop.diag.last
    assert int(d['target_losses']) == 1 and int(d['target_restarts']) == 1
    # The fault is published by the 50 ms housekeeping once the target is silent for
    # target_timeout_s (0.1 s): within 0.15 s of the kill, plus scheduling.
    print(f'target-lost fault {lost_after * 1e3:.1f} ms after the kill')
    assert lost_after < 1.0
    st = stamps_of(loop.collector.messages['measurement'])
    assert np.all(np.diff(st) > 0) and np.all(np.diff(st) % DT_NS == 0)


def _late_after(ticks, meas, stamp_ns):
    """Consecutive late ticks at the target right after the sample stamped stamp_ns."""
    # One stream, nothing lost: sample i of the bag is the emulator's streamed tick i.
    i = int((stamp_ns - meas['stamp'][0]) // DT_NS) + 1
    n = 0
    while i + n < len(ticks) and ticks[i + n, 2] == 0:
        n += 1
    return n


def _jitter_bound(d):
    """Late ticks a safe command can meet, from the run's own measured transit jitter.

    The bridge sends a safe command from its receive thread as the sample comes in, so
    it misses its tick only while the receive side lags: a lag of J (the largest the
    bridge measured, one-way transit above its least) queues J / period samples whose
    commands come too late. + 3 ticks: the return leg, and the lag after taking the
    sample (lock, GIL), which the bridge does not measure.
    """
    return int(math.ceil(float(d['transit_jitter_max_s']) / DT)) + 3


def test_controller_killed_mid_run_watchdog_acts_within_its_timeout(tmp_path):
    v_min, v_max, timeout_s = -5.0, 40.0, 0.05
    loop = Loop(tmp_path, ('--record-ticks',), controller=True, collect=(),
                bridge={'v_min': v_min, 'v_max': v_max, 'command_timeout_s': timeout_s},
                bag_topics=('measurement', 'drive', 'diagnostics'))
    try:
        loop.start()
        # Running, past the stream's start grace (the watchdog's command_timeout_s holds
        # from then on), and the drive has met the 40 V ceiling (15 um needs ~45 V).
        grace = int(START_GRACE_S * RATE)
        loop.wait(lambda: loop.diag.count('in_time_commands') > 150
                  and loop.diag.count('samples') > grace + 50
                  and loop.diag.count('clamped_commands') > 0, 30.0, 'loop not running')
        loop.graph.procs['pi_controller'].kill()
        loop.wait(lambda: 'command timeout' in loop.diag.last.get('_message', ''), 10.0,
                  'no watchdog fault')
        loop.client.spin_until(lambda: False, 0.3)
        loop.finish()
        assert loop.bridge.proc.poll() is None
    finally:
        loop.close()
    meas, drives, diags = measurements_from_bag(tmp_path / 'bag')
    d = loop.diag.last
    ticks = np.array(loop.target.stats()['ticks'], dtype=float).reshape(-1, 5)
    # After the kill nothing can clear the watchdog (a drive still in flight answers a
    # sample older than the timeout: stale), so a second trip came before the kill: the
    # host held the live controller's answers back past command_timeout_s. The watchdog
    # did its job, but the test's premise (one silence, the kill's) does not hold.
    if int(d['timeouts']) > 1:
        pytest.skip(f"the watchdog also tripped {int(d['timeouts']) - 1} times before the "
                    f"kill: {d['late_commands']} of {int(d['samples']) - 1} commands late "
                    f"(load {os.getloadavg()[0]:.1f})")
    # The bag holds every published sample, on the grid, and the bridge's accounting
    # holds exactly (one stream, nothing lost over loopback).
    assert meas['stamp'].size == int(d['samples']) == int(d['steps']) + 1
    assert np.all(np.diff(meas['stamp']) == DT_NS)
    assert int(d['in_time_commands']) + int(d['late_commands']) == int(d['samples']) - 1
    assert int(d['timeouts']) == 1
    # The drive voltage never left its window (effort = the amplifier monitor reading).
    assert meas['v'].min() >= v_min - 1e-9 and meas['v'].max() <= v_max + 1e-9
    # The PI's 0-15 um sine needs ~45 V (Section 4.3): the 40 V ceiling was reached
    # (the amplifier's first-order lag settles to 1e-6 within a 2 ms period).
    assert meas['v'].max() == pytest.approx(v_max, abs=1e-3)
    # The watchdog counts samples (the target's clock): it fires at the first sample more
    # than command_timeout_s after the newest one the controller answered, exactly. (The
    # bridge names that sample: the test process lags the SCHED_FIFO loop and cannot
    # have every drive the controller sent before it was killed.)
    t_d = int(d['watchdog_answered_stamp_ns'])
    fired = int(d['watchdog_stamp_ns'])
    print(f'watchdog fired {(fired - t_d) * 1e-6:.1f} ms after the newest answered sample')
    assert fired - t_d == round(timeout_s * 1e9) + DT_NS
    assert drives['stamp'].size and drives['stamp'].max() <= t_d
    # Its ramp (1e5 V/s: 200 V a step, more than the 40 V ceiling) puts 0 V in force at
    # the first tick after it whose safe command was in time at the target (the emulator's
    # record says which), and from then on the drive stays at safe_voltage. 1e-5 V: the
    # amplifier's first-order lag (2.9 kHz) leaves e^(-2 pi 2902 x 2 ms) ~ 1e-16 of a step.
    first = int(np.flatnonzero(meas['stamp'] > fired)[0])
    held = _late_after(ticks, meas, fired)
    assert first + held < meas['v'].size
    assert np.all(np.abs(meas['v'][first + held:]) < 1e-5), held
    bound = _jitter_bound(d)
    print(f'{held} late ticks before the safe voltage was in force (bound {bound})')
    assert held <= bound
    # The fault is in the bag, as an ERROR from the bridge.
    faults = [m for _, level, m, _ in diags if level == 2]
    assert any('command timeout' in m for m in faults)


def test_estop_default_window_latches_past_the_stroke_until_reset(tmp_path):
    # A 0-18 um sine: past the default window's +16.5 um (Table 5's 15 um + Table 7's
    # 10 % overshoot); the side-by-side test shows 0-15 um stays inside it.
    peak = 18e-6
    loop = Loop(tmp_path, controller=True, collect=(), peak=peak,
                bag_topics=('measurement', 'diagnostics'))
    try:
        loop.start()
        if not loop.client.spin_until(lambda: int(loop.diag.last.get('estops', 0)) >= 1,
                                      30.0):
            # The loop reaches 18 um only while the controller keeps its deadlines: with
            # most of its commands late (91 % measured once at load 10) it never gets
            # there. That is the host, not the e-stop; a host keeping time must latch.
            d = loop.diag.last
            late, n = int(d.get('late_commands', 0)), int(d.get('samples', 1)) - 1
            if n > 0 and late / n >= 0.5:
                pytest.skip(f'no e-stop in 30 s with {late} of {n} commands late '
                            f'(load {os.getloadavg()[0]:.1f}): the loop never reached 18 um')
            pytest.fail(f'no e-stop within 30 s; last diagnostics {d}')
        loop.client.spin_until(lambda: False, 0.5)
        latched = loop.diag.last
        res = loop.client.set_parameters('/hardware_bridge', {'estop_reset': True})
        assert res == [(True, '')]
        loop.wait(lambda: any(d['estop'] == 'clear' for d in loop.diag.statuses
                              if d['_t'] > latched['_t']), 10.0, 'e-stop not cleared')
        loop.wait(lambda: loop.client.get_parameters('/hardware_bridge', ['estop_reset'])
                  == {'estop_reset': False}, 10.0, 'estop_reset not read back false')
        loop.finish()
    finally:
        loop.close()
    assert latched['estop'].startswith('emergency stop') and latched['_level'] == 2
    # The controller kept pushing (its drives ignored, or stale if it lagged that far).
    assert int(latched['ignored_commands']) + int(latched['stale_commands']) > 0
    meas, _, diags = measurements_from_bag(tmp_path / 'bag')
    assert meas['stamp'].size == int(loop.diag.last['samples'])
    # Exact: it latched at the third consecutive sample above the window (estop_samples
    # 3), the first such run in the stream; nothing below the window counted.
    out = meas['laser'] > ESTOP_WINDOW_M
    assert not np.any(meas['laser'] < -ESTOP_WINDOW_M)
    runs = np.flatnonzero(out[:-2] & out[1:-1] & out[2:])
    assert runs.size
    third = int(runs[0]) + 2
    assert meas['stamp'][third] == int(latched['estop_stamp_ns'])
    # The safe command goes out from the receive thread (no ROS hop): 0 V is in force
    # within the run's own jitter bound (see _jitter_bound) of the latch.
    safe = np.flatnonzero((np.arange(len(meas['v'])) > third) & (np.abs(meas['v']) < 0.05))
    bound = _jitter_bound(latched)
    print(f'safe voltage {safe[0] - third if safe.size else None} samples after the latch '
          f'(bound {bound + 1})')
    assert safe.size and safe[0] - third <= 1 + bound
    # Latched: the flapper came back inside the window and the drive stayed at 0 V
    # (for the 100 samples checked here; the reset came 0.5 s after the latch).
    inside = np.flatnonzero(np.abs(meas['laser'][safe[0]:]) < ESTOP_WINDOW_M)
    assert inside.size > 100
    assert np.all(np.abs(meas['v'][safe[0]:safe[0] + inside[0] + 100]) < 0.05)


def test_non_finite_and_out_of_window_drives_never_reach_the_amplifier(tmp_path):
    v_max, slew = 40.0, 1.0e4        # V, V/s: at most 10 V per 1 ms sample
    # The test process answers slower than a period: the emulator applies late commands
    # (command_window 50) so that what the bridge let through reaches the amplifier.
    loop = Loop(tmp_path, ('--command-window', '50'),
                bridge={'v_max': v_max, 'slew_limit_v_per_s': slew,
                        # The test process may lag seconds behind: keep its drives fresh.
                        'command_timeout_s': 10.0})
    sent = {'nan': 0, 'big': 0}
    from rclpy.qos import QoSProfile
    pub = loop.client.node.create_publisher(JointState, '/drive', QoSProfile(depth=100))

    def answer(msg):
        k = sent['nan'] + sent['big']
        if k >= 400:
            return
        bad = k % 5 == 0
        sent['nan' if bad else 'big'] += 1
        out = JointState()
        out.header.stamp = msg.header.stamp
        out.name = ['drive']
        out.effort = [math.nan if bad else 200.0]
        pub.publish(out)

    loop.client.node.create_subscription(JointState, '/measurement', answer, 100)
    try:
        loop.wait(lambda: loop.client.node.count_subscribers('/drive') >= 1, 30.0, 'no drive')
        loop.start()
        loop.wait(lambda: sent['nan'] + sent['big'] >= 400, 30.0, 'not all drives sent')
        loop.wait(lambda: int(loop.diag.last.get('rejected_commands', -1)) == sent['nan'],
                  10.0, 'rejected count')
    finally:
        loop.close()
    d = loop.diag.last
    assert int(d['clamped_commands']) > 0 and int(d['slew_limited_commands']) > 0, d
    eff = np.array([m.effort[0] for m in loop.collector.messages['measurement']])
    assert eff.max() <= v_max + 1e-9
    # The amplifier model follows its input with a first-order lag: never faster than it.
    assert np.max(np.diff(eff)) <= slew * DT_NS * 1e-9 + 1e-9
    assert eff.max() == pytest.approx(v_max, abs=1e-6)


def test_rate_mismatch_is_a_fault_and_the_target_is_not_started(tmp_path):
    client = Client()
    target = Target(tmp_path, '--rate', '250')      # the bridge expects RATE
    bridge = Bridge(tmp_path, bridge_params(target.port, running=True, min_subscribers=0))
    diag = Diagnostics(client)
    try:
        assert client.spin_until(lambda: 'target runs at 250 Hz' in
                                 diag.last.get('_message', ''), 30.0), diag.last
    finally:
        bridge.stop()
        target.stop()
        client.close()
    assert diag.last['_level'] == 2 and int(diag.last['samples']) == 0


def _run_daqmx_bridge(tmp_path, extra_path=''):
    pfile = tmp_path / 'p.yaml'
    with open(pfile, 'w') as f:
        yaml.safe_dump({'/hardware_bridge': {'ros__parameters': {'backend': 'nidaqmx'}}}, f)
    env = process_env()
    if extra_path:
        env['PYTHONPATH'] = extra_path + os.pathsep + env['PYTHONPATH']
    r = subprocess.run([sys.executable, '-m', 'piezo_flapper_ros.nodes.hardware_bridge',
                        '--ros-args', '--params-file', str(pfile)], env=env,
                       capture_output=True, text=True, timeout=60)
    err = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2
    assert len(err) == 1 and 'Traceback' not in r.stderr
    # One sentence: a single full stop, at the end.
    assert err[0].count('. ') == 0 and err[0].rstrip().endswith('.')
    return err[0]


def test_nidaqmx_backend_without_the_package_fails_in_one_sentence(tmp_path):
    assert 'needs the nidaqmx Python package' in _run_daqmx_bridge(tmp_path)


def test_nidaqmx_backend_without_the_driver_fails_in_one_sentence(tmp_path):
    # The package present, the NI driver not: what nidaqmx 1.7 raises then (its
    # DaqNotFoundError message, two sentences) on the first call into the driver.
    pkg = tmp_path / 'fake' / 'nidaqmx'
    pkg.mkdir(parents=True)
    (pkg / '__init__.py').write_text('')
    (pkg / 'system.py').write_text(
        'class System:\n'
        '    @staticmethod\n'
        '    def local():\n'
        '        raise OSError("Could not find an installation of NI-DAQmx. Please ensure '
        'that NI-DAQmx is installed on this machine or contact National Instruments '
        'for support.")\n')
    line = _run_daqmx_bridge(tmp_path, str(tmp_path / 'fake'))
    assert 'cannot reach the NI-DAQmx driver' in line and 'Please ensure' not in line


def test_target_emulator_node_speaks_the_protocol_and_takes_live_fault_rates(tmp_path):
    port = free_port()
    pfile = tmp_path / 'te.yaml'
    with open(pfile, 'w') as f:
        yaml.safe_dump({'/target_emulator': {'ros__parameters': {
            'port': port, 'key_file': str(key_file_for(tmp_path))}}}, f)
    proc = start_process([sys.executable, '-m', 'piezo_flapper_ros.nodes.target_emulator',
                          '--ros-args', '--params-file', str(pfile)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    client = Client()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', 0))
    sock.settimeout(0.2)
    host = P.HostEnd(load_key(key_file_for(tmp_path)))
    try:
        assert client.spin_until(
            lambda: ('target_emulator', '/') in client.node.get_node_names_and_namespaces(),
            60.0)
        assert client.set_parameters('/target_emulator', {'drop_rate': 0.1}) == [(True, '')]
        # One fault per sample: 0.1 + 0.95 > 1 is refused, the old value stays.
        res = client.set_parameters('/target_emulator', {'reorder_rate': 0.95})
        assert not res[0][0] and 'must not exceed 1' in res[0][1]
        assert client.get_parameters('/target_emulator', ['reorder_rate']) == {
            'reorder_rate': 0.0}
        samples = []
        deadline = time.monotonic() + 30.0
        while len(samples) < 200 and time.monotonic() < deadline:
            sock.sendto(host.seal(P.Heartbeat(seq=0, t_ns=0, state=P.STATE_RUN,
                                              rate_hz=RATE)), ('127.0.0.1', port))
            try:
                pkt = host.open(sock.recv(2048))
            except socket.timeout:
                continue
            if isinstance(pkt, P.Sample):
                samples.append(pkt.seq)
        assert len(samples) >= 200
        # Samples are missing: the live 10 % drop rate is in force.
        assert samples[-1] - samples[0] + 1 > len(samples)
    finally:
        sock.close()
        client.close()
        stop_process(proc)
    # Without --ros-args it is the plain command line, no ROS.
    r = subprocess.run([sys.executable, '-m', 'piezo_flapper_ros.nodes.target_emulator',
                        '--port', '0', '--duration', '0.2', '--key-file',
                        str(key_file_for(tmp_path))], env=process_env(), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and 'listening on' in r.stdout

"""SIGINT / SIGTERM end a node cleanly, every time (nodes/shutdown.py).

With rclpy's own handlers a SIGTERM to an idle pi_controller was an RCLError traceback
(exit 1) about once in 20 and lost, the process waiting forever, about once in 100. The
mechanism is checked deterministically in a child interpreter (a signal while the
executor is blocked in its wait, one before the node exists, a second one while shutting
down); the node executables are then stopped, idle and busy, and must exit with status 0,
no traceback, within a bound.
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from piezo_flapper_ros.runner.graph import Client

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXIT_BOUND_S = 10.0   # generous for a loaded 2-core host; measured 0.25-0.5 s idle


def _env():
    return dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))


def _script(body, timeout=60.0):
    code = textwrap.dedent('''
        import os, signal, threading, time
        import rclpy
        from rclpy.context import Context
        from piezo_flapper_ros.ros.node_runner import make_executor
        from rclpy.signals import SignalHandlerOptions
        from piezo_flapper_ros.ros.shutdown import ShutdownSignals
        signals = ShutdownSignals()
        ctx = Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node('shutdown_probe', context=ctx)
        executor = make_executor(ctx)
        executor.add_node(node)
    ''') + textwrap.dedent(body)
    return subprocess.run([sys.executable, '-c', code], env=_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_signal_wakes_an_executor_blocked_in_its_wait():
    # Nothing else in the wait set ever fires: only the signal's guard can end spin().
    r = _script('''
        signals.attach(node)
        def later():
            time.sleep(0.5)
            os.kill(os.getpid(), signal.SIGTERM)
        threading.Thread(target=later, daemon=True).start()
        t0 = time.monotonic()
        signals.spin(executor)
        print('woke', signals.signum, round(time.monotonic() - t0, 3))
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    ''')
    assert r.returncode == 0, r.stderr
    word, signum, elapsed = r.stdout.split()
    assert word == 'woke' and int(signum) == signal.SIGTERM
    assert 0.4 <= float(elapsed) < 5.0


def test_signal_before_the_node_is_attached_is_not_lost():
    r = _script('''
        os.kill(os.getpid(), signal.SIGINT)
        assert signals.received.wait(5.0)
        signals.attach(node)
        signals.spin(executor)
        print('returned', signals.signum)
    ''')
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ['returned', str(int(signal.SIGINT))]


def test_second_signal_while_shutting_down_exits_at_once():
    r = _script('''
        signals.attach(node)
        os.kill(os.getpid(), signal.SIGTERM)
        signals.spin(executor)
        print('cleanup starts', flush=True)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30.0)   # a cleanup that hangs
        print('not reached')
    ''')
    assert r.returncode == 128 + signal.SIGTERM
    assert r.stdout.split('\n')[0] == 'cleanup starts' and 'not reached' not in r.stdout


def _spawn(node, *params):
    args = [a for p in params for a in ('-p', p)]
    return subprocess.Popen([sys.executable, '-m', f'piezo_flapper_ros.nodes.{node}',
                             '--ros-args', *args], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _kill(p):
    # A node whose test failed before stopping it must not outlive the test.
    if p.poll() is None:
        p.kill()
        p.communicate()


def _stop(p, sig):
    t0 = time.monotonic()
    p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=EXIT_BOUND_S)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail(f'{p.args[2]} did not exit within {EXIT_BOUND_S} s of {sig.name}')
    return p.returncode, err, time.monotonic() - t0


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_idle_node_stops_cleanly_every_time(sig):
    client = Client()
    times = []
    try:
        for i in range(6):
            p = _spawn('pi_controller', f'kp:={1.0e5 + i}')
            try:
                got = client.get_parameters('/pi_controller', ['kp'], timeout=60.0)
                assert got['kp'] == 1.0e5 + i
                rc, err, elapsed = _stop(p, sig)
            finally:
                _kill(p)
            assert rc == 0 and 'Traceback' not in err, err
            times.append(elapsed)
    finally:
        client.close()
    print(f'{sig.name}: exit times {[round(t, 3) for t in times]} s')


def test_busy_node_stops_cleanly():
    # Real time: the plant ticks on its own 1 kHz timer, so the signal lands mid-callback
    # or mid-wait at random.
    client = Client()
    try:
        for _ in range(3):
            p = _spawn('plant_simulator', 'time_mode:=realtime')
            try:
                client.get_parameters('/plant_simulator', ['time_mode'], timeout=60.0)
                time.sleep(0.3)   # not synchronisation: let it run some ticks first
                rc, err, _ = _stop(p, signal.SIGTERM)
            finally:
                _kill(p)
            assert rc == 0 and 'Traceback' not in err, err
    finally:
        client.close()

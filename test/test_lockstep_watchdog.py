"""The lockstep watchdog: no drive for lockstep_watchdog_s of wall time, then safe steps.

plant_simulator alone in a composed graph, a test client answering its samples until it
stops: the plant raises the command-timeout fault, steps on at safe_voltage one step per
10 ms wall poll (ros/plant_steppers.py LockstepStepper) and resumes with the first drive
that answers a sample of the fault. Moved from test_realtime.py (issue 19), `alone` as
it was there: the watchdog counts wall time.
"""

import math

from diagnostic_msgs.msg import DiagnosticArray
import pytest
from sensor_msgs.msg import JointState

from piezo_flapper_ros.runner.graph import Client, Graph
from piezo_flapper_ros.ros.messages import entry, joint_state
from piezo_flapper_ros.ros.qos import lockstep_publisher, lockstep_subscription
from piezo_flapper_ros.schema.timing import stamp_to_ns

pytestmark = pytest.mark.alone


def test_lockstep_watchdog_steps_to_safe_voltage_and_resumes():
    """No drive for lockstep_watchdog_s of wall time: fault, safe steps, then resume."""
    watchdog_s = 0.3
    graph = Graph({'plant_simulator': {'running': False, 'min_subscribers': 1,
                                       'lockstep_watchdog_s': watchdog_s,
                                       'safe_voltage': 0.0, 'publish_applied': True}},
                  nodes=('plant_simulator',))
    client = Client()
    answer = [True]
    meas = []
    applied = {}
    try:
        graph.start()
        pub = lockstep_publisher(client.node, JointState, 'drive')

        def on_measurement(m):
            t = stamp_to_ns(m.header.stamp)
            meas.append((t, m.effort[0]))
            if answer[0]:
                pub.publish(joint_state(t, ('drive',), effort=(100.0,)))

        lockstep_subscription(client.node, JointState, 'measurement', on_measurement)
        lockstep_subscription(client.node, JointState, 'applied_drive', lambda m: applied.update(
            {stamp_to_ns(m.header.stamp): (entry(m, 'drive', 'effort'),
                                           entry(m, 'drive', 'position'),
                                           entry(m, 'sample', 'position'))}))
        diag = []
        client.node.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda m: diag.extend((s.level, s.message) for s in m.status), 100)
        assert client.spin_until(lambda: pub.get_subscription_count() > 0, 30.0)
        assert client.set_parameters('/plant_simulator', {'running': True}) == [(True, '')]
        assert client.spin_until(lambda: len(meas) > 200, 30.0)
        answer[0] = False
        n_stop = len(meas)
        # 10 ms a safe step once the watchdog fired: wait for 30 of them.
        assert client.spin_until(lambda: len(meas) > n_stop + 30, watchdog_s + 30.0)
        plant = graph.composed['plant_simulator']
        assert plant.fault == 'command timeout' and plant.counts['timeouts'] == 1
        assert any(level == b'\x02' and msg == 'command timeout' for level, msg in diag)
        # The stack discharged to safe_voltage: 100 V over a 2.9 kHz first-order amplifier
        # is below 1 mV within 0.7 ms of plant time, 7 steps at 10 kHz (core/plant.py).
        assert abs(meas[-1][1]) < 1e-3
        # Simulated time went on, one step per sample, none skipped.
        stamps = [t for t, _ in meas]
        assert all(b - a == 100_000 for a, b in zip(stamps, stamps[1:]))
        answer[0] = True
        pub.publish(joint_state(meas[-1][0], ('drive',), effort=(100.0,)))
        n_back = len(meas)
        assert client.spin_until(lambda: len(meas) > n_back + 200, 30.0)
        assert plant.fault == '' and plant.counts['timeouts'] == 1
        safe = plant.counts['safe_steps']
        assert 30 <= safe <= len(meas)
        # The per-interval record: every step's, the answered ones at 100 V with age 0, the
        # safe ones at safe_voltage answering nothing (age nan); every sample published.
        client.spin_until(lambda: False, 0.2)
        keys = sorted(applied)
        assert keys == list(range(0, len(keys) * 100_000, 100_000))
        assert set(keys) <= {t for t, _ in meas}
        rec = [applied[t] for t in keys]
        assert sum(1 for v, age, _ in rec if math.isnan(age) and v == 0.0) == safe
        assert sum(1 for v, age, _ in rec if age == 0.0 and v == 100.0) == len(rec) - safe
        assert all(pub == 1.0 for _, _, pub in rec)
    finally:
        graph.stop()
        client.close()

"""Synthetic runs with known answers for the offline-analysis tests (not a test module).

A sine reference and an output lagging it, written as a bag by rosbags; the analysis of
a bag at a path.
"""

import math

import numpy as np
from rosbags.typesys import get_typestore, Stores

from piezo_flapper_ros.bag import analysis
from piezo_flapper_ros.bag.reader import encode_joint_state, open_bag

JS = 'sensor_msgs/msg/JointState'
TOPICS = {'/measurement': JS, '/reference': JS}
START = 1_700_000_000_000_000_000   # log time base (ns); only its order matters
A = 7.5e-6                          # half of the thesis's 0-15 um stroke (Table 16)
F = 10.0                            # Hz, Table 16's fastest sine
LAG = 0.05                          # rad: the output lags the reference
RATE = 10000.0                      # Hz, control rate
CYCLES = 5                          # Section 4.3: 5 cycles


def ts():
    return get_typestore(Stores.ROS2_KILTED)


def sine_run(order='reference first', lag=LAG, cycles=CYCLES, duplicates=False):
    """(messages, t_ns, r, y): a sine reference and an output lagging it by ``lag``.

    ``order`` changes only how the topics interleave in the bag ('reference first',
    'reference late': written 7 steps after its measurement); ``duplicates`` sends every
    reference twice, as the reference_generator's re-send path does for half of them.
    """
    dt_ns = int(round(1e9 / RATE))
    n = int(round(cycles / F * RATE)) + 1
    t_ns = np.arange(n, dtype=np.int64) * dt_ns
    th = 2.0 * math.pi * F * t_ns * 1e-9
    r = A * (1.0 - np.cos(th))
    y = A * (1.0 - np.cos(th - lag))
    refs = [encode_joint_state(int(t), ('reference',), (float(v),)) for t, v in zip(t_ns, r)]
    meas = [encode_joint_state(int(t), ('strain_gauge', 'laser'), (float(v), float(v)),
                               (1.0, 1.0)) for t, v in zip(t_ns, y)]
    msgs = []
    delay = 7 if order == 'reference late' else 0
    for k in range(n + delay):
        if k < n and delay == 0:
            msgs.append(('/reference', refs[k]))
            if duplicates:
                msgs.append(('/reference', refs[k]))
        if k < n:
            msgs.append(('/measurement', meas[k]))
        if delay and k >= delay:
            msgs.append(('/reference', refs[k - delay]))
            if duplicates:
                msgs.append(('/reference', refs[k - delay]))
    return [(topic, START + i, raw) for i, (topic, raw) in enumerate(msgs)], t_ns, r, y


SINE_INFO = {'analysis': {'kind': 'sine', 'period_s': 1.0 / F, 'input_signal': 'reference',
                          'output_signal': 'laser', 'sample_rate_hz': 1000.0}}


def grid(t_ns, *arrays, step=10):
    """Return the samples the 1 kHz analysis grid keeps (every 10th 10 kHz step)."""
    return [a[::step] for a in (t_ns * 1e-9,) + arrays]


def analyze_bag(path, overrides=None):
    """Return the report of bag.analysis.analyze on the bag at path."""
    with open_bag(path) as bag:
        return analysis.analyze(bag, overrides)[0]

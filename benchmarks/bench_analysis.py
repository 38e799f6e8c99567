"""Offline analysis speed against just reading the same bag with rosbags.

    python benchmarks/bench_analysis.py [--duration 60] [--rate 10000] [--keep DIR]

Writes a synthetic lockstep-like bag with the rosbags Writer (MCAP): `measurement` and
`reference` at ``rate`` Hz for ``duration`` s (a 10 Hz 0-15 um sine, the output lagging
it by 0.05 rad with 0.033 um noise), then times, on the same bag:

1. read: iterate AnyReader.messages() over those two topics (raw CDR, nothing decoded);
2. read + deserialize: the same, each message deserialised by rosbags;
3. analyze: piezo_flapper_ros.bag.analysis.analyze (pairing, CycleAnalyzer, report;
   no plots), as `analyze <bag> --no-plots` runs it.

Each pass runs once; the table gives CPU time (process_time, the figure to compare on a
shared machine) and wall time. All three are linear in the number of messages (the
analysis keeps one cycle of samples), so the ratios do not depend on the duration; the
absolute times scale with duration * rate.
"""

import argparse
import math
import os
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from piezo_flapper_ros.bag.analysis import analyze  # noqa: E402
from piezo_flapper_ros.bag.reader import encode_joint_state, open_bag  # noqa: E402
from piezo_flapper_ros.bag.recorder import write_bag  # noqa: E402

JS = 'sensor_msgs/msg/JointState'
AMPLITUDE = 7.5e-6
FREQUENCY_HZ = 10.0
LAG_RAD = 0.05


def messages(duration, rate, seed=0):
    """Yield (topic, log ns, raw) of the synthetic run in the order a recorder sees it."""
    rng = np.random.default_rng(seed)
    dt_ns = int(round(1e9 / rate))
    n = int(round(duration * rate)) + 1
    start = 1_700_000_000_000_000_000
    w = 2.0 * math.pi * FREQUENCY_HZ
    for k in range(n):
        t_ns = k * dt_ns
        t = t_ns * 1e-9
        ref = AMPLITUDE * (1.0 - math.cos(w * t))
        y = AMPLITUDE * (1.0 - math.cos(w * t - LAG_RAD)) + 3.3e-8 * rng.standard_normal()
        log = start + 2 * k * 1000
        yield 'reference', log, encode_joint_state(t_ns, ('reference',), (ref,))
        yield 'measurement', log + 1000, encode_joint_state(
            t_ns, ('strain_gauge', 'laser'), (y, y), (0.0, 0.0))


def make_bag(path, duration, rate):
    run_info = {'analysis': {'kind': 'sine', 'period_s': 1.0 / FREQUENCY_HZ,
                             'input_signal': 'reference', 'output_signal': 'laser',
                             'sample_rate_hz': 1000.0}}
    topics = {'/measurement': JS, '/reference': JS}
    write_bag(path, topics, ((f'/{t}', log, raw) for t, log, raw in
                             messages(duration, rate)), run_info)


def time_read(path, decode):
    """Return ((cpu s, wall s), messages) of one pass over the two topics."""
    with open_bag(path) as bag:
        c0, w0 = time.process_time(), time.perf_counter()
        n = 0
        for _, msgtype, _, raw in bag.messages(['/measurement', '/reference']):
            if decode:
                bag.deserialize(raw, msgtype)
            n += 1
        return (time.process_time() - c0, time.perf_counter() - w0), n


def time_analyze(path):
    """Return ((cpu s, wall s), report) of one analysis."""
    with open_bag(path) as bag:
        c0, w0 = time.process_time(), time.perf_counter()
        report, _ = analyze(bag)
        return (time.process_time() - c0, time.perf_counter() - w0), report


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--duration', type=float, default=60.0, help='run length (s)')
    p.add_argument('--rate', type=float, default=10000.0, help='step rate (Hz)')
    p.add_argument('--keep', help='write the bag here and keep it')
    args = p.parse_args()
    tmp = None
    if args.keep:
        path = args.keep
    else:
        tmp = tempfile.mkdtemp(prefix='pfr_bench_')
        path = os.path.join(tmp, 'bag')
    try:
        t0 = time.perf_counter()
        make_bag(path, args.duration, args.rate)
        size = sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))
        print(f'bag: {args.duration:g} s at {args.rate:g} Hz, {size / 1e6:.1f} MB, '
              f'written in {time.perf_counter() - t0:.1f} s')
        read, n = time_read(path, False)
        deser, _ = time_read(path, True)
        ana, report = time_analyze(path)
        print(f'messages: {n}; cycles analysed: {len(report["hysteresis_percent"]["per_cycle"])}, '
              f'hysteresis {report["hysteresis_percent"]["mean"]:.3f} % '
              f'(ellipse: 100 sin(lag) = {100 * math.sin(LAG_RAD):.3f} %)')
        print('| pass | CPU s | CPU us/message | analyze / pass (CPU) | wall s |')
        print('|---|---|---|---|---|')
        for name, (cpu, wall) in (('read (raw)', read), ('read + deserialize', deser),
                                  ('analyze', ana)):
            print(f'| {name} | {cpu:.2f} | {cpu / n * 1e6:.2f} | {ana[0] / cpu:.2f} | '
                  f'{wall:.2f} |')
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == '__main__':
    main()

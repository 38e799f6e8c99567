"""Recording runs into bags: real lockstep runs, a recorder process under signals, refusals.

Every wait has a timeout and waits for something observable (message counts, the
recorder's ~/status); none sleeps.
"""

import json
import math
import os
import signal
import subprocess
import sys

from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import pytest
import rclpy
from rclpy.context import Context
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
import yaml

from piezo_flapper_ros import __version__
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.bag.report import analyze_bag
from piezo_flapper_ros.bag.reader import (decode_joint_state, encode_joint_state, open_bag,
                                          repair_bag)
from piezo_flapper_ros.bag.recorder import (BagRecorder, RecorderError, snapshot_parameters,
                                            write_bag)
from piezo_flapper_ros.runner.graph import Client, Graph, graph_parameters
from piezo_flapper_ros.ros.node_runner import make_executor
from piezo_flapper_ros.schema.timing import stamp_to_ns

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RATE = 10000.0                     # Hz, control rate of the runs
DT_NS = int(1e9 / RATE)
KEEP_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
JS = 'sensor_msgs/msg/JointState'
LIVE_TOPICS = ('measurement', 'reference', 'feedforward', 'drive', 'analysis')


def _row(m):
    return stamp_to_ns(m.header.stamp), list(m.name), list(m.position), list(m.effort)


def record_run(path, frequency, cycles, storage='mcap'):
    """Record a composed lockstep run of ``cycles`` sine periods; return (status, live).

    ``live``: what the test's own subscriptions saw, per topic, as (stamp, name,
    position, effort). The run is over when every live topic has reached the last step's
    stamp, the analyzer has published every cycle and the recorder has at least as many
    messages of each topic as the test saw.
    """
    params = graph_parameters({'reference_generator': {'frequency_hz': frequency,
                                                       'cycles': cycles},
                               'plant_simulator': {'duration_s': cycles / frequency},
                               'hysteresis_analyzer': {'period_s': 1.0 / frequency}}, RATE,
                              # This test's live subscriptions and the recorder.
                              listeners=2, reference_listeners=2)
    end_ns = int(round(cycles / frequency * RATE)) * DT_NS
    client = Client()
    graph = Graph(params)
    live = {t: [] for t in LIVE_TOPICS}
    rec = None
    try:
        for topic in LIVE_TOPICS:
            client.node.create_subscription(JointState, topic,
                                            lambda m, t=topic: live[t].append(_row(m)),
                                            KEEP_ALL)
        graph.start()
        client.wait_for_graph(graph, 60.0)
        snap = snapshot_parameters(client, [graph.fq(n) for n in graph.nodes])
        rec = BagRecorder(client.node, path, storage=storage, parameters=snap,
                          run_info={'scenario': {'name': 'test', 'frequency_hz': frequency},
                                    'analysis': {'kind': 'sine', 'period_s': 1.0 / frequency}})
        assert client.set_parameters('/plant_simulator', {'running': True}) == [(True, '')]

        def over():
            if len(live['analysis']) < cycles:
                return False
            for t in LIVE_TOPICS[:4]:
                if not live[t] or max(r[0] for r in live[t][-3:]) < end_ns:
                    return False
            return all(rec.received[f'/{t}'] >= len(live[t]) for t in LIVE_TOPICS)

        assert client.spin_until(over, 240.0), {t: len(v) for t, v in live.items()}
        rec.close()
        return rec.status(), live
    finally:
        if rec is not None:
            rec.close()
        graph.stop()
        client.close()


def _anyreader_rows(path, topic):
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [_rosbags_row(r.deserialize(raw, c.msgtype)) for c, _, raw in r.messages(conns)]


def _rosbags_row(m):
    s = m.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec, list(m.name), list(m.position), list(m.effort)


def test_lockstep_run_round_trip(tmp_path):
    bag = tmp_path / 'run'
    status, live = record_run(bag, 10.0, 2)       # 10 Hz, 2 cycles: 2001 steps
    counts = {t: n for t, n in status['received'].items()}
    assert counts['/measurement'] == 2001         # steps 0..2000, each published once
    # rosbags reads what was recorded, every topic, plus the /run_info message.
    with AnyReader([bag]) as r:
        got = {c.topic: c.msgcount for c in r.connections}
        assert got == dict(counts, **{'/run_info': 1})
        info_conn = [c for c in r.connections if c.topic == '/run_info'][0]
        raw = next(r.messages([info_conn]))[2]
        run_info = json.loads(r.deserialize(raw, info_conn.msgtype).data)
    # The independent reader (mcap + mcap_ros2) sees the same messages, decoded the same.
    mcap_counts = {}
    mcap_meas = []
    with open(bag / 'run.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages():
            mcap_counts[channel.topic] = mcap_counts.get(channel.topic, 0) + 1
            if channel.topic == '/measurement':
                assert schema.name == 'sensor_msgs/msg/JointState'
                mcap_meas.append(_rosbags_row(msg))
    assert {t: n for t, n in mcap_counts.items()} == {t: n for t, n in got.items() if n}
    rows = _anyreader_rows(bag, '/measurement')
    assert rows == mcap_meas == live['measurement']
    # The bag says what the run was: package version and every node's parameters.
    assert run_info['version'] == __version__
    assert run_info['scenario'] == {'name': 'test', 'frequency_hz': 10.0}
    assert set(run_info['parameters']) == {
        '/plant_simulator', '/reference_generator', '/bouc_wen_compensator', '/pi_controller',
        '/hysteresis_analyzer'}
    assert run_info['parameters']['/reference_generator']['frequency_hz'] == 10.0
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert json.loads(meta['custom_data']['piezo_flapper_ros.run_info']) == run_info
    # The plant's offered QoS is stored with the topic (LOCKSTEP_QOS: reliable, volatile).
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in meta['topics_with_message_count']}
    qos = topics['/measurement']['offered_qos_profiles']
    assert [q['reliability'] for q in qos] == ['reliable']
    assert [q['durability'] for q in qos] == ['volatile']


def test_offline_report_equals_the_online_analyzer(tmp_path):
    bag = tmp_path / 'run'
    _, live = record_run(bag, 10.0, 3)            # 3 cycles: one inner cycle
    report = analyze_bag(bag, tmp_path / 'report')
    online = {int(name_pos[2][0]): dict(zip(name_pos[1], name_pos[2]))
              for name_pos in live['analysis']}
    assert sorted(online) == [0, 1, 2]
    per = report['hysteresis_percent']['per_cycle']
    assert len(per) == 3
    for k in range(3):
        # The same code on the same samples: equal to the last bit.
        assert per[k] == online[k]['hysteresis_percent']
        assert report['hysteresis_input_axis_percent']['per_cycle'][k] == \
            online[k]['hysteresis_input_axis_percent']
        assert report['max_tracking_error_m']['per_cycle'][k] == online[k]['max_tracking_error']
        assert report['rms_tracking_error_m']['per_cycle'][k] == online[k]['rms_tracking_error']
        assert report['peak_to_peak_m']['per_cycle'][k] == online[k]['peak_to_peak']
    assert report['hysteresis_percent']['mean'] == online[1]['hysteresis_percent']
    assert report['online_analysis']['agrees'] is True
    assert (tmp_path / 'report' / 'loops.png').exists()


def _dedup(rows, end_ns):
    out = []
    for row in rows:
        if row[0] <= end_ns and row not in out[-3:]:
            out.append(row)
    return out


def test_same_seed_same_bag_content(tmp_path):
    f, cycles = 40.0, 2                           # 0.05 s: 501 steps
    end_ns = int(round(cycles / f * RATE)) * DT_NS
    for name in ('a', 'b'):
        record_run(tmp_path / name, f, cycles)
    for topic in ('/measurement', '/reference', '/feedforward', '/drive', '/analysis'):
        # The reference generator re-sends some references; whether the last re-send made
        # it into the bag before the stop depends on timing, the content does not.
        a = _dedup(_anyreader_rows(tmp_path / 'a', topic), end_ns)
        b = _dedup(_anyreader_rows(tmp_path / 'b', topic), end_ns)
        assert a == b and a, topic


# ------------------------------------------------------------------ recorder process

class Publisher:
    """A node in its own context publishing JointState on /measurement, reading status."""

    def __init__(self):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
        self.node = rclpy.create_node('test_publisher', context=self.ctx)
        # The package's executor, as every node of the graph and the recorder have.
        self.executor = make_executor(self.ctx)
        self.executor.add_node(self.node)
        self.pub = self.node.create_publisher(JointState, '/measurement', KEEP_ALL)
        self.status = {}
        self.node.create_subscription(DiagnosticArray, '/recorder/status', self._on_status, 10)

    def _on_status(self, msg):
        self.status = {kv.key: int(kv.value) for kv in msg.status[0].values}

    def spin_until(self, predicate, timeout):
        import time
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def close(self):
        # LeanExecutor keeps the node's handles entered: it lets go of them first.
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def start_recorder(out, *params):
    cmd = [sys.executable, '-m', 'piezo_flapper_ros.nodes.recorder', '--ros-args',
           '-p', f'output:={out}', '-p', 'topics:=[/measurement]', '-p', 'snapshot:=false']
    for p in params:
        cmd += ['-p', p]
    return subprocess.Popen(cmd, env=dict(os.environ, PYTHONPATH=ROOT),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


N = 2000
CHUNK = 4096


def _message(i):
    return encode_joint_state(i, ('strain_gauge', 'laser'), (float(i), -float(i)), (1.0, 1.0))


@pytest.mark.parametrize('sig,storage', [('SIGINT', 'mcap'), ('SIGTERM', 'mcap'),
                                         ('SIGKILL', 'mcap'), ('SIGKILL', 'sqlite3')])
def test_recorder_process_survives_signals(tmp_path, sig, storage):
    out = tmp_path / 'bag'
    killed_mcap = sig == 'SIGKILL' and storage == 'mcap'
    # MCAP under SIGKILL: no periodic flush, so what survives is exactly the closed chunks.
    flush = '1000.0' if killed_mcap else '0.2'
    pub = Publisher()
    proc = start_recorder(out, f'storage:={storage}', f'chunk_bytes:={CHUNK}',
                          f'flush_period_s:={flush}', 'status_period_s:=0.05')
    try:
        assert pub.spin_until(lambda: pub.pub.get_subscription_count() >= 1 and pub.status,
                              60.0), proc.poll()
        for i in range(N):
            m = JointState()
            m.header.stamp.sec = i
            m.name = ['strain_gauge', 'laser']
            m.position = [float(i), -float(i)]
            m.effort = [1.0, 1.0]
            pub.pub.publish(m)
        if killed_mcap:
            def seen():
                return pub.status.get('received /measurement') == N
        else:
            # status counts include the /run_info message: N + 1 in the file.
            def seen():
                return pub.status.get('received /measurement') == N and \
                    pub.status.get('flushed') == N + 1
        assert pub.spin_until(seen, 60.0), pub.status
        status = dict(pub.status)
        proc.send_signal(getattr(signal, sig))
        proc.wait(30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
        pub.close()
    if sig != 'SIGKILL':
        err = proc.stderr.read()
        assert proc.returncode == 0, err
        assert (out / 'metadata.yaml').exists()
        # Issue 21: the recorder says where the bag is when it closes (N + /run_info).
        assert f'bag closed: {out}, {N + 1} messages' in err, err
    else:
        assert proc.returncode == -signal.SIGKILL
        assert not (out / 'metadata.yaml').exists()
    with open_bag(out) as bag:
        assert bag.complete == (sig != 'SIGKILL')
        rows = [decode_joint_state(raw) for _, _, _, raw in bag.messages(['/measurement'])]
        assert bag.run_info()['recorder']['storage'] == storage
    stamps = [r[0] for r in rows]
    # Whatever is in the bag is what was published, in order, from the first message.
    assert stamps == [i * 1_000_000_000 for i in range(len(rows))]
    assert all(r[2] == (float(i), -float(i)) for i, r in enumerate(rows))
    if killed_mcap:
        # Exactly the messages of the chunks closed before the kill (status 'flushed',
        # less /run_info); the open chunk held less than a chunk's worth of messages.
        assert len(rows) == status['flushed'] - 1
        per_chunk = CHUNK // (31 + len(_message(0))) + 1
        assert N - len(rows) <= per_chunk
    else:
        assert len(rows) == N


def test_existing_output_is_refused(tmp_path):
    out = tmp_path / 'taken'
    out.mkdir()
    (out / 'keep.txt').write_text('precious\n')
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    try:
        node = rclpy.create_node('test_recorder', context=ctx)
        with pytest.raises(RecorderError, match='exists already'):
            BagRecorder(node, out, topics=['/measurement'])
        with pytest.raises(RecorderError, match='/not_there'):
            BagRecorder(node, tmp_path / 'new', topics=['/not_there'], wait_s=0.2)
        assert not (tmp_path / 'new').exists()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert sorted(os.listdir(out)) == ['keep.txt']
    assert (out / 'keep.txt').read_text() == 'precious\n'
    proc = start_recorder(out)
    _, err = proc.communicate(timeout=60.0)
    assert proc.returncode == 2
    # Middleware log lines (Fast DDS: RTPS_...) are not ours; ours is one line.
    ours = [line for line in err.splitlines() if line.strip() and 'RTPS_' not in line]
    assert len(ours) == 1 and 'exists already' in ours[0], err
    assert sorted(os.listdir(out)) == ['keep.txt']


def test_unclosed_mcap_reads_every_complete_chunk(tmp_path):
    bag = tmp_path / 'b'
    start = 1_700_000_000_000_000_000
    write_bag(bag, {'/measurement': JS},
              [('/measurement', start + i, _message(i)) for i in range(N)], chunk_bytes=CHUNK)
    mcap = bag / 'b.mcap'
    data = mcap.read_bytes()
    with open(mcap, 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 10
    (bag / 'metadata.yaml').unlink()
    # Cut inside the 5th chunk, right at the end of the 8th, and in the summary section.
    cuts = [chunks[4].chunk_start_offset + chunks[4].chunk_length // 2,
            chunks[7].chunk_start_offset + chunks[7].chunk_length, len(data) - 40]
    for cut in cuts:
        mcap.write_bytes(data[:cut])
        complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        # Log times are start + i: a chunk holds messages start_time..end_time.
        expect = sum(c.message_end_time - c.message_start_time + 1 for c in complete)
        with pytest.raises(Exception):
            AnyReader([bag]).open()                # rosbags alone cannot read it
        with open_bag(bag) as b:
            assert not b.complete
            rows = [decode_joint_state(raw)[0] for _, _, _, raw in b.messages()]
        assert rows == list(range(expect)), cut
        # The repaired copy is a closed bag that rosbags reads by itself.
        fixed = tmp_path / f'fixed{cut}'
        assert repair_bag(bag, fixed) == expect
        with AnyReader([fixed]) as r:
            assert [decode_joint_state(raw)[0] for _, _, raw in r.messages()] == rows
            assert r.connections[0].digest == r.typestore.hash_rihs01(JS)


def test_by_hand_recording_ends_with_the_reference(tmp_path):
    # README's recipe for a run started by hand: the plant held (running:=false) and
    # never stopping (duration_s 0), the recorder up, then running true. The reference's
    # 3 cycles end at 0.3 s; the plant goes on with the reference held. Issue 21: the
    # held output was counted as more cycles without a value, so the report said n/a.
    f, cycles = 10.0, 3
    period_ns = int(round(1e9 / f))
    params = graph_parameters({'reference_generator': {'frequency_hz': f, 'cycles': cycles},
                               'plant_simulator': {'duration_s': 0.0},
                               'hysteresis_analyzer': {'period_s': 1.0 / f}}, RATE,
                              # The test's subscription and the recorder; the recorder
                              # alone subscribes to `reference`.
                              listeners=2, reference_listeners=1)
    client = Client()
    graph = Graph(params)
    live = []
    seen = [-1]
    rec = None
    bag = tmp_path / 'by_hand'

    def on_measurement(m):
        seen[0] = max(seen[0], stamp_to_ns(m.header.stamp))

    try:
        client.node.create_subscription(JointState, 'measurement', on_measurement, KEEP_ALL)
        client.node.create_subscription(JointState, 'analysis', live.append, KEEP_ALL)
        graph.start()
        client.wait_for_graph(graph, 60.0)
        snap = snapshot_parameters(client, [graph.fq(n) for n in graph.nodes])
        # No analysis settings in run_info: the analysis finds them as `analyze` does
        # for a recorder node's bag (the parameter snapshot).
        rec = BagRecorder(client.node, bag, parameters=snap)
        assert client.set_parameters('/plant_simulator', {'running': True}) == [(True, '')]
        # Two and a half periods of the hold, by the plant's own stamps.
        hold_end = cycles * period_ns + 5 * period_ns // 2
        node = graph.composed['hysteresis_analyzer']
        analyzer = node.cycles
        # The analyzer is no part of the loop: it may lag behind the plant.
        assert client.spin_until(
            lambda: seen[0] >= hold_end and analyzer.held_from is not None, 240.0), (
                seen, analyzer.current_cycle, len(node.results), node.guard.counts)
        held_from = analyzer.held_from
        rec.close()
    finally:
        if rec is not None:
            rec.close()
        graph.stop()
        client.close()
    assert held_from == cycles
    # The online analyzer published the reference's cycles and nothing for the hold.
    assert sorted(int(m.position[0]) for m in live) == list(range(cycles))
    report = analyze_bag(bag, tmp_path / 'report')
    per = report['hysteresis_percent']['per_cycle']
    assert len(per) == cycles and all(math.isfinite(v) for v in per), per
    # The report judges the run against Table 5's 3 %. The default 10 Hz PI + compensator
    # loop reads ~3.07 % on the mounted stack (issue 18; test_graph's TABLE16_10HZ_BOUND),
    # at the limit's edge: the check must be evaluated on that figure, not a worse one.
    spec = {row['name'].split(' ')[0]: row for row in report['spec']}
    row = spec['hysteresis_percent']
    assert row['limit'] == thesis.SPEC_HYSTERESIS_PERCENT, spec
    assert 0.0 < row['measured'] < 1.5 * thesis.SPEC_HYSTERESIS_PERCENT, spec
    assert row['passed'] == (row['measured'] <= row['limit']), spec
    assert report['online_analysis']['agrees'] is True


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorder_killed_mid_run_leaves_a_bag_plain_readers_open(tmp_path, storage):
    # Issue 22: a SIGKILL'd recorder's MCAP bag opened only with the project's reader.
    # Now `analyze` (here --repair-only) closes it in place, and plain rosbags and mcap's
    # indexed reader open it; the loss is at most what came in the last flush_period_s
    # (0.5 s, the default), checked against the recorder's own ~/status.
    import random
    import time

    from mcap.reader import SeekingReader
    from rosbags.rosbag2 import Reader

    out = tmp_path / 'bag'
    pub = Publisher()
    statuses = []       # (status stamp ns, received /measurement, flushed)

    def on_status(msg):
        values = {kv.key: int(kv.value) for kv in msg.status[0].values}
        statuses.append((stamp_to_ns(msg.header.stamp), values.get('received /measurement', 0),
                         values.get('flushed', 0)))

    pub.node.create_subscription(DiagnosticArray, '/recorder/status', on_status, 100)
    proc = start_recorder(out, f'storage:={storage}', 'status_period_s:=0.05')
    sent = 0
    try:
        assert pub.spin_until(lambda: pub.pub.get_subscription_count() >= 1 and pub.status,
                              60.0), proc.poll()
        # Publish at about 1 kHz until the recorder has seen 2 s worth, then a random
        # moment more, and kill it in the middle of the stream.
        extra = random.uniform(0.0, 0.5)
        until = None
        while True:
            m = JointState()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(sent * 1_000_000, 10**9)
            m.name = ['strain_gauge', 'laser']
            m.position = [float(sent), -float(sent)]
            m.effort = [1.0, 1.0]
            pub.pub.publish(m)
            sent += 1
            pub.executor.spin_once(timeout_sec=0.001)
            if until is None and pub.status.get('received /measurement', 0) >= 2000:
                until = time.monotonic() + extra
            if until is not None and time.monotonic() >= until:
                break
            assert sent < 10**6 and proc.poll() is None
        kill_ns = time.time_ns()
        proc.kill()
        proc.wait(30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
        pub.close()
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(Exception):
        Reader(out).open()      # no metadata.yaml: what plain rosbags refused
    p = subprocess.run([sys.executable, '-m', 'piezo_flapper_ros.cli.analyze', str(out),
                        '--repair-only'], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=ROOT), check=False)
    assert p.returncode == 0 and p.stderr == '', p.stderr
    assert p.stdout.count('\n') == 1 and 'repaired in place' in p.stdout, p.stdout
    with Reader(out) as r:
        conns = [c for c in r.connections if c.topic == '/measurement']
        stamps = [decode_joint_state(raw)[0] for _, _, raw in r.messages(connections=conns)]
        total = sum(1 for _ in r.messages())
    # What is in the bag is what was published, in order, from the first message on.
    assert stamps == [i * 1_000_000 for i in range(len(stamps))]
    if storage == 'mcap':
        with open(out / 'bag.mcap', 'rb') as f:
            reader = make_reader(f)
            assert isinstance(reader, SeekingReader)
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes
            assert summary.statistics.message_count == total
            assert sum(1 for _ in reader.iter_messages(topics=['/measurement'])) == len(stamps)
    # Everything the recorder had received 1 s before the kill is in the bag (it flushes
    # every 0.5 s), and everything it said it had flushed (less /run_info).
    before = [s for s in statuses if s[0] <= kill_ns - 1_000_000_000]
    assert before, statuses[:3]
    assert len(stamps) >= before[-1][1], (len(stamps), before[-1])
    assert len(stamps) >= statuses[-1][2] - 1, (len(stamps), statuses[-1])
    # The lost stretch: from the last status that had no more than the bag to the kill.
    held = max(s[0] for s in statuses if s[1] <= len(stamps))
    print(f'{storage}: sent {sent}, received {statuses[-1][1]} at the last status, '
          f'{len(stamps)} in the bag; lost at most the last {(kill_ns - held) * 1e-9:.3f} s '
          f'(kill {extra:.3f} s after 2000 received)')
    # A second repair finds nothing to do.
    from piezo_flapper_ros.bag.reader import repair_in_place
    assert repair_in_place(out) == ''

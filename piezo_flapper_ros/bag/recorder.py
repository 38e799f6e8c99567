"""Record topics of a running graph into a rosbag2 bag, as received, with what the run was.

BagRecorder attaches raw subscriptions to an existing rclpy node and writes each
message's CDR bytes untouched with rosbags' Writer (bag version 9, MCAP or sqlite3), so
the bag holds exactly what was published, with the type definitions and the publishers'
offered QoS. Log time is the receive time (the rmw's received_timestamp, system clock,
as rosbag2 records it), made non-decreasing in write order; header stamps are left as
they are, and the offline analysis pairs by those, never by log time.

What the run was goes in twice, as the same JSON object: a std_msgs/String message on
/run_info, written first (log time = start of recording) and flushed at once, so it
survives a killed recorder; and the bag's metadata custom_data key
``piezo_flapper_ros.run_info``, written when the bag is closed.

Durability: MCAP chunks are closed at ``chunk_bytes`` (rosbags' own limit is 1 MiB) and
every ``flush_period_s`` of wall time, and flushed to the file each time; sqlite3 commits
on the same period. A SIGKILL'd MCAP bag is readable up to its last complete chunk with
piezo_flapper_ros.bag.reader.open_bag.
"""

import array
import json
import math
import os
from pathlib import Path
import subprocess
import threading
import time

from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import get_typestore, Stores

from .. import __version__
from ..schema.recorder import (DEFAULT_CHUNK_BYTES, DEFAULT_DEPTH,
                               DEFAULT_TOPICS, STORAGE_NAMES)

RUN_INFO_TOPIC = '/run_info'
RUN_INFO_TYPE = 'std_msgs/msg/String'
RUN_INFO_KEY = 'piezo_flapper_ros.run_info'
# Everything a run publishes (relative names resolve in the recording node's namespace).
STORAGES = {name: getattr(StoragePlugin, name.upper()) for name in STORAGE_NAMES}

_TYPESTORE = None


def typestore():
    """Return the rosbags typestore bags are written with (ROS 2 Kilted)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_KILTED)
    return _TYPESTORE


class RecorderError(ValueError):
    """A recording that cannot start: existing path, missing topic, unknown type."""


def git_revision():
    """Return the git commit of the package source, or None outside a repository."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(['git', '-C', here, 'rev-parse', 'HEAD'], capture_output=True,
                             text=True, timeout=5.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else None


def jsonable(value):
    """Turn parameter values, numpy scalars and tuples into plain JSON values (nan: None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, array.array)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if hasattr(value, 'item') and callable(value.item):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def make_run_info(run_info=None, parameters=None, topics=(), storage=''):
    """Build the run_info object stored in a bag.

    ``run_info`` (the caller's dict: ``scenario``, ``analysis`` settings, anything else)
    is kept as given; added are ``package``, ``version``, ``git_revision``,
    ``parameters`` ({node: {name: value}}, when given) and ``recorder`` (topics, storage).
    """
    out = jsonable(dict(run_info or {}))
    out.setdefault('package', 'piezo_flapper_ros')
    out.setdefault('version', __version__)
    out.setdefault('git_revision', git_revision())
    if parameters is not None:
        out['parameters'] = jsonable(parameters)
    out['recorder'] = {'topics': list(topics), 'storage': storage}
    return out


# ------------------------------------------------------------------ parameter snapshot

def snapshot_parameters(source, node_names=(), timeout=5.0, skip_missing=False):
    """Read the full parameter set of each node over its list/get_parameters services.

    ``source`` is a dict (returned as plain JSON values), a graph.Client (spun with its
    spin_until) or an rclpy Node that no executor is spinning (spun here in a temporary
    executor). ``node_names`` are fully qualified ('/plant_simulator'). ``timeout`` is
    for all the nodes together; a node whose services have not answered by then raises
    TimeoutError, or is left out when ``skip_missing``. Returns {node: {parameter: value}}.
    """
    if isinstance(source, dict):
        return jsonable(source)
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.srv import GetParameters, ListParameters
    from rclpy.parameter import Parameter

    deadline = time.monotonic() + timeout
    if hasattr(source, 'spin_until') and hasattr(source, 'node'):
        node = source.node

        def until(pred):
            return source.spin_until(pred, max(0.0, deadline - time.monotonic()))
    else:
        node = source

        def until(pred):
            return _spin_node_until(node, pred, max(0.0, deadline - time.monotonic()))

    def call(srv_type, service, request):
        if hasattr(source, 'call') and hasattr(source, 'node'):
            # A graph.Client: its clients are kept and re-send an unanswered request
            # (a new client per call invites a dropped response on a loaded host).
            return source.call(srv_type, service, request,
                               max(0.0, deadline - time.monotonic()))
        cli = node.create_client(srv_type, service)
        try:
            if not until(cli.service_is_ready):
                raise TimeoutError(f'{service} not available within {timeout} s')
            future = cli.call_async(request)
            if not until(future.done):
                raise TimeoutError(f'{service} did not answer within {timeout} s')
            return future.result()
        finally:
            node.destroy_client(cli)

    out = {}
    for name in node_names:
        try:
            listed = call(ListParameters, f'{name}/list_parameters', ListParameters.Request())
            names = sorted(listed.result.names)
            got = call(GetParameters, f'{name}/get_parameters', GetParameters.Request(names=names))
        except TimeoutError:
            if skip_missing:
                continue
            raise
        out[name] = {n: jsonable(Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value)
                     for n, v in zip(names, got.values)}
    return out


def _spin_node_until(node, predicate, timeout):
    from ..ros.node_runner import make_executor
    executor = make_executor(node.context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            executor.spin_once(timeout_sec=0.01)
        return True
    finally:
        executor.remove_node(node)
        executor.shutdown(timeout_sec=1.0)


# ------------------------------------------------------------------------------ topics

def _message_class(msgtype):
    import importlib
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def _qos_time(duration):
    ns = int(duration.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def offered_qos(info):
    """Return a publisher's offered QoS (rclpy TopicEndpointInfo) as a rosbags Qos."""
    p = info.qos_profile
    return Qos(QosHistory(int(p.history)), int(p.depth), QosReliability(int(p.reliability)),
               QosDurability(int(p.durability)), _qos_time(p.deadline), _qos_time(p.lifespan),
               QosLiveliness(int(p.liveliness)), _qos_time(p.liveliness_lease_duration),
               bool(p.avoid_ros_namespace_conventions))


def subscription_qos(infos, depth=DEFAULT_DEPTH):
    """Return the recorder's QoS for a topic, after rosbag2's rules.

    Reliable unless a publisher is best effort (a reliable reader would not match it);
    transient local only if every publisher is. History keep-all when ``depth`` is 0: a
    full keep-last reader queue drops its oldest samples while the recorder catches up,
    a keep-all one holds the acknowledgement back, so the reliable publisher resends.
    """
    profiles = [i.qos_profile for i in infos]
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in profiles)
    latched = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    history = dict(history=HistoryPolicy.KEEP_ALL) if depth == 0 else dict(
        history=HistoryPolicy.KEEP_LAST, depth=int(depth))
    return QoSProfile(
        **history,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def resolve_topics(node, topics, timeout):
    """Wait up to ``timeout`` s for every topic to show in the graph.

    Returns [(fully qualified name, msgtype, publisher infos)] in the order given.
    Raises RecorderError naming the topics still missing, a topic with several types, or
    a type the Kilted typestore does not know (its definition could not go in the bag).
    """
    names = []
    for t in topics:
        fq = node.resolve_topic_name(t)
        if fq not in names and fq != RUN_INFO_TOPIC:
            names.append(fq)
    deadline = time.monotonic() + timeout
    while True:
        found = dict(node.get_topic_names_and_types())
        missing = [n for n in names if n not in found]
        if not missing:
            break
        if time.monotonic() >= deadline:
            raise RecorderError(f'topics not in the graph after {timeout:g} s: '
                                + ', '.join(missing))
        # Discovery runs in the middleware's threads; the graph needs no spinning.
        time.sleep(0.05)
    store = typestore()
    out = []
    for name in names:
        types = found[name]
        if len(types) != 1:
            raise RecorderError(f'{name} has several types: {", ".join(types)}')
        msgtype = types[0]
        if msgtype not in store.fielddefs:
            raise RecorderError(f'{name}: type {msgtype} is unknown to the rosbags '
                                'Kilted typestore')
        infos = node.get_publishers_info_by_topic(name)
        want = store.hash_rihs01(msgtype)
        for i in infos:
            h = i.topic_type_hash
            if h.version == 1 and f'RIHS01_{h.value.hex()}' != want:
                raise RecorderError(f'{name}: {msgtype} published by {i.node_name} has a '
                                    'different definition than the Kilted one')
        out.append((name, msgtype, infos))
    return out


# ---------------------------------------------------------------------------- recorder

class BagRecorder:
    """Write the raw messages of ``topics`` seen by ``node`` into a new bag at ``path``.

    ``node``: an rclpy node someone spins (the runner's Client node, or the recorder
    node); the callbacks run in its executor. ``storage``: 'mcap' or 'sqlite3'.
    ``run_info``: the caller's dict (scenario, analysis settings); ``parameters``: the
    parameter snapshot ({node: {name: value}}, see snapshot_parameters). ``wait_s``:
    how long to wait for the topics to appear. ``chunk_bytes`` / ``flush_period_s``:
    see the module docstring. ``depth``: subscription queue depth (0: keep all).

    Raises RecorderError before creating anything when ``path`` exists, a topic does not
    appear in time or its type is unknown. close() (or the with-block) finishes the bag.
    """

    def __init__(self, node, path, topics=DEFAULT_TOPICS, storage='mcap', run_info=None,
                 parameters=None, wait_s=10.0, chunk_bytes=DEFAULT_CHUNK_BYTES,
                 flush_period_s=0.5, depth=DEFAULT_DEPTH):
        self.path = Path(path)
        if os.path.lexists(self.path):
            raise RecorderError(f'{self.path} exists already; not overwriting it')
        if storage not in STORAGES:
            raise RecorderError(f'storage must be one of {", ".join(STORAGES)}, got {storage!r}')
        if not int(chunk_bytes) > 0:
            raise RecorderError(f'chunk_bytes must be > 0, got {chunk_bytes!r}')
        if not float(flush_period_s) >= 0.0:
            raise RecorderError(f'flush_period_s must be >= 0, got {flush_period_s!r}')
        self.node = node
        self.storage = storage
        self.chunk_bytes = int(chunk_bytes)
        resolved = resolve_topics(node, topics, wait_s)
        self.topics = [name for name, _, _ in resolved]
        self.run_info = make_run_info(run_info, parameters, self.topics, storage)
        self.received = {name: 0 for name in self.topics}
        self.written = 0
        self.flushed = 0
        self.flushes = 0
        self._lock = threading.Lock()
        self._last_ns = 0
        self._subs = []
        self._timer = None

        store = typestore()
        text = json.dumps(self.run_info, sort_keys=True)
        writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
        writer.set_custom_data(RUN_INFO_KEY, text)
        writer.open()
        self._writer = writer
        try:
            info_conn = writer.add_connection(RUN_INFO_TOPIC, RUN_INFO_TYPE, typestore=store,
                                              serialization_format='cdr')
            conns = {}
            for name, msgtype, infos in resolved:
                conns[name] = writer.add_connection(
                    name, msgtype, typestore=store, serialization_format='cdr',
                    offered_qos_profiles=[offered_qos(i) for i in infos])
            self.start_ns = time.time_ns()
            self._last_ns = self.start_ns
            msg = store.types[RUN_INFO_TYPE](data=text)
            writer.write(info_conn, self.start_ns,
                         bytes(store.serialize_cdr(msg, RUN_INFO_TYPE)))
            self.written = 1
            # Header, type definitions, connections and run_info reach the file now.
            self._flush_locked()
        except Exception:
            self._writer = None
            writer.close()
            raise

        for name, msgtype, infos in resolved:
            self._subs.append(node.create_subscription(
                _message_class(msgtype), name, self._callback(name, conns[name]),
                subscription_qos(infos, depth), raw=True))
        if flush_period_s > 0.0:
            self._timer = node.create_timer(float(flush_period_s), self.flush,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _callback(self, name, conn):
        def on_message(raw, info):
            t_ns = info.get('received_timestamp') or time.time_ns()
            with self._lock:
                if self._writer is None:
                    return
                # Non-decreasing log time: readers replay write order, and the scan of an
                # unclosed MCAP file requires it.
                if t_ns < self._last_ns:
                    t_ns = self._last_ns
                self._last_ns = t_ns
                self._writer.write(conn, t_ns, raw)
                self.received[name] += 1
                self.written += 1
                st = self._writer.storage
                if isinstance(st, McapWriter) and st.chunk.bio.tell() >= self.chunk_bytes:
                    self._flush_locked()
        return on_message

    def _flush_locked(self):
        st = self._writer.storage
        if isinstance(st, McapWriter):
            if st.chunk.msgs:
                st.close_chunk()
            st.bio.flush()
        elif isinstance(st, Sqlite3Writer):
            st.conn.commit()
        self.flushed = self.written
        self.flushes += 1

    def flush(self):
        """Put everything received so far into the file (MCAP: close the chunk)."""
        with self._lock:
            if self._writer is not None and self.flushed != self.written:
                self._flush_locked()

    def status(self):
        """Counters: received per topic, written and flushed message counts (with /run_info)."""
        with self._lock:
            return {'path': str(self.path), 'received': dict(self.received),
                    'written': self.written, 'flushed': self.flushed, 'flushes': self.flushes,
                    'open': self._writer is not None}

    @property
    def is_open(self):
        return self._writer is not None

    def close(self):
        """Stop recording and finish the bag (index, metadata.yaml); safe to call twice."""
        with self._lock:
            writer, self._writer = self._writer, None
        if writer is None:
            return
        for sub in self._subs:
            _quietly(self.node.destroy_subscription, sub)
        if self._timer is not None:
            _quietly(self.node.destroy_timer, self._timer)
        self._subs = []
        self._timer = None
        writer.close()
        self.flushed = self.written

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _quietly(fn, *args):
    # After a shutdown (Ctrl-C) the node's entities may already be gone.
    try:
        fn(*args)
    except Exception:   # noqa: BLE001
        pass


def write_bag(path, topics, messages, run_info=None, storage='mcap', chunk_bytes=None):
    """Write a bag from already serialised messages, without ROS (tests, tools, benchmarks).

    ``topics``: {topic: msgtype} (Kilted types); ``messages``: iterable of
    (topic, log time ns, raw CDR) in non-decreasing log time. ``run_info`` (a dict) goes
    in as the recorder stores it: /run_info first, and custom_data. ``chunk_bytes``:
    MCAP chunk size (None: rosbags' 1 MiB). Returns the path.
    """
    path = Path(path)
    if os.path.lexists(path):
        raise RecorderError(f'{path} exists already; not overwriting it')
    store = typestore()
    writer = Writer(path, version=9, storage_plugin=STORAGES[storage])
    text = None
    if run_info is not None:
        text = json.dumps(jsonable(run_info), sort_keys=True)
        writer.set_custom_data(RUN_INFO_KEY, text)
    writer.open()
    try:
        conns = {}
        info_conn = None
        if text is not None:
            info_conn = writer.add_connection(RUN_INFO_TOPIC, RUN_INFO_TYPE, typestore=store)
        for topic, msgtype in topics.items():
            conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
        first = True
        for topic, t_ns, raw in messages:
            if first and info_conn is not None:
                msg = store.types[RUN_INFO_TYPE](data=text)
                writer.write(info_conn, t_ns, bytes(store.serialize_cdr(msg, RUN_INFO_TYPE)))
            first = False
            writer.write(conns[topic], t_ns, raw)
            st = writer.storage
            if chunk_bytes and isinstance(st, McapWriter) and st.chunk.bio.tell() >= chunk_bytes:
                st.close_chunk()
    finally:
        writer.close()
    return path

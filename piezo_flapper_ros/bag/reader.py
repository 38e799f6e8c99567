"""Open a rosbag2 bag for reading, also one whose recorder was killed.

open_bag(path) returns a Bag around rosbags' AnyReader:

- a closed bag (a directory with metadata.yaml, MCAP or sqlite3) is read as it is;
- a bag directory without metadata.yaml (the recorder was killed) is read from its
  storage file: an MCAP file without a footer is scanned up to the end of its last
  complete record, so every complete chunk is read and a half-written one is skipped;
  a sqlite3 file is read as committed (a hot journal is rolled back first, in place,
  as sqlite3 itself would on the next open);
- anything else raises BagError with a one-line reason.

Bag.run_info() is the JSON object the recorder stored (the /run_info message, else the
custom_data key). decode_joint_state (schema/cdr.py, the nodes' codec) reads
sensor_msgs/JointState CDR without building a message object (the offline analysis
reads millions of them).
"""

from io import BytesIO
import json
from pathlib import Path
import sqlite3
import struct

from rosbags.highlevel import AnyReader
from rosbags.rosbag2.storage_mcap import McapReader, read_sized, read_string
import yaml

from ..schema.cdr import (decode_joint_state, encode_joint_state,  # noqa: F401 - bag users'
                          joint_state_entry)
from ..schema.cdr import stamp_ns as joint_state_stamp_ns  # noqa: F401 - the same
from ..schema.timing import stamp_to_ns
from .recorder import RUN_INFO_KEY, RUN_INFO_TOPIC

MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_DATA_END = 0x0F


class BagError(Exception):
    """A bag that cannot be read; the message is one line naming what is wrong."""


class _UnclosedMcapReader(McapReader):
    """rosbags' MCAP reader for a file that was never closed (no summary, no footer).

    rosbags needs the footer to find the data section; a killed recorder never wrote
    one. Here the data section ends after the last complete top-level record, and
    rosbags' own linear scan (meta_scan, messages_scan) does the rest.
    """

    skipped_bytes = 0

    def _open(self):
        bio = self.bio
        if bio.read(8) != MCAP_MAGIC:
            raise BagError('not an MCAP file (bad magic)')
        if bio.read(1) != bytes([_OP_HEADER]):
            raise BagError('MCAP file does not start with a header record')
        if read_string(BytesIO(read_sized(bio))) != 'ros2':
            raise BagError('MCAP profile is not ros2')
        self.data_start = bio.tell()
        size = bio.seek(0, 2)
        pos = self.data_start
        while pos + 9 <= size:
            bio.seek(pos)
            head = bio.read(9)
            (length,) = struct.unpack_from('<Q', head, 1)
            if head[0] in (_OP_DATA_END, _OP_FOOTER) or pos + 9 + length > size:
                break
            pos += 9 + length
        self.data_end = pos
        self.skipped_bytes = size - pos
        self.meta_scan()
        stats = self.statistics
        counts = stats.channel_message_counts
        self.connections = [c._replace(msgcount=counts.get(c.id, 0)) for c in self.connections]
        n = stats.message_count
        self.metadata = self.metadata._replace(
            duration=stats.end_time - stats.start_time + 1 if n else 0,
            start_time=stats.start_time if n else 2**63 - 1,
            end_time=stats.end_time + 1 if n else 0, message_count=n)


class Bag:
    """An open bag: topics, messages in log-time order, run_info; close() when done."""

    def __init__(self, path, reader, complete, note='', custom_data=None, storage='mcap'):
        self.path = Path(path)
        self.storage = storage
        self.reader = reader
        self.complete = complete
        self.note = note
        self.custom_data = dict(custom_data or {})

    @property
    def topics(self):
        """{topic: (msgtype, message count)}."""
        out = {}
        for c in self.reader.connections:
            msgtype, n = out.get(c.topic, (c.msgtype, 0))
            out[c.topic] = (msgtype, n + c.msgcount)
        return out

    @property
    def message_count(self):
        return sum(n for _, n in self.topics.values())

    def messages(self, topics=None):
        """Yield (topic, msgtype, log time ns, raw CDR) for ``topics`` (all when None)."""
        conns = [c for c in self.reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, t_ns, raw = next(it)
            except StopIteration:
                return
            except Exception as e:   # noqa: BLE001 - whatever rosbags meets in a damaged file
                raise BagError(f'{self.path}: damaged bag: {_one_line(e)}') from None
            yield conn.topic, conn.msgtype, t_ns, raw

    def deserialize(self, raw, msgtype):
        """Return the rosbags message object of raw CDR."""
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as e:   # noqa: BLE001
            raise BagError(f'{self.path}: cannot decode a {msgtype} message: '
                           f'{_one_line(e)}') from None

    def run_info(self):
        """Return what the run was, as the recorder stored it ({} when the bag has none)."""
        if RUN_INFO_TOPIC in self.topics:
            for _, msgtype, _, raw in self.messages([RUN_INFO_TOPIC]):
                try:
                    return json.loads(self.deserialize(raw, msgtype).data)
                except (ValueError, AttributeError):
                    break
        text = self.custom_data.get(RUN_INFO_KEY)
        if text:
            try:
                return json.loads(text)
            except ValueError:
                pass
        return {}

    def close(self):
        if self.reader is not None:
            self.reader.close()
            self.reader = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _one_line(e):
    text = ' '.join(str(e).split()) or type(e).__name__
    return text if len(text) < 300 else text[:297] + '...'


def _mcap_closed(path):
    with open(path, 'rb') as f:
        if f.read(8) != MCAP_MAGIC:
            raise BagError(f'{path}: not an MCAP file (bad magic)')
        size = f.seek(0, 2)
        if size < 16:
            return False
        f.seek(size - 8)
        return f.read(8) == MCAP_MAGIC


def _rollback_hot_journal(db3):
    # A killed sqlite3 writer leaves its open transaction in <db>-journal; rosbags reads
    # read-only and would ignore it, so let sqlite3 roll it back first.
    journal = Path(str(db3) + '-journal')
    if journal.exists() and journal.stat().st_size > 0:
        with sqlite3.connect(str(db3)) as conn:
            conn.execute('SELECT count(*) FROM sqlite_master').fetchone()
        conn.close()


def _storage_file(path):
    files = sorted(p for p in path.iterdir() if p.suffix in ('.mcap', '.db3'))
    if not files:
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml, no .mcap or .db3 file)')
    if len(files) > 1:
        raise BagError(f'{path}: no metadata.yaml and several storage files '
                       f'({", ".join(p.name for p in files)}); cannot tell their order')
    return files[0]


def _open_any(paths, replace_storage=None):
    try:
        reader = AnyReader(paths)
        if replace_storage is not None:
            reader.readers[0].storage = replace_storage
        reader.open()
    except BagError as e:
        raise BagError(f'{paths[0]}: {e}') from None
    except Exception as e:   # noqa: BLE001
        raise BagError(f'{paths[0]}: not a readable bag: {_one_line(e)}') from None
    return reader


def open_bag(path):
    """Open the bag at ``path`` (directory, or its .mcap/.db3 file); see the module doc."""
    from ..inputs import check_file, InputError, read_text
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    try:
        # A FIFO or a device in place of a bag file would hang or never end the read.
        if path.is_dir():
            for p in path.iterdir():
                if p.name == 'metadata.yaml' or p.suffix in ('.mcap', '.db3'):
                    check_file(p, 'bag file', max_bytes=None)
        else:
            check_file(path, 'bag file', max_bytes=None)
    except InputError as e:
        raise BagError(str(e)) from None
    meta = path / 'metadata.yaml' if path.is_dir() else None
    if meta is not None and meta.exists():
        try:
            info = yaml.safe_load(read_text(meta, 'bag metadata')) or {}
            info = info.get('rosbag2_bagfile_information') or {}
            custom = info.get('custom_data') or {}
            storage = info.get('storage_identifier') or 'mcap'
        except InputError as e:
            raise BagError(str(e)) from None
        except (OSError, yaml.YAMLError, AttributeError) as e:
            raise BagError(f'{path}: unreadable metadata.yaml: {_one_line(e)}') from None
        return Bag(path, _open_any([path]), True, custom_data=custom, storage=storage)
    storage = _storage_file(path) if path.is_dir() else path
    if storage.suffix == '.db3':
        try:
            _rollback_hot_journal(storage)
        except sqlite3.Error as e:
            raise BagError(f'{storage}: not a readable sqlite3 bag: {_one_line(e)}') from None
        return Bag(path, _open_any([storage]), False, storage='sqlite3',
                   note='no metadata.yaml: read the committed messages of the sqlite3 file')
    if storage.suffix != '.mcap':
        raise BagError(f'{path}: not a rosbag2 bag (expected a directory with metadata.yaml, '
                       'an .mcap or a .db3 file)')
    if _mcap_closed(storage):
        return Bag(path, _open_any([storage]), True,
                   note='' if meta is None else 'no metadata.yaml; read the MCAP file')
    unclosed = _UnclosedMcapReader(storage)
    reader = _open_any([storage], replace_storage=unclosed)
    if not reader.connections:
        reader.close()
        raise BagError(f'{storage}: MCAP file was never closed and holds no complete chunk')
    note = (f'MCAP file was never closed (recorder killed?): read up to its last complete '
            f'record, {unclosed.skipped_bytes} bytes after it ignored')
    return Bag(path, reader, False, note=note)


def repair_bag(src, dst):
    """Copy the readable part of the bag ``src`` into a new, closed bag at ``dst``.

    For tools that need metadata.yaml and an indexed file (ros2 bag info/play): the
    copy has the same connections (type definitions, offered QoS), messages, log times
    and custom_data. Returns the number of messages copied.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    dst = Path(dst)
    if dst.exists():
        raise BagError(f'{dst} exists already; not overwriting it')
    with open_bag(src) as bag:
        plugin = StoragePlugin.SQLITE3 if bag.storage == 'sqlite3' else StoragePlugin.MCAP
        writer = Writer(dst, version=9, storage_plugin=plugin)
        for key, value in bag.custom_data.items():
            writer.set_custom_data(key, value)
        if not bag.custom_data.get(RUN_INFO_KEY):
            info = bag.run_info()
            if info:
                writer.set_custom_data(RUN_INFO_KEY, json.dumps(info, sort_keys=True))
        writer.open()
        n = 0
        try:
            conns = {}
            for c in bag.reader.connections:
                conns[c.id] = writer.add_connection(
                    c.topic, c.msgtype, msgdef=c.msgdef.data,
                    rihs01=c.digest or bag.reader.typestore.hash_rihs01(c.msgtype),
                    serialization_format=c.ext.serialization_format,
                    offered_qos_profiles=c.ext.offered_qos_profiles)
            for conn, t_ns, raw in bag.reader.messages():
                writer.write(conns[conn.id], t_ns, raw)
                n += 1
        finally:
            writer.close()
    return n


def repair_in_place(path):
    """Close a killed recorder's bag where it lies, so plain readers open it.

    A bag directory without metadata.yaml (the recorder was killed: no metadata, and for
    MCAP no summary or footer) is copied with repair_bag into a temporary sibling, whose
    storage file then replaces the original one (os.replace, atomic) and whose
    metadata.yaml is put in last: at every moment the directory holds either the
    original file or the closed copy, each readable here. Returns '' when the bag needs
    nothing, else what was done (one line). Raises BagError as open_bag does.
    """
    import os
    import shutil
    import tempfile
    path = Path(path)
    if not path.is_dir() or (path / 'metadata.yaml').exists():
        return ''
    storage = _storage_file(path)
    with open_bag(path) as bag:
        note = bag.note
    tmp = Path(tempfile.mkdtemp(prefix=f'.{path.name}.repair-', dir=path.parent))
    try:
        dst = tmp / storage.stem
        n = repair_bag(path, dst)
        made = _storage_file(dst)
        for p in (made, dst / 'metadata.yaml'):
            with open(p, 'rb') as f:
                os.fsync(f.fileno())
        # A journal left beside the old sqlite3 file would be replayed into the new one.
        for extra in ('-journal', '-wal', '-shm'):
            stale = Path(str(storage) + extra)
            if stale.exists():
                stale.unlink()
        if made.name != storage.name:
            raise BagError(f'{path}: repair wrote {made.name}, not {storage.name}')
        # The copy's metadata.yaml names <stem><suffix>, the original file's name.
        os.replace(made, storage)
        os.replace(dst / 'metadata.yaml', path / 'metadata.yaml')
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return f'{note}; repaired in place: {n} messages, {storage.name} closed, metadata.yaml written'


def read_joint_state(bag, raw, msgtype):
    """Return (stamp ns, names, position, effort) of a bag's JointState message.

    Little-endian CDR through the package's codec (schema/cdr.py), anything else through
    rosbags' deserialisation.
    """
    fast = decode_joint_state(raw)
    if fast is not None:
        return fast
    m = bag.deserialize(raw, msgtype)
    return (stamp_to_ns(m.header.stamp), list(m.name), tuple(m.position), tuple(m.effort))

"""rosbag2 bags of an lb_consensus run: write (raw CDR), read back decoded, repair after a kill.

Pure: rosbags and the standard library, no rclpy, so the analysis reads bags without ROS.

Format. A bag is what Jazzy's ``ros2 bag`` writes: a directory with ``metadata.yaml``
(rosbag2 version 9, storage ``mcap``) and one ``<name>.mcap`` file with one channel per topic,
each carrying its type name and its full ``ros2msg`` definition (so ``ros2 bag``, the ``mcap``
tools, Foxglove and ``rosbags.highlevel.AnyReader`` decode it without our packages). The
scenario is in the bag twice: the ``RunControl`` messages on ``lb/control`` (its YAML text),
and ``custom_data`` in ``metadata.yaml`` (keys ``lb_consensus.scenario_name``,
``lb_consensus.scenario_yaml``, ``lb_consensus.mode``), filled from the first RunControl.

A killed writer. rosbags' MCAP writer keeps the current chunk (up to 1 MiB) in memory and
writes the summary and footer only at close; ``metadata.yaml`` is written at close too.
Measured with rosbags 0.11.9 after SIGKILL of a writing process: the directory has no
``metadata.yaml`` (``AnyReader`` on the directory: "Expected metadata file ... does not
exist") and the ``.mcap`` file ends inside a chunk or its message indexes, without footer
(``AnyReader`` on the file: "File end magic is invalid"; rosbags has no fallback scan for a
missing footer). So a refreshed ``metadata.yaml`` alone cannot make such a bag readable.
What this module does:

* ``BagWriter.flush()`` (the recorder calls it every ``flush_period``) closes the pending
  chunk, flushes the file to the OS and rewrites a provisional ``metadata.yaml`` that
  matches exactly the chunks flushed so far. A SIGKILL therefore loses only what arrived
  since the last flush (plus at most the 1 MiB rosbags chunk that may be written half).
  The data reaches the OS page cache, not the disk: a SIGKILL loses nothing more, a power
  cut can (no fsync, which would cost a disk round trip per flush).
* ``reindex(path)`` repairs the bag: it scans the MCAP records in order, keeps every chunk
  that is complete and decodes (checksum, if any, verified), stops at the first truncated or
  undecodable record, and writes a new MCAP file (the header, the kept chunks byte for byte,
  fresh message indexes, summary, statistics and footer) next to the old one, then replaces
  it atomically and writes ``metadata.yaml`` (counts from the scan; ``custom_data`` from the
  provisional ``metadata.yaml`` or, failing that, from the RunControl in the bag). Rewriting
  instead of patching in place means a crash during ``reindex`` leaves the original intact.

``merge(out, inputs)`` joins the bags that several recorders (one per host) wrote of one run:
the union of their messages, a sample that two recorders both received written once.

``lb-bag info|reindex PATH`` and ``... merge OUT IN [IN ...]`` (also
``lb-bag``) run the same from a shell.
"""

from __future__ import annotations

from binascii import crc32
from dataclasses import dataclass, field
from functools import lru_cache
from hashlib import blake2b
from heapq import merge as merge_sorted
import os
from pathlib import Path
import struct
import sys
from typing import Any, Iterator, NamedTuple, Sequence

from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML
import yaml as pyyaml

__all__ = [
    'BagError', 'BagMessage', 'BagInfo', 'BagWriter', 'ReindexReport', 'TopicInfo',
    'INTERFACE_PACKAGE', 'RUN_CONTROL_TYPE', 'SCENARIO_KEYS',
    'bag_info', 'is_complete', 'iter_messages', 'make_qos', 'merge', 'msg_dir', 'read_bag',
    'reindex', 'scenario_yaml', 'typestore',
]

INTERFACE_PACKAGE = 'lb_consensus_msgs'
RUN_CONTROL_TYPE = f'{INTERFACE_PACKAGE}/msg/RunControl'
SCENARIO_KEYS = {'name': 'lb_consensus.scenario_name', 'yaml': 'lb_consensus.scenario_yaml',
                 'mode': 'lb_consensus.mode'}

_MAGIC = b'\x89MCAP0\r\n'
_FOOTER_LEN = 1 + 8 + 20  # opcode, record length, summary_start, summary_offset_start, crc
_REPO_MSG_DIR = Path(__file__).resolve().parent.parent / 'msg_defs' / 'msg'


class BagError(Exception):
    """A path is not a bag this module can read or write; the message names path and fault."""


# -- types ----------------------------------------------------------------------------------

def msg_dir() -> Path:
    """Directory of the lb_consensus_msgs ``.msg`` files: installed share dir, else the repo's."""
    prefixes = [sys.prefix, *os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)]
    for prefix in prefixes:
        candidate = Path(prefix) / 'share' / INTERFACE_PACKAGE / 'msg' if prefix else None
        if candidate is not None and any(candidate.glob('*.msg')):
            return candidate
    if any(_REPO_MSG_DIR.glob('*.msg')):
        return _REPO_MSG_DIR
    raise BagError(f'{INTERFACE_PACKAGE}: no .msg files under {sys.prefix}/share or '
                   f'{_REPO_MSG_DIR}')


@lru_cache(maxsize=None)
def _lb_types(directory: str) -> dict:
    types: dict = {}
    for path in sorted(Path(directory).glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(),
                                        f'{INTERFACE_PACKAGE}/msg/{path.stem}'))
    return types


def typestore() -> Typestore:
    """A fresh Jazzy typestore with every lb_consensus_msgs type registered."""
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(_lb_types(str(msg_dir())))
    return store


def make_qos(*, history: str = 'keep_last', depth: int = 10, reliability: str = 'reliable',
             durability: str = 'volatile', deadline_ns: int | None = None,
             lifespan_ns: int | None = None, liveliness: str = 'automatic',
             lease_ns: int | None = None) -> Qos:
    """A rosbags ``Qos`` (for ``offered_qos_profiles``) from names; None durations = infinite."""
    def duration(ns: int | None) -> QosTime:
        if ns is None or ns >= 2**63 - 1 or ns < 0:
            return QosTime(9223372036, 854775807)  # what rosbag2 writes for "infinite"
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    def member(enum, name: str):
        return enum.__members__.get(name.upper(), enum.__members__['UNKNOWN'])

    return Qos(member(QosHistory, history), int(depth), member(QosReliability, reliability),
               member(QosDurability, durability), duration(deadline_ns), duration(lifespan_ns),
               member(QosLiveliness, liveliness), duration(lease_ns), False)


# -- metadata.yaml --------------------------------------------------------------------------

@dataclass
class _Topic:
    name: str
    msgtype: str
    digest: str
    qos: list[Qos]
    count: int = 0


def _metadata_info(mcap_name: str, topics: Sequence[_Topic], start: int, end: int,
                   custom_data: dict[str, str]) -> dict:
    """rosbag2_bagfile_information, in the layout rosbags' Writer.close produces."""
    count = sum(t.count for t in topics)
    start = start if count else 0
    duration = max(0, end - start) if count else 0
    info = {
        'version': 9,
        'storage_identifier': 'mcap',
        'relative_file_paths': [mcap_name],
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                'serialization_format': 'cdr',
                                'offered_qos_profiles': dump_qos_v9(t.qos),
                                'type_description_hash': t.digest},
             'message_count': t.count}
            for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': mcap_name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': dict(custom_data) or None,
        'ros_distro': 'rosbags',
    }
    return info


def _yaml(obj: Any) -> str:
    # libyaml's emitter: the recorder refreshes metadata.yaml every flush, and ruamel's pure
    # Python emitter took 80 ms for 45 topics (12 times as long)
    return pyyaml.dump(obj, Dumper=getattr(pyyaml, 'CSafeDumper', pyyaml.SafeDumper),
                       default_flow_style=False, sort_keys=False, allow_unicode=True)


def _metadata_text(info: dict) -> str:
    return _yaml({'rosbag2_bagfile_information': info})


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(text, 'utf8')
    tmp.replace(path)


def _load_metadata(path: Path) -> dict | None:
    try:
        data = YAML(typ='safe').load((path / 'metadata.yaml').read_text())
        return data['rosbag2_bagfile_information']
    except Exception:  # noqa: BLE001 - a missing or broken file is "no metadata"
        return None


def _scenario_fields(msg: Any) -> dict[str, str]:
    return {SCENARIO_KEYS['name']: str(msg.scenario_name),
            SCENARIO_KEYS['yaml']: str(msg.scenario_yaml),
            SCENARIO_KEYS['mode']: str(msg.mode)}


# -- writing --------------------------------------------------------------------------------

class BagWriter:
    """A rosbag2 (version 9, MCAP) bag written from raw CDR bytes, one connection per topic.

    ``open()`` (or ``with``), ``add_topic()`` once per topic, ``write()`` per message,
    ``flush()`` periodically (bounds what a kill loses), ``close()`` at the end.
    """

    def __init__(self, path: str | Path, *, store: Typestore | None = None) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'{self.path}: exists already; a bag is written to a new directory')
        self.mcap_path = self.path / f'{self.path.name}.mcap'
        self.store = store if store is not None else typestore()
        self.custom_data: dict[str, str] = {}
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._conns: dict[str, Connection] = {}
        self._topics: dict[str, _Topic] = {}
        self._control_topics: set[str] = set()
        self._start = 2**63 - 1
        self._end = 0
        self._open = False

    # context manager: close on success, close as well on error (what was written is kept)
    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> BagWriter:
        try:
            self._writer.open()
        except Exception as err:  # noqa: BLE001 - rosbags raises WriterError or OSError
            raise BagError(f'{self.path}: cannot create bag: {err}') from err
        self._open = True
        return self

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        return {name: t.count for name, t in self._topics.items()}

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type of every connection in the bag."""
        return {name: t.msgtype for name, t in self._topics.items()}

    def has_topic(self, topic: str) -> bool:
        return topic in self._conns

    def add_topic(self, topic: str, msgtype: str, *, qos: Sequence[Qos] = ()) -> None:
        """Add a connection for ``topic`` with its type, its definition and offered QoS."""
        if not self._open:
            raise BagError(f'{self.path}: bag is not open')
        if topic in self._conns:
            raise BagError(f'{self.path}: topic {topic} added twice')
        if msgtype not in self.store.fielddefs:
            raise BagError(f'{self.path}: topic {topic}: type {msgtype} is not in the typestore')
        conn = self._writer.add_connection(topic, msgtype, typestore=self.store,
                                           offered_qos_profiles=list(qos))
        self._conns[topic] = conn
        self._topics[topic] = _Topic(topic, msgtype, conn.digest, list(qos))
        if msgtype == RUN_CONTROL_TYPE:
            self._control_topics.add(topic)

    def write(self, topic: str, data: bytes | memoryview, timestamp: int) -> None:
        """Write one message: its CDR bytes as received and a timestamp in ns."""
        self._writer.write(self._conns[topic], timestamp, data)
        self._topics[topic].count += 1
        if timestamp < self._start:
            self._start = timestamp
        if timestamp > self._end:
            self._end = timestamp
        if topic in self._control_topics and SCENARIO_KEYS['yaml'] not in self.custom_data:
            # Rare (once per run): decode it so metadata.yaml carries the scenario as well.
            try:
                msg: Any = self.store.deserialize_cdr(bytes(data), RUN_CONTROL_TYPE)
            except Exception:  # noqa: BLE001 - a bad message stays in the bag, undecoded
                return
            self.set_scenario(msg.scenario_yaml, name=msg.scenario_name, mode=msg.mode)

    def set_scenario(self, yaml_text: str, *, name: str = '', mode: str = '') -> None:
        """Store the scenario in ``custom_data`` of metadata.yaml."""
        self.custom_data.update({SCENARIO_KEYS['name']: str(name),
                                 SCENARIO_KEYS['yaml']: str(yaml_text),
                                 SCENARIO_KEYS['mode']: str(mode)})

    def flush(self) -> None:
        """Put everything written so far into the file and refresh metadata.yaml to match it."""
        if not self._open:
            return
        # rosbags' MCAP storage (chunk, close_chunk and bio are not in its StorageWriter
        # protocol); it exists once the writer is open
        storage: Any = self._writer.storage
        # rosbags keeps the current chunk in memory until it reaches 1 MiB: close it now.
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        _write_atomically(self._writer.metapath, _metadata_text(_metadata_info(
            self.mcap_path.name, list(self._topics.values()), self._start, self._end,
            self.custom_data)))

    def close(self) -> None:
        """Write the last chunk, the MCAP summary and footer, and the final metadata.yaml."""
        if not self._open:
            return
        self._open = False
        for key, value in self.custom_data.items():
            self._writer.set_custom_data(key, value)
        self._writer.close()


# -- reading --------------------------------------------------------------------------------

class BagMessage(NamedTuple):
    """One message of a bag: topic, timestamp (ns, receive time), type and decoded message."""

    topic: str
    timestamp: int
    msgtype: str
    msg: Any


class TopicInfo(NamedTuple):
    msgtype: str
    count: int  # type: ignore[assignment]  # shadows tuple.count; the name is public
    msgdef: str


@dataclass
class BagInfo:
    """What a bag holds, without decoding its messages."""

    path: Path
    topics: dict[str, TopicInfo]
    message_count: int
    start_time: int
    end_time: int
    custom_data: dict[str, str] = field(default_factory=dict)


def _mcap_files(path: Path) -> list[Path]:
    return sorted(p for p in path.glob('*.mcap') if p.is_file())


def _check_bag_dir(path: str | Path) -> Path:
    """The bag directory, or a BagError naming what is wrong with ``path``."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag directory')
    if not path.is_dir():
        raise BagError(f'{path}: not a bag directory (a file; a rosbag2 bag is a directory '
                       'with metadata.yaml and an .mcap file)')
    files = _mcap_files(path)
    if not files:
        what = 'empty directory' if not any(path.iterdir()) else 'no .mcap file in directory'
        raise BagError(f'{path}: not a bag: {what}')
    for mcap in files:
        with mcap.open('rb') as f:
            if f.read(8) != _MAGIC:
                raise BagError(f'{mcap}: not an MCAP file (bad magic)')
    return path


def is_complete(path: str | Path) -> bool:
    """Whether the bag was closed: metadata.yaml present and every MCAP file has its footer."""
    path = _check_bag_dir(path)
    if not (path / 'metadata.yaml').is_file():
        return False
    return all(_has_footer(p) for p in _mcap_files(path))


def _has_footer(mcap: Path) -> bool:
    size = mcap.stat().st_size
    if size < 8 + _FOOTER_LEN + 8:
        return False
    with mcap.open('rb') as f:
        f.seek(size - _FOOTER_LEN - 8)
        tail = f.read()
    return tail[-8:] == _MAGIC and tail[0] == 0x02


def _open_reader(path: str | Path, repair: bool) -> AnyReader:
    path = _check_bag_dir(path)
    if not is_complete(path):
        if not repair:
            missing = ('no metadata.yaml' if not (path / 'metadata.yaml').is_file()
                       else 'MCAP file without footer')
            raise BagError(f'{path}: bag was not closed ({missing}; recorder killed?): run '
                           f'lb-bag reindex {path}')
        reindex(path)
    reader = AnyReader([path])
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags raises several error types
        raise BagError(f'{path}: cannot read bag: {err}') from err
    return reader


def iter_messages(path: str | Path, *, topics: Sequence[str] | None = None,
                  repair: bool = False) -> Iterator[BagMessage]:
    """Decoded messages of a bag in timestamp order, optionally only on ``topics``.

    ``repair=True`` reindexes a bag whose recorder was killed instead of raising BagError.
    """
    reader = _open_reader(path, repair)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, timestamp, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001
                raise BagError(f'{path}: topic {conn.topic} at {timestamp}: cannot decode '
                               f'{conn.msgtype}: {err}') from err
            yield BagMessage(conn.topic, timestamp, conn.msgtype, msg)
    finally:
        reader.close()


def read_bag(path: str | Path, *, topics: Sequence[str] | None = None,
             repair: bool = False) -> dict[str, list[BagMessage]]:
    """Every decoded message of a bag, per topic in timestamp order."""
    out: dict[str, list[BagMessage]] = {}
    for item in iter_messages(path, topics=topics, repair=repair):
        out.setdefault(item.topic, []).append(item)
    return out


def bag_info(path: str | Path) -> BagInfo:
    """Topics (type, count, definition), totals and custom_data of a closed bag."""
    reader = _open_reader(path, repair=False)
    try:
        topics = {name: TopicInfo(info.msgtype or '', info.msgcount,
                                  info.msgdef.data if info.msgdef else '')
                  for name, info in reader.topics.items()}
        custom: dict[str, str] = {}
        for sub in reader.readers:
            storage = getattr(sub, 'storage', None)
            custom.update(getattr(getattr(storage, 'metadata', None), 'custom', None) or {})
        return BagInfo(Path(path), topics, reader.message_count, reader.start_time,
                       reader.end_time, custom)
    finally:
        reader.close()


def scenario_yaml(path: str | Path) -> str | None:
    """The scenario text of a bag: from custom_data, else from its first RunControl message."""
    info = bag_info(path)
    if info.custom_data.get(SCENARIO_KEYS['yaml']):
        return info.custom_data[SCENARIO_KEYS['yaml']]
    control = [t for t, i in info.topics.items() if i.msgtype == RUN_CONTROL_TYPE]
    for item in iter_messages(path, topics=control):
        return str(item.msg.scenario_yaml)
    return None


# -- reindex --------------------------------------------------------------------------------

class ReindexReport(NamedTuple):
    """What ``reindex`` found: kept chunks and messages, and the bytes it dropped."""

    path: Path
    rewritten: bool          # False: the bag was complete, nothing changed
    chunks: int
    messages: int
    counts: dict[str, int]   # messages per topic
    dropped_bytes: int       # the unreadable tail of the MCAP file
    reason: str              # why the scan stopped ('' when it reached the data end)


_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')


class _Buf:
    """A cursor over bytes that raises ``_Truncated`` instead of returning short reads."""

    def __init__(self, data: bytes | memoryview) -> None:
        self.data = memoryview(data)
        self.pos = 0

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise _Truncated(f'record of {n} bytes at {self.pos} past the end')
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode()

    def left(self) -> int:
        return len(self.data) - self.pos


class _Truncated(Exception):
    pass


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == '':
        return bytes(data)
    if compression == 'zstd':
        if sys.version_info >= (3, 14):
            from compression import zstd
        else:
            from backports import zstd
        return zstd.decompress(data)
    if compression == 'lz4':
        from lz4.frame import decompress
        return decompress(data)
    raise _Truncated(f'unsupported chunk compression {compression!r}')


def _record(op: int, body: bytes) -> bytes:
    return bytes([op]) + _U64.pack(len(body)) + body


def _mcap_string(text: str) -> bytes:
    data = text.encode()
    return _U32.pack(len(data)) + data


@dataclass
class _Chunk:
    raw: bytes                                    # the whole chunk record, opcode included
    start: int
    end: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    index: dict[int, list[tuple[int, int]]]       # channel -> [(log_time, offset in chunk)]


def _scan_chunk(raw: memoryview, schemas: dict, channels: dict) -> _Chunk:
    body = _Buf(raw[9:])
    start, end, usize, crc = body.u64(), body.u64(), body.u64(), body.u32()
    compression = body.string()
    csize = body.u64()
    data = _decompress(bytes(body.take(csize)), compression, usize)
    if len(data) != usize:
        raise _Truncated(f'chunk size {len(data)} != {usize}')
    if crc and crc32(data) != crc:
        raise _Truncated('chunk checksum mismatch')
    inner = _Buf(data)
    index: dict[int, list[tuple[int, int]]] = {}
    found_schemas: dict = {}
    found_channels: dict = {}
    while inner.left():
        offset = inner.pos
        op = inner.take(1)[0]
        rec_raw = inner.take(inner.u64())
        rec = _Buf(rec_raw)
        if op == 0x03:
            sid = rec.u16()
            found_schemas[sid] = (rec.string(), bytes(rec_raw))
        elif op == 0x04:
            cid, sid, topic = rec.u16(), rec.u16(), rec.string()
            found_channels[cid] = (sid, topic, bytes(rec_raw))
        elif op == 0x05:
            cid, _, log_time = rec.u16(), rec.u32(), rec.u64()
            index.setdefault(cid, []).append((log_time, offset))
    # Only a chunk that decoded to its end contributes schemas and channels.
    schemas.update(found_schemas)
    channels.update(found_channels)
    return _Chunk(bytes(raw), start, end, compression, csize, usize, index)


def _channel_qos(channel_record: bytes) -> list[Qos]:
    rec = _Buf(channel_record)
    rec.u16(), rec.u16(), rec.string(), rec.string()
    meta = _Buf(rec.take(rec.u32()))
    while meta.left():
        key, value = meta.string(), meta.string()
        if key == 'offered_qos_profiles':
            try:
                return parse_qos(value)
            except Exception:  # noqa: BLE001
                return []
    return []


def _digest(msgtype: str, msgdef: str) -> str:
    try:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - no hash is allowed in metadata.yaml
        return ''


def reindex(path: str | Path) -> ReindexReport:
    """Make a bag whose writer was killed readable: rebuild its MCAP summary and metadata.yaml.

    A complete bag is left as it is. Otherwise every complete chunk is kept and the
    truncated tail is dropped (``ReindexReport.dropped_bytes``).
    """
    path = _check_bag_dir(path)
    files = _mcap_files(path)
    if len(files) != 1:
        raise BagError(f'{path}: {len(files)} .mcap files; reindex handles a single-file bag')
    mcap = files[0]
    if is_complete(path):
        return ReindexReport(path, False, 0, 0, {}, 0, '')

    data = memoryview(mcap.read_bytes())
    buf = _Buf(data)
    header = _read_header(mcap, buf)
    scan = _scan_records(buf)
    dropped = len(data) - scan.good_end
    topics = _scanned_topics(scan)
    with_msgs = [c for c in scan.chunks if c.index]
    start_time = min((c.start for c in with_msgs), default=0)
    end_time = max((c.end for c in with_msgs), default=0)

    old_meta = _load_metadata(path) or {}
    custom = dict(old_meta.get('custom_data') or {})
    if SCENARIO_KEYS['yaml'] not in custom:
        custom.update(_scenario_from_chunks(scan.chunks, topics))
    info = _metadata_info(mcap.name, list(topics.values()), start_time, end_time, custom)

    tmp = mcap.with_name(mcap.name + '.reindex')
    _write_mcap(tmp, header, scan.chunks, scan.schemas, scan.channels, _yaml(info).strip())
    tmp.replace(mcap)
    _write_atomically(path / 'metadata.yaml', _metadata_text(info))
    counts = {t.name: t.count for t in topics.values()}
    return ReindexReport(path, True, len(scan.chunks), sum(counts.values()), counts, dropped,
                         scan.reason)


def _read_header(mcap: Path, buf: _Buf) -> bytes:
    """The magic and the header record (``buf`` left after them); BagError if not ros2 MCAP."""
    buf.take(8)
    try:
        if buf.take(1)[0] != 0x01:
            raise _Truncated('no header record')
        header_body = buf.take(buf.u64())
        if _Buf(header_body).string() != 'ros2':
            raise BagError(f'{mcap}: MCAP profile is not ros2')
    except _Truncated as err:
        raise BagError(f'{mcap}: not a readable MCAP file ({err})') from None
    return bytes(buf.data[:buf.pos])


@dataclass
class _Scan:
    """The records of an MCAP data section up to its end or its first unreadable record."""

    # schema id -> (type name, record body)
    schemas: dict[int, tuple[str, bytes]] = field(default_factory=dict)
    # channel id -> (schema id, topic, record body)
    channels: dict[int, tuple[int, str, bytes]] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    reason: str = ''           # why the scan stopped ('' when it reached the data end)
    good_end: int = 0          # the end of the last good record


def _scan_records(buf: _Buf) -> _Scan:
    """Chunks, schemas and channels from ``buf`` on (after the header)."""
    scan = _Scan(good_end=buf.pos)
    data = buf.data
    while buf.left():
        start = buf.pos
        try:
            op = buf.take(1)[0]
            body = buf.take(buf.u64())
            if op == 0x06:
                scan.chunks.append(_scan_chunk(data[start:buf.pos], scan.schemas,
                                               scan.channels))
            elif op == 0x03:
                sid = _Buf(body).u16()
                scan.schemas[sid] = (_Buf(body[2:]).string(), bytes(body))
            elif op == 0x04:
                b = _Buf(body)
                cid, sid, topic = b.u16(), b.u16(), b.string()
                scan.channels[cid] = (sid, topic, bytes(body))
            elif op in (0x0F, 0x02, 0x08, 0x0B, 0x0D, 0x0E):
                scan.reason = 'end of data section'
                scan.good_end = start
                break
            # 0x07 message indexes are rebuilt; metadata, attachments, others are skipped.
        except (_Truncated, struct.error, UnicodeDecodeError, ValueError) as err:
            scan.reason = f'record at byte {start}: {err}'
            break
        except Exception as err:  # noqa: BLE001 - a decompressor's own error types
            scan.reason = f'record at byte {start}: {type(err).__name__}: {err}'
            break
        scan.good_end = buf.pos
    return scan


def _scanned_topics(scan: _Scan) -> dict[int, _Topic]:
    """Topics in channel order, with the types and definitions the bag itself carries, and
    the messages each has in the kept chunks."""
    topics: dict[int, _Topic] = {}
    for cid, (sid, topic, rec) in sorted(scan.channels.items()):
        name, schema_rec = scan.schemas.get(sid, ('', b''))
        sb = _Buf(schema_rec)
        msgdef = ''
        if schema_rec:
            sb.u16(), sb.string(), sb.string()
            msgdef = bytes(sb.take(sb.u32())).decode()
        topics[cid] = _Topic(topic, name, _digest(name, msgdef), _channel_qos(rec))
    for chunk in scan.chunks:
        for cid, entries in chunk.index.items():
            if cid in topics:
                topics[cid].count += len(entries)
    return topics


def _scenario_from_chunks(chunks: list[_Chunk], topics: dict[int, _Topic]) -> dict[str, str]:
    control = {cid for cid, t in topics.items() if t.msgtype == RUN_CONTROL_TYPE}
    if not control:
        return {}
    store = typestore()
    for chunk in chunks:
        for cid in control & chunk.index.keys():
            _, offset = chunk.index[cid][0]
            body = _Buf(chunk.raw[9:])
            body.u64(), body.u64(), body.u64(), body.u32()
            compression = body.string()
            data = _decompress(bytes(body.take(body.u64())), compression, 0)
            rec = _Buf(data[offset + 9:offset + 9 + _U64.unpack(data[offset + 1:offset + 9])[0]])
            rec.take(2 + 4 + 8 + 8)
            try:
                return _scenario_fields(store.deserialize_cdr(bytes(rec.take(rec.left())),
                                                              RUN_CONTROL_TYPE))
            except Exception:  # noqa: BLE001
                continue
    return {}


def _write_mcap(target: Path, header: bytes, chunks: list[_Chunk], schemas: dict,
                channels: dict, meta_text: str) -> None:
    """A complete, indexed MCAP file in the layout rosbags' McapWriter.close produces."""
    with target.open('wb') as out:
        out.write(header)
        chunk_indexes: list[bytes] = []
        for chunk in chunks:
            chunk_start = out.tell()
            out.write(chunk.raw)
            chunk_end = out.tell()
            offsets = []
            for cid, entries in sorted(chunk.index.items()):
                offsets.append((cid, out.tell()))
                entries = sorted(entries)
                body = _U16.pack(cid) + _U32.pack(16 * len(entries)) + b''.join(
                    _U64.pack(ts) + _U64.pack(off) for ts, off in entries)
                out.write(_record(0x07, body))
            index_len = out.tell() - chunk_end
            chunk_indexes.append(
                _U64.pack(chunk.start) + _U64.pack(chunk.end) + _U64.pack(chunk_start)
                + _U64.pack(chunk_end - chunk_start) + _U32.pack(10 * len(offsets))
                + b''.join(_U16.pack(c) + _U64.pack(o) for c, o in offsets)
                + _U64.pack(index_len) + _mcap_string(chunk.compression)
                + _U64.pack(chunk.compressed_size) + _U64.pack(chunk.uncompressed_size))

        metadata_start = out.tell()
        inner = _mcap_string('serialized_metadata') + _mcap_string(meta_text)
        out.write(_record(0x0C, _mcap_string('rosbag2') + _U32.pack(len(inner)) + inner))
        metadata_end = out.tell()
        out.write(_record(0x0F, _U32.pack(0)))

        schema_start = out.tell()
        for sid in sorted(schemas):
            out.write(_record(0x03, schemas[sid][1]))
        channel_start = out.tell()
        for cid in sorted(channels):
            out.write(_record(0x04, channels[cid][2]))
        chunk_index_start = out.tell()
        for rec in chunk_indexes:
            out.write(_record(0x08, rec))
        metadata_index_start = out.tell()
        out.write(_record(0x0D, _U64.pack(metadata_start)
                          + _U64.pack(metadata_end - metadata_start) + _mcap_string('rosbag2')))
        statistics_start = out.tell()
        counts: dict[int, int] = {}
        for chunk in chunks:
            for cid, entries in chunk.index.items():
                counts[cid] = counts.get(cid, 0) + len(entries)
        with_msgs = [c for c in chunks if c.index]
        out.write(_record(0x0B, _U64.pack(sum(counts.values())) + _U16.pack(len(schemas))
                          + _U32.pack(len(channels)) + _U32.pack(0) + _U32.pack(1)
                          + _U32.pack(len(chunks))
                          + _U64.pack(min((c.start for c in with_msgs), default=0))
                          + _U64.pack(max((c.end for c in with_msgs), default=0))
                          + _U32.pack(10 * len(counts))
                          + b''.join(_U16.pack(c) + _U64.pack(n)
                                     for c, n in sorted(counts.items()))))
        summary_offset_start = out.tell()
        for op, begin, end in ((0x03, schema_start, channel_start),
                               (0x04, channel_start, chunk_index_start),
                               (0x08, chunk_index_start, metadata_index_start),
                               (0x0D, metadata_index_start, statistics_start),
                               (0x0B, statistics_start, summary_offset_start)):
            if end != begin:
                out.write(_record(0x0E, bytes([op]) + _U64.pack(begin) + _U64.pack(end - begin)))
        out.write(_record(0x02, _U64.pack(schema_start) + _U64.pack(summary_offset_start)
                          + _U32.pack(0)))
        out.write(_MAGIC)
        out.flush()
        os.fsync(out.fileno())


# -- merge ----------------------------------------------------------------------------------

def merge(out: str | Path, inputs: Sequence[str | Path]) -> dict:
    """Write a new bag ``out`` with the union of the messages of ``inputs``, in time order.

    The inputs are bags of one run recorded at the same time by several recorders (one per
    host): a message with the same topic and the same CDR bytes is the same publisher sample,
    written once, at its earliest receive timestamp. Exactly: the multiset union, so a message
    that one recorder has twice (two samples with equal content) is written twice. Messages are
    copied as raw CDR, never decoded (compared by a 128-bit BLAKE2 digest of topic and bytes).
    Topics keep their types, definitions and offered QoS (the profiles of all inputs);
    ``custom_data`` is that of the inputs (the scenario must agree), else taken from the first
    RunControl as the recorder does. Returns path, inputs, messages_in, written, duplicates
    and topics (topic -> messages written).
    """
    out = Path(out)
    if out.exists():
        raise BagError(f'{out}: exists already; a bag is written to a new directory')
    if not inputs:
        raise BagError(f'{out}: no input bags to merge')
    custom: dict[str, str] = {}
    for path in inputs:
        for key, value in bag_info(path).custom_data.items():
            if key in SCENARIO_KEYS.values() and custom.get(key, value) != value:
                raise BagError(f'{path}: {key} differs from that of the bags before it; '
                               'merge bags of one run only')
            custom.setdefault(key, value)
    store = typestore()
    readers: list[AnyReader] = []
    try:
        readers.extend(_open_reader(path, repair=False) for path in inputs)
        topics: dict[str, tuple[str, list[Qos]]] = {}
        for path, reader in zip(inputs, readers):
            for conn in reader.connections:
                msgtype, qos = topics.setdefault(conn.topic, (conn.msgtype, []))
                if msgtype != conn.msgtype:
                    raise BagError(f'{path}: topic {conn.topic} has type {conn.msgtype}, '
                                   f'not {msgtype} as in the bags before it')
                qos.extend(q for q in getattr(conn.ext, 'offered_qos_profiles', [])
                           if q not in qos)
                if msgtype not in store.fielddefs and conn.msgdef.data:
                    store.register(get_types_from_msg(conn.msgdef.data, msgtype))

        def stream(index: int, reader: AnyReader) -> Iterator[tuple[int, int, str, bytes]]:
            for conn, timestamp, raw in reader.messages():
                yield timestamp, index, conn.topic, raw

        hashes = {topic: blake2b(topic.encode() + b'\0', digest_size=16) for topic in topics}

        # digest -> [times written, times seen in input 0, input 1, ...]
        counts: dict[int, list[int]] = {}
        messages_in = 0
        with BagWriter(out, store=store) as writer:
            writer.custom_data.update(custom)
            for topic, (msgtype, qos) in topics.items():
                writer.add_topic(topic, msgtype, qos=qos)
            for timestamp, index, topic, raw in merge_sorted(
                    *(stream(i, r) for i, r in enumerate(readers)), key=lambda m: m[0]):
                messages_in += 1
                digest = hashes[topic].copy()
                digest.update(raw)
                seen = counts.setdefault(int.from_bytes(digest.digest(), 'little'),
                                         [0] * (len(readers) + 1))
                seen[index + 1] += 1
                if seen[index + 1] > seen[0]:
                    seen[0] += 1
                    writer.write(topic, raw, timestamp)
            written = writer.counts
    finally:
        for reader in readers:
            reader.close()
    total = sum(written.values())
    return {'path': out, 'inputs': [Path(p) for p in inputs], 'messages_in': messages_in,
            'written': total, 'duplicates': messages_in - total, 'topics': written}

"""lb_consensus.bags without ROS: synthetic bags written, read back, cut, killed and repaired."""

from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from ruamel.yaml import YAML

from lb_consensus import bags
from lb_consensus.bags import BagError, BagWriter

PKG = 'lb_consensus_msgs/msg/'
MESSAGE_TYPES = ['Job', 'LoadStamped', 'JobTransfer', 'TransferAck', 'TopologyUpdate',
                 'JobArrivals', 'ArrivalAck', 'JobsCompleted', 'LinkDelay', 'RunControl',
                 'TransferRequest']
SCENARIO = 'name: six_nodes\nagents: 6\ntick_period: 0.1\n'

_INT = {'uint8', 'uint16', 'uint32', 'uint64', 'int8', 'int16', 'int32', 'int64', 'byte',
        'char', 'octet'}


def _base_value(kind: str, k: int):
    if kind == 'bool':
        return True
    if kind in ('uint8', 'octet', 'byte'):
        return (7 * k + 1) % 256
    if kind in _INT:
        return (-3 - k) if kind.startswith('int') else 1_000 + 7 * k
    if kind in ('float32', 'float64'):
        return 0.125 * (k + 1)
    if kind == 'string':
        return f'value {k} \u00e9'
    raise AssertionError(kind)


def _value(store, spec, k: int):
    nodetype, detail = spec
    if nodetype == Nodetype.BASE:
        return _base_value(detail[0], k)
    if nodetype == Nodetype.NAME:
        return filled(store, detail, k)
    inner, _ = detail
    items = [_value(store, inner, k + i) for i in range(3)]
    if inner[0] == Nodetype.BASE and inner[1][0] not in ('string', 'bool'):
        return np.array(items, dtype=inner[1][0])
    return items


def filled(store, msgtype: str, k: int = 1):
    """A rosbags message of ``msgtype`` with every field set to a non-default value."""
    if msgtype == 'builtin_interfaces/msg/Time':
        return store.types[msgtype](sec=1_700_000_000 + k, nanosec=123_456_789 + k)
    _, fields = store.fielddefs[msgtype]
    cls = store.types[msgtype]
    return cls(**{name: _value(store, spec, k + i) for i, (name, spec) in enumerate(fields)})


def plain(value):
    """rosbags message -> nested dict/list, so a mismatch names the field."""
    if hasattr(value, '__dataclass_fields__'):
        return {f: plain(getattr(value, f)) for f in value.__dataclass_fields__
                if f != '__msgtype__'}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def topic_of(name: str) -> str:
    return f'/lb/test/{name.lower()}'


def write_sample_bag(path: Path, *, per_type: int = 3, flush_every: int = 0) -> dict:
    """A bag with ``per_type`` messages of every lb type; returns topic -> [(ts, message)]."""
    store = bags.typestore()
    sent: dict[str, list] = {}
    ts = 1_700_000_000_000_000_000
    with BagWriter(path, store=store) as writer:
        for name in MESSAGE_TYPES:
            writer.add_topic(topic_of(name), PKG + name, qos=[bags.make_qos(depth=7)])
        for k in range(per_type):
            for name in MESSAGE_TYPES:
                msg = filled(store, PKG + name, k)
                if name == 'RunControl':
                    msg.scenario_yaml = SCENARIO
                ts += 1_000_000
                writer.write(topic_of(name), store.serialize_cdr(msg, PKG + name), ts)
                sent.setdefault(topic_of(name), []).append((ts, msg))
            if flush_every and (k + 1) % flush_every == 0:
                writer.flush()
    return sent


def assert_same(got: dict, sent: dict, *, prefix: bool = False) -> None:
    for topic, items in sent.items():
        have = got.get(topic, [])
        if prefix:
            items = items[:len(have)]
        assert len(have) == len(items), topic
        for item, (ts, msg) in zip(have, items):
            assert item.timestamp == ts
            assert plain(item.msg) == plain(msg), f'{topic} at {ts}'


# -- types ----------------------------------------------------------------------------------

def test_typestore_has_every_type_with_the_ros_hash():
    store = bags.typestore()
    for name in MESSAGE_TYPES:
        assert PKG + name in store.types
    generated = bags.msg_dir() / 'LoadStamped.json'
    if generated.exists():  # rosidl's own hash: ros2 bag checks the bag's hash against it
        hashes = json.loads(generated.read_text())['type_hashes']
        want = next(h['hash_string'] for h in hashes if h['type_name'] == PKG + 'LoadStamped')
        assert store.hash_rihs01(PKG + 'LoadStamped') == want


def test_sample_differs_from_default():
    store = bags.typestore()
    for name in MESSAGE_TYPES:
        sample = plain(filled(store, PKG + name))
        zero = plain(store.deserialize_cdr(store.serialize_cdr(
            store.types[PKG + name](**{f: _zero(store, spec) for f, spec in
                                       store.fielddefs[PKG + name][1]}), PKG + name),
            PKG + name))
        for field in sample:
            assert sample[field] != zero[field], f'{name}.{field}'


def _zero(store, spec):
    nodetype, detail = spec
    if nodetype == Nodetype.BASE:
        return {'bool': False, 'string': ''}.get(detail[0], 0)
    if nodetype == Nodetype.NAME:
        _, fields = store.fielddefs[detail]
        return store.types[detail](**{f: _zero(store, s) for f, s in fields})
    inner = detail[0]
    if inner[0] == Nodetype.BASE and inner[1][0] not in ('string', 'bool'):
        return np.array([], dtype=inner[1][0])
    return []


# -- write and read -------------------------------------------------------------------------

def test_round_trip_field_for_field(tmp_path):
    path = tmp_path / 'run'
    sent = write_sample_bag(path, per_type=4)
    got = bags.read_bag(path)
    assert set(got) == set(sent)
    assert_same(got, sent)
    assert [m.msgtype for m in got[topic_of('LoadStamped')]] == [PKG + 'LoadStamped'] * 4


def test_metadata_is_rosbag2_version_9_mcap_with_the_scenario(tmp_path):
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=2)
    meta = YAML(typ='safe').load((path / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['run.mcap']
    assert info['message_count'] == 2 * len(MESSAGE_TYPES)
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    store = bags.typestore()
    for name in MESSAGE_TYPES:
        t = topics[topic_of(name)]
        assert t['message_count'] == 2
        assert t['topic_metadata']['type'] == PKG + name
        assert t['topic_metadata']['type_description_hash'] == store.hash_rihs01(PKG + name)
        assert t['topic_metadata']['offered_qos_profiles'][0]['depth'] == 7
    assert info['custom_data'][bags.SCENARIO_KEYS['yaml']] == SCENARIO
    assert bags.scenario_yaml(path) == SCENARIO


def test_bag_carries_the_message_definitions(tmp_path):
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=1)
    # An empty default typestore: AnyReader can only decode from what the bag carries.
    with AnyReader([path]) as reader:
        defs = {c.topic: c.msgdef.data for c in reader.connections}
        assert 'float64 queue_length' in defs[topic_of('LoadStamped')]
        assert 'MSG: lb_consensus_msgs/Job' in defs[topic_of('JobTransfer')]
        assert 'MSG: std_msgs/Header' in defs[topic_of('RunControl')]
        assert reader.message_count == len(MESSAGE_TYPES)
    info = bags.bag_info(path)
    assert info.topics[topic_of('Job')].msgtype == PKG + 'Job'
    assert info.topics[topic_of('Job')].count == 1


@pytest.mark.parametrize('reindexed', [False, True])
def test_standard_mcap_reader_reads_the_bag(tmp_path, reindexed):
    """Foxglove's mcap library (optional test dependency) agrees: the files are valid MCAP."""
    mcap_reader = pytest.importorskip('mcap.reader')
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=4, flush_every=1)
    if reindexed:
        data = (path / 'run.mcap').read_bytes()
        (path / 'run.mcap').write_bytes(data[:len(data) - 300])
        kill_state(path)
        assert bags.reindex(path).messages == 4 * len(MESSAGE_TYPES)
    with (path / 'run.mcap').open('rb') as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 4 * len(MESSAGE_TYPES)
        assert len(summary.chunk_indexes) == 4
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert sum(1 for _ in reader.iter_messages()) == 4 * len(MESSAGE_TYPES)


# -- killed and cut bags --------------------------------------------------------------------

def kill_state(path: Path) -> None:
    """What a SIGKILL leaves when the writer flushed but never closed."""
    (path / 'metadata.yaml').unlink(missing_ok=True)


def test_unclosed_bag_is_refused_until_reindexed(tmp_path):
    path = tmp_path / 'run'
    sent = write_sample_bag(path, per_type=2)
    mcap = path / 'run.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) - 200])  # summary and footer gone
    with pytest.raises(BagError, match='reindex') as err:
        bags.read_bag(path)
    assert str(path) in str(err.value) and '\n' not in str(err.value)
    assert_same(bags.read_bag(path, repair=True), sent)


def test_reindex_keeps_whole_chunks_of_a_file_cut_in_the_middle(tmp_path):
    path = tmp_path / 'run'
    sent = write_sample_bag(path, per_type=6, flush_every=2)  # three chunks of 2 per type
    mcap = path / 'run.mcap'
    data = mcap.read_bytes()
    with AnyReader([path]) as reader:
        assert reader.message_count == 6 * len(MESSAGE_TYPES)
    # Cut inside the second chunk: find its start from the first chunk record's length.
    first = data.index(b'\x06', 8 + 9 + int.from_bytes(data[9:17], 'little'))
    second = first + 9 + int.from_bytes(data[first + 1:first + 9], 'little')
    while data[second] == 0x07:  # the first chunk's message indexes
        second += 9 + int.from_bytes(data[second + 1:second + 9], 'little')
    assert data[second] == 0x06
    mcap.write_bytes(data[:second + 100])
    kill_state(path)

    report = bags.reindex(path)
    assert report.rewritten and report.chunks == 1 and report.dropped_bytes == 100
    assert report.messages == 2 * len(MESSAGE_TYPES)
    assert 'record at byte' in report.reason
    got = bags.read_bag(path)
    assert {t: len(v) for t, v in got.items()} == {t: 2 for t in sent}
    assert_same(got, sent, prefix=True)
    # custom_data came back from the RunControl in the kept chunk
    assert bags.bag_info(path).custom_data[bags.SCENARIO_KEYS['yaml']] == SCENARIO
    assert bags.reindex(path).rewritten is False  # now complete: nothing to do


def test_reindex_with_nothing_but_the_header(tmp_path):
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=1)
    mcap = path / 'run.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[:8 + 9 + int.from_bytes(data[9:17], 'little') + 5])
    kill_state(path)
    report = bags.reindex(path)
    assert report.messages == 0 and report.chunks == 0
    assert bags.read_bag(path) == {}


KILLED_WRITER = textwrap.dedent('''
    import sys, time
    from lb_consensus import bags
    store = bags.typestore()
    T = 'lb_consensus_msgs/msg/LoadStamped'
    w = bags.BagWriter(sys.argv[1], store=store).open()
    w.add_topic('/lb/agent_0/load', T)
    i = 0
    while True:
        msg = store.types[T](header=store.types['std_msgs/msg/Header'](
            stamp=store.types['builtin_interfaces/msg/Time'](sec=i, nanosec=0), frame_id='a'),
            agent_id=0, tick=i, queue_length=float(i), productivity=1.0, load=float(i),
            jobs_queued=0, jobs_arrived=0, jobs_completed=0, jobs_sent=0, jobs_received=0,
            work_completed=0.0, work_sent=0.0, work_received=0.0, transfers_pending=0,
            work_pending=0.0, step_size=0.5, control=0.0)
        w.write('/lb/agent_0/load', store.serialize_cdr(msg, T), 1_000_000 + i)
        i += 1
        if i % 500 == 0:
            w.flush()
            print(i, flush=True)  # everything up to i is in the file now
''')


def test_reindex_a_writer_killed_with_sigkill(tmp_path):
    path = tmp_path / 'killed'
    proc = subprocess.Popen([sys.executable, '-c', KILLED_WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True)
    flushed = 0
    try:
        deadline = time.monotonic() + 30
        while flushed < 3000 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            flushed = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
    assert flushed >= 3000, 'writer did not get going'
    assert not (path / 'metadata.yaml').exists() or not bags.is_complete(path)
    with pytest.raises(BagError, match='not closed'):
        bags.read_bag(path)

    report = bags.reindex(path)
    got = bags.read_bag(path)['/lb/agent_0/load']
    # Everything flushed before the kill is there, in order, intact; the rest is lost.
    assert report.messages == len(got) >= flushed
    assert [m.msg.tick for m in got] == list(range(len(got)))
    assert [m.timestamp for m in got] == [1_000_000 + i for i in range(len(got))]
    assert all(m.msg.load == float(m.msg.tick) for m in got)


# -- errors ---------------------------------------------------------------------------------

def _one_line(err: pytest.ExceptionInfo, path: Path, text: str) -> None:
    message = str(err.value)
    assert '\n' not in message and str(path) in message and text in message, message


def test_missing_path(tmp_path):
    with pytest.raises(BagError) as err:
        bags.read_bag(tmp_path / 'nope')
    _one_line(err, tmp_path / 'nope', 'no such bag directory')
    with pytest.raises(BagError):
        bags.reindex(tmp_path / 'nope')


def test_empty_directory(tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError) as err:
        bags.read_bag(tmp_path / 'empty')
    _one_line(err, tmp_path / 'empty', 'empty directory')
    with pytest.raises(BagError) as err:
        bags.reindex(tmp_path / 'empty')
    _one_line(err, tmp_path / 'empty', 'empty directory')


def test_a_file_is_not_a_bag(tmp_path):
    text = tmp_path / 'notes.txt'
    text.write_text('hello')
    with pytest.raises(BagError) as err:
        bags.read_bag(text)
    _one_line(err, text, 'not a bag directory')


def test_a_directory_of_other_files_is_not_a_bag(tmp_path):
    (tmp_path / 'd').mkdir()
    (tmp_path / 'd' / 'metadata.yaml').write_text('x: 1\n')
    with pytest.raises(BagError) as err:
        bags.read_bag(tmp_path / 'd')
    _one_line(err, tmp_path / 'd', 'no .mcap file')


def test_an_mcap_that_is_not_mcap(tmp_path):
    (tmp_path / 'd').mkdir()
    fake = tmp_path / 'd' / 'd.mcap'
    fake.write_bytes(b'SQLite format 3\x00' + bytes(100))
    with pytest.raises(BagError) as err:
        bags.reindex(tmp_path / 'd')
    _one_line(err, fake, 'not an MCAP file')


def test_corrupt_metadata_is_a_bag_error(tmp_path):
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=1)
    (path / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9}\n')
    with pytest.raises(BagError) as err:
        bags.read_bag(path)
    _one_line(err, path, 'cannot read bag')


def test_writer_refuses_an_existing_path(tmp_path):
    with pytest.raises(BagError) as err:
        BagWriter(tmp_path)
    _one_line(err, tmp_path, 'exists already')


def test_writer_refuses_an_unknown_type(tmp_path):
    with BagWriter(tmp_path / 'b') as writer, pytest.raises(BagError, match='not in the'):
        writer.add_topic('/lb/x', 'nope_msgs/msg/Nope')


def test_command_line(tmp_path):
    path = tmp_path / 'run'
    write_sample_bag(path, per_type=2)
    shutil.copy(path / 'run.mcap', tmp_path / 'keep.mcap')
    kill_state(path)
    env = dict(os.environ, PYTHONPATH=str(Path(bags.__file__).resolve().parents[1]))
    run = [sys.executable, '-m', 'lb_consensus.cli.bag']
    ok = subprocess.run(run + ['reindex', str(path)], capture_output=True, text=True,
                        timeout=60, env=env)
    assert ok.returncode == 0 and 'kept 1 chunks' in ok.stdout, ok.stderr
    info = subprocess.run(run + ['info', str(path)], capture_output=True, text=True,
                          timeout=60, env=env)
    assert info.returncode == 0 and '/lb/test/loadstamped' in info.stdout
    bad = subprocess.run(run + ['info', str(tmp_path / 'nope')], capture_output=True,
                         text=True, timeout=60, env=env)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


# -- merge ----------------------------------------------------------------------------------

def write_bag(path: Path, items: list, *, depth: int = 7) -> None:
    """A bag of ``items`` [(type name, timestamp, message)], one topic per type."""
    store = bags.typestore()
    with BagWriter(path, store=store) as writer:
        for name in dict.fromkeys(name for name, _, _ in items):
            writer.add_topic(topic_of(name), PKG + name, qos=[bags.make_qos(depth=depth)])
        for name, ts, msg in sorted(items, key=lambda item: item[1]):
            writer.write(topic_of(name), store.serialize_cdr(msg, PKG + name), ts)


def two_recorders(tmp_path: Path) -> tuple[Path, Path, list]:
    """Bags A and B of one run: some samples in both (B received them 3 ms later), some in
    one only, and in A one sample content twice; returns the union [(name, ts, msg)]."""
    store = bags.typestore()
    t0 = 1_700_000_000_000_000_000
    control = filled(store, PKG + 'RunControl', 0)
    control.scenario_yaml = SCENARIO
    loads = [(t0 + 10_000_000 * k, filled(store, PKG + 'LoadStamped', k)) for k in range(8)]
    delays = [(t0 + 10_000_000 * k + 1, filled(store, PKG + 'LinkDelay', k)) for k in range(3)]
    a = [('RunControl', t0, control), *(('LoadStamped', ts, m) for ts, m in loads[:6]),
         ('LoadStamped', t0 + 95_000_000, loads[0][1])]          # the same content again
    b = [('RunControl', t0 + 2_000_000, control),
         *(('LoadStamped', ts + 3_000_000, m) for ts, m in loads[3:]),
         *(('LinkDelay', ts, m) for ts, m in delays)]
    write_bag(tmp_path / 'a', a)
    write_bag(tmp_path / 'b', b, depth=3)
    union = [*a, *(('LoadStamped', ts + 3_000_000, m) for ts, m in loads[6:]),
             *(('LinkDelay', ts, m) for ts, m in delays)]
    return tmp_path / 'a', tmp_path / 'b', sorted(union, key=lambda item: item[1])


def test_merge_writes_the_union_of_two_recorders(tmp_path):
    a, b, union = two_recorders(tmp_path)
    out = tmp_path / 'ab'
    result = bags.merge(out, [a, b])
    assert result['messages_in'] == 8 + 9 and result['written'] == len(union) == 13
    assert result['duplicates'] == 4  # RunControl and loads 3, 4, 5
    assert bags.is_complete(out)
    got = [(m.topic, m.timestamp, plain(m.msg)) for m in bags.iter_messages(out)]
    want = [(topic_of(name), ts, plain(msg)) for name, ts, msg in union]
    assert got == want  # earliest receive time of each sample, in time order
    info = bags.bag_info(out)
    assert {t: i.count for t, i in info.topics.items()} == {
        topic_of('RunControl'): 1, topic_of('LoadStamped'): 9, topic_of('LinkDelay'): 3}
    assert info.custom_data[bags.SCENARIO_KEYS['yaml']] == SCENARIO
    meta = YAML(typ='safe').load((out / 'metadata.yaml').read_text())
    qos = {t['topic_metadata']['name']: [q['depth'] for q in
                                         t['topic_metadata']['offered_qos_profiles']]
           for t in meta['rosbag2_bagfile_information']['topics_with_message_count']}
    assert qos[topic_of('LoadStamped')] == [7, 3] and qos[topic_of('LinkDelay')] == [3]
    # merging a bag with itself changes nothing; with the merged bag neither
    assert bags.merge(tmp_path / 'aa', [a, a])['written'] == 8
    assert bags.merge(tmp_path / 'ab2', [out, b, a])['written'] == 13


def test_merge_refuses_bags_of_other_runs(tmp_path):
    store = bags.typestore()
    a, _, _ = two_recorders(tmp_path)
    other = filled(store, PKG + 'RunControl', 1)
    other.scenario_yaml = 'name: other\n'
    write_bag(tmp_path / 'c', [('RunControl', 5, other)])
    with pytest.raises(BagError) as err:
        bags.merge(tmp_path / 'ac', [a, tmp_path / 'c'])
    _one_line(err, tmp_path / 'c', 'merge bags of one run only')
    assert not (tmp_path / 'ac').exists()
    shutil.copytree(a, tmp_path / 'killed')
    kill_state(tmp_path / 'killed')
    with pytest.raises(BagError) as err:
        bags.merge(tmp_path / 'ak', [a, tmp_path / 'killed'])
    _one_line(err, tmp_path / 'killed', 'reindex')


def test_merge_command_line(tmp_path):
    a, b, _ = two_recorders(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(Path(bags.__file__).resolve().parents[1]))

    def run(*args):
        return subprocess.run([sys.executable, '-m', 'lb_consensus.cli.bag', 'merge',
                               *map(str, args)], capture_output=True, text=True, timeout=60,
                              env=env)

    ok = run(tmp_path / 'ab', a, b)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip().splitlines() == [
        f'{tmp_path / "ab"}: 17 messages in, 13 written, 4 duplicates dropped']
    (tmp_path / 'notes.txt').write_text('hello')
    for args, text in (((tmp_path / 'ab', a, b), 'exists already'),
                       ((tmp_path / 'x', a, tmp_path / 'notes.txt'), 'not a bag directory'),
                       ((tmp_path / 'x', a, tmp_path / 'nope'), 'no such bag directory'),
                       ((tmp_path / 'x',), 'give OUT and at least one IN')):
        bad = run(*args)
        lines = bad.stderr.strip().splitlines()
        assert bad.returncode == 2 and text in lines[-1], bad.stderr
        assert len(lines) == 1 or lines[0].startswith('usage:'), bad.stderr
    assert not (tmp_path / 'x').exists()

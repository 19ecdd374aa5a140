"""BagRecorder over real DDS: what it records reads back field for field; a kill loses little."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time

import pytest
import yaml

from conftest import spin_until

rclpy = pytest.importorskip('rclpy')
msgs = pytest.importorskip('lb_consensus_msgs.msg')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from lb_consensus import bags  # noqa: E402
from msg_samples import as_plain, filled  # noqa: E402
from lb_consensus.nodes.bag_recorder import BagRecorder  # noqa: E402
from lb_consensus.nodes.qos import CONTROL_QOS, LOAD_QOS  # noqa: E402
from lb_consensus.nodes.topics import CONTROL_TOPIC, delay_topic, load_topic, transfer_topic  # noqa

pytestmark = pytest.mark.ros

# What the launcher offers on lb/control: one message, kept for late joiners.
RUN_CONTROL = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
SCENARIO = 'name: recorder_test\nagents: 3\n'
RECORDER = [sys.executable, '-m', 'lb_consensus.nodes.bag_recorder', '--ros-args']


def test_recorder_records_every_lb_topic_field_for_field(ros_context, tmp_path):
    bag = tmp_path / 'bag'
    launcher = Node('launcher', context=ros_context)
    nodes = [launcher]
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(launcher)
    try:
        # RunControl first, before the recorder exists: it must still end up in the bag.
        control = filled('RunControl', 1)
        control.scenario_yaml = SCENARIO
        launcher.create_publisher(msgs.RunControl, CONTROL_TOPIC, RUN_CONTROL).publish(control)
        pubs = {
            '/' + load_topic(1): (launcher.create_publisher(
                msgs.LoadStamped, load_topic(1), LOAD_QOS), 'LoadStamped'),
            '/' + transfer_topic(2): (launcher.create_publisher(
                msgs.JobTransfer, transfer_topic(2), CONTROL_QOS), 'JobTransfer'),
            '/' + delay_topic(1): (launcher.create_publisher(
                msgs.LinkDelay, delay_topic(1), LOAD_QOS), 'LinkDelay'),
            '/lb/test/note': (launcher.create_publisher(String, 'lb/test/note', CONTROL_QOS),
                              None),
        }
        outside = launcher.create_publisher(String, 'other/note', CONTROL_QOS)
        executor.spin_once(timeout_sec=0.2)

        recorder = BagRecorder(context=ros_context, parameter_overrides=[
            Parameter('bag', value=str(bag)), Parameter('discovery_period', value=0.1),
            Parameter('flush_period', value=0.2)])
        nodes.append(recorder)
        executor.add_node(recorder)
        control_topic = '/' + CONTROL_TOPIC
        # every topic, and the recorder's own parameters in effect (lb/parameters)
        wanted = set(pubs) | {control_topic, '/lb/parameters'}
        assert spin_until(executor, lambda: wanted <= set(recorder.recorded_topics)
                          and all(p.get_subscription_count() for p, _ in pubs.values())
                          and recorder.counts.get(control_topic) == 1
                          and recorder.counts.get('/lb/parameters', 0) >= 1, timeout=60.0), \
            f'recorder has {recorder.recorded_topics}, counts {recorder.counts}'

        t0 = time.time_ns()
        sent: dict[str, list] = {control_topic: [control]}
        for k in range(5):
            for topic, (pub, name) in pubs.items():
                msg = filled(name, k) if name else String(data=f'note {k}')
                pub.publish(msg)
                sent.setdefault(topic, []).append(msg)
            outside.publish(String(data='not recorded'))
            executor.spin_once(timeout_sec=0.01)
        assert spin_until(executor, lambda: all(
            recorder.counts.get(t, 0) == len(v) for t, v in sent.items()), timeout=60.0), \
            recorder.counts
        t1 = time.time_ns()
        counts = recorder.close()
        assert counts.pop('/lb/parameters', 0) >= 1
        assert counts == {t: len(v) for t, v in sent.items()}
        assert '/other/note' not in recorder.recorded_topics
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()

    assert bags.is_complete(bag)
    got = bags.read_bag(bag)
    assert set(got) == set(sent) | {'/lb/parameters'}
    for topic, items in sent.items():
        assert [as_plain(m.msg) for m in got[topic]] == [as_plain(m) for m in items], topic
    for topic in pubs:
        assert all(t0 <= m.timestamp <= t1 for m in got[topic]), 'receive stamps out of range'
    assert got[control_topic][0].msg.scenario_yaml == SCENARIO

    with AnyReader([bag]) as reader:  # decodes from the definitions the bag carries
        conns = {c.topic: c for c in reader.connections}
        assert conns['/' + load_topic(1)].msgtype == 'lb_consensus_msgs/msg/LoadStamped'
        assert 'float64 queue_length' in conns['/' + load_topic(1)].msgdef.data
        assert 'MSG: lb_consensus_msgs/Job' in conns['/' + transfer_topic(2)].msgdef.data
        assert conns['/lb/test/note'].msgtype == 'std_msgs/msg/String'
        qos = conns[control_topic].ext.offered_qos_profiles
        assert qos and qos[0].durability.name == 'TRANSIENT_LOCAL'
    assert bags.bag_info(bag).custom_data[bags.SCENARIO_KEYS['yaml']] == SCENARIO


def test_recorder_ignores_foreign_types(ros_context, tmp_path):
    geometry = pytest.importorskip('geometry_msgs.msg')
    node = Node('talker', context=ros_context)
    recorder = BagRecorder(context=ros_context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')), Parameter('discovery_period', value=0.1)])
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(recorder)
    try:
        node.create_publisher(geometry.Point, 'lb/test/point', CONTROL_QOS)
        assert spin_until(executor, lambda: '/lb/test/point' in recorder.ignored, timeout=60.0)
        assert 'geometry_msgs/msg/Point' in recorder.ignored['/lb/test/point']
        assert set(recorder.recorded_topics) <= {'/lb/parameters'}  # its own parameters
    finally:
        executor.shutdown()
        recorder.destroy_node()  # closes the bag
        node.destroy_node()
    assert bags.is_complete(tmp_path / 'bag')
    assert set(bags.read_bag(tmp_path / 'bag')) <= {'/lb/parameters'}


def _publish_loads(executor, pub, ticks, period: float) -> None:
    for tick in ticks:
        msg = msgs.LoadStamped(agent_id=0, tick=tick, load=float(tick))
        pub.publish(msg)
        executor.spin_once(timeout_sec=period)


def _start_recorder(bag, env, *params):
    return subprocess.Popen(
        RECORDER + ['-p', f'bag:={bag}', '-p', 'discovery_period:=0.1', *params],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextlib.contextmanager
def _load_publisher_and_recorder(ros_context, ros_env, bag, flush_period: str):
    """A LoadStamped publisher of agent 0 and a recorder process that hears it."""
    node = Node('agent_0', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    pub = node.create_publisher(msgs.LoadStamped, load_topic(0), CONTROL_QOS)
    proc = _start_recorder(bag, ros_env, '-p', f'flush_period:={flush_period}')
    try:
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0
                          or proc.poll() is not None, timeout=60.0)
        yield executor, pub, proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()


def _all_acked(pub, timeout: float = 60.0) -> bool:
    """Until the recorder's reader has acknowledged every sample (it holds them)."""
    from rclpy.duration import Duration
    return pub.wait_for_all_acked(Duration(seconds=timeout))


def _on_file(bag, topic: str) -> int:
    """Messages of ``topic`` that the recorder's last flush put on file (its metadata.yaml)."""
    try:
        info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    except (OSError, TypeError, KeyError, yaml.YAMLError):  # not yet written, or being replaced
        return 0
    return sum(t['message_count'] for t in info['topics_with_message_count']
               if t['topic_metadata']['name'] == topic)


def test_recorder_process_killed_keeps_what_it_flushed(ros_context, ros_env, tmp_path):
    bag = tmp_path / 'killed'
    topic = '/' + load_topic(0)
    with _load_publisher_and_recorder(ros_context, ros_env, bag, '0.2') as (executor, pub,
                                                                           proc):
        assert proc.poll() is None, proc.communicate()
        flushed = 200
        _publish_loads(executor, pub, range(flushed), 0.002)
        assert _all_acked(pub), 'the recorder did not take the first 200'
        assert spin_until(executor, lambda: _on_file(bag, topic) >= flushed, timeout=60.0), \
            f'{_on_file(bag, topic)} of {flushed} on file after 60 s'
        _publish_loads(executor, pub, range(flushed, flushed + 100), 0.0)  # may be lost
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.communicate()

    assert not bags.is_complete(bag)
    report = bags.reindex(bag)
    data = bags.read_bag(bag)
    got = data[topic]
    ticks = [m.msg.tick for m in got]
    # Nothing before the last flush is lost; the unflushed tail may be, the order is kept.
    assert ticks == list(range(len(ticks))) and flushed <= len(ticks) <= flushed + 100
    assert report.messages == len(ticks) + len(data.get('/lb/parameters', []))


def test_recorder_process_closes_the_bag_on_sigint(ros_context, ros_env, tmp_path):
    bag = tmp_path / 'clean'
    with _load_publisher_and_recorder(ros_context, ros_env, bag, '5') as (executor, pub, proc):
        _publish_loads(executor, pub, range(50), 0.002)
        # the recorder's reader holds all 50; those no callback took yet it records at close
        assert _all_acked(pub), 'the recorder did not acknowledge the 50 samples'
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    said = out + err  # the recorder's status goes through the ROS logger (stderr)
    assert f'to {bag}' in said and f'/{load_topic(0)}: 50' in said, said
    assert bags.is_complete(bag)  # no flush happened: close wrote everything
    assert [m.msg.tick for m in bags.read_bag(bag)['/' + load_topic(0)]] == list(range(50))


@pytest.mark.parametrize('params, expect', [
    ([], 'parameter bag: no output directory given'),
    (['-p', 'bag:={existing}'], 'exists already'),
    (['-p', 'bag:={new}', '-p', 'flush_period:=0.0'],
     'parameter flush_period: 0.0 is not a finite number > 0'),
    (['-p', 'bag:={new}', '-p', 'topics_prefix:=/'], 'parameter topics_prefix'),
])
def test_bad_parameter_is_one_clear_line(ros_env, tmp_path, params, expect):
    params = [p.format(existing=tmp_path, new=tmp_path / 'new') for p in params]
    proc = subprocess.run(RECORDER + params, env=ros_env, capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and expect in lines[0], proc.stderr
    assert not (tmp_path / 'new').exists()

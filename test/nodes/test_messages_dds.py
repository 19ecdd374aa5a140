"""Every lb_consensus_msgs type crosses real DDS between two nodes with its values intact."""

from __future__ import annotations

import importlib

import pytest

from conftest import spin_until

rclpy = pytest.importorskip('rclpy')
msgs = importlib.import_module('lb_consensus_msgs.msg')
from msg_samples import as_plain, filled  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes.qos import CONTROL_QOS  # noqa: E402

pytestmark = pytest.mark.ros

MESSAGE_TYPES = ['Job', 'LoadStamped', 'JobTransfer', 'TransferAck', 'TopologyUpdate',
                 'JobArrivals', 'ArrivalAck', 'JobsCompleted', 'LinkDelay', 'RunControl',
                 'TransferRequest']


def test_sample_messages_differ_from_defaults():
    # The round trip below only proves something if every field holds a non-default value.
    for name in MESSAGE_TYPES:
        default, sample = as_plain(getattr(msgs, name)()), as_plain(filled(name))
        for field in default:
            assert default[field] != sample[field], f'{name}.{field} sample equals its default'


@pytest.mark.parametrize('name', MESSAGE_TYPES)
def test_round_trip_between_two_nodes(ros_context, name):
    cls = getattr(msgs, name)
    sender = Node('sender', context=ros_context)
    receiver = Node('receiver', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sender)
    executor.add_node(receiver)
    got = []
    try:
        topic = f'lb/test/{name.lower()}'
        pub = sender.create_publisher(cls, topic, CONTROL_QOS)
        receiver.create_subscription(cls, topic, got.append, CONTROL_QOS)
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout=60.0), \
            'subscription not discovered within 60 s'
        sent = filled(name)
        pub.publish(sent)
        assert spin_until(executor, lambda: got, timeout=60.0), f'{name} not received in 60 s'
        assert as_plain(got[0]) == as_plain(sent)
        assert got[0] == sent
    finally:
        executor.shutdown()
        sender.destroy_node()
        receiver.destroy_node()


def test_cdr_decodes_with_rosbags_typestore():
    """The CDR bytes rclpy sends decode, field for field, with rosbags' independent reader."""
    from pathlib import Path

    from rclpy.serialization import serialize_message
    from rosbags.typesys import get_typestore, get_types_from_msg, Stores

    store = get_typestore(Stores.ROS2_JAZZY)
    msg_dir = Path(__file__).resolve().parents[2] / 'msg_defs' / 'msg'
    types = {}
    for path in sorted(msg_dir.glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'lb_consensus_msgs/msg/{path.stem}'))
    store.register(types)
    for name in MESSAGE_TYPES:
        sent = filled(name)
        decoded = store.deserialize_cdr(serialize_message(sent), f'lb_consensus_msgs/msg/{name}')
        for field, value in as_plain(sent).items():
            theirs = getattr(decoded, field)
            assert _plain_rosbags(theirs) == pytest.approx(value) if isinstance(value, float) \
                else _plain_rosbags(theirs) == value, f'{name}.{field}'


def _plain_rosbags(value):
    if hasattr(value, '__dataclass_fields__'):
        return {f: _plain_rosbags(getattr(value, f)) for f in value.__dataclass_fields__
                if f != '__msgtype__'}
    if hasattr(value, 'tolist'):
        return value.tolist()
    if isinstance(value, list):
        return [_plain_rosbags(v) for v in value]
    return value

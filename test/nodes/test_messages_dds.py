"""Every lb_consensus_msgs type crosses real DDS between two nodes with its values intact."""

from __future__ import annotations

import array
import importlib

import pytest

from conftest import spin_until

rclpy = pytest.importorskip('rclpy')
msgs = importlib.import_module('lb_consensus_msgs.msg')
from builtin_interfaces.msg import Time  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from lb_consensus.nodes.qos import CONTROL_QOS  # noqa: E402

pytestmark = pytest.mark.ros

MESSAGE_TYPES = ['Job', 'LoadStamped', 'JobTransfer', 'TransferAck', 'TopologyUpdate',
                 'JobArrivals', 'ArrivalAck', 'JobsCompleted', 'LinkDelay', 'RunControl',
                 'TransferRequest']


def sample_value(type_name: str, k: int):
    """A distinct, non-default value for a field of rosidl type ``type_name``."""
    if type_name.startswith('sequence<'):
        inner = type_name[len('sequence<'):-1]
        return [sample_value(inner, k + i) for i in range(3)]
    if type_name == 'boolean':
        return True
    if type_name in ('uint32', 'uint64'):
        return 1_000 + 7 * k if type_name == 'uint32' else 2**40 + 11 * k
    if type_name in ('int32', 'int64'):
        return -3 - k
    if type_name == 'double':
        return 0.125 * (k + 1) + 1e-9
    if type_name == 'string':
        return f'value {k} \u00e9'
    if type_name == 'builtin_interfaces/Time':
        return Time(sec=1_700_000_000 + k, nanosec=123_456_789 + k)
    if type_name == 'std_msgs/Header':
        return Header(stamp=sample_value('builtin_interfaces/Time', k), frame_id=f'agent_{k}')
    if type_name.startswith('lb_consensus_msgs/'):
        return filled(type_name.split('/')[-1], k)
    raise AssertionError(f'no sample for field type {type_name}')


def filled(name: str, k: int = 1):
    """A message of type ``name`` with every field set to a non-default value."""
    cls = getattr(msgs, name)
    msg = cls()
    for i, (field, type_name) in enumerate(cls.get_fields_and_field_types().items()):
        setattr(msg, field, sample_value(type_name, k + i))
    return msg


def as_plain(value):
    """Message -> nested dict/list, so a mismatch names the field."""
    if hasattr(value, 'get_fields_and_field_types'):
        return {f: as_plain(getattr(value, f)) for f in value.get_fields_and_field_types()}
    if isinstance(value, (list, tuple, array.array)):
        return [as_plain(v) for v in value]
    return value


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
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout=10.0), \
            'subscription not discovered within 10 s'
        sent = filled(name)
        pub.publish(sent)
        assert spin_until(executor, lambda: got, timeout=10.0), f'{name} not received in 10 s'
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

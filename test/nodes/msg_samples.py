"""Messages of every lb_consensus_msgs type with every field set (for round-trip tests)."""

from __future__ import annotations

import array
import importlib

from builtin_interfaces.msg import Time
import numpy as np
from std_msgs.msg import Header

msgs = importlib.import_module('lb_consensus_msgs.msg')

__all__ = ['sample_value', 'filled', 'as_plain']


def sample_value(type_name: str, k: int):
    """A distinct, non-default value for a field of rosidl type ``type_name``."""
    if type_name.startswith('sequence<'):
        inner = type_name[len('sequence<'):-1]
        return [sample_value(inner, k + i) for i in range(3)]
    if type_name == 'boolean':
        return True
    if type_name in ('uint8', 'octet'):
        return (7 * k + 1) % 256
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
    """rclpy or rosbags message -> nested dict/list, so both compare and a mismatch names it."""
    if hasattr(value, 'get_fields_and_field_types'):
        return {f: as_plain(getattr(value, f)) for f in value.get_fields_and_field_types()}
    if hasattr(value, '__dataclass_fields__'):
        return {f: as_plain(getattr(value, f)) for f in value.__dataclass_fields__
                if f != '__msgtype__'}
    if isinstance(value, (list, tuple, array.array, np.ndarray)):
        return [as_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value

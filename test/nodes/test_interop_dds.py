"""A LoadStamped from the venv is read by a DDS client of another vendor (Cyclone DDS)."""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys
import time

import pytest

from conftest import spin_until

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('cyclonedds')
from lb_consensus_msgs.msg import LoadStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes.qos import LOAD_QOS  # noqa: E402
from lb_consensus.nodes.topics import load_topic  # noqa: E402

pytestmark = pytest.mark.ros
READER = Path(__file__).resolve().parents[1] / 'interop' / 'cyclone_reader.py'


def test_cyclone_dds_reads_load_stamped(ros_context, ros_env, domain_id):
    reader = subprocess.Popen([sys.executable, str(READER), str(domain_id), load_topic(4), '60'],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ros_env)
    node = Node('interop_publisher', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    try:
        assert reader.stdout.readline().strip() == 'READY'
        pub = node.create_publisher(LoadStamped, load_topic(4), LOAD_QOS)
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout=60.0), \
            'the Cyclone DDS reader was not discovered within 60 s'
        msg = LoadStamped(agent_id=4, tick=2**33 + 5, queue_length=7400.5, productivity=3.5,
                          load=7400.5 / 3.5, jobs_queued=17, jobs_arrived=40, jobs_completed=23,
                          jobs_sent=3, jobs_received=2, work_completed=11.25, work_sent=1.5,
                          work_received=0.75, transfers_pending=1, work_pending=0.5,
                          step_size=0.1, control=-12.5)
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1_765_000_000, 999_999_999
        msg.header.frame_id = 'agent_4'
        # Publish until the reader has one (it exits then): it is volatile and may match our
        # writer after the first samples.
        deadline = time.monotonic() + 60
        while reader.poll() is None and time.monotonic() < deadline:
            pub.publish(msg)
            executor.spin_once(timeout_sec=0.05)
        out, err = reader.communicate(timeout=30)
        assert reader.returncode == 0, f'Cyclone reader failed: {err[-500:]}'
        got = json.loads(out.strip().splitlines()[-1])
        assert got['header'] == {'stamp': {'sec': 1_765_000_000, 'nanosec': 999_999_999},
                                 'frame_id': 'agent_4'}
        for field in LoadStamped.get_fields_and_field_types():
            if field != 'header':
                assert got[field] == getattr(msg, field), field
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.communicate()
        executor.shutdown()
        node.destroy_node()

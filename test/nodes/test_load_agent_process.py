"""The load_agent executable in its own OS process talks to this one over DDS."""

from __future__ import annotations

import subprocess

import pytest

from conftest import spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.msg import LoadStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes.qos import LOAD_QOS  # noqa: E402
from lb_consensus.nodes.topics import load_topic  # noqa: E402

pytestmark = pytest.mark.ros
LOAD_AGENT = str(VENV_BIN / 'load_agent')


def test_agent_process_publishes_its_state_every_tick(ros_context, ros_env):
    got: list[LoadStamped] = []
    node = Node('observer', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    node.create_subscription(LoadStamped, load_topic(3), got.append, LOAD_QOS)
    ticks, p, q0 = 15, 1.7, 20.0
    # neighbors=[9]: the agent waits for a publisher of agent 9 before tick 0, i.e. for us.
    node.create_publisher(LoadStamped, load_topic(9), LOAD_QOS)
    proc = subprocess.Popen(
        [LOAD_AGENT, '--ros-args', '-r', '__node:=agent_3', '-p', 'agent_id:=3',
         '-p', 'neighbors:=[9]', '-p', f'productivity:={p}', '-p', f'initial_queue:={q0}',
         '-p', f'ticks:={ticks}', '-p', 'tick_period:=0.05', '-p', 'discovery_timeout:=60.0'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the agent flushes its publishers before it exits: what it sent reaches us after
        spin_until(executor, lambda: len(got) >= ticks, timeout=120.0)
        assert [m.tick for m in got] == list(range(ticks)), 'ticks missing or out of order'
        for m in got:
            q = max(q0 - p * m.tick, 0.0)
            assert m.agent_id == 3
            assert m.productivity == pytest.approx(p)
            assert m.queue_length == pytest.approx(q)
            assert m.load == pytest.approx(q / p)
            assert m.header.frame_id == 'agent_3'
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got]
        assert stamps == sorted(stamps) and len(set(stamps)) == ticks
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
        executor.shutdown()
        node.destroy_node()


@pytest.mark.parametrize('param, value, expect', [
    ('productivity', '0.0', 'parameter productivity: 0.0 is not a finite number > 0'),
    ('initial_queue', '-5.0', 'parameter initial_queue: -5.0 is not a finite number >= 0'),
    ('neighbors', '[1,1]', 'parameter neighbors: [1, 1] repeats an agent'),
    ('neighbors', '[0]', 'contains the agent itself (0)'),
    ('ticks', '-1', 'parameter ticks: -1 is not an integer >= 0'),
])
def test_bad_parameter_is_one_clear_line(ros_env, param, value, expect):
    proc = subprocess.run([LOAD_AGENT, '--ros-args', '-p', f'{param}:={value}'],
                          env=ros_env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and expect in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr


@pytest.mark.parametrize('exe, args, expect', [
    ('job_source', [], 'job_source: parameter scenario: missing'),
    ('job_source', ['-p', 'scenario:={six}', '-p', 'journal_dir:={file}'],
     'job_source: parameter journal_dir: '),
    ('job_source', ['-p', 'scenario:={bad}'], 'protocol.weights'),
    ('topology_manager', ['-p', 'scenario:={bad}'], 'protocol.weights'),
    ('load_agent', ['-p', 'scenario:={six}', '-p', 'agent_id:=9'], 'agent_id: 9'),
    ('load_agent', ['-p', 'scenario:={six}', '-p', 'journal_dir:={file}'],
     'load_agent: parameter journal_dir: '),
    ('load_agent', ['-p', 'scenario:={six}', '-p', 'fault_drop:=1.0'],
     'parameter fault_drop: 1.0 is not a finite number >= 0 and < 1'),
    ('bag_recorder', ['-p', 'bag:={file}'], 'bag_recorder: parameter bag: '),
])
def test_every_node_rejects_a_bad_parameter_in_one_line(ros_env, tmp_path, exe, args, expect):
    from conftest import REPO

    six = REPO / 'config' / 'six_node.yaml'
    bad = tmp_path / 'bad.yaml'
    bad.write_text(six.read_text().replace('weights: paper', 'weights: inverse'))
    file = tmp_path / 'a_file'
    file.write_text('not a directory')
    args = [a.format(six=six, bad=bad, file=file) for a in args]
    proc = subprocess.run([str(VENV_BIN / exe), '--ros-args', *args],
                          env=ros_env, capture_output=True, text=True, timeout=30)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and expect in lines[0], proc.stderr

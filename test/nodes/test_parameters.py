"""Honest parameters: ranges and read-only start-up parameters on running nodes, the
scenario's values as defaults an explicit parameter overrides, --params-file, use_sim_time
refused, the values in effect published for the bag."""

from __future__ import annotations

import subprocess

import pytest
import yaml

from conftest import REPO, spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.msg import NodeParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.qos import PARAMETERS_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]
SIX = REPO / 'config' / 'six_node.yaml'


def _agent(ros_env, *params: str, name: str = 'load_agent_2') -> subprocess.Popen:
    """Agent 2 of the six-node scenario, waiting for a RunControl that never comes."""
    return subprocess.Popen(
        [str(VENV_BIN / 'load_agent'), '--ros-args', '-r', f'__node:={name}', '-p',
         'agent_id:=2', '-p', f'scenario:={SIX}', '-p', 'wait_for_start:=true', *params],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class _Client:
    """A plain rclpy parameter client of one node (what lb-param and ros2 param use)."""

    def __init__(self, context, target: str) -> None:
        self.node = Node('param_probe', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.client = AsyncParameterClient(self.node, target)
        assert spin_until(self.executor, lambda: self.client.services_are_ready(), 90.0), \
            f'no parameter services of {target}'

    def call(self, future):
        assert spin_until(self.executor, future.done, 30.0)
        return future.result()

    def set(self, **values):
        return self.call(self.client.set_parameters(
            [Parameter(k, value=v) for k, v in values.items()])).results

    def get(self, *names):
        return [v for v in self.call(self.client.get_parameters(list(names))).values]

    def describe(self, name):
        return self.call(self.client.describe_parameters([name])).descriptors[0]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate()
    return out + err


def test_a_start_up_parameter_is_read_only_and_a_range_is_enforced(ros_context, ros_env):
    proc = _agent(ros_env, '-p', 'mode:=jobs')
    client = None
    try:
        client = _Client(ros_context, '/load_agent_2')
        refused, = client.set(tick_period=0.5)
        assert not refused.successful and 'read-only' in refused.reason, refused.reason
        # the value did not change behind the refusal
        assert client.get('tick_period')[0].double_value == pytest.approx(0.1)
        desc = client.describe('tick_period')
        assert desc.read_only and desc.floating_point_range, desc
        assert client.describe('retry_ticks').integer_range[0].from_value == 1
        # a threshold may change while running, within its range, with its type
        ok, = client.set(diag_late_fraction=0.05)
        assert ok.successful, ok.reason
        assert client.get('diag_late_fraction')[0].double_value == pytest.approx(0.05)
        out_of_range, = client.set(diag_late_fraction=2.0)
        assert not out_of_range.successful and 'range' in out_of_range.reason
        sim_time, = client.set(use_sim_time=True)
        assert not sim_time.successful and 'wall time' in sim_time.reason
        # the explicit mode overrides the scenario's (paper); the scenario's step is shown
        assert client.get('mode')[0].string_value == 'jobs'
    finally:
        if client is not None:
            client.close()
        _stop(proc)


def test_the_scenarios_value_is_the_default_and_a_params_file_overrides_it(ros_context, ros_env,
                                                                           tmp_path):
    params = tmp_path / 'p.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'retry_ticks': 7}},
                                      '/**/load_agent_2': {'ros__parameters': {
                                          'diag_window': 4.5}}}))
    proc = _agent(ros_env, '--params-file', str(params))
    records: list[NodeParameters] = []
    client = None
    try:
        client = _Client(ros_context, '/load_agent_2')
        client.node.create_subscription(NodeParameters, topics.PARAMETERS_TOPIC, records.append,
                                        PARAMETERS_QOS)
        mode, retry, window = client.get('mode', 'retry_ticks', 'diag_window')
        assert mode.string_value == 'paper'  # six_node.yaml's protocol.mode
        assert retry.integer_value == 7 and window.double_value == pytest.approx(4.5)
        # the values in effect, as a parameter file, for the bag (transient local)
        assert spin_until(client.executor, lambda: records, 60.0)
        doc = yaml.safe_load(records[-1].parameters_yaml)
        assert records[-1].node == '/load_agent_2'
        assert doc['/load_agent_2']['ros__parameters']['retry_ticks'] == 7
        assert doc['/load_agent_2']['ros__parameters']['mode'] == 'paper'
        client.set(diag_max_retries=9)
        assert spin_until(client.executor, lambda: yaml.safe_load(
            records[-1].parameters_yaml)['/load_agent_2']['ros__parameters'][
                'diag_max_retries'] == 9, 30.0), 'a change is published again'
    finally:
        if client is not None:
            client.close()
        _stop(proc)


@pytest.mark.parametrize('params, expect', [
    (['-p', 'use_sim_time:=true'], 'use_sim_time: true is not supported'),
    (['-p', 'retry_ticks:=1.5'], 'parameter retry_ticks: 1.5 is not an integer >= 1'),
    (['-p', 'fault_drop:=1.0'], 'parameter fault_drop: 1.0 is not a finite number >= 0 and < 1'),
    (['-p', 'diag_late_fraction:=-0.5'], 'parameter diag_late_fraction: -0.5 is not'),
])
def test_a_bad_start_up_value_is_one_line(ros_env, params, expect):
    proc = _agent(ros_env, *params)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        _stop(proc)
    assert proc.returncode == 2, (out, err)
    assert expect in err and err.strip().count('\n') == 0 and 'Traceback' not in err, err


def test_every_node_refuses_sim_time(ros_env):
    for exe in ('topology_manager', 'job_source', 'run_coordinator'):
        proc = subprocess.run([str(VENV_BIN / exe), '--ros-args', '-p', f'scenario:={SIX}',
                               '-p', 'use_sim_time:=true'], env=ros_env, capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2 and 'use_sim_time' in proc.stderr, (exe, proc.stderr)
        assert proc.stderr.strip().count('\n') == 0, proc.stderr

"""A run tuned while it goes on, and watched: a step-size change at a named tick through the
run coordinator's parameters reaches every agent at that tick and is in the bag; the agents'
/diagnostics are heard by a plain rclpy subscriber, one status per agent at about 1 Hz."""

from __future__ import annotations

from collections import defaultdict
import math
import subprocess

import pytest

from conftest import REPO, spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from lb_consensus_msgs.msg import RunControl, RunTuning  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402

from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.common import stamp_to_ns  # noqa: E402
from lb_consensus.nodes.qos import RUN_CONTROL_QOS, TUNING_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(400)]
TICK = 0.1
TICKS = 150
NEW_STEP = 0.05  # six_node.yaml: alpha = 0.1


class _Watcher:
    """A plain rclpy node: /diagnostics (default QoS, as any ROS tool), lb/control, and a
    parameter client of the run coordinator."""

    def __init__(self, context) -> None:
        self.node = Node('watcher', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.statuses: dict[str, list[tuple[int, int]]] = defaultdict(list)  # name: (ns, lvl)
        self.control: list[RunControl] = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                      QoSProfile(depth=50))
        self.node.create_subscription(RunControl, topics.CONTROL_TOPIC, self.control.append,
                                      RUN_CONTROL_QOS)
        self.tunings: list[RunTuning] = []
        self.node.create_subscription(RunTuning, topics.TUNING_TOPIC, self.tunings.append,
                                      TUNING_QOS)
        self.coordinator = AsyncParameterClient(self.node, '/run_coordinator')

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for s in msg.status:
            self.statuses[s.hardware_id].append((stamp_to_ns(msg.header.stamp), s.level[0]))

    def tick_now(self) -> int:
        c = self.control[0]
        return math.floor((self.node.get_clock().now().nanoseconds - stamp_to_ns(c.start_time))
                          / 1e9 / c.tick_period)

    def set_atomically(self, **values):
        future = self.coordinator.set_parameters_atomically(
            [Parameter(k, value=v) for k, v in values.items()])
        assert spin_until(self.executor, future.done, 60.0)
        return future.result().result

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def test_a_step_change_at_a_named_tick_reaches_every_agent_and_the_bag(ros_context, ros_env,
                                                                       tmp_path):
    from lb_consensus import bags

    bag = tmp_path / 'bag'
    launch = subprocess.Popen(
        [str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node.yaml'), '--duration',
         str(TICKS * TICK), '--tick-period', str(TICK), '--bag', str(bag)],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watcher = _Watcher(ros_context)
    try:
        assert spin_until(watcher.executor, lambda: watcher.control, 180.0), 'no RunControl'
        assert spin_until(watcher.executor, watcher.coordinator.services_are_ready, 60.0)
        # a tick that is gone: refused, with the reason, and nothing published
        late = watcher.set_atomically(tune_at_tick=1, step_size=NEW_STEP)
        assert not late.successful and 'too early' in late.reason, late.reason
        # a named tick ahead (a slow machine gets a later one: the test needs no speed)
        at = max(watcher.tick_now() + 25, 40)
        result = watcher.set_atomically(tune_at_tick=at, step_size=NEW_STEP)
        assert result.successful, result.reason
        # what the agents get: the RunTuning on lb/tuning (rclpy drops a success's reason)
        assert spin_until(watcher.executor, lambda: watcher.tunings, 30.0)
        assert (watcher.tunings[0].sequence, watcher.tunings[0].from_tick) == (1, at)
        out, _ = launch.communicate(timeout=300)
        spin_until(watcher.executor, lambda: False, 0.5)  # the last statuses
    finally:
        if launch.poll() is None:
            launch.kill()
            launch.communicate()
        watcher.close()
    assert launch.returncode == 0, out[-3000:]
    assert at < TICKS - 10, f'tuned at {at}: the machine was too slow to test it'

    data = bags.read_bag(bag)
    tuning = data['/lb/tuning']
    assert [(m.msg.sequence, m.msg.from_tick) for m in tuning] == [(1, at)]
    assert tuning[0].msg.step_size == pytest.approx(NEW_STEP) and \
        tuning[0].msg.redistribution == -1 and math.isnan(tuning[0].msg.fault_drop)
    for i in range(6):
        # LoadStamped of tick t carries the step used at tick t - 1
        steps = {m.msg.tick: m.msg.step_size for m in data[f'/lb/agent_{i}/load']}
        assert all(steps[t] == pytest.approx(0.1) for t in range(1, at + 1)), (i, steps)
        assert all(steps[t] == pytest.approx(NEW_STEP) for t in range(at + 1, TICKS)), (i, steps)
    params = {m.msg.node for m in data['/lb/parameters']}
    assert {f'/load_agent_{i}' for i in range(6)} | {'/run_coordinator',
                                                      '/bag_recorder'} <= params, params

    # /diagnostics: one status per agent, about once a second, for the whole run
    assert set(watcher.statuses) >= {f'agent_{i}' for i in range(6)}, set(watcher.statuses)
    for i in range(6):
        stamps = sorted({ns for ns, _ in watcher.statuses[f'agent_{i}']})
        assert len(stamps) >= TICKS * TICK / 2, (i, len(stamps))
        gaps = sorted(b - a for a, b in zip(stamps, stamps[1:]))
        assert 0.8e9 < gaps[len(gaps) // 2] < 1.25e9, (i, gaps)


def test_diagnostics_say_error_when_no_neighbour_is_heard(ros_context, ros_env):
    """Agent 2 alone: its neighbours never publish, so after d_max + 2 ticks it is ERROR."""
    proc = subprocess.Popen(
        [str(VENV_BIN / 'load_agent'), '--ros-args', '-r', '__node:=load_agent_2', '-p',
         'agent_id:=2', '-p', f'scenario:={REPO / "config" / "six_node.yaml"}',
         '-p', 'discovery_timeout:=0.5', '-p', 'ticks:=10000'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    got: list = []
    node = Node('diag_listener', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    node.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: got.extend(m.status), QoSProfile(depth=10))
    try:
        assert spin_until(executor, lambda: any(s.level == b'\x02' for s in got), 120.0), \
            [(s.level, s.message) for s in got]
        error = next(s for s in got if s.level == b'\x02')
        assert 'no neighbour heard' in error.message and error.hardware_id == 'agent_2'
        values = {kv.key: kv.value for kv in error.values}
        assert values['state'] == 'running' and float(values['ticks_since_heard']) > 3
        assert {'queue', 'load', 'late_phases', 'latency_p99_ms', 'pending_transfers',
                'refused_measurements', 'journal'} <= set(values)
    finally:
        proc.kill()
        proc.communicate()
        executor.shutdown()
        node.destroy_node()

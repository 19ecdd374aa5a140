"""RunCoordinator: starts a run once every node is discovered (publishes the RunControl).

Parameters: scenario (YAML path, required), ticks (0 = the scenario's), tick_period (s, > 0,
default 0.1), mode ('' = the scenario's, 'paper' or 'jobs'), recorder (bool: wait until a
bag recorder hears every topic), control_readers (0 = one per agent plus the topology
manager and the job source, and the recorder with ``recorder``: the ``ros2 run`` set of one
process per node), topology_managers (default 1: one per host), discovery_timeout (s, 0 =
20 + n / 20), start_margin (s, default 0.5), summary (bool): all read-only (start-up).
Run-wide tuning (nodes/tuning.py): step_size, redistribution, fault_drop, fault_duplicate and
tune_at_tick may be set while the run goes on (``lb-param tune --at-tick T step_size=0.05``);
each accepted change is a RunTuning on lb/tuning that every agent applies from tick T.

It waits until every agent's load topic has its readers (the E_max neighbours, and the
recorder), ``control_readers`` nodes read ``lb/control`` and the topology managers publish,
then publishes the RunControl that fixes tick 0 ``start_margin`` ahead (transient local: a
node that joins later still gets it) and stays until the run is over, so that late joiners
are served. ``lb-launch`` runs it as one of its processes; with ``ros2 run`` it is the node
that makes the others start ticking. Exit codes: 0 when the run is over, 1 when discovery
did not complete in time (one line says what was missing), 2 for a bad parameter.
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any

from lb_consensus_msgs.msg import RunControl
from rclpy.node import Node

from lb_consensus.core.scenario import Scenario
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import declare, declare_scenario, mode_parameter, ns_to_stamp, \
    ParameterRecord, run_node
from lb_consensus.nodes.tuning import RunTuner
from lb_consensus.nodes.qos import RUN_CONTROL_QOS

__all__ = ['RunCoordinator', 'main', 'load_readers', 'recorder_hears_all']

END_MARGIN_S = 2.0  # the coordinator leaves this long after the last tick


def load_readers(scenario: Scenario) -> dict[int, int]:
    """Agent -> how many agents read its load topic (its E_max out-neighbours; with
    random links at least one: every agent_host reads every load, agent_host.LoadRouter)."""
    if scenario.links.kind == 'ring_random':
        return {i: 1 for i in range(scenario.n)}
    src, _, _ = scenario.links.edge_arrays(scenario.n)
    readers = {i: 0 for i in range(scenario.n)}
    for s in src.tolist():
        readers[s] += 1
    return readers


def recorder_hears_all(node: Node) -> bool:
    """The bag recorder subscribes to every lb/ topic that has a publisher (but lb/control,
    which it takes transient-local when it is published, and the hidden topics of the
    workers' ExecuteJob actions, ``.../_action/...``, which it does not record)."""
    control = node.resolve_topic_name(topics.CONTROL_TOPIC)
    prefix = node.resolve_topic_name(topics.PREFIX.rstrip('/')) + '/'
    for name, _ in node.get_topic_names_and_types():
        if not name.startswith(prefix) or name == control or '/_action/' in name:
            continue
        if not node.get_publishers_info_by_topic(name):
            continue
        if not any(info.node_name == 'bag_recorder'
                   for info in node.get_subscriptions_info_by_topic(name)):
            return False
    return True


class RunCoordinator(Node):
    """Waits for discovery, then publishes the run's RunControl and stays until its end."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault('node_name', 'run_coordinator')
        super().__init__(**kwargs)
        self.print_summary = declare(self, 'summary', False, 'print a JSON summary', bool)
        self.scenario: Scenario = declare_scenario(self)
        n = self.scenario.n
        self.ticks = declare(self, 'ticks', self.scenario.ticks, "ticks of the run (default: "
                             "the scenario's; 0 = the scenario's)", int,
                             minimum=0) or self.scenario.ticks
        self.tick_period = declare(self, 'tick_period', 0.1, 'seconds per tick', float,
                                   positive=True)
        self.mode = mode_parameter(declare(self, 'mode', '', "'' (the scenario's), 'paper' or "
                                           "'jobs'", str))
        self.recorder = declare(self, 'recorder', False,
                                'wait until a bag_recorder hears every lb/ topic', bool)
        self.control_readers = declare(
            self, 'control_readers', 0, 'nodes that must read lb/control (0: one per agent, '
            'the topology manager, the job source and the recorder)', int,
            minimum=0) or n + 2 + int(self.recorder)
        self.managers = declare(self, 'topology_managers', 1,
                                'topology managers that must publish (one per host)', int,
                                minimum=0)
        self.timeout = declare(self, 'discovery_timeout', 0.0,
                               's to wait for discovery (0: 20 + n / 20)', float) \
            or 20.0 + n / 20
        self.margin = declare(self, 'start_margin', 0.5, 's from discovery to tick 0', float)
        self.readers = load_readers(self.scenario)
        self._pub = self.create_publisher(RunControl, topics.CONTROL_TOPIC, RUN_CONTROL_QOS)
        self.tuner = RunTuner(self)
        self.parameter_record = ParameterRecord(self)
        self.t0 = time.monotonic()
        self.discovered_s: float | None = None
        self.start_ns: int | None = None
        self.end: float | None = None
        self.failed = ''

    def missing(self) -> str:
        """What discovery still lacks ('' when complete)."""
        readers = self.count_subscribers(topics.CONTROL_TOPIC)
        if readers < self.control_readers:
            return f'{readers} of {self.control_readers} nodes read lb/control'
        managers = self.count_publishers(topics.TOPOLOGY_TOPIC)
        if managers < self.managers:
            return f'{managers} of {self.managers} topology managers publish'
        for i, want in self.readers.items():
            have = self.count_subscribers(topics.load_topic(i))
            if have < want + int(self.recorder):
                return f'agent {i}: {have} of {want + int(self.recorder)} readers of its load'
        if self.recorder and not recorder_hears_all(self):
            return 'the bag recorder does not hear every lb/ topic yet'
        return ''

    def poll(self) -> bool:
        """One look (between spins): start the run once discovered; True when done."""
        now = time.monotonic()
        if self.end is not None:
            return now >= self.end
        lacking = self.missing()
        if not lacking:
            self.start()
            return False
        if now - self.t0 > self.timeout:
            self.failed = (f'discovery did not complete within {self.timeout:.0f} s '
                           f'({lacking})')
            return True
        return False

    def start(self) -> None:
        self.discovered_s = time.monotonic() - self.t0
        start_ns = self.get_clock().now().nanoseconds + int(self.margin * 1e9)
        msg = RunControl(start_time=ns_to_stamp(start_ns), tick_period=self.tick_period,
                         ticks=self.ticks, scenario_name=self.scenario.name,
                         scenario_yaml=self.scenario.source,
                         mode=self.mode or self.scenario.protocol.mode)
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub.publish(msg)
        self.start_ns = start_ns
        self.tuner.started()
        self.end = time.monotonic() + self.margin + self.ticks * self.tick_period + END_MARGIN_S
        self.get_logger().info(
            f'{self.control_readers} nodes discovered in {self.discovered_s:.1f} s; '
            f'{self.ticks} ticks of {self.tick_period:g} s from +{self.margin:g} s')

    def summary(self) -> dict[str, Any]:
        return {'node': 'run_coordinator', 'started': self.end is not None,
                'discovered_s': (round(self.discovered_s, 3)
                                 if self.discovered_s is not None else None),
                'ticks': self.ticks, 'control_readers': self.control_readers,
                'tunings': self.tuner.published}

    def current_tick(self) -> int | None:
        """The tick running now (negative before tick 0); None before the start."""
        if self.start_ns is None:
            return None
        return math.floor((self.get_clock().now().nanoseconds - self.start_ns) / 1e9
                          / self.tick_period)


def main(args: list[str] | None = None) -> int:
    def at_exit(node: RunCoordinator) -> None:
        if node.print_summary:
            print(json.dumps(node.summary()), flush=True)

    failed: list[str] = []

    def done(node: RunCoordinator) -> bool:
        if node.poll():
            if node.failed:
                failed.append(node.failed)
            return True
        return False

    code = run_node('run_coordinator', RunCoordinator, done=done, at_exit=at_exit, args=args)
    if failed:
        print(f'run_coordinator: {failed[0]}', file=sys.stderr)
        return 1
    return code


if __name__ == '__main__':
    sys.exit(main())

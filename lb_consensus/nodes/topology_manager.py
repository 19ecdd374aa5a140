"""TopologyManager: draws which E_max links are open in each tick and publishes it.

Parameters: scenario (YAML path, required), summary (bool). It waits for the launcher's
RunControl (lb/control), then publishes the TopologyUpdate of tick t a quarter tick before
tick t starts, so every agent holds it when it runs the step of tick t. Agents gate their
links with it: a link closed in tick t carries no measurement and no new transfer.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from lb_consensus_msgs.msg import RunControl, TopologyUpdate
from rclpy.node import Node
from rclpy.timer import Timer

from lb_consensus.nodes.common import declare, declare_scenario, ns_to_stamp, \
    ParameterRecord, RunClock, run_node
from lb_consensus.nodes.qos import CONTROL_QOS, RUN_CONTROL_QOS
from lb_consensus.core.topology import draw_links
from lb_consensus.nodes import topics

__all__ = ['TopologyManager', 'main', 'TOPOLOGY_STREAM']

TOPOLOGY_STREAM = 3  # scenario.rng stream of the topology


class TopologyManager(Node):
    """Publishes the open links of every tick, drawn from the scenario's probabilities."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault('node_name', 'topology_manager')
        super().__init__(**kwargs)
        self.print_summary = declare(self, 'summary', False, 'print a JSON summary', bool)
        self.scenario = declare_scenario(self)
        self.rng = self.scenario.rng(TOPOLOGY_STREAM)
        self.clock: RunClock | None = None
        self.ticks = 0
        self.published = 0
        self.open_counts: dict[tuple[int, int], int] = {}
        self.done = False
        self._pub = self.create_publisher(TopologyUpdate, topics.TOPOLOGY_TOPIC, CONTROL_QOS)
        self.parameter_record = ParameterRecord(self)
        self.create_subscription(RunControl, topics.CONTROL_TOPIC, self._on_control,
                                 RUN_CONTROL_QOS)
        self._timer: Timer | None = None

    def _on_control(self, msg: RunControl) -> None:
        if self.clock is not None:
            return
        self.ticks = int(msg.ticks)
        self.clock = RunClock.from_control(msg, offset_phases=-0.25)
        self._timer = self.create_timer(self.clock.poll_period, self._on_timer)

    def _on_timer(self) -> None:
        if self.clock is None:  # not reached: the timer starts with the clock
            return
        for t in self.clock.due(self.get_clock().now().nanoseconds):
            if self.ticks and t >= self.ticks:
                self.done = True
                return
            src, dst = draw_links(self.scenario, self.rng)
            msg = TopologyUpdate(tick=t, source_agents=src.tolist(), target_agents=dst.tolist())
            msg.header.stamp = ns_to_stamp(self.get_clock().now().nanoseconds)
            self._pub.publish(msg)
            self.published += 1
            if self.scenario.links.kind == 'list':
                for s, d in zip(src.tolist(), dst.tolist()):
                    self.open_counts[(s, d)] = self.open_counts.get((s, d), 0) + 1

    def summary(self) -> dict:
        freq = {f'{s}->{d}': c / self.published for (s, d), c in sorted(self.open_counts.items())}
        return {'node': 'topology_manager', 'ticks_published': self.published,
                'late_ticks': self.clock.missed if self.clock else 0, 'link_frequency': freq}


def main(args=None) -> int:
    def at_exit(node):
        if node.print_summary:
            print(json.dumps(node.summary()), flush=True)
    return run_node('topology_manager', TopologyManager, done=lambda n: n.done,
                    at_exit=at_exit, args=args)


if __name__ == '__main__':
    sys.exit(main())

"""LoadAgent: one agent of the network; publishes its load every tick and hears its neighbours.

This first version serves its queue at its productivity (q <- max(q - p, 0)) and keeps the
latest LoadStamped from each in-neighbour with its stamp; the local voting step and job
transfers arrive with the protocol core. Parameters (all read once, at start-up):

agent_id (int >= 0), neighbors (int[]: agents it listens to), productivity (float > 0),
initial_queue (float >= 0), tick_period (s, > 0), ticks (int >= 0, 0 = until stopped),
discovery_timeout (s >= 0: how long to wait for the neighbours before tick 0),
summary (bool: print one JSON line with what it received when it stops).
"""

from __future__ import annotations

import json
import sys
import time

from builtin_interfaces.msg import Time
from lb_consensus_msgs.msg import LoadStamped
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rcl_interfaces.msg import ParameterDescriptor

from lb_consensus.nodes.qos import LOAD_QOS
from lb_consensus.topics import load_topic

__all__ = ['LoadAgent', 'ParameterError', 'main']


class ParameterError(ValueError):
    """A node parameter has a value the node cannot run with."""


def stamp_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class LoadAgent(Node):
    """One agent: its queue, its productivity and what it last heard from each neighbour."""

    def __init__(self, **kwargs) -> None:
        kwargs.setdefault('node_name', 'load_agent')
        super().__init__(**kwargs)
        self.agent_id = self._int_param('agent_id', 0, 'this agent\'s id', minimum=0)
        self.neighbors = self._neighbors_param()
        self.productivity = self._float_param('productivity', 1.0,
                                              'work units served per tick', positive=True)
        self.queue = self._float_param('initial_queue', 0.0, 'work units queued at start')
        self.tick_period = self._float_param('tick_period', 0.1, 'seconds per tick',
                                             positive=True)
        self.max_ticks = self._int_param('ticks', 0, 'ticks to run, 0 = until stopped',
                                         minimum=0)
        self.discovery_timeout = self._float_param(
            'discovery_timeout', 5.0, 'seconds to wait for the neighbours before tick 0')
        self.print_summary = self.declare_parameter(
            'summary', False, ParameterDescriptor(description='print a JSON summary at exit')
        ).value

        self.tick = 0
        self.done = False
        self.latest: dict[int, LoadStamped] = {}
        self.received: dict[int, int] = {j: 0 for j in self.neighbors}
        self.latency_ms: dict[int, list[float]] = {j: [] for j in self.neighbors}

        self._pub = self.create_publisher(LoadStamped, load_topic(self.agent_id), LOAD_QOS)
        for j in self.neighbors:
            self.create_subscription(LoadStamped, load_topic(j),
                                     lambda msg, j=j: self._on_load(j, msg), LOAD_QOS)
        self._started_at = time.monotonic()
        self._ticking = False
        self._timer = self.create_timer(self.tick_period, self._on_timer)

    # -- parameters -------------------------------------------------------------------------

    def _int_param(self, name: str, default: int, text: str, *, minimum: int) -> int:
        value = self.declare_parameter(name, default, ParameterDescriptor(description=text)).value
        if not isinstance(value, int) or value < minimum:
            raise ParameterError(f'parameter {name}: {value!r} is not an integer >= {minimum}')
        return value

    def _float_param(self, name: str, default: float, text: str, *,
                     positive: bool = False) -> float:
        value = self.declare_parameter(
            name, float(default),
            ParameterDescriptor(description=text, dynamic_typing=True)).value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f'parameter {name}: {value!r} is not a number')
        value = float(value)
        bad = not value == value or value in (float('inf'), float('-inf'))
        if bad or (value <= 0 if positive else value < 0):
            allowed = '> 0' if positive else '>= 0'
            raise ParameterError(f'parameter {name}: {value!r} is not a finite number {allowed}')
        return value

    def _neighbors_param(self) -> list[int]:
        self.declare_parameter('neighbors', Parameter.Type.INTEGER_ARRAY, ParameterDescriptor(
            description='ids of the agents this agent hears (its in-neighbours in E_max)'))
        param = self.get_parameter_or('neighbors', Parameter('neighbors', value=[]))
        value = list(param.value) if param.value is not None else []
        if any(not isinstance(j, int) or j < 0 for j in value):
            raise ParameterError(f'parameter neighbors: {value!r} is not a list of agent ids >= 0')
        if self.agent_id in value:
            raise ParameterError(f'parameter neighbors: {value!r} contains the agent itself '
                                 f'({self.agent_id})')
        if len(set(value)) != len(value):
            raise ParameterError(f'parameter neighbors: {value!r} repeats an agent')
        return value

    # -- callbacks --------------------------------------------------------------------------

    def _on_load(self, j: int, msg: LoadStamped) -> None:
        if msg.agent_id != j:
            return  # a message on j's topic that does not say it is from j
        now_ns = self.get_clock().now().nanoseconds
        self.latest[j] = msg
        self.received[j] += 1
        self.latency_ms[j].append((now_ns - stamp_to_ns(msg.header.stamp)) / 1e6)

    def _neighbours_discovered(self) -> bool:
        return all(self.count_publishers(load_topic(j)) > 0 for j in self.neighbors) and (
            self._pub.get_subscription_count() >= len(self.neighbors))

    def _on_timer(self) -> None:
        if self.done:
            return
        if not self._ticking:
            waited = time.monotonic() - self._started_at
            if not self._neighbours_discovered() and waited < self.discovery_timeout:
                return
            self._ticking = True
        self._publish_state()
        self.queue = max(self.queue - self.productivity, 0.0)
        self.tick += 1
        if self.max_ticks and self.tick >= self.max_ticks:
            self.done = True

    def _publish_state(self) -> None:
        msg = LoadStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = f'agent_{self.agent_id}'
        msg.agent_id = self.agent_id
        msg.tick = self.tick
        msg.queue_length = self.queue
        msg.productivity = self.productivity
        msg.load = self.queue / self.productivity
        self._pub.publish(msg)

    def summary(self) -> dict:
        """What this agent sent and heard: ticks, and per neighbour count, last load, latency."""
        heard = {}
        for j in self.neighbors:
            lat = sorted(self.latency_ms[j])
            last = self.latest.get(j)
            heard[str(j)] = {
                'messages': self.received[j],
                'last_tick': int(last.tick) if last else None,
                'last_load': float(last.load) if last else None,
                'latency_ms_p50': lat[len(lat) // 2] if lat else None,
                'latency_ms_max': lat[-1] if lat else None,
            }
        return {'agent': self.agent_id, 'ticks_published': self.tick, 'queue': self.queue,
                'heard': heard}


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = LoadAgent()
        # Stop after the last tick plus a grace period so neighbours still hear it.
        while rclpy.ok() and not node.done:
            rclpy.spin_once(node, timeout_sec=0.1)
        grace_end = time.monotonic() + 3 * node.tick_period + 0.5
        while rclpy.ok() and time.monotonic() < grace_end:
            rclpy.spin_once(node, timeout_sec=0.05)
        if node.print_summary:
            print(json.dumps(node.summary()), flush=True)
        return 0
    except ParameterError as err:
        print(f'load_agent: {err}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None and node.print_summary:
            print(json.dumps(node.summary()), flush=True)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())

"""agent_host: K LoadAgent nodes in one process on one executor (for large networks).

Usage: ``agent_host --agents 0,1,2 [--executor single|events] --ros-args -p scenario:=F ...``
(``--agents 0-63`` is a range). Every ``-p`` after ``--ros-args`` applies to all the agents;
each gets its own ``agent_id`` and node name ``load_agent_<id>``. Runs until every agent has
done its ticks, then prints one JSON summary line per agent when ``summary`` is set.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter

from lb_consensus.nodes.common import ParameterError
from lb_consensus.nodes.load_agent import LoadAgent

__all__ = ['main', 'parse_agents']


def parse_agents(text: str) -> list[int]:
    """'0,3,5-7' -> [0, 3, 5, 6, 7]."""
    ids: list[int] = []
    for part in text.split(','):
        lo, sep, hi = part.strip().partition('-')
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise argparse.ArgumentTypeError(f'{text!r} is not a list of agent ids like 0,3,5-7')
        ids.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    if len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f'{text!r} names an agent twice')
    return ids


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    ros_args = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    ours = argv[1:len(argv) - len(ros_args)] if ros_args else argv[1:]
    parser = argparse.ArgumentParser(prog='agent_host', description=__doc__.splitlines()[0])
    parser.add_argument('--agents', type=parse_agents, required=True)
    parser.add_argument('--executor', choices=('single', 'events'), default='single')
    args = parser.parse_args(ours)
    rclpy.init(args=[argv[0], *ros_args])
    nodes: list[LoadAgent] = []
    try:
        if args.executor == 'events':
            from rclpy.experimental import EventsExecutor
            executor = EventsExecutor()
        else:
            executor = SingleThreadedExecutor()
        for i in args.agents:
            node = LoadAgent(node_name=f'load_agent_{i}',
                             parameter_overrides=[Parameter('agent_id', value=i)])
            nodes.append(node)
            executor.add_node(node)
        while rclpy.ok() and not all(n.done for n in nodes):
            executor.spin_once(timeout_sec=0.05)
        grace_end = time.monotonic() + 3 * nodes[0].tick_period + 0.5
        while rclpy.ok() and time.monotonic() < grace_end:
            executor.spin_once(timeout_sec=0.05)
        return 0
    except ParameterError as err:
        print(f'agent_host: {err}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        for node in nodes:
            if node.print_summary:
                print(json.dumps(node.summary()), flush=True)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())

"""JobSource: injects the scenario's arriving jobs, each delivered to an agent exactly once.

Parameters: scenario (YAML path, required), retry_ticks (int), summary (bool). It waits
for the launcher's RunControl; a quarter tick before tick t it sends the jobs arriving in
tick t (``sim.generate_jobs``: the same ids, agents and complexities as the simulator) as one
JobArrivals batch per target agent, and keeps each batch until the agent's ArrivalAck comes
back, sending it again every ``retry_ticks``. Agents apply a batch id once. So a job the
source emitted is never lost before an agent owns it, and never owned twice.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from lb_consensus_msgs.msg import ArrivalAck, Job, JobArrivals, RunControl
import numpy as np
from rclpy.node import Node

from lb_consensus import sim, topics
from lb_consensus.nodes.common import declare, declare_scenario, ns_to_stamp, RunClock, \
    run_node
from lb_consensus.nodes.qos import CONTROL_QOS, RUN_CONTROL_QOS

__all__ = ['JobSource', 'main']


class JobSource(Node):
    """Sends each tick's new jobs to their agents and resends until acknowledged."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault('node_name', 'job_source')
        super().__init__(**kwargs)
        self.retry_ticks = declare(self, 'retry_ticks', 3, 'ticks before a batch is resent',
                                   int, minimum=1)
        self.print_summary = declare(self, 'summary', False, 'print a JSON summary', bool)
        self.scenario = declare_scenario(self)
        self.jobs = sim.generate_jobs(self.scenario)
        self.id_offset = sim.initial_jobs(self.scenario).count
        self.clock: RunClock | None = None
        self.ticks = 0
        self.tick = -1
        self.next_batch = 0
        self.pending: dict[int, tuple[JobArrivals, int]] = {}  # batch -> (msg, last sent)
        self.stats = dict.fromkeys(('batches', 'jobs', 'retries', 'acked', 'duplicate_acks'), 0)
        self.done = False
        self._pubs = {}
        self.create_subscription(ArrivalAck, topics.ARRIVAL_ACK_TOPIC, self._on_ack,
                                 CONTROL_QOS)
        self.create_subscription(RunControl, topics.CONTROL_TOPIC, self._on_control,
                                 RUN_CONTROL_QOS)
        # a publisher per agent that can get jobs, before tick 0 (recorders match them)
        for agent in np.unique(self.jobs.agents).tolist():
            self._publisher(agent)
        self._bounds = np.searchsorted(self.jobs.ticks, np.arange(
            int(self.jobs.ticks[-1]) + 2 if self.jobs.count else 1), side='left')

    def _publisher(self, agent: int):
        pub = self._pubs.get(agent)
        if pub is None:
            pub = self._pubs[agent] = self.create_publisher(
                JobArrivals, topics.arrivals_topic(agent), CONTROL_QOS)
        return pub

    def _on_control(self, msg: RunControl) -> None:
        if self.clock is not None:
            return
        self.ticks = int(msg.ticks)
        self.clock = RunClock.from_control(msg, offset_phases=-0.25)
        self.create_timer(self.clock.poll_period, self._on_timer)

    def _on_ack(self, msg: ArrivalAck) -> None:
        entry = self.pending.pop(int(msg.batch_id), None)
        if entry is None:
            self.stats['duplicate_acks'] += 1
        elif int(entry[0].target_agent) == int(msg.agent_id):
            self.stats['acked'] += 1
        else:
            self.pending[int(msg.batch_id)] = entry  # an ack from the wrong agent: ignore

    def _emit(self, t: int) -> None:
        if t + 1 >= len(self._bounds):
            return
        lo, hi = int(self._bounds[t]), int(self._bounds[t + 1])
        if hi <= lo:
            return
        now = self.get_clock().now().nanoseconds
        agents = self.jobs.agents[lo:hi]
        for agent in np.unique(agents).tolist():
            idx = lo + np.nonzero(agents == agent)[0]
            stamp = ns_to_stamp(now)
            jobs = [Job(id=int(self.id_offset + k), complexity=float(self.jobs.complexities[k]),
                        arrival_stamp=stamp, arrival_tick=t) for k in idx.tolist()]
            msg = JobArrivals(batch_id=self.next_batch, tick=t, target_agent=agent, jobs=jobs)
            msg.header.stamp = stamp
            self.next_batch += 1
            self.pending[int(msg.batch_id)] = (msg, t)
            self._publisher(agent).publish(msg)
            self.stats['batches'] += 1
            self.stats['jobs'] += len(jobs)

    def _on_timer(self) -> None:
        for t in self.clock.due(self.get_clock().now().nanoseconds):
            self.tick = t
            self._emit(t)
            for batch, (msg, last) in list(self.pending.items()):
                if t - last >= self.retry_ticks:
                    self.pending[batch] = (msg, t)
                    self._publisher(int(msg.target_agent)).publish(msg)
                    self.stats['retries'] += 1
            finished = t + 1 >= len(self._bounds) - 1 and not self.pending
            if finished or (self.ticks and t >= self.ticks):
                self.done = True

    def summary(self) -> dict:
        return {'node': 'job_source', **self.stats, 'unacknowledged': len(self.pending),
                'jobs_total': int(self.jobs.count)}


def main(args=None) -> int:
    def at_exit(node):
        if node.print_summary:
            print(json.dumps(node.summary()), flush=True)
    return run_node('job_source', JobSource, done=lambda n: n.done, at_exit=at_exit,
                    args=args)


if __name__ == '__main__':
    sys.exit(main())

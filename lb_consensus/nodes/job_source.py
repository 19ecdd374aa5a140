"""JobSource: injects the scenario's arriving jobs, each delivered to an agent exactly once.

Parameters: scenario (YAML path, required), retry_ticks (int), summary (bool), journal_dir
(str). It waits for the launcher's RunControl; a quarter tick before tick t it sends the jobs
arriving in tick t (``workload.generate_jobs``: the same ids, agents and complexities as the
simulator) as one JobArrivals batch per target agent, and keeps each batch until the agent's
ArrivalAck comes back, sending it again after ``retry_ticks``, then after twice, four and
eight times as long (an agent that is dead or cut off is not flooded). Agents apply a batch id
once.
So a job the source emitted is never lost before an agent owns it, and never owned twice.

Batch ids are a function of the scenario (tick by tick, agents in order), so the same batch
always has the same id and the same jobs. With ``journal_dir`` the source commits (fsync) the
first tick it has not emitted and its unacknowledged batches *before* it publishes a tick's
batches; restarted (after SIGKILL), it resends the unacknowledged ones and emits the ticks it
missed, late, with their own ids: nothing is emitted under a new id, nothing is skipped.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from lb_consensus_msgs.msg import ArrivalAck, Job, JobArrivals, RunControl
import numpy as np
from rclpy.node import Node
from rclpy.publisher import Publisher

from lb_consensus.core import workload
from lb_consensus.nodes import topics
from lb_consensus.core.journal import Journal, JournalError
from lb_consensus.nodes.common import declare, declare_scenario, ns_to_stamp, \
    ParameterError, ParameterRecord, RunClock, run_node, stamp_to_ns
from lb_consensus.nodes.qos import CONTROL_QOS, RUN_CONTROL_QOS

__all__ = ['JobSource', 'main']

MAX_BACKOFF = 3  # the n-th resend waits retry_ticks * 2^min(n - 1, MAX_BACKOFF) ticks


class JobSource(Node):
    """Sends each tick's new jobs to their agents and resends until acknowledged."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault('node_name', 'job_source')
        super().__init__(**kwargs)
        self.retry_ticks = declare(self, 'retry_ticks', 3, 'ticks before a batch is resent',
                                   int, minimum=1)
        self.print_summary = declare(self, 'summary', False, 'print a JSON summary', bool)
        self.scenario = declare_scenario(self)
        self.jobs = workload.generate_jobs(self.scenario)
        self.id_offset = workload.initial_jobs(self.scenario).count
        self.clock: RunClock | None = None
        self.ticks = 0
        self.tick = -1
        self.next_batch = 0
        # batch -> (msg, tick last sent, times sent)
        self.pending: dict[int, tuple[JobArrivals, int, int]] = {}
        self.stats = dict.fromkeys(('batches', 'jobs', 'retries', 'acked', 'duplicate_acks',
                                    'restored_pending', 'late_ticks'), 0)
        self.done = False
        self._pubs: dict[int, Publisher] = {}
        self._bounds = np.searchsorted(self.jobs.ticks, np.arange(
            int(self.jobs.ticks[-1]) + 2 if self.jobs.count else 1), side='left')
        self.journal: Journal | None = None
        self.restored_tick: int | None = None  # the first tick not emitted before a restart
        journal_dir = declare(self, 'journal_dir', '', 'directory of the durable journal '
                              '(empty: none); a restarted source resumes from it', str)
        self.parameter_record = ParameterRecord(self)
        if journal_dir:
            try:
                self.journal = Journal(journal_dir, 'job_source')
                last = self.journal.load()
                if last is not None:
                    self._restore(last[1])
            except (JournalError, KeyError, TypeError, ValueError) as err:
                raise ParameterError(f'parameter journal_dir: {err}') from None
        self.create_subscription(ArrivalAck, topics.ARRIVAL_ACK_TOPIC, self._on_ack,
                                 CONTROL_QOS)
        self.create_subscription(RunControl, topics.CONTROL_TOPIC, self._on_control,
                                 RUN_CONTROL_QOS)
        # a publisher per agent that can get jobs, before tick 0 (recorders match them)
        for agent in np.unique(self.jobs.agents).tolist():
            self._publisher(agent)
        if self.restored_tick is not None:
            self.get_logger().info(
                f'restored from {self.journal.path}: next tick {self.restored_tick}, '
                f'{len(self.pending)} batches unacknowledged')

    # -- the journal ------------------------------------------------------------------------

    def _snapshot(self) -> dict:
        return {'next_tick': self.tick + 1, 'next_batch': self.next_batch,
                'pending': [[b, int(m.tick), int(m.target_agent), stamp_to_ns(m.header.stamp)]
                            for b, (m, *_) in sorted(self.pending.items())],
                'stats': self.stats}

    def _restore(self, snap: dict) -> None:
        self.restored_tick = int(snap['next_tick'])
        self.tick = self.restored_tick - 1
        self.next_batch = int(snap['next_batch'])
        self.stats.update({k: int(v) for k, v in snap['stats'].items()})
        for batch, t, agent, stamp in snap['pending']:
            self.pending[int(batch)] = (self._batch(int(batch), int(t), int(agent), int(stamp)),
                                        -self.retry_ticks, 0)  # resent at the first tick
        self.stats['restored_pending'] += len(snap['pending'])

    def _batch(self, batch: int, t: int, agent: int, stamp_ns: int) -> JobArrivals:
        """Batch ``batch``: the jobs of tick t for ``agent`` (the same whenever it is made)."""
        lo, hi = int(self._bounds[t]), int(self._bounds[t + 1])
        idx = lo + np.nonzero(self.jobs.agents[lo:hi] == agent)[0]
        stamp = ns_to_stamp(stamp_ns)
        jobs = [Job(id=int(self.id_offset + k), complexity=float(self.jobs.complexities[k]),
                    arrival_stamp=stamp, arrival_tick=t) for k in idx.tolist()]
        msg = JobArrivals(batch_id=batch, tick=t, target_agent=agent, jobs=jobs)
        msg.header.stamp = stamp
        return msg

    def _publisher(self, agent: int) -> Publisher:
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
        if self.restored_tick is not None:
            self.clock.next = self.restored_tick  # the missed ticks come due at once, late
        self.create_timer(self.clock.poll_period, self._on_timer)

    def _on_ack(self, msg: ArrivalAck) -> None:
        entry = self.pending.pop(int(msg.batch_id), None)
        if entry is None:
            self.stats['duplicate_acks'] += 1
        elif int(entry[0].target_agent) == int(msg.agent_id):
            self.stats['acked'] += 1
        else:
            self.pending[int(msg.batch_id)] = entry  # an ack from the wrong agent: ignore

    def _emit(self, t: int) -> list[JobArrivals]:
        """Tick t's batches, registered as pending (one per target agent, ids in order)."""
        if t + 1 >= len(self._bounds):
            return []
        lo, hi = int(self._bounds[t]), int(self._bounds[t + 1])
        if hi <= lo:
            return []
        now = self.get_clock().now().nanoseconds
        out = []
        for agent in np.unique(self.jobs.agents[lo:hi]).tolist():
            msg = self._batch(self.next_batch, t, agent, now)
            self.next_batch += 1
            self.pending[int(msg.batch_id)] = (msg, t, 1)
            self.stats['batches'] += 1
            self.stats['jobs'] += len(msg.jobs)
            out.append(msg)
        return out

    def _on_timer(self) -> None:
        if self.clock is None:  # not reached: the timer starts with the clock
            return
        due = self.clock.due(self.get_clock().now().nanoseconds)
        if len(due) > 1 and self.restored_tick is not None:
            self.stats['late_ticks'] += len(due) - 1
        for t in due:
            self.tick = t
            new = self._emit(t)
            if self.journal is not None:
                self.journal.commit(t, self._snapshot())  # durable before anyone sees them
            for msg in new:
                self._publisher(int(msg.target_agent)).publish(msg)
            for batch, (msg, last, sent) in list(self.pending.items()):
                # backoff: an agent that does not answer (dead, cut off) is not flooded
                if t - last >= self.retry_ticks << min(max(sent - 1, 0), MAX_BACKOFF):
                    self.pending[batch] = (msg, t, sent + 1)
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

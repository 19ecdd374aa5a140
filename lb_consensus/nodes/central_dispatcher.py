"""central_dispatcher: the benchmark's baseline, one FIFO queue for every worker.

One node, ``central_dispatcher``, instead of the agents: it serves SubmitJobs at
``lb/agent_<agent_id>/submit`` (default ``lb/agent_0/submit``, so ``lb-submit`` finds it as
agent 0, with ``--agents 0`` or without) with the agents' checks (``core.realjobs``: key,
cost, payload size, duplicate keys, queue bounds), queues the accepted jobs in arrival
order, and whenever a worker has a free slot sends it the job at the head: an ExecuteJob
goal on ``lb/agent_<i>/execute`` for each of the ``workers`` workers (the sleep_workers of
``lb-launch --executor sleep --central``), the free slot that has waited longest first.
Every job that ended gives a JobResult on ``lb/results`` as an agent's does (``agent_id``
is the worker's index, ``attempts`` the executions started), so ``lb-submit --wait`` reports
makespan and sojourn unchanged. A lost execution (the goal refused, ABORTED with its jobs
CANCELLED, no outcome, or the worker gone from the graph or replaced by a restarted one:
the GIDs of its status publishers, as nodes/real_jobs.py checks them) puts the job back at
the head of the queue, up to ``max_attempts`` executions; then it fails.

At the end (``duration``, SIGINT or SIGTERM) it prints one JSON line: ``node``, ``jobs``
(accepted), ``succeeded``, ``failed``, ``requeued``, ``waiting``, ``in_flight``, ``goals``
(sent), ``messages`` (sent and received: submission requests and answers, goal requests
and responses, result requests and results, JobResults published; the action's feedback
and status topics not counted) and ``messages_by_kind``.

Parameters (read once at start; a bad one: one line, exit code 2):

- ``scenario`` (YAML: the number of workers, and their productivities for ``measured_cost``);
- ``workers`` (int >= 0, default 0: the scenario's n);
- ``worker_concurrency`` (int >= 1, default 1: goals in flight per worker);
- ``worker_prefetch`` (int >= 0, default 0: more goals in flight per worker, waiting there
  for a worker that runs ``worker_concurrency`` at once: lb-launch --executor sleep sets 1);
- ``goal_jobs`` (int >= 1, default 1: jobs per goal, a batch from the queue's head, at most
  1/n of the jobs waiting: fewer round trips, but a slow worker's batch at the tail can
  lengthen the makespan);
- ``agent_id`` (int >= 0, default 0: the SubmitJobs service it serves, the agent part of
  its job ids);
- ``duration`` (s >= 0, default 0: until stopped); ``tick_period`` (s > 0, default 0.1: a
  work unit's time on a worker of productivity 1);
- ``default_cost`` (> 0, default 1.0), ``max_attempts`` (int >= 1, default 3),
  ``max_jobs``, ``max_work``, ``max_payload_bytes`` (the queue's bounds), as an agent's.

``python -m lb_consensus.nodes.central_dispatcher --ros-args -p scenario:=SCENARIO.yaml``
"""

from __future__ import annotations

from collections import Counter, deque
import json
import math
import sys
import time
from typing import Any, NamedTuple

from action_msgs.msg import GoalStatus
from lb_consensus_msgs.action import ExecuteJob
from lb_consensus_msgs.msg import Job, JobOutcome, JobResult
from lb_consensus_msgs.srv import SubmitJobs
from rclpy.action import ActionClient
from rclpy.node import Node

from lb_consensus.core.agent_core import JobRecord
from lb_consensus.core.realjobs import check_submission, job_id, Limits
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import declare, declare_scenario, ns_to_stamp, \
    ParameterError, ParameterRecord, run_node, stamp_to_ns
from lb_consensus.nodes.qos import RESULTS_QOS

__all__ = ['CentralDispatcher', 'main']

CHECK_S = 0.1  # how often the workers are looked for in the graph (lost, new)
FAILED = JobOutcome.FAILED


class _Goal(NamedTuple):
    """A goal in flight: its worker, jobs and the worker processes (the GIDs of the
    action's status publishers at the dispatch) that could hold it."""

    worker: int
    jobs: list[JobRecord]
    servers: frozenset[bytes]


class CentralDispatcher(Node):
    """One queue, n workers: the next job to the next free worker."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('central_dispatcher', **kwargs)
        scenario = declare_scenario(self, required=False)
        n = declare(self, 'workers', 0, "the workers (0: the scenario's agents)", int,
                    minimum=0) or (scenario.n if scenario is not None else 0)
        if n < 1:
            raise ParameterError('parameter workers: 0 and no scenario; give workers (>= 1) '
                                 'or the scenario')
        self.n = n
        self.productivity = ([float(p) for p in scenario.agents.productivity]
                             if scenario is not None and scenario.n == n else [])
        self.concurrency = declare(self, 'worker_concurrency', 1, 'goals in flight per '
                                   'worker', int, minimum=1)
        self.concurrency += declare(self, 'worker_prefetch', 0, 'goals in flight per worker '
                                    'beyond worker_concurrency (they wait at the worker)', int,
                                    minimum=0)
        self.goal_jobs = declare(self, 'goal_jobs', 1, 'jobs per goal', int, minimum=1)
        self.agent_id = declare(self, 'agent_id', 0, 'serves lb/agent_<i>/submit', int,
                                minimum=0)
        self.duration = declare(self, 'duration', 0.0, 'seconds to run (0: until stopped)',
                                float)
        self.tick_period = declare(self, 'tick_period', 0.1, 'seconds per tick', float,
                                   positive=True)
        self.default_cost = declare(self, 'default_cost', 1.0, 'cost of a job without one',
                                    float, positive=True)
        self.max_attempts = declare(self, 'max_attempts', 3, 'executions of a job at most',
                                    int, minimum=1)
        try:
            self.limits = Limits(
                declare(self, 'max_jobs', 10_000, 'jobs waiting at most', int, minimum=1),
                declare(self, 'max_work', 1e6, 'work units waiting at most', float,
                        positive=True),
                declare(self, 'max_payload_bytes', 65_536, 'largest payload', int, minimum=0))
        except ValueError as err:
            raise ParameterError(str(err)) from None
        self.queue: deque[JobRecord] = deque()
        self.queued_work = 0.0
        self.keys: set[str] = set()
        self.seq = 0
        self.goals: dict[int, _Goal] = {}  # goal number -> what it carries
        self.next_goal = 0
        self.busy = [0] * n  # goals in flight per worker
        self.free_since = [0.0] * n  # when a worker's slot last came free (monotonic)
        self.ready: set[int] = set()  # workers seen in the graph (logged once)
        self.counts: Counter[str] = Counter()
        self.messages: Counter[str] = Counter()
        self.executes = [ActionClient(self, ExecuteJob, topics.execute_action(i))
                        for i in range(n)]
        self.status_topics = [self.resolve_topic_name(topics.execute_action(i)) +
                              '/_action/status' for i in range(n)]
        self.pub_results = self.create_publisher(JobResult, topics.RESULTS_TOPIC, RESULTS_QOS)
        self.create_service(SubmitJobs, topics.submit_service(self.agent_id), self.on_submit)
        self.create_timer(CHECK_S, self.check_workers)
        ParameterRecord(self)
        self.t0 = time.monotonic()
        self.get_logger().info(f'serving {topics.submit_service(self.agent_id)}; {n} workers '
                               f'at lb/agent_<i>/execute, {self.concurrency} goal(s) each, '
                               f'{self.goal_jobs} job(s) a goal')

    @property
    def done(self) -> bool:
        return bool(self.duration) and time.monotonic() - self.t0 >= self.duration

    # -- submission -------------------------------------------------------------------------

    def on_submit(self, request: SubmitJobs.Request,
                  response: SubmitJobs.Response) -> SubmitJobs.Response:
        self.messages['submissions'] += 1
        now_ns = self.get_clock().now().nanoseconds
        for j in request.jobs:
            key, payload = str(j.key), bytes(j.payload)
            cost = float(j.cost) if j.has_cost else self.default_cost
            reason = check_submission(key, cost, len(payload), limits=self.limits,
                                      queued_jobs=len(self.queue),
                                      queued_work=self.queued_work, seen=key in self.keys,
                                      stopping=self.done)
            jid = 0
            if not reason:
                jid = job_id(self.agent_id, self.seq)
                self.seq += 1
                self.keys.add(key)
                self.queue.append(JobRecord(jid, cost, now_ns, 0, key, 0, payload))
                self.queued_work += cost
                self.counts['jobs'] += 1
            else:
                self.counts['refused'] += 1
            response.accepted.append(not reason)
            response.job_ids.append(jid)
            response.reasons.append(reason)
        response.agent_id = self.agent_id
        self.messages['answers'] += 1
        self.dispatch()
        return response

    # -- the workers ------------------------------------------------------------------------

    def dispatch(self) -> None:
        """The head of the queue to the free slots, the longest free first."""
        if self.done:
            return
        free = sorted((i for i in range(self.n) if self.busy[i] < self.concurrency
                       and self.executes[i].server_is_ready()),
                      key=lambda i: self.free_since[i])
        for i in free:
            while self.queue and self.busy[i] < self.concurrency:
                # a batch shrinks at the tail: at most a 1/n share of what waits
                size = min(self.goal_jobs, max(1, len(self.queue) // self.n))
                self._send(i, [self._pop() for _ in range(size)])

    def _pop(self) -> JobRecord:
        job = self.queue.popleft()
        self.queued_work = max(0.0, self.queued_work - job.complexity)
        return job._replace(attempts=job.attempts + 1)

    def _send(self, worker: int, jobs: list[JobRecord]) -> None:
        number = self.next_goal
        self.next_goal += 1
        self.goals[number] = _Goal(worker, jobs, self._servers(worker))
        self.busy[worker] += 1
        goal = ExecuteJob.Goal(jobs=[_job_msg(j) for j in jobs], agent_id=worker)
        self.messages['goals'] += 1
        self.executes[worker].send_goal_async(goal).add_done_callback(
            lambda f, g=number: self._on_goal(g, f))

    def _on_goal(self, number: int, future: Any) -> None:
        if number not in self.goals:
            return  # lost already (the worker vanished)
        self.messages['goal_responses'] += 1
        handle = future.result() if not future.exception() else None
        if handle is None or not handle.accepted:
            self._lost(number)
            return
        self.messages['result_requests'] += 1
        handle.get_result_async().add_done_callback(lambda f, g=number: self._on_result(g, f))

    def _on_result(self, number: int, future: Any) -> None:
        goal = self._end(number)
        if goal is None:
            return
        self.messages['results'] += 1
        res = future.result() if not future.exception() else None
        outcomes = list(res.result.outcomes) if res is not None else []
        aborted = res is None or res.status == GoalStatus.STATUS_ABORTED
        worker = str(res.result.worker) if res is not None else ''
        lost = []
        for k, job in enumerate(goal.jobs):
            o = outcomes[k] if k < len(outcomes) else None
            if o is None or (aborted and o.status == JobOutcome.CANCELLED):
                lost.append(job)  # never ran to its end: waits again
            else:
                self._result(job, goal.worker, int(o.status), str(o.reason), worker,
                             int(o.exit_code), stamp_to_ns(o.started), stamp_to_ns(o.finished),
                             int(o.output_bytes))
        self._requeue(lost, goal.worker)
        self.dispatch()

    def _end(self, number: int) -> _Goal | None:
        goal = self.goals.pop(number, None)
        if goal is not None:
            self.busy[goal.worker] -= 1
            self.free_since[goal.worker] = time.monotonic()
        return goal

    def _lost(self, number: int) -> None:
        goal = self._end(number)
        if goal is not None:
            self._requeue(goal.jobs, goal.worker)

    def _requeue(self, jobs: list[JobRecord], worker: int) -> None:
        """Lost executions: back to the queue's head (in order), or failed after
        ``max_attempts``."""
        for job in reversed(jobs):
            if job.attempts >= self.max_attempts:
                self._result(job, worker, FAILED, f'worker lost {job.attempts} times (at '
                             f'most {self.max_attempts} executions)')
                continue
            self.queue.appendleft(job)
            self.queued_work += job.complexity
            self.counts['requeued'] += 1

    def _servers(self, worker: int) -> frozenset[bytes]:
        return frozenset(bytes(info.endpoint_gid) for info in
                         self.get_publishers_info_by_topic(self.status_topics[worker]))

    def check_workers(self) -> None:
        """A worker gone from the graph, or replaced (a new GID), loses its goals; then
        dispatch (a worker that appeared takes jobs)."""
        for number, goal in list(self.goals.items()):
            ready = self.executes[goal.worker].server_is_ready()
            servers = self._servers(goal.worker) if ready else frozenset()
            known = goal.servers
            replaced = bool(servers - known) or not known & servers
            if not ready or (known and replaced):
                self._lost(number)
        new = {i for i in range(self.n) if self.executes[i].server_is_ready()} - self.ready
        if new:
            self.ready |= new
            self.get_logger().info(f'workers ready: {len(self.ready)} of {self.n} (new: '
                                   f'{", ".join(map(str, sorted(new)))})')
        self.dispatch()

    # -- results ----------------------------------------------------------------------------

    def _result(self, job: JobRecord, worker: int, status: int, reason: str,
                name: str = '', exit_code: int = -1, started_ns: int = 0,
                finished_ns: int = 0, output_bytes: int = 0) -> None:
        now = self.get_clock().now()
        started = started_ns or now.nanoseconds
        finished = finished_ns or now.nanoseconds
        p = self.productivity[worker] if self.productivity else math.nan
        measured = (finished - started) / 1e9 / self.tick_period * p
        msg = JobResult(job_id=job.id, key=job.key, agent_id=worker, worker=name,
                        status=status, attempts=job.attempts, reason=reason,
                        exit_code=exit_code, submitted=ns_to_stamp(job.arrival_ns),
                        started=ns_to_stamp(started), finished=ns_to_stamp(finished),
                        cost=job.complexity,
                        measured_cost=measured if math.isfinite(measured) else 0.0,
                        output_bytes=output_bytes)
        msg.header.stamp = now.to_msg()
        self.pub_results.publish(msg)
        self.messages['job_results'] += 1
        self.counts['succeeded' if status == JobOutcome.SUCCEEDED else 'failed'] += 1

    def summary(self) -> dict[str, Any]:
        """The one-line JSON printed at the end."""
        c = self.counts
        return {'node': self.get_name(), 'jobs': c['jobs'], 'refused': c['refused'],
                'succeeded': c['succeeded'], 'failed': c['failed'], 'requeued': c['requeued'],
                'waiting': len(self.queue),
                'in_flight': sum(len(g.jobs) for g in self.goals.values()),
                'goals': self.messages['goals'], 'messages': sum(self.messages.values()),
                'messages_by_kind': dict(self.messages)}


def _job_msg(j: JobRecord) -> Job:
    return Job(id=j.id, complexity=j.complexity, arrival_stamp=ns_to_stamp(j.arrival_ns),
               key=j.key, attempts=j.attempts, payload=j.payload)


def main(args: list[str] | None = None) -> int:
    def at_exit(node: CentralDispatcher) -> None:
        print(json.dumps(node.summary()), flush=True)
    return run_node('central_dispatcher', CentralDispatcher, done=lambda n: n.done,
                    at_exit=at_exit, args=args)


if __name__ == '__main__':
    sys.exit(main())

"""A LoadAgent's real jobs: the SubmitJobs service, the worker (ExecuteJob action client),
and the records of what happened to each job (``core.realjobs``, docs/workers.md).

Endpoints (jobs mode), relative to the run's namespace:

- service ``lb/agent_<i>/submit`` (SubmitJobs): per job accepted or refused with the reason;
  with a journal the accepted jobs are committed before the answer leaves;
- ``lb/agent_<i>/submitted`` (JobArrivals, payloads left out): every accepted batch, the
  jobs' entry into the job ledger; ``batch_id`` is the agent's submission sequence;
- ``lb/agent_<i>/started`` / ``requeued`` (JobsCompleted-typed id lists): dispatched to the
  worker / back to waiting after a lost execution;
- ``lb/results`` (JobResult): one per real job that ended, after the commit of its tick
  (with the tick's JobsCompleted, so the ledger sees it end like a simulated job);
- action client ``lb/agent_<i>/execute`` (ExecuteJob) with ``executor:=action``: waiting
  jobs go to the worker from the queue's head, one goal per job (up to ``worker_batch``
  jobs per goal), up to ``worker_concurrency`` (+ ``worker_prefetch``, goals that wait at a
  worker running ``parallel`` goals at once) goals at once, as soon as a slot is free (a
  result frees one). A worker
  that vanishes (its server leaves the graph, or is replaced by a restarted one: checked
  every tick by the GID of its status publisher) loses its jobs' executions: they wait
  again, up to ``max_attempts`` executions, then fail. One worker per agent: a server that
  was not there at a job's dispatch is its replacement (a SIGKILLed worker stays in the
  graph until its DDS lease runs out, 20 s; its goals never end), so the job is lost at once.
"""

from __future__ import annotations

import math
from typing import Any, TYPE_CHECKING

from lb_consensus_msgs.action import ExecuteJob
from action_msgs.msg import GoalStatus
from lb_consensus_msgs.msg import JobArrivals, JobOutcome, JobResult, JobsCompleted
from lb_consensus_msgs.srv import SubmitJobs
from rclpy.action import ActionClient

from lb_consensus.core.agent_core import EndedJob, JobRecord
from lb_consensus.core.realjobs import Limits
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import ns_to_stamp, ParameterError, stamp_to_ns
from lb_consensus.nodes.load_agent import jobs_to_msg  # (load_agent imports this lazily)
from lb_consensus.nodes.qos import CONTROL_QOS, RESULTS_QOS

if TYPE_CHECKING:
    from lb_consensus.nodes.load_agent import LoadAgent

__all__ = ['RealJobs']


class RealJobs:
    """The real-job endpoints of one LoadAgent (built in jobs mode only)."""

    def __init__(self, agent: LoadAgent) -> None:
        self.agent = agent
        self.core = agent.core
        i = agent.agent_id
        self.limits = agent_limits(agent)
        self.concurrency = int(agent._param('worker_concurrency', 1, 'jobs on the worker at '
                                            'once (executor action)', int, minimum=1))
        self.default_cost = float(agent._param(
            'default_cost', 1.0, 'cost of a submitted job without one (work units)', float,
            positive=True))
        self._pub_results = agent.create_publisher(JobResult, topics.RESULTS_TOPIC, RESULTS_QOS)
        self._pub_submitted = agent.create_publisher(JobArrivals, topics.submitted_topic(i),
                                                     CONTROL_QOS)
        self._pub_started = agent.create_publisher(JobsCompleted, topics.started_topic(i),
                                                   CONTROL_QOS)
        self._pub_requeued = agent.create_publisher(JobsCompleted, topics.requeued_topic(i),
                                                    CONTROL_QOS)
        self.client: ActionClient | None = None
        if self.core.cfg.executor == 'action':
            self.client = ActionClient(agent, ExecuteJob, topics.execute_action(i))
        self.prefetch = int(agent._param(
            'worker_prefetch', 0, 'goals sent beyond worker_concurrency, to wait at the worker '
            '(one that runs worker_concurrency at once: a sleep_worker with parallel) so it '
            'never idles between goals', int, minimum=0))
        self.batch = int(agent._param('worker_batch', 1, 'jobs per ExecuteJob goal at most '
                                      '(executor action; for many short jobs)', int,
                                      minimum=1))
        self._in_flight: dict[int, int] = {}  # job id -> its goal's number
        self._goals: dict[int, list[int]] = {}  # goal number -> its jobs still in flight
        self._next_goal = 0
        # job id -> the worker processes (their status publishers' GIDs) that could hold it:
        # when none of them is left, or another one came (a worker restarted has a new GID,
        # and its predecessor's goals never end), the execution is lost
        self._servers_of: dict[int, frozenset[bytes]] = {}
        self._status_topic = agent.resolve_topic_name(
            topics.execute_action(i)) + '/_action/status'
        agent.create_service(SubmitJobs, topics.submit_service(i), self.on_submit)

    # -- submission -------------------------------------------------------------------------

    def on_submit(self, request: SubmitJobs.Request,
                  response: SubmitJobs.Response) -> SubmitJobs.Response:
        agent = self.agent
        jobs = [(str(j.key), float(j.cost) if j.has_cost else None, bytes(j.payload))
                for j in request.jobs]
        now_ns = agent.get_clock().now().nanoseconds
        answers, accepted = self.core.submit(jobs, limits=self.limits,
                                             default_cost=self.default_cost, tick=agent.tick,
                                             now_ns=now_ns)
        record = None
        if accepted:
            # the batch id: the agent's count of accepted jobs (journaled), unique per agent
            record = JobArrivals(batch_id=self.core.counters['jobs_submitted'], tick=agent.tick,
                                 target_agent=agent.agent_id,
                                 jobs=jobs_to_msg([j._replace(payload=b'') for j in accepted]))
            record.header.stamp = ns_to_stamp(now_ns)
            agent.commit_now()  # durable before the answer and the record (with a journal)
            self._pub_submitted.publish(record)
        response.agent_id = agent.agent_id
        response.accepted = [a for a, _, _ in answers]
        response.job_ids = [i for _, i, _ in answers]
        response.reasons = [r for _, _, r in answers]
        if accepted:
            self.dispatch()
        return response

    # -- the worker -------------------------------------------------------------------------

    def dispatch(self) -> None:
        """Send waiting jobs to the worker while it has free slots (not after the run): a
        goal per free slot, each of up to ``worker_batch`` jobs from the queue's head."""
        if self.client is None or self.agent.done or not self.client.server_is_ready():
            return
        free = self.concurrency + self.prefetch - len(self._goals)
        jobs = self.core.dispatch(free * self.batch)
        if not jobs:
            return
        msg = JobsCompleted(agent_id=self.agent.agent_id, tick=self.agent.tick,
                            job_ids=[j.id for j in jobs])
        msg.header.stamp = self.agent.get_clock().now().to_msg()
        self._pub_started.publish(msg)
        servers = self._servers()
        size = -(-len(jobs) // free)  # the jobs spread over the free slots
        for start in range(0, len(jobs), size):
            group = jobs[start:start + size]
            goal_id = self._next_goal
            self._next_goal += 1
            self._goals[goal_id] = [j.id for j in group]
            for job in group:
                self._in_flight[job.id] = goal_id
                self._servers_of[job.id] = servers
            goal = ExecuteJob.Goal(jobs=jobs_to_msg(group), agent_id=self.agent.agent_id)
            future = self.client.send_goal_async(goal)
            future.add_done_callback(lambda f, g=goal_id: self._on_goal(g, f))

    def _on_goal(self, goal_id: int, future: Any) -> None:
        if goal_id not in self._goals:
            return  # lost already (the worker vanished)
        handle = future.result() if not future.exception() else None
        if handle is None or not handle.accepted:
            for job in list(self._goals.get(goal_id, ())):
                self._lost(job)
            return
        handle.get_result_async().add_done_callback(lambda f, g=goal_id: self._on_result(g, f))

    def _on_result(self, goal_id: int, future: Any) -> None:
        jobs = self._goals.pop(goal_id, None)
        if jobs is None:
            return
        res = future.result() if not future.exception() else None
        outcomes = {int(o.job_id): o for o in res.result.outcomes} if res is not None else {}
        # aborted (a worker stopping: its jobs CANCELLED) or without an outcome: the
        # execution is lost, the job waits again
        aborted = res is not None and res.status == GoalStatus.STATUS_ABORTED
        worker = str(res.result.worker) if res is not None else ''
        for job in jobs:
            self._in_flight.pop(job, None)
            self._servers_of.pop(job, None)
            o = outcomes.get(job)
            if o is None or (aborted and o.status == JobOutcome.CANCELLED):
                self._requeued(job, self.core.on_outcome(job, None))
            else:
                self.core.on_outcome(job, EndedJob(
                    JobRecord(job, 0.0, 0, 0), int(o.status), str(o.reason),
                    worker, int(o.exit_code), stamp_to_ns(o.started),
                    stamp_to_ns(o.finished), int(o.output_bytes)))
        if self.agent.done:
            self.report_late()
        self.dispatch()

    def report_late(self) -> None:
        """Results that came after the run's last tick: committed and reported now (there
        is no finish to do it), as one JobsCompleted of the last tick."""
        ended = self.core.take_ended()
        if ended:
            self.agent.report_ended(ended)

    def _servers(self) -> frozenset[bytes]:
        return frozenset(bytes(info.endpoint_gid) for info in
                         self.agent.get_publishers_info_by_topic(self._status_topic))

    def _lost(self, job: int) -> None:
        goal_id = self._in_flight.pop(job, None)
        self._servers_of.pop(job, None)
        if goal_id is not None and job in self._goals.get(goal_id, ()):
            self._goals[goal_id].remove(job)
            if not self._goals[goal_id]:
                del self._goals[goal_id]
        self._requeued(job, self.core.on_outcome(job, None))

    def _requeued(self, job: int, what: str) -> None:
        if what == 'requeued':
            msg = JobsCompleted(agent_id=self.agent.agent_id, tick=self.agent.tick,
                                job_ids=[job])
            msg.header.stamp = self.agent.get_clock().now().to_msg()
            self._pub_requeued.publish(msg)

    def on_tick(self) -> None:
        """Every finish: a worker gone from the graph loses what it ran; dispatch."""
        if self.client is None:
            return
        if self._in_flight:
            servers = self._servers() if self.client.server_is_ready() else frozenset()
            ready = bool(servers) or self.client.server_is_ready()
            for job in list(self._in_flight):
                known = self._servers_of.get(job, frozenset())
                replaced = bool(servers - known) or not known & servers
                if (known and replaced) or not ready:
                    self._lost(job)
        self.dispatch()

    # -- results ----------------------------------------------------------------------------

    def publish_results(self, results: list[EndedJob]) -> None:
        """One JobResult per real job that ended (after the tick's commit)."""
        agent = self.agent
        now = agent.get_clock().now()
        for e in results:
            if not e.job.key:
                continue
            started = e.started_ns or now.nanoseconds
            finished = e.finished_ns or now.nanoseconds
            measured = (finished - started) / 1e9 / agent.tick_period * self.core.p
            msg = JobResult(job_id=e.job.id, key=e.job.key, agent_id=agent.agent_id,
                            worker=e.worker, status=e.status, attempts=e.job.attempts,
                            reason=e.reason, exit_code=e.exit_code,
                            submitted=ns_to_stamp(e.job.arrival_ns),
                            started=ns_to_stamp(started), finished=ns_to_stamp(finished),
                            cost=e.job.complexity,
                            measured_cost=measured if math.isfinite(measured) else 0.0,
                            output_bytes=e.output_bytes)
            msg.header.stamp = now.to_msg()
            self._pub_results.publish(msg)


def agent_limits(agent: LoadAgent) -> Limits:
    """The submission bounds (node parameters)."""
    max_jobs = agent._param('max_jobs', 10_000, 'jobs waiting at most (submissions over it '
                            'are refused)', int, minimum=1)
    max_work = agent._param('max_work', 1e6, 'work units waiting at most', float,
                            positive=True)
    max_payload = agent._param('max_payload_bytes', 65_536, 'largest payload accepted',
                               int, minimum=0)
    try:
        return Limits(max_jobs, max_work, max_payload)
    except ValueError as err:
        raise ParameterError(str(err)) from None

"""A LoadAgent with real jobs over DDS, in one executor: submission (accepted and refused),
dispatch to a worker (a minimal ExecuteJob server written here), results on lb/results, a
worker that vanishes mid-job or is SIGKILLed and restarted (the job runs again on the next one),
the journal."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import spin_until

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.action import ExecuteJob  # noqa: E402
from lb_consensus_msgs.msg import JobArrivals, JobOutcome, JobResult, JobsCompleted, \
    JobSubmission  # noqa: E402
from lb_consensus_msgs.srv import SubmitJobs  # noqa: E402
from rclpy.action import ActionServer  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.task import Future  # noqa: E402

from lb_consensus.core.realjobs import is_real  # noqa: E402
from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.load_agent import LoadAgent  # noqa: E402
from lb_consensus.nodes.qos import CONTROL_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(180)]


class Worker:
    """An ExecuteJob server that answers each goal at once, or (``hold``) never: a worker
    that dies mid-job."""

    def __init__(self, context, agent: int, name: str, hold: bool = False) -> None:
        self.node = Node(name, context=context)
        self.hold = hold
        self.goals: list = []
        self.server = ActionServer(self.node, ExecuteJob, topics.execute_action(agent),
                                   execute_callback=self.execute)

    async def execute(self, handle):
        self.goals.append(handle.request)
        if self.hold:
            await Future()  # never done: the worker dies mid-job (the test drops the node)
        handle.succeed()
        job = handle.request.jobs[0]
        now = self.node.get_clock().now().to_msg()
        return ExecuteJob.Result(worker=self.node.get_name(), outcomes=[JobOutcome(
            job_id=job.id, key=job.key, status=JobOutcome.SUCCEEDED, exit_code=0,
            started=now, finished=now, output_bytes=len(job.payload))])


def agent(context, tmp_path, **params) -> LoadAgent:
    values = {'agent_id': 0, 'neighbors': [1], 'mode': 'jobs', 'productivity': 1.0,
              'tick_period': 0.05, 'discovery_timeout': 0.0, 'executor': 'action',
              'worker_concurrency': 2, 'max_jobs': 5, 'journal_dir': str(tmp_path / 'j'),
              **params}
    return LoadAgent(context=context, node_name='load_agent_0',
                     parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


def submission(key: str, cost: float | None = 1.0, payload: bytes = b'') -> JobSubmission:
    return JobSubmission(key=key, has_cost=cost is not None, cost=cost or 0.0,
                         payload=list(payload))


class Client:
    def __init__(self, context) -> None:
        self.node = Node('client', context=context)
        self.srv = self.node.create_client(SubmitJobs, topics.submit_service(0))
        self.results: list[JobResult] = []
        self.submitted: list[JobArrivals] = []
        self.started: list[int] = []
        self.requeued: list[int] = []
        n = self.node
        n.create_subscription(JobResult, topics.RESULTS_TOPIC, self.results.append,
                              CONTROL_QOS)
        n.create_subscription(JobArrivals, topics.submitted_topic(0), self.submitted.append,
                              CONTROL_QOS)
        n.create_subscription(JobsCompleted, topics.started_topic(0),
                              lambda m: self.started.extend(m.job_ids), CONTROL_QOS)
        n.create_subscription(JobsCompleted, topics.requeued_topic(0),
                              lambda m: self.requeued.extend(m.job_ids), CONTROL_QOS)

    def submit(self, executor, jobs) -> SubmitJobs.Response:
        assert spin_until(executor, self.srv.service_is_ready, 60.0), 'no submit service'
        future = self.srv.call_async(SubmitJobs.Request(jobs=jobs))
        assert spin_until(executor, future.done, 60.0), 'no answer'
        return future.result()


def test_submitted_jobs_run_on_the_worker_and_end_once(ros_context, tmp_path):
    ex = SingleThreadedExecutor(context=ros_context)
    a, client, worker = agent(ros_context, tmp_path), Client(ros_context), \
        Worker(ros_context, 0, 'worker_a')
    for n in (a, client.node, worker.node):
        ex.add_node(n)
    try:
        answer = client.submit(ex, [submission('k1', 2.0, b'abc'), submission('k2', None),
                                    submission('', 1.0), submission('k3', float('nan')),
                                    submission('k1', 1.0)])
        assert list(answer.accepted) == [True, True, False, False, False]
        assert [r.split(':')[0] for r in answer.reasons[2:]] == ['bad key', 'bad cost',
                                                               'duplicate key']
        ids = list(answer.job_ids[:2])
        assert all(is_real(i) for i in ids) and answer.job_ids[2] == 0
        assert spin_until(ex, lambda: len(client.results) >= 2, 60.0), 'no results'
        by_key = {r.key: r for r in client.results}
        assert set(by_key) == {'k1', 'k2'} and len(client.results) == 2
        r1 = by_key['k1']
        assert r1.status == JobResult.SUCCEEDED and r1.worker == 'worker_a'
        assert r1.attempts == 1 and r1.job_id == ids[0] and r1.cost == 2.0
        assert r1.output_bytes == 3 and by_key['k2'].cost == 1.0  # the default cost
        assert [bytes(g.jobs[0].payload) for g in worker.goals][:1] == [b'abc']
        assert spin_until(ex, lambda: len(client.submitted) >= 1 and
                          len(client.started) >= 2, 30.0)
        assert [j.key for j in client.submitted[0].jobs] == ['k1', 'k2']
        assert sorted(client.started) == sorted(ids)
        # the queue bound (max_jobs 5): the batch is checked before any of it runs
        many = client.submit(ex, [submission(f'm{i}', 1000.0) for i in range(8)])
        assert list(many.accepted) == [True] * 5 + [False] * 3
        assert all(r.startswith('queue full (jobs)') for r in many.reasons[5:])
    finally:
        ex.shutdown()
        for n in (a, client.node, worker.node):
            n.destroy_node()


def test_a_worker_lost_mid_job_runs_the_job_again_on_the_next(ros_context, tmp_path):
    ex = SingleThreadedExecutor(context=ros_context)
    a, client = agent(ros_context, tmp_path, worker_concurrency=1), Client(ros_context)
    dying = Worker(ros_context, 0, 'worker_dying', hold=True)
    for n in (a, client.node, dying.node):
        ex.add_node(n)
    try:
        answer = client.submit(ex, [submission('once')])
        assert list(answer.accepted) == [True]
        assert spin_until(ex, lambda: dying.goals, 60.0), 'the job never reached the worker'
        ex.remove_node(dying.node)
        dying.server.destroy()
        dying.node.destroy_node()  # killed mid-job: its goal never ends
        assert spin_until(ex, lambda: client.requeued, 60.0), 'the lost job was not requeued'
        good = Worker(ros_context, 0, 'worker_good')
        ex.add_node(good.node)
        assert spin_until(ex, lambda: client.results, 60.0), 'no result after the loss'
        (r,) = client.results
        assert r.key == 'once' and r.attempts == 2 and r.worker == 'worker_good'
        assert r.status == JobResult.SUCCEEDED
        deadline = time.monotonic() + 1.0
        spin_until(ex, lambda: time.monotonic() > deadline, 5.0)
        assert len(client.results) == 1  # one result for the job
        ex.remove_node(good.node)
        good.node.destroy_node()
    finally:
        ex.shutdown()
        for n in (a, client.node):
            n.destroy_node()


def test_a_real_job_keeps_its_key_attempts_and_payload_through_a_transfer_message():
    from rclpy.serialization import deserialize_message, serialize_message

    from lb_consensus.core.agent_core import JobRecord
    from lb_consensus.core.realjobs import job_id
    from lb_consensus.nodes.load_agent import jobs_from_msg, jobs_to_msg
    from lb_consensus_msgs.msg import JobTransfer

    jobs = [JobRecord(job_id(2, 7), 3.5, 123_456_789, 4, 'k-7', 2, b'\x00payload\xff'),
            JobRecord(11, 1.0, 5, 1)]  # a simulated one beside it
    wire = serialize_message(JobTransfer(jobs=jobs_to_msg(jobs)))
    back = jobs_from_msg(deserialize_message(wire, JobTransfer).jobs)
    assert back == jobs


LEASE_S = 20.0  # Fast DDS: a participant that stops announcing itself is dropped after it


def _sleep_worker(env: dict[str, str], name: str, speed: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, '-m', 'lb_consensus.nodes.workers', 'sleep_worker', '--ros-args',
         '-r', f'__node:={name}', '-p', 'agent_id:=0', '-p', f'speed:={speed}'], env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_worker_sigkilled_and_restarted_loses_its_job_when_the_new_one_comes(
        ros_context, ros_env, tmp_path):
    """A SIGKILLed worker stays in the graph until its DDS lease runs out (20 s): the job is
    requeued as soon as the restarted worker (a new GID) is there, not then."""
    ex = SingleThreadedExecutor(context=ros_context)
    a, client = agent(ros_context, tmp_path, worker_concurrency=1), Client(ros_context)
    for n in (a, client.node):
        ex.add_node(n)
    status = a.resolve_topic_name(topics.execute_action(0)) + '/_action/status'
    at: dict[str, float] = {}  # when: killed, both in the graph at once, requeued
    client.node.create_subscription(JobsCompleted, topics.requeued_topic(0), lambda m: at.
                                    setdefault('requeued', time.monotonic()), CONTROL_QOS)
    client.node.create_timer(0.05, lambda: at.setdefault('both', time.monotonic()) if
                             client.node.count_publishers(status) >= 2 else None)
    first = _sleep_worker(ros_env, 'worker_first', 1.0)  # 600 s for the job: killed first
    second = None
    try:
        assert spin_until(ex, lambda: client.node.count_publishers(status) == 1, 60.0)
        assert list(client.submit(ex, [submission('long', 600.0)]).accepted) == [True]
        assert spin_until(ex, lambda: client.started, 60.0), 'not dispatched'
        spin_until(ex, lambda: False, 1.0)  # the goal reaches the worker (or not: lost too)
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
        at['killed'] = time.monotonic()
        second = _sleep_worker(ros_env, 'worker_second', 1000.0)
        assert spin_until(ex, lambda: client.results, 120.0), 'no result after the restart'
        (r,) = client.results
        assert r.key == 'long' and r.attempts == 2 and r.worker == 'worker_second'
        assert r.status == JobResult.SUCCEEDED and client.requeued == [r.job_id]
        if at.get('both', math.inf) - at['killed'] > LEASE_S / 2:
            pytest.skip('the restarted worker came too late to tell its replacing the killed '
                        'one from the killed one\'s lease running out')
        # requeued soon after the new one came, well before the old one's lease ran out
        assert at['requeued'] - at['both'] < LEASE_S / 2, at
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        ex.shutdown()
        for n in (a, client.node):
            n.destroy_node()


class BatchWorker(Worker):
    """Runs every job of a goal; leaves out the last outcome of its first goal (that job's
    execution is lost: the agent runs it again)."""

    async def execute(self, handle):
        self.goals.append(handle.request)
        handle.succeed()
        now = self.node.get_clock().now().to_msg()
        jobs = list(handle.request.jobs)
        if len(self.goals) == 1:
            jobs = jobs[:-1]
        return ExecuteJob.Result(worker=self.node.get_name(), outcomes=[JobOutcome(
            job_id=j.id, key=j.key, status=JobOutcome.SUCCEEDED, exit_code=0, started=now,
            finished=now, output_bytes=0) for j in jobs])


@pytest.mark.timeout(120)
def test_worker_batch_sends_several_jobs_per_goal_and_requeues_a_missing_outcome(
        ros_context, tmp_path):
    ex = SingleThreadedExecutor(context=ros_context)
    a = agent(ros_context, tmp_path, worker_concurrency=1, worker_batch=5, max_jobs=100)
    client, worker = Client(ros_context), BatchWorker(ros_context, 0, 'worker_b')
    for n in (a, client.node, worker.node):
        ex.add_node(n)
    try:
        assert spin_until(ex, a.real.client.server_is_ready, 60.0), 'no worker'
        answer = client.submit(ex, [submission(f'b{i}', 1.0) for i in range(12)])
        assert all(answer.accepted)
        assert spin_until(ex, lambda: len({r.key for r in client.results}) >= 12, 60.0), \
            f'results for {sorted(r.key for r in client.results)}'
        sizes = [len(g.jobs) for g in worker.goals]
        assert max(sizes) == 5 and sum(sizes) == 13, sizes  # 12 jobs, one ran twice
        assert len(client.results) == 12  # each job ended once
        assert sorted(r.attempts for r in client.results)[-1] == 2
        assert len(client.requeued) == 1
    finally:
        ex.shutdown()
        for n in (a, client.node, worker.node):
            n.destroy_node()

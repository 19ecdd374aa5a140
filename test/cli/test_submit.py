"""lb-submit, the console script, against stub agents in this process: real SubmitJobs servers
(answering as the issue-15 contract says: ``check_submission`` with their limits, network
ids, refusals with the reason; or never answering, or answering too late, or vanishing) and a
JobResult publisher on lb/results, over DDS in this test's own domain."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import threading
import time

import pytest

from conftest import reaped, REPO

rclpy = pytest.importorskip('rclpy')
from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from lb_consensus.core.realjobs import check_submission, job_id, Limits  # noqa: E402
from lb_consensus.nodes.topics import RESULTS_TOPIC, submit_service  # noqa: E402
from lb_consensus_msgs.msg import JobResult  # noqa: E402
from lb_consensus_msgs.srv import SubmitJobs  # noqa: E402

pytestmark = pytest.mark.ros
TOOL_TIMEOUT_S = 60.0
DEFAULT_COST = 1.0


class StubAgent:
    """Agent ``agent``'s SubmitJobs service. ``mode``: 'answer'; 'silent' (takes every
    request, answers none until the test ends); 'lose_first' (accepts the first request's
    jobs, but its answer comes only when the test ends; answers the later ones). Every
    accepted job gets a JobResult (``fail``: FAILED; ``twice``: published twice; ``no_result``:
    none), one every 20 ms, once lb/results has a reader."""

    def __init__(self, net: StubNetwork, agent: int, mode: str = 'answer',
                 limits: Limits = Limits(), fail: frozenset[str] = frozenset(),
                 twice: frozenset[str] = frozenset(),
                 no_result: frozenset[str] = frozenset()) -> None:
        self.net, self.agent, self.mode, self.limits = net, agent, mode, limits
        self.fail, self.twice, self.no_result = fail, twice, no_result
        self.requests: list[list[tuple[str, bool, float, bytes]]] = []
        self.seen: set[str] = set()
        self.queued_work = 0.0
        self.lock = threading.Lock()
        self.service = net.node.create_service(SubmitJobs, submit_service(agent), self.serve,
                                               callback_group=net.group)

    def serve(self, request, response):
        with self.lock:
            self.requests.append([(j.key, j.has_cost, j.cost, bytes(j.payload))
                                  for j in request.jobs])
            first = len(self.requests) == 1
            if self.mode != 'silent':
                self._decide(request, response)
        if self.mode == 'silent' or (self.mode == 'lose_first' and first):
            self.net.released.wait(TOOL_TIMEOUT_S)  # the answer comes too late, or never
        return response

    def _decide(self, request, response) -> None:
        response.agent_id = self.agent
        now = self.net.node.get_clock().now().to_msg()
        for job in request.jobs:
            cost = job.cost if job.has_cost else DEFAULT_COST
            reason = check_submission(job.key, cost, len(job.payload), limits=self.limits,
                                      queued_jobs=len(self.seen), queued_work=self.queued_work,
                                      seen=job.key in self.seen)
            jid = 0 if reason else job_id(self.agent, len(self.seen))
            response.accepted.append(not reason)
            response.job_ids.append(jid)
            response.reasons.append(reason)
            if reason:
                continue
            self.seen.add(job.key)
            self.queued_work += cost
            if job.key not in self.no_result:
                copies = 2 if job.key in self.twice else 1
                self.net.pending += [(self, jid, job.key, cost, now)] * copies


class StubNetwork:
    """One node holding the stub agents (in namespace ``ns``) and the lb/results publisher,
    spun by a MultiThreadedExecutor in a thread until ``close()``."""

    def __init__(self, context, ns: str = '') -> None:
        self.node = Node('stub_agents', namespace=ns or None, context=context)
        self.group = ReentrantCallbackGroup()
        self.released = threading.Event()
        self.pending: list[tuple] = []
        self.results = self.node.create_publisher(
            JobResult, RESULTS_TOPIC, QoSProfile(depth=1000,
                                                 reliability=ReliabilityPolicy.RELIABLE,
                                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.published = 0
        self.node.create_timer(0.02, self._publish_one)
        self.executor = MultiThreadedExecutor(num_threads=6, context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def agent(self, agent: int, **kw) -> StubAgent:
        return StubAgent(self, agent, **kw)

    def _publish_one(self) -> None:
        if not self.pending or self.results.get_subscription_count() == 0:
            return
        stub, jid, key, cost, submitted = self.pending.pop(0)
        now = self.node.get_clock().now().to_msg()
        msg = JobResult(job_id=jid, key=key, agent_id=stub.agent, worker='stub_worker',
                        status=JobResult.FAILED if key in stub.fail else JobResult.SUCCEEDED,
                        attempts=1, reason='exit code 3' if key in stub.fail else '',
                        submitted=submitted, started=submitted, finished=now, cost=cost,
                        measured_cost=cost)
        msg.header.stamp = now
        self.results.publish(msg)
        self.published += 1

    def close(self) -> None:
        """Release the answers held back, let them go out (rclpy's shutdown does not wait for
        running callbacks: a response sent by a destroyed node is an error), stop."""
        self.released.set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not all(
                task.done() for task in list(getattr(self.executor, '_futures', ()))):
            time.sleep(0.01)
        self.executor.shutdown()
        self.thread.join(timeout=10)
        self.node.destroy_node()


@pytest.fixture
def net(ros_context):
    network = StubNetwork(ros_context)
    yield network
    network.close()


@pytest.fixture
def run_a(ros_context):
    network = StubNetwork(ros_context, ns='/run_a')
    yield network
    network.close()


def submit(env, *args: str, stdin: str = '', timeout: float = TOOL_TIMEOUT_S):
    """Run lb-submit (the module: the venv's console scripts may predate it) to its end."""
    return subprocess.run([sys.executable, '-m', 'lb_consensus.cli.submit', *args], cwd=REPO,
                          env=env, input=stdin, capture_output=True, text=True,
                          timeout=timeout)


def lines(*jobs: dict) -> str:
    return ''.join(json.dumps(j) + '\n' for j in jobs)


def keys_sent(stub: StubAgent) -> list[str]:
    return [k for request in stub.requests for k, *_ in request]


@pytest.mark.timeout(90)
def test_accepted_and_refused_jobs_are_counted_by_reason(net, ros_env):
    small = Limits(max_jobs=4, max_payload_bytes=16)
    a0, a1 = net.agent(0, limits=small), net.agent(1, limits=small)
    jobs = [{'key': f'k{i}', 'cost': 1.5, 'payload': 'x' * (40 if i in (1, 4) else 3)}
            for i in range(10)]
    jobs[0] = {'key': 'k0'}  # the agent's default cost, an empty payload
    jobs[2] = {'key': 'k2', 'cost': 2, 'payload_b64': 'AAEC/w=='}
    proc = submit(ros_env, '--agents', '0,1', '--batch', '3', '--json', '--progress',
                  stdin=lines(*jobs))
    assert proc.returncode == 1, proc.stderr
    s = json.loads(proc.stdout)
    # round robin, 3 a call: k0-k2 -> 0, k3-k5 -> 1, k6-k8 -> 0, k9 -> 1; k1, k4 too large;
    # agent 0 holds 4 jobs at most, so k8 is refused
    assert (s['accepted'], s['rejected']) == (7, 3)
    assert s['rejected_by_reason'] == {'payload too large': 2, 'queue full (jobs)': 1}
    assert s['succeeded'] is None and s['problems'] == ['3 rejected']
    assert [len(r) for r in a0.requests] == [3, 3] and [len(r) for r in a1.requests] == [3, 1]
    assert a0.requests[0][0] == ('k0', False, 0.0, b'')
    assert a0.requests[0][2] == ('k2', True, 2.0, bytes([0, 1, 2, 255]))
    assert a1.requests[0][0] == ('k3', True, 1.5, b'xxx')
    assert a0.seen == {'k0', 'k2', 'k6', 'k7'} and a1.seen == {'k3', 'k5', 'k9'}
    progress = proc.stderr.splitlines()
    assert progress and progress[-1] == 'submitted 10/10  accepted 7  rejected 3'


@pytest.mark.timeout(90)
def test_a_batch_an_agent_does_not_answer_goes_to_the_next(net, ros_env):
    silent, live = net.agent(0, mode='silent'), net.agent(1)
    jobs = [{'key': f'j{i}', 'cost': 1} for i in range(10)]
    proc = submit(ros_env, '--agents', '0,1', '--batch', '4', '--answer-timeout', '2',
                  stdin=lines(*jobs))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.splitlines()[-1] == 'ok' and 'accepted      10' in proc.stdout
    assert proc.stderr == ''  # no progress off a terminal unless asked
    # the first batch went to agent 0 first; after its silence, every batch to agent 1
    assert keys_sent(silent) == ['j0', 'j1', 'j2', 'j3']
    assert keys_sent(live) == [f'j{i}' for i in range(10)]


# an agent in a process of its own that takes requests and answers none; SIGTERM ends it
# mid-call (its node and service destroyed, so the graph sees it go at once)
SILENT_AGENT = """
import signal, sys, threading
import rclpy
from rclpy.node import Node
from lb_consensus_msgs.srv import SubmitJobs

def serve(request, response):
    print('request', len(request.jobs), flush=True)
    threading.Event().wait()

signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
rclpy.init()
node = Node('silent_agent')
node.create_service(SubmitJobs, sys.argv[1], serve)
print('ready', flush=True)
try:
    rclpy.spin(node)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def read_line(proc: subprocess.Popen, timeout: float, stream=None) -> str:
    """The next line of ``proc``'s stdout (or ``stream``), '' if none came within
    ``timeout`` seconds."""
    stream = proc.stdout if stream is None else stream
    if not select.select([stream], [], [], timeout)[0]:
        return ''
    return stream.readline().strip()


@pytest.mark.timeout(90)
def test_an_agent_that_ends_mid_call_is_not_waited_for(net, ros_env, tmp_path):
    live = net.agent(5)
    path = tmp_path / 'jobs.jsonl'
    path.write_text(lines(*({'key': f'v{i}'} for i in range(5))))
    popen = dict(cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                 text=True)
    with reaped(subprocess.Popen([sys.executable, '-c', SILENT_AGENT, submit_service(3)],
                                 **popen)) as agent:
        assert read_line(agent, 30) == 'ready', agent.stderr
        with reaped(subprocess.Popen(
                [sys.executable, '-m', 'lb_consensus.cli.submit', str(path), '--agents',
                 '3,5', '--json', '--answer-timeout', '600'], **popen)) as proc:
            assert read_line(agent, 30) == 'request 5'  # the first batch went to agent 3
            agent.terminate()
            agent.communicate(timeout=30)
            out, err = proc.communicate(timeout=TOOL_TIMEOUT_S)  # not the answer timeout
    assert proc.returncode == 0, err
    assert json.loads(out)['accepted'] == 5 and live.seen == {f'v{i}' for i in range(5)}


@pytest.mark.timeout(90)
def test_a_duplicate_key_on_a_retry_counts_as_accepted(net, ros_env):
    """Agent 0 accepts the first batch but answers too late: the retry (the only agent, again)
    is refused with 'duplicate key', which means accepted; --wait sees every result."""
    slow = net.agent(0, mode='lose_first')
    jobs = [{'key': f'd{i}', 'cost': 0.5} for i in range(6)]
    proc = submit(ros_env, '--agents', '0', '--batch', '3', '--answer-timeout', '2', '--wait',
                  '--timeout', '30', '--json', stdin=lines(*jobs))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads(proc.stdout)
    assert (s['accepted'], s['accepted_on_retry'], s['rejected']) == (6, 3, 0)
    assert (s['succeeded'], s['failed'], s['duplicates'], s['waiting']) == (6, 0, 0, 0)
    assert keys_sent(slow) == ['d0', 'd1', 'd2', 'd0', 'd1', 'd2', 'd3', 'd4', 'd5']
    assert s['ok'] and s['problems'] == []


@pytest.mark.timeout(90)
def test_wait_counts_results_a_duplicate_once_and_the_keys_still_waiting(run_a, ros_env):
    run_a.agent(2, fail=frozenset({'w3'}), twice=frozenset({'w0'}),
                no_result=frozenset({'w5'}))
    jobs = [{'key': f'w{i}', 'cost': 1} for i in range(8)]
    proc = submit(ros_env, '--namespace', 'run_a', '--wait', '--timeout', '3', '--json',
                  stdin=lines(*jobs))
    assert proc.returncode == 1, proc.stderr
    s = json.loads(proc.stdout)
    assert (s['accepted'], s['succeeded'], s['failed'], s['failed_by_status']) == \
        (8, 6, 1, {'failed': 1})
    assert (s['duplicates'], s['waiting'], s['waiting_keys']) == (1, 1, ['w5'])
    assert run_a.published == 8  # w0 twice, w5 never
    assert s['makespan_s'] > 0 and 0 < s['sojourn_p50_s'] <= s['sojourn_p95_s']
    assert s['problems'] == ['1 failed', '1 still waiting']
    text = submit(ros_env, '--namespace', '/run_a', '--wait', '--timeout', '30',
                  stdin=lines({'key': 'w9'}))
    assert text.returncode == 0, text.stdout + text.stderr
    assert 'succeeded     1' in text.stdout and text.stdout.splitlines()[-1] == 'ok'


@pytest.mark.timeout(90)
def test_malformed_lines_are_reported_and_the_rest_sent(net, ros_env, tmp_path):
    stub = net.agent(4)
    path = tmp_path / 'jobs.jsonl'
    path.write_text('# three good jobs, four bad ones\n'
                    '{"key": "m1", "cost": 1}\n'
                    '\n'
                    '{"key": "m2", "cost": "x"}\n'
                    '{"key": "m3", "cost": -2}\n'
                    '{"key": "m4", "payload": "echo"}\n'
                    'not json\n'
                    '{"key": "m1", "cost": 3}\n'
                    '{"key": "m5", "payload_b64": "aGk="}\n')
    proc = submit(ros_env, str(path))
    assert proc.returncode == 1
    assert proc.stderr.splitlines() == [
        "lb-submit: line 4: cost: 'x' is not allowed; expected a number > 0",
        'lb-submit: line 5: cost: -2 is not allowed; expected a number > 0',
        'lb-submit: line 7: not JSON (Expecting value, column 1); expected an object like '
        '{"key": "k1", "cost": 2.5, "payload": "text"}',
        "lb-submit: line 8: key: 'm1' is repeated (line 2); expected a key once in the input"]
    assert sorted(keys_sent(stub)) == ['m1', 'm4', 'm5']
    assert 'accepted      3' in proc.stdout
    assert proc.stdout.splitlines()[-1] == 'not ok: 4 malformed lines'


@pytest.mark.timeout(60)
def test_no_agent_is_one_line_and_exit_code_2(net, ros_env):
    net.agent(0)  # in the root namespace: not in /elsewhere
    proc = submit(ros_env, '--namespace', '/elsewhere', '--discovery-timeout', '1',
                  stdin=lines({'key': 'n1'}))
    assert proc.returncode == 2 and proc.stdout == ''
    assert proc.stderr.splitlines() == [
        f'lb-submit: no agent serves lb/agent_<i>/submit in namespace /elsewhere in '
        f'ROS_DOMAIN_ID={ros_env["ROS_DOMAIN_ID"]} within 1 s (is the run up?)']
    listed = submit(ros_env, '--agents', '7,8', '--discovery-timeout', '1',
                    stdin=lines({'key': 'n1'}))
    assert listed.returncode == 2
    assert 'none of agents 7, 8 serves lb/agent_<i>/submit' in listed.stderr


@pytest.mark.timeout(90)
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_ctrl_c_or_sigterm_while_waiting_prints_what_was_done(net, ros_env, tmp_path, sig):
    net.agent(0, no_result=frozenset({'c2'}))
    path = tmp_path / 'jobs.jsonl'
    path.write_text(lines(*({'key': f'c{i}'} for i in range(4))))
    with reaped(subprocess.Popen(
            [sys.executable, '-m', 'lb_consensus.cli.submit', str(path), '--wait', '--json',
             '--progress'], cwd=REPO, env=ros_env, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)) as proc:
        deadline = time.monotonic() + 30
        progress = ''
        while not progress.endswith('done 3/4') and time.monotonic() < deadline:
            progress = read_line(proc, 1.0, proc.stderr) or progress
        assert progress.endswith('done 3/4'), progress  # three results in, c2 never comes
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=TOOL_TIMEOUT_S)
    assert proc.returncode == 130, err
    s = json.loads(out)
    assert (s['accepted'], s['waiting_keys'], s['problems']) == \
        (4, ['c2'], ['1 still waiting', 'interrupted'])

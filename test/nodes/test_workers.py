"""The workers (sleep_worker, command_worker, the docs' example) in their own processes,
driven over DDS by an ActionClient of ExecuteJob in this one: durations, concurrent goals,
cancels, the allow-list, timeouts that kill the process group, bad input, SIGTERM."""

from __future__ import annotations

import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

import pytest

from conftest import next_domain_id, REPO, reaped, spin_until

rclpy = pytest.importorskip('rclpy')
from action_msgs.msg import GoalStatus  # noqa: E402
from lb_consensus_msgs.action import ExecuteJob  # noqa: E402
from lb_consensus_msgs.msg import Job, JobOutcome  # noqa: E402
from rclpy.action import ActionClient  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.core.realjobs import job_id  # noqa: E402
from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.common import stamp_to_ns  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

SPEED = 4.0  # the sleep worker's (agent 0)
TIMEOUT_S = 3.0  # the command worker's (agent 1)
ALLOWED = '[echo, sh]'
DOC = REPO / 'docs' / 'workers.md'
WAIT_S = 60.0  # a generous deadline for anything that should take a second


def _worker(env: dict[str, str], kind: str, agent: int, *params: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, '-m', 'lb_consensus.nodes.workers', kind, '--ros-args',
         '-p', f'agent_id:={agent}', *[a for p in params for a in ('-p', p)]],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    return proc.wait()


class _Client:
    """ExecuteJob clients of a few agents in one node; goals sent and awaited by spinning."""

    def __init__(self, context: Context) -> None:
        self.node = Node('workers_test_client', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.clients: dict[int, ActionClient] = {}
        self.feedback: dict[bytes, list] = {}

    def client(self, agent: int) -> ActionClient:
        if agent not in self.clients:
            self.clients[agent] = ActionClient(self.node, ExecuteJob, topics.execute_action(agent))
        client = self.clients[agent]
        assert spin_until(self.executor, client.server_is_ready, WAIT_S), \
            f'no worker at {topics.execute_action(agent)}'
        return client

    def send(self, agent: int, jobs: list[Job]):
        """The goal handle of an accepted goal (its feedback in self.feedback)."""
        got: list = []
        future = self.client(agent).send_goal_async(
            ExecuteJob.Goal(jobs=jobs, agent_id=agent), feedback_callback=got.append)
        assert spin_until(self.executor, future.done, WAIT_S), 'goal not answered'
        handle = future.result()
        assert handle.accepted
        self.feedback[bytes(handle.goal_id.uuid)] = got
        return handle

    def result(self, handle, feedback: int = 0):
        """(goal status, result, feedback outcomes) once the goal ended and ``feedback``
        messages came (a topic: they may arrive after the result)."""
        future = handle.get_result_async()
        assert spin_until(self.executor, future.done, WAIT_S), 'no result'
        got = self.feedback[bytes(handle.goal_id.uuid)]
        assert spin_until(self.executor, lambda: len(got) >= feedback, WAIT_S), got
        res = future.result()
        return res.status, res.result, [m.feedback for m in got]

    def run(self, agent: int, jobs: list[Job], feedback: int = 0):
        return self.result(self.send(agent, jobs), feedback)

    def close(self) -> None:
        for client in self.clients.values():
            client.destroy()
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture(scope='module')
def net():
    """One domain for the file: a sleep_worker (agent 0), a command_worker (agent 1) and
    the test's client; ``net.env`` starts more processes in it."""
    domain = next_domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.pop('ROS_STATIC_PEERS', None)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    procs = [_worker(env, 'sleep_worker', 0, f'speed:={SPEED}'),
             _worker(env, 'command_worker', 1, f'allowed:={ALLOWED}', f'timeout_s:={TIMEOUT_S}')]
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    client = _Client(context)
    client.env = env
    try:
        yield client
    finally:
        client.close()
        rclpy.try_shutdown(context=context)
        codes = [_stop(p) for p in procs]
        assert codes == [0, 0], [p.stderr.read() if p.stderr else '' for p in procs]


_SEQ = iter(range(1, 10**6))


def _job(cost: float = 1.0, payload: bytes | str = b'') -> Job:
    seq = next(_SEQ)
    data = payload.encode() if isinstance(payload, str) else payload
    return Job(id=job_id(5, seq), key=f'k{seq}', complexity=cost, payload=data)


def _cmd(command: str, *args: str) -> str:
    return json.dumps({'command': command, 'args': list(args)})


def _span(o: JobOutcome) -> tuple[int, int]:
    return stamp_to_ns(o.started), stamp_to_ns(o.finished)


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, dead and not yet reaped, is not)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(')', 1)[1].split()[0] not in ('Z', 'X')


def _pids(path: Path) -> list[int]:
    """The pids a job wrote to ``path`` (two lines: the shell, its background child)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        lines = path.read_text().split() if path.exists() else []
        if len(lines) == 2:
            return [int(x) for x in lines]
        time.sleep(0.01)
    raise AssertionError(f'{path}: the job did not write its pids')


# a command that writes its pid and its background child's to $1, then waits for the child
PID_SCRIPT = 'echo $$ > "$1.tmp"; sleep 60 & echo $! >> "$1.tmp"; mv "$1.tmp" "$1"; wait'


# -- sleep_worker ---------------------------------------------------------------------------

def test_sleep_worker_runs_jobs_in_order_for_cost_over_speed(net):
    jobs = [_job(2.0), _job(0.4)]
    status, result, feedback = net.run(0, jobs, feedback=2)
    assert status == GoalStatus.STATUS_SUCCEEDED
    assert result.worker == 'sleep_worker'
    assert [(o.job_id, o.key) for o in result.outcomes] == [(j.id, j.key) for j in jobs]
    assert [f.outcome.key for f in feedback] == [j.key for j in jobs]
    assert all(f.worker == 'sleep_worker' for f in feedback)
    for job, o in zip(jobs, result.outcomes):
        assert (o.status, o.exit_code, o.output_bytes, o.reason) == \
            (JobOutcome.SUCCEEDED, 0, 0, '')
        start, end = _span(o)
        assert end - start >= job.complexity / SPEED * 1e9 * 0.999  # wall clock: ~NTP slew
    assert _span(result.outcomes[1])[0] >= _span(result.outcomes[0])[1]  # one after another


def test_sleep_worker_runs_two_goals_at_once(net):
    handles = [net.send(0, [_job(4.0)]) for _ in range(2)]
    spans = []
    for handle in handles:
        status, result, _ = net.result(handle)
        assert status == GoalStatus.STATUS_SUCCEEDED
        assert result.outcomes[0].status == JobOutcome.SUCCEEDED
        spans.append(_span(result.outcomes[0]))
    assert max(s for s, _ in spans) < min(e for _, e in spans), f'not concurrent: {spans}'


def test_a_cancel_stops_the_running_job_and_cancels_the_rest(net):
    begin = time.monotonic()
    handle = net.send(0, [_job(400.0), _job(1.0)])  # 100 s, then 0.25 s
    assert spin_until(net.executor, lambda: handle.status == GoalStatus.STATUS_EXECUTING,
                      WAIT_S)
    cancel = handle.cancel_goal_async()
    assert spin_until(net.executor, cancel.done, WAIT_S)
    assert len(cancel.result().goals_canceling) == 1
    status, result, feedback = net.result(handle, feedback=1)
    assert status == GoalStatus.STATUS_CANCELED
    assert [o.status for o in result.outcomes] == [JobOutcome.CANCELLED] * 2
    assert [o.reason for o in result.outcomes] == ['cancelled', 'cancelled (not started)']
    assert [f.outcome for f in feedback] == [result.outcomes[0]]  # only the one that ran
    assert time.monotonic() - begin < 50.0  # the first job did not run its 100 s


# -- command_worker -------------------------------------------------------------------------

def test_an_allowed_command_returns_its_exit_code_and_output_size(net):
    jobs = [_job(payload=_cmd('sh', '-c', 'printf abcde; printf xy >&2')),
            _job(payload=_cmd('echo', 'a', 'b')), _job(payload=json.dumps({'command': 'echo'}))]
    status, result, feedback = net.run(1, jobs, feedback=3)
    assert status == GoalStatus.STATUS_SUCCEEDED and result.worker == 'command_worker'
    assert [(o.status, o.exit_code, o.output_bytes, o.reason) for o in result.outcomes] == \
        [(JobOutcome.SUCCEEDED, 0, 7, ''), (JobOutcome.SUCCEEDED, 0, 4, ''),
         (JobOutcome.SUCCEEDED, 0, 1, '')]
    assert [f.outcome for f in feedback] == list(result.outcomes)
    for o in result.outcomes:
        start, end = _span(o)
        assert 0 < start <= end


def test_a_nonzero_exit_is_failed(net):
    status, result, _ = net.run(1, [_job(payload=_cmd('sh', '-c', 'echo oops >&2; exit 3'))])
    o, = result.outcomes
    assert status == GoalStatus.STATUS_SUCCEEDED  # the goal ran; the job failed
    assert (o.status, o.exit_code, o.output_bytes, o.reason) == \
        (JobOutcome.FAILED, 3, 5, 'exit code 3')


def test_a_command_not_on_the_allow_list_is_refused_and_does_not_run(net, tmp_path):
    touched = tmp_path / 'touched'
    jobs = [_job(payload=_cmd('touch', str(touched))),
            _job(payload=_cmd('/bin/echo', 'x'))]  # the list names 'echo', not a path
    status, result, _ = net.run(1, jobs)
    assert status == GoalStatus.STATUS_SUCCEEDED
    assert [o.reason for o in result.outcomes] == [
        "command 'touch' is not allowed; allowed: echo, sh",
        "command '/bin/echo' is not allowed; allowed: echo, sh"]
    assert all((o.status, o.exit_code, o.output_bytes) == (JobOutcome.FAILED, -1, 0)
               for o in result.outcomes)
    assert not touched.exists()


@pytest.mark.parametrize('payload, reason', [
    (b'echo hello', r'malformed payload: not UTF-8 JSON \(.*\); expected \{"command"'),
    (b'\xff\xfe', r'malformed payload: not UTF-8 JSON'),
    (b'["echo"]', r'malformed payload: a JSON list; expected an object'),
    (b'{"command": 3}', r'malformed payload: command 3 is not a non-empty string'),
    (b'{"command": "echo", "args": "a b"}', r"malformed payload: args 'a b' is not a list"),
    (b'{"command": "echo", "env": {}}', r"malformed payload: unknown field 'env'"),
])
def test_a_malformed_payload_is_failed_with_a_reason(net, payload, reason):
    status, result, _ = net.run(1, [_job(payload=payload)])
    o, = result.outcomes
    assert (o.status, o.exit_code) == (JobOutcome.FAILED, -1)
    assert re.match(reason, o.reason) and '\n' not in o.reason, o.reason


def test_a_command_over_the_timeout_is_killed_with_its_group(net, tmp_path):
    pids = tmp_path / 'pids'
    handle = net.send(1, [_job(payload=_cmd('sh', '-c', PID_SCRIPT, 'sh', str(pids)))])
    shell, child = _pids(pids)
    assert _alive(shell) and _alive(child)
    status, result, _ = net.result(handle)
    o, = result.outcomes
    assert status == GoalStatus.STATUS_SUCCEEDED
    assert o.status == JobOutcome.TIMED_OUT and o.exit_code < 0, o  # ended by a signal
    assert o.reason == f'timed out after {TIMEOUT_S:g} s; process group killed'
    start, end = _span(o)
    assert end - start >= TIMEOUT_S * 1e9 * 0.999
    assert not _alive(shell)  # reaped by the worker
    deadline = time.monotonic() + WAIT_S  # the orphan: killed, then reaped by init
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not _alive(child)


def test_sigterm_stops_the_running_command_and_aborts_its_goal(net, tmp_path):
    pids = tmp_path / 'pids'
    with reaped(_worker(net.env, 'command_worker', 2, 'allowed:=[sh]')) as proc:
        handle = net.send(2, [_job(payload=_cmd('sh', '-c', PID_SCRIPT, 'sh', str(pids))),
                              _job(payload=_cmd('sh', '-c', 'true'))])
        shell, child = _pids(pids)
        proc.send_signal(signal.SIGTERM)
        status, result, _ = net.result(handle)
        assert status == GoalStatus.STATUS_ABORTED
        assert [(o.status, o.reason) for o in result.outcomes] == [
            (JobOutcome.CANCELLED, 'worker stopping'),
            (JobOutcome.CANCELLED, 'worker stopping (not started)')]
        out, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err
    assert not _alive(shell) and not _alive(child)


def test_a_goal_beyond_max_goals_is_rejected(net):
    with reaped(_worker(net.env, 'sleep_worker', 4, 'max_goals:=1', 'speed:=1.0')) as proc:
        first = net.send(4, [_job(400.0)])
        future = net.client(4).send_goal_async(ExecuteJob.Goal(jobs=[_job()], agent_id=4))
        assert spin_until(net.executor, future.done, WAIT_S)
        assert not future.result().accepted
        cancel = first.cancel_goal_async()
        assert spin_until(net.executor, cancel.done, WAIT_S)
        assert net.result(first)[0] == GoalStatus.STATUS_CANCELED
        again = net.send(4, [_job(0.1)])  # the slot is free again
        assert net.result(again)[0] == GoalStatus.STATUS_SUCCEEDED
        assert _stop(proc) == 0


def test_parallel_1_runs_the_goals_one_after_another_in_the_order_they_came(net):
    with reaped(_worker(net.env, 'sleep_worker', 5, 'parallel:=1', 'speed:=10.0')) as proc:
        handles = [net.send(5, [_job(2.0)]) for _ in range(3)]  # 0.2 s each, all accepted
        spans = []
        for handle in handles:
            status, result, _ = net.result(handle)
            assert status == GoalStatus.STATUS_SUCCEEDED
            spans.append(_span(result.outcomes[0]))
        for (s0, e0), (s1, _) in zip(spans, spans[1:]):
            assert s1 >= e0, f'overlap: {spans}'  # one at a time, in the order sent
        # a waiting goal cancelled before its turn: its job CANCELLED, never started
        first = net.send(5, [_job(400.0)])
        waiting = net.send(5, [_job(1.0)])
        cancel = waiting.cancel_goal_async()
        assert spin_until(net.executor, cancel.done, WAIT_S)
        status, result, _ = net.result(waiting)
        assert status == GoalStatus.STATUS_CANCELED
        assert [o.status for o in result.outcomes] == [JobOutcome.CANCELLED]
        assert result.outcomes[0].reason == 'cancelled (not started)'
        cancel = first.cancel_goal_async()
        assert spin_until(net.executor, cancel.done, WAIT_S)
        assert net.result(first)[0] == GoalStatus.STATUS_CANCELED
        assert _stop(proc) == 0


# -- parameters and the docs' example ------------------------------------------------------

@pytest.mark.parametrize('kind, param, line', [
    ('sleep_worker', 'speed:=0.0', 'sleep_worker: parameter speed: 0.0 is not a finite '
     'number > 0'),
    ('command_worker', 'allowed:=[echo, no-such-command]', "command_worker: parameter "
     "allowed: 'no-such-command' is not an executable (not found on PATH); give names of "
     'executables'),
])
def test_a_bad_parameter_is_one_line_and_exit_code_2(net, kind, param, line):
    with reaped(_worker(net.env, kind, 3, param)) as proc:
        out, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 2
    assert err.strip() == line


def _doc_example() -> str:
    text = DOC.read_text()
    block = re.search(r'<!-- example-worker: begin -->\n```python\n(.*?)```\n'
                      r'<!-- example-worker: end -->', text, re.S)
    assert block, f'{DOC}: no example worker block'
    return block.group(1)


def test_the_docs_example_worker_serves_a_goal(net, tmp_path):
    code = _doc_example()
    assert 20 <= len(code.splitlines()) <= 35
    script = tmp_path / 'byte_count_worker.py'
    script.write_text(code)
    with reaped(subprocess.Popen(
            [sys.executable, str(script), '--ros-args', '-p', 'agent_id:=7'], env=net.env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as proc:
        jobs = [_job(payload=b'12345'), _job(payload=b'')]
        status, result, feedback = net.run(7, jobs, feedback=2)
        assert status == GoalStatus.STATUS_SUCCEEDED and result.worker == 'byte_count_worker'
        assert [(o.key, o.status, o.output_bytes) for o in result.outcomes] == \
            [(jobs[0].key, JobOutcome.SUCCEEDED, 5), (jobs[1].key, JobOutcome.SUCCEEDED, 0)]
        assert [f.outcome for f in feedback] == list(result.outcomes)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err

"""The real-job cases of ``lb-faults``: submitted jobs on workers, a fault, every job accounted.

Each case is one real run of ``config/six_node_real.yaml`` (six agents, no simulated jobs):
``lb-launch --executor sleep`` (a ``sleep_worker`` per agent, speed p_i / tick period) with the
case's fault, ``lb-submit --wait --json`` of a JSON-lines file generated into the case's
directory (``jobs.jsonl``), and ``lb-analyze --json`` of the bag. It is judged by the
lb-submit summary and the bag's ``real_jobs`` and ``ledger`` together: every accepted key is
in the bag, every accepted copy ended (a JobResult), no copy lost, no key's success counted
twice, the ledger balanced, lb-submit and the bag agree on succeeded and failed, and the
case's own checks (``checks`` in its result: one line each, all must hold). Cases:

- ``real_worker_kill``: 200 jobs (cost 4-12 work units) to agent 4; ``--restart --kill
  worker_4@10``: the job the worker was running goes back to the queue and runs again
  (attempts 2 in the result of at least one key); every key succeeds once.
- ``real_agent_restart``: the same jobs; ``--restart --kill agent_4@10``: agent 4 SIGKILLed
  and restarted from its journal recovers its waiting jobs and the ones on its worker (they
  run again); every key succeeds, a second result of a key is a duplicate (reported, not
  counted twice).
- ``real_submit_failover``: 150 jobs (cost 2-6) to ``--agents 2,0,1`` in batches of 2, with
  journals (each answer waits for a commit: lb-submit takes about a second). The agent
  lb-submit tries first (agent 0: lb-submit goes round the agents in id order) is SIGSTOPped
  as soon as its first batch is answered (lb-submit's first progress line) and SIGCONTinued
  once lb-submit has submitted every job (at the latest half-way through the run, and always
  before it ends: a stopped agent would ignore the launcher's SIGINT and SIGTERM and fail
  the run). The batch it gets while stopped goes to the next agent after ``--answer-timeout
  3``; continued, the stopped agent takes that batch too: its keys are accepted twice, both
  copies run, each key is counted once (a further result is a duplicate). Every key succeeds.
- ``real_bad_input``: ``--executor action`` with a ``command_worker`` per agent started here
  (allow-list ``echo``) and a parameter file with ``max_jobs: 30`` and ``max_payload_bytes:
  512`` for the agents; one call (``--batch 100``) to agent 3 of: four malformed lines
  (negative cost, NaN cost, empty key, an unknown field: each refused by lb-submit with one
  line, not sent), a 1000-byte payload (refused by the agent: ``payload too large``), two jobs
  naming commands not on the allow-list (``touch`` and ``/bin/echo``: accepted, FAILED by the
  worker with the reason, nothing runs), and 40 ``echo`` jobs, of which 28 fit the bound and
  12 are refused ``queue full (jobs)``. The 28 succeed; nothing accepted is lost.

A result: ``keys_submitted`` (job lines of the input), ``accepted``, ``refused`` and
``refused_by_reason`` (lb-submit's ``malformed`` lines and the agents' reasons), ``succeeded``,
``failed`` (keys, from the bag), ``duplicates`` (further results of a key), ``copies`` and
``keys_accepted_twice``, ``lost``, ``at_end`` (where the copies are), ``attempts`` (counted
results by attempts), lb-submit's makespan and sojourn, ``checks`` and ``passed``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import threading
import time
from typing import Any, Callable, NamedTuple, TYPE_CHECKING

from lb_consensus.nodes.launch_plan import executable

if TYPE_CHECKING:
    from lb_consensus.cli.faults import _Launch

__all__ = ['REAL_CASES', 'REAL_CONFIG', 'SPECS', 'Spec', 'run_real_case', 'stop_workers',
           'bad_input_lines', 'sleep_jobs']

REPO = Path(__file__).resolve().parents[2]
REAL_CONFIG = REPO / 'config' / 'six_node_real.yaml'
REAL_CASES = ('real_worker_kill', 'real_agent_restart', 'real_submit_failover',
              'real_bad_input')
KILL_AT_S = 10.0  # the kills, seconds after tick 0 (the jobs are in by then)
VICTIM = 4  # whose worker, or who, is killed
ALLOWED = 'echo'  # real_bad_input: the command workers' allow-list
MAX_JOBS, MAX_PAYLOAD = 30, 512  # real_bad_input: the agents' bounds
BAD_AGENT = 3  # real_bad_input: the agent all of it goes to
ECHO_JOBS = 40
PREFIX = {'real_worker_kill': 'w', 'real_agent_restart': 'a', 'real_submit_failover': 'f'}


class Spec(NamedTuple):
    """A real case: its run's seconds of ticks, executor, lb-launch and lb-submit options and
    the jobs (count, cost range in work units; real_bad_input writes its own)."""

    duration: float
    executor: str
    launch: tuple[str, ...]
    submit: tuple[str, ...]
    jobs: int = 0
    cost: tuple[int, int] = (0, 0)


SPECS = {
    'real_worker_kill': Spec(35.0, 'sleep', ('--restart', '--kill',
                                             f'worker_{VICTIM}@{KILL_AT_S:g}'),
                             ('--agents', str(VICTIM)), 200, (4, 12)),
    'real_agent_restart': Spec(35.0, 'sleep', ('--restart', '--kill',
                                               f'agent_{VICTIM}@{KILL_AT_S:g}'),
                               ('--agents', str(VICTIM)), 200, (4, 12)),
    # (journals: each answer waits for a commit, so lb-submit takes long enough to stop one)
    'real_submit_failover': Spec(35.0, 'sleep', ('--journal',), (
        '--agents', '2,0,1', '--batch', '2', '--answer-timeout', '3'), 150, (2, 6)),
    'real_bad_input': Spec(15.0, 'action', (), ('--agents', str(BAD_AGENT), '--batch', '100')),
}


def _error(text: str) -> Exception:
    """A faults.FaultError (imported here: faults imports this module)."""
    from lb_consensus.cli.faults import FaultError
    return FaultError(text)


# -- the inputs ---------------------------------------------------------------------------------

def sleep_jobs(prefix: str, count: int, cost: tuple[int, int]) -> list[str]:
    """``count`` JSON lines of jobs for sleep workers: keys ``<prefix>NNN``, costs cycling
    through lo..hi work units."""
    lo, hi = cost
    return [json.dumps({'key': f'{prefix}{k:03d}', 'cost': float(lo + k % (hi - lo + 1)),
                        'payload': f'task {k}'}) for k in range(count)]


def bad_input_lines(sentinel: Path) -> tuple[list[str], dict[str, Any]]:
    """real_bad_input's JSON lines and what must come of them: the malformed lines (by line
    number), the agent's refusals by reason, the keys accepted, succeeded and failed.
    ``sentinel``: the file the ``touch`` job (not allowed) would create."""
    malformed = ['{"key": "neg", "cost": -1, "payload": "{}"}',
                 '{"key": "nan", "cost": NaN, "payload": "{}"}',
                 '{"key": "", "cost": 1, "payload": "{}"}',
                 '{"key": "colour", "cost": 1, "colour": "red"}']
    lines = malformed + [json.dumps({'key': 'big', 'cost': 1.0, 'payload': 'x' * 1000})]
    denied = [('touch', [str(sentinel)]), ('/bin/echo', ['not as the list names it'])]
    lines += [json.dumps({'key': f'denied_{k}', 'cost': 1.0,
                          'payload': json.dumps({'command': c, 'args': a})})
              for k, (c, a) in enumerate(denied)]
    lines += [json.dumps({'key': f'echo_{k:02d}', 'cost': 1.0,
                          'payload': json.dumps({'command': ALLOWED, 'args': ['job', str(k)]})})
              for k in range(ECHO_JOBS)]
    accepted = MAX_JOBS  # the denied ones first, then echo jobs up to the bound
    return lines, {'malformed_lines': list(range(1, len(malformed) + 1)),
                   'refused': {'payload too large': 1,
                               'queue full (jobs)': len(denied) + ECHO_JOBS - accepted},
                   'accepted': accepted, 'succeeded': accepted - len(denied),
                   'failed': len(denied)}


def _inputs(case: str, work: Path) -> tuple[Path, dict[str, Any]]:
    """The case's jobs file and its expectation (keys accepted, succeeded and failed)."""
    spec = SPECS[case]
    if case == 'real_bad_input':
        lines, expect = bad_input_lines(work / 'touched')
    else:
        lines = sleep_jobs(PREFIX[case], spec.jobs, spec.cost)
        expect = {'malformed_lines': [], 'refused': {}, 'accepted': spec.jobs,
                  'succeeded': spec.jobs, 'failed': 0}
    path = work / 'jobs.jsonl'
    path.write_text('\n'.join(lines) + '\n')
    return path, expect


def _limits_file(work: Path) -> Path:
    """real_bad_input: the agents' small bounds, a ROS 2 parameter file for every node."""
    path = work / 'limits.yaml'
    path.write_text(f'/**:\n  ros__parameters:\n    max_jobs: {MAX_JOBS}\n'
                    f'    max_payload_bytes: {MAX_PAYLOAD}\n')
    return path


# -- running ------------------------------------------------------------------------------------

class _Submit:
    """lb-submit as a child: its summary (stdout) to a file, its stderr kept and logged, and
    how many jobs it has submitted (its progress lines)."""

    def __init__(self, args: list[str], env: dict, work: Path,
                 on_progress: Callable[[int], None] | None = None) -> None:
        self.stdout = work / 'submit.json'
        self.stderr: list[str] = []
        self.submitted = 0
        self._on_progress = on_progress  # called (in the reader's thread) with submitted
        with open(self.stdout, 'w') as out:
            self.proc = subprocess.Popen([executable('lb-submit'), *args], env=env, stdout=out,
                                         stderr=subprocess.PIPE, text=True)
        self._log = work / 'submit.log'
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None  # stderr=PIPE
        with open(self._log, 'w') as log:
            for line in self.proc.stderr:
                log.write(line)
                log.flush()
                self.stderr.append(line.rstrip('\n'))
                m = re.match(r'submitted (\d+)/', line)
                if m:
                    self.submitted = int(m.group(1))
                    if self._on_progress is not None:
                        self._on_progress(self.submitted)

    def summary(self, timeout: float) -> dict[str, Any]:
        """Its summary once it exits (FaultError: it did not, or printed none)."""
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise _error(f'lb-submit did not finish within {timeout:.0f} s (log: '
                         f'{self._log})') from None
        self._reader.join(timeout=5)
        try:
            summary = json.loads(self.stdout.read_text())
        except json.JSONDecodeError:
            summary = None
        if code not in (0, 1) or not isinstance(summary, dict):
            last = self.stderr[-1] if self.stderr else ''
            raise _error(f'lb-submit exited with {code}: {last} (log: {self._log})')
        return summary


def _pid_of(command: list[str]) -> int | None:
    """The pid of the process running ``command`` (a console script's interpreter has it
    as the end of its command line)."""
    want = [c.encode() for c in command]
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/cmdline', 'rb') as f:
                argv = f.read().split(b'\0')[:-1]
        except OSError:
            continue
        if argv[-len(want):] == want:
            return int(entry)
    return None


def _command_workers(n: int, work: Path, env: dict) -> list[subprocess.Popen]:
    """real_bad_input: a command_worker per agent, allow-list ``ALLOWED``."""
    procs = []
    for i in range(n):
        with open(work / f'command_worker_{i}.log', 'w') as log:
            procs.append(subprocess.Popen(
                [executable('command_worker'), '--ros-args', '-r',
                 f'__node:=command_worker_{i}', '-p', f'agent_id:={i}', '-p',
                 f'allowed:=[{ALLOWED}]', '-p', 'timeout_s:=10.0'], env=env, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True))
    return procs


def stop_workers(procs: list[subprocess.Popen]) -> list[int | None]:
    """SIGTERM, then (after 10 s) SIGKILL; their exit codes."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + 10.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return [p.returncode for p in procs]


def _wait_start(launch: _Launch, work: Path) -> None:
    deadline = time.monotonic() + 120.0
    while launch.tick0 is None and launch.proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if launch.tick0 is None:
        _end_launch(launch)
        raise _error(f'the run did not start; see {work / "launch.log"}')


def _end_launch(launch: _Launch) -> None:
    """An lb-launch still running (a case that went wrong): SIGINT, so that it stops its
    children (each in its own session: a SIGKILLed launcher would leave them), then SIGKILL."""
    if launch.proc.poll() is not None:
        return
    launch.proc.send_signal(signal.SIGINT)
    try:
        launch.proc.wait(timeout=90.0)
    except subprocess.TimeoutExpired:
        launch.proc.kill()
        launch.proc.wait()


class _Stopped:
    """real_submit_failover: the agent SIGSTOPped, and when it was stopped and continued."""

    def __init__(self, agent: int, pid: int) -> None:
        self.agent, self.pid = agent, pid
        self.stopped_at: float | None = None
        self.continued_at: float | None = None

    def stop(self, submitted: int = 0) -> None:
        """SIGSTOP, once (``submitted``: lb-submit's progress, the reader's callback)."""
        if self.stopped_at is None and submitted >= 1:
            os.kill(self.pid, signal.SIGSTOP)
            self.stopped_at = time.monotonic()

    def cont(self) -> None:
        if self.stopped_at is not None and self.continued_at is None:
            try:
                os.kill(self.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            self.continued_at = time.monotonic()


def _failover_victim(work: Path, spec: Spec) -> _Stopped:
    """The agent lb-submit tries first (its agents in id order), to be SIGSTOPped."""
    agents = sorted(int(a) for a in spec.submit[spec.submit.index('--agents') + 1].split(','))
    command = json.loads((work / 'bag.logs' / 'commands.json').read_text())[f'agent_{agents[0]}']
    pid = _pid_of(command)
    if pid is None:
        raise _error(f'real_submit_failover: no process of agent {agents[0]} ({command[0]})')
    return _Stopped(agents[0], pid)


def _submission(case: str, work: Path, jobs: Path, env: dict, launch: _Launch,
                duration: float) -> tuple[dict[str, Any], _Submit, _Stopped | None]:
    """lb-submit of the jobs and its summary; real_submit_failover: its first agent is
    stopped once lb-submit has had its first batch answered (its first progress line), and
    continued once every job is submitted."""
    spec = SPECS[case]
    victim = _failover_victim(work, spec) if case == 'real_submit_failover' else None
    total = sum(1 for line in jobs.read_text().splitlines() if line.strip())
    try:
        sub = _Submit([str(jobs), *spec.submit, '--wait', '--json', '--progress', '--timeout',
                       f'{duration + 30:g}'], env, work,
                      on_progress=victim.stop if victim is not None else None)
        if victim is not None:
            assert launch.tick0 is not None  # _wait_start
            latest = launch.tick0 + duration / 2
            while sub.submitted < total and sub.proc.poll() is None and \
                    time.monotonic() < latest:
                time.sleep(0.05)
            victim.cont()
        summary = sub.summary(duration + 90.0)
    finally:
        if victim is not None:
            victim.cont()
    return summary, sub, victim


def run_real_case(case: str, out: Path, *, config: Path = REAL_CONFIG,
                  duration: float | None = None, tick_period: float = 0.1,
                  env: dict | None = None) -> dict[str, Any]:
    """Run one real case (see the module docstring); its figures and checks."""
    from lb_consensus.cli.faults import _Launch
    from lb_consensus.core.scenario import load_scenario

    spec = SPECS[case]
    duration = spec.duration if duration is None else duration
    env = dict(os.environ if env is None else env)
    work = out / case
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    jobs, expect = _inputs(case, work)
    args = [str(config), '--executor', spec.executor, '--duration', f'{duration:g}',
            '--tick-period', f'{tick_period:g}', '--bag', str(work / 'bag'), *spec.launch]
    if case == 'real_bad_input':
        args += ['--params-file', str(_limits_file(work))]
    t0 = time.monotonic()
    workers: list[subprocess.Popen] = []
    launch = _Launch(args, env, work / 'launch.log')
    try:
        if spec.executor == 'action':
            workers = _command_workers(load_scenario(config).n, work, env)
        _wait_start(launch, work)
        summary, sub, victim = _submission(case, work, jobs, env, launch, duration)
        code = launch.wait(duration + 120.0)
    finally:
        _end_launch(launch)
        worker_codes = stop_workers(workers)
    ana = _analyze(work, env)
    result = _judge(case, summary, ana, expect)
    _case_checks(case, work, result, ana, expect, sub=sub, victim=victim,
                 worker_codes=worker_codes)
    result['checks']['lb-launch exited 0'] = code == 0
    result['passed'] = all(result['checks'].values())
    result['wall_s'] = round(time.monotonic() - t0, 1)
    return result


def _analyze(work: Path, env: dict) -> dict[str, Any]:
    """lb-analyze --json of the case's bag (its report in work/analysis)."""
    proc = subprocess.run([executable('lb-analyze'), str(work / 'bag'), '--json', '--out',
                           str(work / 'analysis')], capture_output=True, text=True,
                          timeout=600, env=env)
    (work / 'analyze.log').write_text(proc.stderr)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ['']
        raise _error(f'lb-analyze of {work / "bag"} exited with {proc.returncode}: {tail[0]}')
    numbers = json.loads(proc.stdout)
    if 'real_jobs' not in numbers:
        raise _error(f'lb-analyze: {work / "bag"} has no real jobs')
    return numbers


# -- judging ------------------------------------------------------------------------------------

def _judge(case: str, summary: dict[str, Any], ana: dict[str, Any],
           expect: dict[str, Any]) -> dict[str, Any]:
    """What every real case reports and checks: lb-submit's summary against the bag."""
    rj, led = ana['real_jobs'], ana['ledger']
    st, dup = rj['status'], rj['duplicates']
    lost = st['lost'] + led['counts']['lost'] + led['counts']['wrong_agent']
    refused = dict(summary['rejected_by_reason'])
    if summary['malformed']:
        refused['malformed'] = summary['malformed']
    res: dict[str, Any] = {
        'case': case, 'real': True, 'keys_submitted': summary['lines'],
        'accepted': summary['accepted'], 'refused': summary['rejected'] + summary['malformed'],
        'refused_by_reason': refused, 'succeeded': rj['succeeded'], 'failed': rj['failed'],
        'failed_by_status': rj['failed_by_status'], 'duplicates': dup['results'],
        'copies': rj['copies'], 'keys_accepted_twice': dup['keys_accepted_twice'],
        'copies_run_again': dup['copies_run_again'], 'lost': lost,
        'at_end': {k: st[k] for k in ('ended', 'waiting', 'running', 'in_transfer')},
        'attempts': rj['attempts'],
        'submit': {k: summary[k] for k in ('succeeded', 'failed', 'duplicates', 'waiting',
                                           'accepted_on_retry', 'makespan_s',
                                           'sojourn_p50_s', 'sojourn_p95_s')},
        'per_agent': {str(a['agent']): {k: a[k] for k in ('accepted', 'jobs_run')}
                      for a in rj['per_agent']},
        'problems': (rj['problems'] + led['problems'])[:5] + dup['listed'][:5]}
    res['checks'] = {
        'ledger balanced, no job lost or completed twice': bool(
            led['balanced'] and led['counts']['lost'] == 0
            and led['counts']['double_completion'] == 0),
        'real_jobs balanced, no copy lost, no success counted twice': bool(
            rj['balanced'] and st['lost'] == 0),
        'every accepted key is in the bag': rj['keys'] == summary['accepted'],
        'every accepted copy ended (nothing waiting, running or in transfer)':
            st['ended'] == rj['copies'],
        'lb-submit and the bag agree (succeeded, failed, none waiting)': bool(
            summary['succeeded'] == rj['succeeded'] and summary['failed'] == rj['failed']
            and summary['waiting'] == 0 and rj['no_result'] == 0),
        f'{expect["accepted"]} accepted, {expect["succeeded"]} succeeded, '
        f'{expect["failed"]} failed': (summary['accepted'], rj['succeeded'], rj['failed']) ==
        (expect['accepted'], expect['succeeded'], expect['failed']),
        'refusals as expected': refused == ({'malformed': len(expect['malformed_lines'])}
                                            if expect['malformed_lines'] else {})
        | expect['refused'],
    }
    return res


def _case_checks(case: str, work: Path, res: dict[str, Any], ana: dict[str, Any],
                 expect: dict[str, Any], *, sub: _Submit, victim: _Stopped | None,
                 worker_codes: list[int | None]) -> None:
    """The case's own checks and figures, into ``res``."""
    checks: dict[str, bool] = res['checks']
    text = (work / 'launch.log').read_text(errors='replace')
    again = sum(c for a, c in res['attempts'].items() if int(a) >= 2)
    if case in ('real_worker_kill', 'real_agent_restart'):
        name = f'{"worker" if case == "real_worker_kill" else "agent"}_{VICTIM}'
        checks[f'{name} SIGKILLed and restarted'] = (
            f'SIGKILL {name}' in text and f'{name} exited with code -9; restarting' in text)
        res['keys_run_again'] = again
        checks['a job of the kill ran again (attempts >= 2)'] = again > 0
    if case == 'real_agent_restart':
        log = (work / 'bag.logs' / f'agent_{VICTIM}.log').read_text(errors='replace')
        m = re.search(r'restored from \S+ at tick (\d+): (\d+) jobs queued', log)
        res['restored'] = {'tick': int(m.group(1)), 'queued': int(m.group(2))} if m else None
        checks['restored from its journal with its waiting jobs'] = bool(m and int(m.group(2)))
    if case == 'real_submit_failover':
        _failover_checks(res, victim)
    if case == 'real_bad_input':
        _bad_input_checks(work, res, expect, sub, worker_codes)


def _failover_checks(res: dict[str, Any], victim: _Stopped | None) -> None:
    checks: dict[str, bool] = res['checks']
    assert victim is not None  # real_submit_failover stops one
    stopped = victim.agent
    res['stopped_agent'] = {
        'agent': stopped, 'copies_accepted': res['per_agent'].get(str(stopped), {}).get(
            'accepted', 0), 'stopped_s': round((victim.continued_at or math.nan) -
                                             (victim.stopped_at or math.nan), 1)}
    checks[f'agent {stopped} stopped while lb-submit submitted, continued before the end'] = \
        victim.stopped_at is not None and victim.continued_at is not None
    checks['every further copy is a key accepted twice (counted once)'] = \
        res['copies'] - res['accepted'] == res['keys_accepted_twice']
    # the batch it got while stopped went to another agent, and it took it on SIGCONT
    checks[f'agent {stopped} was sent a batch while stopped (its keys accepted twice)'] = \
        res['keys_accepted_twice'] > 0


def _bad_input_checks(work: Path, res: dict[str, Any], expect: dict[str, Any], sub: _Submit,
                      worker_codes: list[int | None]) -> None:
    from lb_consensus import analysis

    checks: dict[str, bool] = res['checks']
    said = [line for line in sub.stderr if re.match(r'lb-submit: line \d+: ', line)]
    res['malformed_said'] = said
    checks['one line from lb-submit per malformed line'] = sorted(
        int(re.match(r'lb-submit: line (\d+)', s).group(1)) for s in said  # type: ignore
    ) == expect['malformed_lines']
    real = analysis.load_run(work / 'bag').real
    assert real is not None  # lb-analyze found real jobs
    reasons = {k: r for k, r, s in zip(real.result_keys, real.reasons,
                                       real.results['status'].tolist()) if s != 0}
    res['failed_reasons'] = reasons
    checks['the commands not on the allow-list FAILED with the reason, and did not run'] = (
        sorted(reasons) == [k for k in sorted(reasons) if k.startswith('denied_')]
        and len(reasons) == expect['failed']
        and all('is not allowed' in r for r in reasons.values())
        and not (work / 'touched').exists())
    checks['the command workers exited 0'] = all(c == 0 for c in worker_codes)


"""lb-submit: submit real jobs (JSON lines) to the agents of a live run, and wait for results.

    lb-submit [FILE|-] [--namespace NS] [--agents 0,3,5] [--batch N] [--spread random]
              [--seed S] [--wait] [--timeout S] [--answer-timeout S] [--discovery-timeout S]
              [--json] [--progress|--no-progress]

**Input.** FILE (default ``-``, stdin) holds one job per line, a JSON object
``{"key": "k1", "cost": 2.5, "payload": "text"}``: ``key`` a string of 1..256 characters,
unique in the input; ``cost`` optional (work units, a number > 0; absent or null: the
agent's default); ``payload`` a string (sent as UTF-8) or ``payload_b64`` (bytes, base64),
neither: empty. Blank lines and lines starting with ``#`` are skipped. The whole input is
read first; a malformed line is one line on stderr (``lb-submit: line 7: cost: 'x' is not
allowed; expected a number > 0``) and is not sent, the rest go.

**Agents.** ``--agents 0,3,5``, or every agent found in the ROS graph: the SubmitJobs
services ``<NS>/lb/agent_<i>/submit`` (``--namespace NS``, default the root; looked up again
before every batch, so agents that appear later get batches too). lb-submit waits up to
``--discovery-timeout`` seconds (default 10) for at least one (of ``--agents``, if given);
none: one line and exit code 2.

**Submission.** Jobs go in batches of ``--batch`` (default 20) jobs per SubmitJobs call, one
call at a time, the batches spread over the agents round robin (``--spread random``: each
batch to an agent drawn uniformly, from ``--seed S``, default 0). An agent that does not answer
within ``--answer-timeout`` seconds (default 5), or whose service is gone, is passed over:
the same batch goes to the next agent (the agents that answered first, then the silent ones,
every agent at most twice), and later batches skip it while others answer. A job refused
with ``duplicate key`` on such a retry counts as accepted: the agent answering had accepted
it in an earlier call whose answer came too late or was lost; the key is in the network
once. Any other refusal is final and counted by its reason (the first words,
``realjobs.REASONS``; ``no answer`` when no agent answered the batch at all).

**Results.** ``--wait`` subscribes to ``<NS>/lb/results`` (JobResult; reliable, transient
local as the agents publish it, so that a writer matched late, an agent discovered late or
restarted, still delivers the results it keeps (the last 10000: ``qos.RESULTS_QOS``); a history
of 2 x jobs, 1000 to 100000) before the first batch, waits (up to 5 s) until it has
matched every results writer in the graph, submits, then waits until every accepted key has
a result, or ``--timeout`` seconds (default 3600) after the last batch. A key's outcome is its
first success, else its first result; every further result of the key is a duplicate
(counted, not counted again). Results of keys not accepted from this input are ignored.

**Output.** Progress on stderr: submitted, accepted, rejected and (``--wait``) done, a line
updated in place on a terminal; ``--progress`` also elsewhere (a line a second),
``--no-progress`` never (default: only on a terminal). The summary on stdout (text, or one
JSON object with ``--json``): accepted (of them on a retry), rejected by reason, and with
``--wait`` succeeded, failed by status, duplicates, still waiting (keys without a result),
the makespan (first call to the last counted result, on lb-submit's clock, s) and the sojourn
p50 / p95 (finished - submitted of the counted results, the agents' stamps, s).

Exit codes: 0 every line was accepted and (``--wait``) every accepted key succeeded; 1
otherwise (the summary's last line says why); 2 bad input (an option, a file that cannot be
read, no agent); 130 Ctrl-C or SIGTERM (the summary of what was done is printed first).
"""

from __future__ import annotations

import argparse
import base64
import binascii
from collections import Counter
from dataclasses import dataclass, field
import json
import math
import random
import re
import signal
import sys
import time
from typing import Any, Callable, Iterable, NamedTuple, Sequence, TextIO

from lb_consensus.cli.ros_session import RosSession
from lb_consensus.cli.errors import command, Parser, UsageError
from lb_consensus.core.realjobs import MAX_KEY_CHARS, REASONS, STATUSES

__all__ = ['main', 'Job', 'LineError', 'parse_line', 'read_jobs', 'reason_of', 'Result',
           'Tally', 'AgentRing', 'percentile', 'summarize', 'render', 'parse_agents']

PROG = 'lb-submit'
FIELDS = ('key', 'cost', 'payload', 'payload_b64')
EXAMPLE = '{"key": "k1", "cost": 2.5, "payload": "text"}'
NO_ANSWER = 'no answer'  # the reason of the jobs of a batch no agent answered
ROUNDS = 2  # a batch goes to every agent at most this many times
SETTLE_S = 0.5  # after the first agent is found, look this long for the others
MATCH_S = 5.0  # --wait: how long to wait for the results writers to match
DRAIN_S = 0.3  # --wait: after the last result, take what is still arriving (duplicates)
SUCCEEDED = 0


class LineError(ValueError):
    """A malformed input line: the message is the one line lb-submit prints."""


@dataclass(frozen=True)
class Job:
    """One job of the input: its line, key, cost (None: the agent's default) and payload."""

    line: int
    key: str
    cost: float | None
    payload: bytes


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + '...'


def parse_line(text: str, line: int) -> Job | None:
    """The job of input line number ``line`` (None for a blank or ``#`` line); LineError
    (one line naming the line, the field and what is allowed) if it is malformed."""
    text = text.strip()
    if not text or text.startswith('#'):
        return None
    where = f'line {line}'
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise LineError(f'{where}: not JSON ({err.msg}, column {err.colno}); expected an '
                        f'object like {EXAMPLE}') from None
    if not isinstance(obj, dict):
        raise LineError(f'{where}: {_short(obj)} is not allowed; expected an object like '
                        f'{EXAMPLE}')
    unknown = [k for k in obj if k not in FIELDS]
    if unknown:
        raise LineError(f'{where}: {unknown[0]}: not a field; expected key, cost, payload '
                        'or payload_b64')
    key = obj.get('key')
    if not isinstance(key, str) or not 0 < len(key) <= MAX_KEY_CHARS:
        got = 'missing' if 'key' not in obj else f'{_short(key)} is not allowed'
        raise LineError(f'{where}: key: {got}; expected a string of 1..{MAX_KEY_CHARS} '
                        'characters')
    cost = obj.get('cost')
    if cost is not None and (isinstance(cost, bool) or not isinstance(cost, (int, float))
                             or not math.isfinite(cost) or cost <= 0):
        raise LineError(f'{where}: cost: {_short(cost)} is not allowed; expected a number > 0')
    return Job(line, key, None if cost is None else float(cost), _payload(obj, where))


def _payload(obj: dict[str, Any], where: str) -> bytes:
    if 'payload' in obj and 'payload_b64' in obj:
        raise LineError(f'{where}: payload_b64: given with payload; expected one of them')
    if 'payload_b64' in obj:
        text = obj['payload_b64']
        try:
            if not isinstance(text, str):
                raise ValueError
            return base64.b64decode(text, validate=True)
        except (ValueError, binascii.Error):
            raise LineError(f'{where}: payload_b64: {_short(text)} is not allowed; expected '
                            'base64 text') from None
    text = obj.get('payload', '')
    if not isinstance(text, str):
        raise LineError(f'{where}: payload: {_short(text)} is not allowed; expected a string '
                        '(or payload_b64 for bytes)')
    return text.encode()


def read_jobs(lines: Iterable[str]) -> tuple[list[Job], list[str], int]:
    """(the jobs, one message per malformed line, the job lines read) of the input lines: a
    key given on an earlier line makes a later line malformed (the key is one job)."""
    jobs: list[Job] = []
    errors: list[str] = []
    first: dict[str, int] = {}
    count = 0
    for number, text in enumerate(lines, 1):
        try:
            job = parse_line(text, number)
        except LineError as err:
            count += 1
            errors.append(str(err))
            continue
        if job is None:
            continue
        count += 1
        if job.key in first:
            errors.append(f'line {number}: key: {_short(job.key)} is repeated (line '
                          f'{first[job.key]}); expected a key once in the input')
            continue
        first[job.key] = number
        jobs.append(job)
    return jobs, errors, count


def reason_of(text: str) -> str:
    """The group of a refusal: its ``REASONS`` first words (else the text up to a colon)."""
    for reason in REASONS:
        if text.startswith(reason):
            return reason
    return text.split(':', 1)[0].strip() or 'unknown'


def parse_agents(text: str) -> list[int]:
    """``--agents 0,3,5`` -> [0, 3, 5]; UsageError naming the value if it is not that."""
    parts = [p.strip() for p in text.split(',')]
    if not all(re.fullmatch(r'\d+', p) for p in parts):
        raise UsageError(f'--agents: {text!r} is not allowed; expected agent ids like 0,3,5')
    return sorted({int(p) for p in parts})


class Result(NamedTuple):
    """What lb-submit keeps of a JobResult: status and the submitted / finished stamps (s)."""

    key: str
    status: int
    submitted: float
    finished: float


@dataclass
class Tally:
    """Everything lb-submit counts: the answers to its calls and the results heard."""

    keys: set[str] = field(default_factory=set)  # the keys of the input's jobs
    lines: int = 0  # job lines read (blank and # lines not counted)
    malformed: int = 0
    submitted: int = 0  # jobs whose batch was answered or given up
    accepted: dict[str, int] = field(default_factory=dict)  # key -> job id (0: on a retry)
    on_retry: int = 0  # accepted as 'duplicate key' on a retry
    rejected: Counter[str] = field(default_factory=Counter)  # reason -> jobs
    results: dict[str, list[Result]] = field(default_factory=dict)  # our keys, as they came
    open: set[str] = field(default_factory=set)  # accepted keys without a result
    first_call: float | None = None  # monotonic seconds
    last_result: float | None = None

    def answer(self, keys: Sequence[str], accepted: Sequence[bool], job_ids: Sequence[int],
               reasons: Sequence[str], retry: bool) -> None:
        """An agent's answer to a batch of ``keys`` (``retry``: not its first call)."""
        for key, ok, jid, reason in zip(keys, accepted, job_ids, reasons):
            self.submitted += 1
            if ok or (retry and reason_of(reason) == 'duplicate key'):
                self.accepted[key] = int(jid) if ok else 0
                self.on_retry += not ok
                if key not in self.results:
                    self.open.add(key)
            else:
                self.rejected[reason_of(reason)] += 1

    def unanswered(self, keys: Sequence[str]) -> None:
        """No agent answered the batch: its jobs are rejected ('no answer')."""
        self.submitted += len(keys)
        self.rejected[NO_ANSWER] += len(keys)

    def result(self, res: Result, now: float) -> None:
        """A JobResult heard at ``now`` (monotonic): kept if its key is one of ours."""
        if res.key not in self.keys:
            return
        earlier = self.results.setdefault(res.key, [])
        if not earlier or (res.status == SUCCEEDED and
                           all(r.status != SUCCEEDED for r in earlier)):
            self.last_result = now  # the key's counted result
        earlier.append(res)
        self.open.discard(res.key)


class AgentRing:
    """The agents, round robin (or, with ``rng``, from a uniformly drawn one): ``order()``
    is where the next batch tries to go."""

    def __init__(self, agents: Iterable[int], rng: random.Random | None = None) -> None:
        self.agents = sorted(set(agents))
        self.silent: set[int] = set()
        self.turn = 0
        self.rng = rng

    def add(self, agents: Iterable[int]) -> None:
        self.agents = sorted(set(self.agents) | set(agents))

    def order(self) -> list[int]:
        """The agents the next batch tries, in turn: the ones answering, from the next in the
        round, then the silent ones; every agent ROUNDS times."""
        live = [a for a in self.agents if a not in self.silent]
        silent = [a for a in self.agents if a in self.silent]
        if live:
            start = self.turn % len(live) if self.rng is None else self.rng.randrange(len(live))
            live = live[start:] + live[:start]
        self.turn += 1
        return (live + silent) * ROUNDS

    def answered(self, agent: int) -> None:
        self.silent.discard(agent)

    def lost(self, agent: int) -> None:
        self.silent.add(agent)


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (0..100) with linear interpolation (numpy's default); None if
    there are no values."""
    if not values:
        return None
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q / 100.0
    low = math.floor(pos)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (pos - low)


def summarize(tally: Tally, waited: bool, interrupted: bool = False) -> dict[str, Any]:
    """The summary's numbers (the JSON of --json; ``render`` writes them as text)."""
    out: dict[str, Any] = {
        'lines': tally.lines, 'malformed': tally.malformed, 'submitted': tally.submitted,
        'accepted': len(tally.accepted), 'accepted_on_retry': tally.on_retry,
        'rejected': sum(tally.rejected.values()), 'rejected_by_reason': dict(tally.rejected),
        'succeeded': None, 'failed': None, 'failed_by_status': None, 'duplicates': None,
        'waiting': None, 'waiting_keys': None, 'makespan_s': None, 'sojourn_p50_s': None,
        'sojourn_p95_s': None}
    problems = []
    if tally.malformed:
        problems.append(f'{tally.malformed} malformed line{"s" * (tally.malformed != 1)}')
    if out['rejected']:
        problems.append(f'{out["rejected"]} rejected')
    if waited:
        counted = {}
        for key in tally.accepted:
            got = tally.results.get(key)
            if got:
                counted[key] = next((r for r in got if r.status == SUCCEEDED), got[0])
        failed = Counter(STATUSES.get(r.status, str(r.status)) for r in counted.values()
                         if r.status != SUCCEEDED)
        sojourns = [r.finished - r.submitted for r in counted.values()]
        waiting = sorted(k for k in tally.accepted if k not in counted)
        out.update(
            succeeded=len(counted) - sum(failed.values()), failed=sum(failed.values()),
            failed_by_status=dict(failed), waiting=len(waiting), waiting_keys=waiting[:20],
            duplicates=sum(len(tally.results[k]) - 1 for k in counted),
            sojourn_p50_s=percentile(sojourns, 50), sojourn_p95_s=percentile(sojourns, 95))
        if tally.first_call is not None and tally.last_result is not None:
            out['makespan_s'] = max(0.0, tally.last_result - tally.first_call)
        problems += [f'{out[k]} {k.replace("waiting", "still waiting")}'
                     for k in ('failed', 'waiting') if out[k]]
    if interrupted:
        problems.append('interrupted')
    out.update(ok=not problems, problems=problems)
    return out


def _by(counts: dict[str, int]) -> str:
    return ', '.join(f'{k} {v}' for k, v in sorted(counts.items()))


def _seconds(value: float | None) -> str:
    return '-' if value is None else f'{value:.3f} s'


def render(summary: dict[str, Any]) -> list[str]:
    """The summary as text lines; the last one is ``ok`` or ``not ok: <why>``."""
    s = summary
    retry = f' ({s["accepted_on_retry"]} on a retry: duplicate key)' if s[
        'accepted_on_retry'] else ''
    lines = [f'jobs          {s["lines"]} lines, {s["malformed"]} malformed, '
             f'{s["submitted"]} submitted',
             f'accepted      {s["accepted"]}{retry}',
             f'rejected      {s["rejected"]}' + (f' ({_by(s["rejected_by_reason"])})'
                                                 if s['rejected'] else '')]
    if s['succeeded'] is not None:
        lines += [f'succeeded     {s["succeeded"]}',
                  f'failed        {s["failed"]}' + (f' ({_by(s["failed_by_status"])})'
                                                    if s['failed'] else ''),
                  f'duplicates    {s["duplicates"]}',
                  f'still waiting {s["waiting"]}' + (
                      f' ({", ".join(s["waiting_keys"])}{", ..." * (s["waiting"] > 20)})'
                      if s['waiting'] else ''),
                  f'makespan      {_seconds(s["makespan_s"])}',
                  f'sojourn       p50 {_seconds(s["sojourn_p50_s"])}, '
                  f'p95 {_seconds(s["sojourn_p95_s"])}']
    lines.append('ok' if s['ok'] else 'not ok: ' + ', '.join(s['problems']))
    return lines


class _Progress:
    """The progress line on stderr: in place on a terminal, else a line a second (only when
    asked for); None: on a terminal only."""

    def __init__(self, stream: TextIO, wanted: bool | None, waiting: bool) -> None:
        self.stream, self.waiting = stream, waiting
        self.tty = stream.isatty()
        self.on = self.tty if wanted is None else wanted
        self.shown = 0.0
        self.drawn = False

    def show(self, tally: Tally, total: int, final: bool = False) -> None:
        now = time.monotonic()
        if not self.on or (not final and now - self.shown < (0.1 if self.tty else 1.0)):
            return
        self.shown = now
        text = (f'submitted {tally.submitted}/{total}  accepted {len(tally.accepted)}  '
                f'rejected {sum(tally.rejected.values())}')
        if self.waiting:
            text += f'  done {len(tally.accepted) - len(tally.open)}/{len(tally.accepted)}'
        if self.tty:
            self.stream.write('\r' + text + '\x1b[K' + ('\n' if final else ''))
        else:
            self.stream.write(text + '\n')
        self.stream.flush()


def _options() -> Parser:
    p = Parser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument('file', nargs='?', default='-', metavar='FILE',
                   help='JSON lines, one job a line (default -: stdin)')
    p.add_argument('--namespace', default='', metavar='NS',
                   help="the run's ROS namespace (lb-launch --namespace; default: the root)")
    p.add_argument('--agents', metavar='0,3,5',
                   help='submit to these agents (default: every agent in the ROS graph)')
    p.add_argument('--batch', type=int, default=20, metavar='N',
                   help='jobs per SubmitJobs call (default 20)')
    p.add_argument('--spread', choices=('round-robin', 'random'), default='round-robin',
                   help='which agent each batch goes to: in turn (default) or drawn '
                   'uniformly (--seed)')
    p.add_argument('--seed', type=int, default=0, metavar='S',
                   help='--spread random: the seed of the draws (default 0)')
    p.add_argument('--wait', action='store_true',
                   help='wait for the results of the accepted jobs (lb/results)')
    p.add_argument('--timeout', type=float, default=3600.0, metavar='S',
                   help='--wait: seconds to wait for results after the last batch '
                   '(default 3600)')
    p.add_argument('--answer-timeout', type=float, default=5.0, metavar='S',
                   help="seconds for an agent's answer before the batch goes to the next "
                   '(default 5)')
    p.add_argument('--discovery-timeout', type=float, default=10.0, metavar='S',
                   help='seconds to wait for an agent in the ROS graph (default 10)')
    p.add_argument('--json', action='store_true', help='the summary as one JSON object')
    p.add_argument('--progress', action=argparse.BooleanOptionalAction, default=None,
                   help='the progress line on stderr (default: only on a terminal)')
    return p


def _check(args: argparse.Namespace) -> None:
    if args.batch < 1:
        raise UsageError(f'--batch: {args.batch} is not allowed; expected an integer >= 1')
    for flag in ('timeout', 'answer_timeout', 'discovery_timeout'):
        value = getattr(args, flag)
        if not 0 < value < math.inf:
            raise UsageError(f'--{flag.replace("_", "-")}: {value:g} is not allowed; expected '
                             'seconds > 0')
    if args.agents is not None:
        args.agents = parse_agents(args.agents)


def _read(name: str) -> list[str]:
    """The input's lines (OSError names a file that cannot be read: exit code 2)."""
    try:
        if name == '-':
            return sys.stdin.read().splitlines()
        with open(name, encoding='utf-8') as f:
            return f.read().splitlines()
    except UnicodeDecodeError as err:
        raise UsageError(f'{name}: not UTF-8 text ({err.reason} at byte {err.start})') from None


@command(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    args = _options().parse_args(argv)
    _check(args)
    from lb_consensus.nodes.launch_plan import namespace

    args.namespace = namespace(args.namespace)
    jobs, errors, lines = read_jobs(_read(args.file))
    for text in errors:
        print(f'{PROG}: {text}', file=sys.stderr)
    tally = Tally(keys={j.key for j in jobs}, lines=lines, malformed=len(errors))
    interrupted = False
    if jobs:
        old = signal.signal(signal.SIGTERM, _interrupt)
        try:
            _run(args, jobs, tally)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGTERM, old)
    summary = summarize(tally, args.wait, interrupted)
    print(json.dumps(summary, indent=2) if args.json else '\n'.join(render(summary)),
          flush=True)
    return 130 if interrupted else 0 if summary['ok'] else 1


def _interrupt(signum: int, frame: Any) -> None:
    """SIGTERM stops lb-submit as Ctrl-C does (the summary of what was done, exit 130)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def _run(args: argparse.Namespace, jobs: list[Job], tally: Tally) -> None:
    """Find the agents, submit every batch and (--wait) wait for the results."""
    progress = _Progress(sys.stderr, args.progress, args.wait)
    ros = _Ros(args.namespace, tally, results_depth=min(max(1000, 2 * len(jobs)), 100_000)
               if args.wait else 0)
    try:
        ring = AgentRing(_find_agents(ros, args), random.Random(args.seed)
                         if args.spread == 'random' else None)
        if args.wait:  # every results writer matched before the first call (bounded)
            ros.spin_until(time.monotonic() + MATCH_S, ros.results_matched)
        for start in range(0, len(jobs), args.batch):
            if args.agents is None:
                ring.add(ros.agents())
            _send(ros, ring, jobs[start:start + args.batch], args.answer_timeout, tally)
            progress.show(tally, len(jobs))
        if args.wait:
            deadline = time.monotonic() + args.timeout

            def done() -> bool:
                progress.show(tally, len(jobs))
                return not tally.open
            if ros.spin_until(deadline, done):
                ros.spin_until(time.monotonic() + DRAIN_S, lambda: False)
    finally:
        progress.show(tally, len(jobs), final=True)
        ros.close()


def _find_agents(ros: _Ros, args: argparse.Namespace) -> list[int]:
    """The agents to submit to (at least one in the graph, or a UsageError: exit code 2)."""
    wanted: Callable[[list[int]], list[int]] = (
        (lambda found: found) if args.agents is None
        else (lambda found: [a for a in args.agents if a in found]))
    deadline = time.monotonic() + args.discovery_timeout
    if not ros.spin_until(deadline, lambda: bool(wanted(ros.agents()))):
        where = f' in namespace {args.namespace}' if args.namespace else ''
        which = ('no agent serves lb/agent_<i>/submit' if args.agents is None else
                 f'none of agents {", ".join(map(str, args.agents))} serves '
                 'lb/agent_<i>/submit')
        raise UsageError(f'{which}{where} in ROS_DOMAIN_ID={ros.domain} within '
                         f'{args.discovery_timeout:g} s (is the run up?)')
    seen = wanted(ros.agents())
    quiet = time.monotonic()

    def settled() -> bool:  # every listed agent there, or no new one for SETTLE_S
        nonlocal seen, quiet
        now = wanted(ros.agents())
        if now != seen:
            seen, quiet = now, time.monotonic()
        return seen == args.agents or time.monotonic() - quiet >= SETTLE_S
    ros.spin_until(min(deadline, time.monotonic() + 4 * SETTLE_S), settled)
    return seen if args.agents is None else args.agents


def _send(ros: _Ros, ring: AgentRing, batch: list[Job], timeout: float, tally: Tally) -> None:
    """One batch: to the agents in the ring's order until one answers."""
    from lb_consensus_msgs.msg import JobSubmission
    from lb_consensus_msgs.srv import SubmitJobs

    request = SubmitJobs.Request(jobs=[
        JobSubmission(key=j.key, has_cost=j.cost is not None,
                      cost=0.0 if j.cost is None else j.cost, payload=j.payload)
        for j in batch])
    keys = [j.key for j in batch]
    retry = False
    for agent in ring.order():
        if tally.first_call is None:
            tally.first_call = time.monotonic()
        answer = ros.call(agent, request, timeout)
        if answer is None or not (len(answer.accepted) == len(answer.job_ids)
                                  == len(answer.reasons) == len(batch)):
            ring.lost(agent)  # silent, gone, or an answer that is not one
            retry = True
            continue
        ring.answered(agent)
        tally.answer(keys, list(answer.accepted), list(answer.job_ids), list(answer.reasons),
                     retry)
        return
    tally.unanswered(keys)


class _Ros(RosSession):
    """lb-submit's own rclpy Context and node: the SubmitJobs clients and the results."""

    def __init__(self, ns: str, tally: Tally, results_depth: int) -> None:
        super().__init__('lb_submit', ns)
        self.ns = ns
        self.clients: dict[int, Any] = {}
        self.pattern = re.compile(re.escape(ns) + r'/lb/agent_(\d+)/submit')
        self.results: Any = None
        if results_depth:
            self._subscribe(tally, results_depth)

    def _subscribe(self, tally: Tally, depth: int) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from lb_consensus_msgs.msg import JobResult
        from lb_consensus.nodes.topics import RESULTS_TOPIC

        def take(msg: Any) -> None:
            tally.result(Result(msg.key, int(msg.status), _secs(msg.submitted),
                                _secs(msg.finished)), time.monotonic())
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.results = self.node.create_subscription(JobResult, RESULTS_TOPIC, take, qos)

    def results_matched(self) -> bool:
        """Every writer of lb/results in the graph (at least one) is matched."""
        from lb_consensus.nodes.topics import RESULTS_TOPIC

        graph = self.node.count_publishers(RESULTS_TOPIC)
        return graph > 0 and self.results.get_publisher_count() >= graph

    def agents(self) -> list[int]:
        """The agents whose SubmitJobs service is in the graph now, under the namespace."""
        found = []
        for name, _ in self.node.get_service_names_and_types():
            match = self.pattern.fullmatch(name)
            if match:
                found.append(int(match.group(1)))
        return sorted(found)

    def call(self, agent: int, request: Any, timeout: float) -> Any:
        """Agent ``agent``'s answer to ``request``, or None: none within ``timeout`` s, or
        its service is not (or no longer) there."""
        from lb_consensus_msgs.srv import SubmitJobs
        from lb_consensus.nodes.topics import submit_service

        client = self.clients.get(agent)
        if client is None:
            client = self.clients[agent] = self.node.create_client(
                SubmitJobs, submit_service(agent))
        deadline = time.monotonic() + timeout
        if not self.spin_until(deadline, lambda: client.service_is_ready()
                               or agent not in self.agents()) or not client.service_is_ready():
            return None
        future = client.call_async(request)
        self.spin_until(deadline, lambda: future.done() or not client.service_is_ready())
        if not future.done():
            client.remove_pending_request(future)  # a late answer is dropped
            return None
        return future.result()


def _secs(stamp: Any) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


if __name__ == '__main__':
    sys.exit(main())

"""The real jobs of a run: every accepted copy accounted for, each key's result counted once.

A client submits a job under its key to an agent; the agent accepts a copy of it (a network
id, announced on ``lb/agent_<i>/submitted``), its worker runs it (``lb/agent_<i>/started``;
``lb/agent_<i>/requeued`` when the worker is lost mid-job) and when it ends the agent
publishes its JobResult (``lb/results``) and the usual JobsCompleted. A key accepted by two
agents (a client that retried elsewhere after a lost answer) is two copies that may both run.
:func:`real_jobs` (None for a bag without real jobs: ``Run.real`` is None) gives:

* per key its counted result: the first success (by finished stamp), else its first result;
  every further result of the key is a duplicate (at least once execution, exactly once
  counting); keys succeeded, failed (by status), without a result yet;
* per copy where it is at the end of the bag: ended (a result or a completion), waiting (in
  a queue), running (started, not requeued, not ended, not moved since), in transfer (in a
  JobTransfer not yet accepted) or lost (the job ledger's finding: its holder reports fewer
  jobs than the bag gives it); ``balanced``: every copy is exactly one of these, none lost,
  no key's success counted twice and no problem (a result, start or requeue of a job no
  agent accepted, a result without its completion or the reverse, a result under another
  key than accepted);
* the attempts of the counted results (a histogram), their sojourn (finished - the key's
  first submission, seconds) p50 / p95, the makespan (the last counted finish - the first
  submission), and per agent the copies it accepted, holds waiting / running, the jobs it ran
  (results published, duplicates included) and their queued and measured cost (work units);
* the timeline (:func:`job_timeline`: a bar per execution, from its JobResult's started to
  finished stamp, or from a start on ``lb/agent_<i>/started`` to its requeue or, still
  running, to the end of the bag) over the span from the first submission to the last end:
  per agent its busy time (the bars' durations summed), occupied time (at least one bar on),
  worker concurrency (``worker_concurrency`` of its NodeParameters in the bag, else the most
  bars at once) and utilisation = busy / (span x concurrency); the same over all agents.

Where a copy is comes from the job ledger's replay (``ledger.ledger_states``); without it (a
paper-mode bag) no copy is in transfer or lost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from lb_consensus.analysis.ledger import JobStates, ledger_states
from lb_consensus.analysis.run import job_name, RealRecords, Run
from lb_consensus.core.realjobs import STATUSES

__all__ = ['AgentBusy', 'FailedCounts', 'RealAgent', 'RealDuplicates', 'RealJobs',
           'RealSojourn', 'RealStatus', 'Timeline', 'AGENT_HEAD', 'TIMELINE_STATUSES',
           'agent_busy', 'agent_rows', 'job_timeline', 'real_jobs', 'real_jobs_lines']

_FAILED = ('failed', 'timed_out', 'cancelled')


class RealStatus(TypedDict):
    """Where the accepted copies are at the end of the bag (each in exactly one)."""

    ended: int  # a JobResult or a completion on lb/agent_<i>/completed
    waiting: int  # in an agent's queue
    running: int  # started on a worker, not requeued, not ended
    in_transfer: int  # in a JobTransfer not yet accepted
    lost: int  # none of these (the job ledger's lost jobs)
    accounted: int  # ended + waiting + running + in_transfer + lost (= copies)


class FailedCounts(TypedDict):
    """Keys whose counted result is not a success, by its status."""

    failed: int  # the job failed (or failed after the maximum of attempts)
    timed_out: int  # the worker stopped it at its timeout
    cancelled: int  # cancelled


class RealDuplicates(TypedDict):
    """What at least once execution produced beyond one result per key."""

    results: int  # results of a key beyond its counted one
    keys_accepted_twice: int  # keys accepted as more than one copy (by two agents)
    copies_run_again: int  # copies completed more than once (re-run after a restart)
    listed: list[str]  # the first 50, one line each


class RealSojourn(TypedDict):
    """Sojourn of the counted results: finished - the key's first submission, seconds."""

    count: int  # counted results
    p50_s: float | None  # median (None: no result)
    p95_s: float | None  # 95th percentile (None: no result)
    mean_s: float | None  # mean (None: no result)
    max_s: float | None  # longest (None: no result)


class RealAgent(TypedDict):
    """One agent's real jobs."""

    agent: int  # agent id
    accepted: int  # copies it accepted
    waiting: int  # copies in its queue at the end
    running: int  # copies running on its worker at the end
    jobs_run: int  # results it published (duplicates included)
    succeeded: int  # of those, succeeded
    cost: float  # the costs they were queued with, work units
    measured_cost: float  # the work units measured, summed
    busy_s: float  # its executions' durations summed, clipped to the span (seconds)
    occupied_s: float  # time with at least one execution on its worker
    concurrency: int  # jobs its worker runs at once (worker_concurrency)
    utilisation: float | None  # busy_s / (span_s * concurrency) (None: an empty span)


class RealJobs(TypedDict):
    """The real jobs of a bag with real jobs: each key's counted result (its first success,
    else its first result; the others are duplicates) and where every accepted copy is at the
    end; ``balanced`` says all."""

    keys: int  # distinct keys (accepted, or named by a result)
    copies: int  # accepted copies (network ids)
    results: int  # JobResult messages (a copy the recorder got twice once)
    succeeded: int  # keys with a success (counted once)
    failed: int  # keys whose counted result is not a success
    failed_by_status: FailedCounts  # those by status
    no_result: int  # keys without any result in the bag
    duplicates: RealDuplicates  # further results, keys accepted twice, copies run again
    status: RealStatus  # where the copies are at the end of the bag
    balanced: bool  # every copy accounted, none lost, no success counted twice, no problem
    problems: list[str]  # one line each (the first 50, then how many more)
    attempts: dict[str, int]  # attempts of the counted results -> keys
    sojourn: RealSojourn  # of the counted results
    makespan_s: float | None  # last counted finish - first submission (None: no result)
    span_s: float  # the timeline's span: first submission to the last execution's end
    utilisation: float | None  # all agents: sum busy_s / (span_s * sum concurrency)
    per_agent: list[RealAgent]  # agents 0..n-1 (and any other that took part)


class _Lines:
    """One-line texts, the first ``limit`` kept, the rest counted."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.lines: list[str] = []
        self.more = 0

    def add(self, text: str) -> None:
        if len(self.lines) < self.limit:
            self.lines.append(text)
        else:
            self.more += 1

    def __len__(self) -> int:
        return len(self.lines) + self.more

    def out(self) -> list[str]:
        return self.lines + ([f'... and {self.more} more'] if self.more else [])


class _Copies:
    """The accepted copies: per id its row of ``RealRecords.submitted``, key and agent."""

    def __init__(self, real: RealRecords, problems: _Lines) -> None:
        sub = real.submitted
        ids, first, count = np.unique(sub['id'], return_index=True, return_counts=True)
        self.ids = ids
        self.row = {int(j): int(r) for j, r in zip(ids.tolist(), first.tolist())}
        self.key = {j: real.keys[r] for j, r in self.row.items()}
        self.agent = {j: int(sub['agent'][r]) for j, r in self.row.items()}
        self.by_key: dict[str, list[int]] = {}
        for j in ids.tolist():
            self.by_key.setdefault(self.key[j], []).append(j)
        # a key's first submission (ns), for its sojourn
        self.first_ns = {k: min(int(sub['stamp_ns'][self.row[j]]) for j in js)
                         for k, js in self.by_key.items()}
        for j in ids[count > 1].tolist():
            problems.add(f'job {job_name(j)} (key {self.key[j]!r}): announced as accepted '
                         f'{int(count[ids == j][0])} times (one id is one copy)')

    def name(self, j: int) -> str:
        key = self.key.get(j)
        return f'job {job_name(j)}' + (f' (key {key!r})' if key is not None else '')


def _counted_results(real: RealRecords, copies: _Copies,
                     problems: _Lines) -> tuple[dict[str, int], list[int]]:
    """Per key its counted result (row of ``real.results``) and every result's key order:
    the first success by finished stamp, else the first result; checks each result's job."""
    R = real.results
    order = np.lexsort((R['stamp_ns'], R['finished_ns'])).tolist()
    first_ok: dict[str, int] = {}
    first: dict[str, int] = {}
    for r in order:
        j, key = int(R['id'][r]), real.result_keys[r]
        known = copies.key.get(j)
        if known is None:
            problems.add(f'job {job_name(j)} (key {key!r}): a JobResult from agent '
                         f'{int(R["agent"][r])}, but no agent announced accepting it')
        elif known != key:
            problems.add(f'{copies.name(j)}: its JobResult names key {key!r}')
            key = known
        status = int(R['status'][r])
        if status not in STATUSES:
            problems.add(f'{copies.name(j)}: result status {status} is none of '
                         f'{sorted(STATUSES)} (counted as failed)')
        first.setdefault(key, r)
        if status == 0:
            first_ok.setdefault(key, r)
    return {k: first_ok.get(k, r) for k, r in first.items()}, order


def _result_key(real: RealRecords, copies: _Copies, r: int) -> str:
    return copies.key.get(int(real.results['id'][r]), real.result_keys[r])


class _Ends(TypedDict):
    status: RealStatus
    waiting_at: dict[int, int]  # agent -> copies waiting there
    running_at: dict[int, int]  # agent -> copies running there
    run_again: list[int]  # copies completed more than once


def _starts(real: RealRecords, copies: _Copies, problems: _Lines) -> dict[int, tuple[int, int]]:
    """Per copy: starts - requeues, and the agent of its last start; checks the ids."""
    out: dict[int, tuple[int, int]] = {}
    for rec, step, what in ((real.started, 1, 'started'), (real.requeued, -1, 'requeued')):
        order = np.argsort(rec['stamp_ns'], kind='stable').tolist()
        for r in order:
            j, a = int(rec['id'][r]), int(rec['agent'][r])
            if j not in copies.key:
                problems.add(f'job {job_name(j)}: {what} by agent {a}, but no agent announced '
                             'accepting it')
                continue
            n, last = out.get(j, (0, a))
            out[j] = (n + step, a if step > 0 else last)
    for j, (n, _) in out.items():
        if n < 0:
            problems.add(f'{copies.name(j)}: requeued more often than started')
    return out


def _ends(run: Run, real: RealRecords, copies: _Copies, states: JobStates | None,
          problems: _Lines) -> _Ends:
    """Where each copy is at the end of the bag (exactly one place), with the problems."""
    with_result = {int(j): int(a) for j, a in zip(real.results['id'].tolist(),
                                                  real.results['agent'].tolist())}
    done_ids, done_count = np.unique(run.completions['id'], return_counts=True)
    completed = dict(zip(done_ids.tolist(), done_count.tolist()))
    starts = _starts(real, copies, problems)
    st: RealStatus = {'ended': 0, 'waiting': 0, 'running': 0, 'in_transfer': 0, 'lost': 0,
                      'accounted': 0}
    waiting_at: dict[int, int] = {}
    running_at: dict[int, int] = {}
    for j in copies.ids.tolist():
        k = states.index_of.get(j) if states is not None else None
        done = int(states.completed[k]) if k is not None and states is not None \
            else completed.get(j, 0)
        n_starts, last_agent = starts.get(j, (0, copies.agent[j]))
        if j in with_result or done:
            st['ended'] += 1
            if not done:
                problems.add(f'{copies.name(j)}: a JobResult from agent {with_result[j]}, '
                             'but no completion on lb/agent_<i>/completed')
            elif j not in with_result:
                problems.add(f'{copies.name(j)}: completed, but no JobResult in the bag')
            continue
        if k is not None and states is not None and states.lost[k]:
            st['lost'] += 1
            problems.add(f'{copies.name(j)}: accepted by agent {copies.agent[j]}, lost: '
                         'neither ended nor waiting, running or in transfer (its holder '
                         'reports fewer jobs than the bag gives it)')
            continue
        if k is not None and states is not None:
            moving, running = bool(states.in_flight[k]), bool(states.running[k])
        else:
            moving, running = False, n_starts > 0
        if moving:
            st['in_transfer'] += 1
        elif running:
            st['running'] += 1
            running_at[last_agent] = running_at.get(last_agent, 0) + 1
        else:
            st['waiting'] += 1
            h = int(states.holder[k]) if k is not None and states is not None \
                else copies.agent[j]
            waiting_at[h] = waiting_at.get(h, 0) + 1
    st['accounted'] = st['ended'] + st['waiting'] + st['running'] + st['in_transfer'] + \
        st['lost']
    return {'status': st, 'waiting_at': waiting_at, 'running_at': running_at,
            'run_again': [j for j in copies.ids.tolist() if completed.get(j, 0) > 1]}


def _duplicates(real: RealRecords, copies: _Copies, counted: dict[str, int],
                order: list[int], run_again: list[int], limit: int) -> RealDuplicates:
    """Results beyond each key's counted one, keys accepted twice, copies run again."""
    listed = _Lines(limit)
    extra = 0
    for r in order:
        key = _result_key(real, copies, r)
        c = counted[key]
        if r != c:
            extra += 1
            listed.add(f'key {key!r}: a further result {_result_text(real, r)} (counted: '
                       f'{_result_text(real, c)})')
    twice = {k: js for k, js in copies.by_key.items() if len(js) > 1}
    for k, js in twice.items():
        listed.add(f'key {k!r}: accepted {len(js)} times (agents '
                   f'{", ".join(str(copies.agent[j]) for j in js)})')
    for j in run_again:
        listed.add(f'{copies.name(j)}: completed more than once (run again)')
    return {'results': extra, 'keys_accepted_twice': len(twice),
            'copies_run_again': len(run_again), 'listed': listed.out()}


def _result_text(real: RealRecords, r: int) -> str:
    R = real.results
    status = STATUSES.get(int(R['status'][r]), f'status {int(R["status"][r])}')
    return (f'{status} on agent {int(R["agent"][r])} (job {job_name(R["id"][r])}, attempts '
            f'{int(R["attempts"][r])})')


def _times(real: RealRecords, copies: _Copies,
           counted: dict[str, int]) -> tuple[RealSojourn, float | None]:
    """Sojourn of the counted results (s) and the makespan (s; None: no result)."""
    R = real.results
    rows = list(counted.items())
    if not rows:
        return {'count': 0, 'p50_s': None, 'p95_s': None, 'mean_s': None, 'max_s': None}, None
    start = [copies.first_ns.get(k, int(R['submitted_ns'][r])) for k, r in rows]
    end = [int(R['finished_ns'][r]) for _, r in rows]
    so = (np.asarray(end, dtype=np.float64) - np.asarray(start, dtype=np.float64)) / 1e9
    first = min(list(copies.first_ns.values()) + start)
    return ({'count': len(rows), 'p50_s': float(np.percentile(so, 50)),
             'p95_s': float(np.percentile(so, 95)), 'mean_s': float(so.mean()),
             'max_s': float(so.max())}, (max(end) - first) / 1e9)


def _per_agent(run: Run, real: RealRecords, copies: _Copies, ends: _Ends,
               tl: Timeline) -> list[RealAgent]:
    R = real.results
    agents = sorted(set(range(run.n)) | set(copies.agent.values())
                    | set(R['agent'].tolist()) | set(tl.agent.tolist()))
    out: list[RealAgent] = []
    for a in agents:
        mine = R['agent'] == a
        busy = agent_busy(tl, a)
        out.append({'agent': a,
                    'accepted': sum(1 for v in copies.agent.values() if v == a),
                    'waiting': ends['waiting_at'].get(a, 0),
                    'running': ends['running_at'].get(a, 0),
                    'jobs_run': int(mine.sum()),
                    'succeeded': int((mine & (R['status'] == 0)).sum()),
                    'cost': float(R['cost'][mine].sum()),
                    'measured_cost': float(R['measured_cost'][mine].sum()),
                    'busy_s': busy['busy_s'], 'occupied_s': busy['occupied_s'],
                    'concurrency': busy['concurrency'], 'utilisation': busy['utilisation']})
    return out


def real_jobs(run: Run, states: JobStates | None = None, *,
              max_listed: int = 50) -> RealJobs | None:
    """The real jobs' section of a run (None: the bag has none); ``states``: the job ledger's
    (``ledger.ledger_states``; computed here in jobs mode when not given)."""
    real = run.real
    if real is None:
        return None
    if states is None and run.mode == 'jobs':
        states = ledger_states(run, max_listed=max_listed)[1]
    problems = _Lines(max_listed)
    copies = _Copies(real, problems)
    counted, order = _counted_results(real, copies, problems)
    ends = _ends(run, real, copies, states, problems)
    R = real.results
    by_status = {name: 0 for name in _FAILED}
    attempts: dict[int, int] = {}
    for r in counted.values():
        status = STATUSES.get(int(R['status'][r]), 'failed')
        if status != 'succeeded':
            by_status[status] += 1
        attempts[int(R['attempts'][r])] = attempts.get(int(R['attempts'][r]), 0) + 1
    succeeded = sum(1 for r in counted.values() if int(R['status'][r]) == 0)
    keys = set(copies.by_key) | set(counted)
    sojourn, makespan = _times(real, copies, counted)
    tl = job_timeline(run)
    assert tl is not None  # run.real is not None
    per_agent = _per_agent(run, real, copies, ends, tl)
    capacity = tl.span_s * sum(a['concurrency'] for a in per_agent)
    st = ends['status']
    once = succeeded == len({k for k, r in counted.items() if int(R['status'][r]) == 0})
    failed: FailedCounts = {'failed': by_status['failed'],
                            'timed_out': by_status['timed_out'],
                            'cancelled': by_status['cancelled']}
    return {
        'keys': len(keys), 'copies': int(len(copies.ids)), 'results': int(len(R['id'])),
        'succeeded': succeeded, 'failed': sum(by_status.values()),
        'failed_by_status': failed, 'no_result': len(keys) - len(counted),
        'duplicates': _duplicates(real, copies, counted, order, ends['run_again'], max_listed),
        'status': st,
        'balanced': bool(st['accounted'] == len(copies.ids) and not st['lost'] and once
                         and not len(problems)),
        'problems': problems.out(),
        'attempts': {str(a): c for a, c in sorted(attempts.items())},
        'sojourn': sojourn, 'makespan_s': makespan, 'span_s': tl.span_s,
        'utilisation': sum(a['busy_s'] for a in per_agent) / capacity if capacity > 0
        else None,
        'per_agent': per_agent,
    }


def real_jobs_lines(rj: RealJobs) -> list[str]:
    """The section as markdown lines (the report and lb-analyze's output)."""
    st, dup, so, fb = rj['status'], rj['duplicates'], rj['sojourn'], rj['failed_by_status']
    lines = [
        f'- **{"balanced" if rj["balanced"] else "NOT balanced"}**: {rj["keys"]} keys, '
        f'{rj["copies"]} copies accepted: {st["ended"]} ended, {st["waiting"]} waiting, '
        f'{st["running"]} running, {st["in_transfer"]} in transfer, {st["lost"]} lost',
        f'- keys: {rj["succeeded"]} succeeded, {rj["failed"]} failed (failed '
        f'{fb["failed"]}, timed out {fb["timed_out"]}, cancelled {fb["cancelled"]}), '
        f'{rj["no_result"]} without a result; {rj["results"]} results',
        f'- duplicates: further results {dup["results"]}, keys accepted twice '
        f'{dup["keys_accepted_twice"]}, copies run again {dup["copies_run_again"]}',
        '- attempts (keys): ' + (', '.join(f'{a}: {c}' for a, c in rj['attempts'].items())
                                 or 'none'),
        (f'- sojourn (s): p50 {so["p50_s"]:.3f}, p95 {so["p95_s"]:.3f}, max '
         f'{so["max_s"]:.3f} of {so["count"]}; makespan {rj["makespan_s"]:.3f} s'
         if so['p50_s'] is not None and so['p95_s'] is not None and so['max_s'] is not None
         and rj['makespan_s'] is not None else '- sojourn: no result'),
        '- utilisation (busy time / (span x worker concurrency)): ' + (
            f'{100 * rj["utilisation"]:.1f} % of all workers over {rj["span_s"]:.3f} s'
            if rj['utilisation'] is not None else 'no execution'),
    ]
    lines += [f'- problem: {p}' for p in rj['problems'][:20]]
    lines += [f'- duplicate: {d}' for d in dup['listed'][:20]]
    return lines


AGENT_HEAD = ('agent', 'accepted', 'waiting', 'running', 'jobs run', 'succeeded', 'cost',
              'measured cost', 'busy s', 'concurrency', 'utilisation')


def agent_rows(rj: RealJobs) -> list[tuple[str, ...]]:
    """The per-agent table's rows (heads: ``AGENT_HEAD``)."""
    return [(str(a['agent']), str(a['accepted']), str(a['waiting']), str(a['running']),
             str(a['jobs_run']), str(a['succeeded']), f'{a["cost"]:.4g}',
             f'{a["measured_cost"]:.4g}', f'{a["busy_s"]:.3f}', str(a['concurrency']),
             '-' if a['utilisation'] is None else f'{100 * a["utilisation"]:.1f} %')
            for a in rj['per_agent']]


# -- the timeline of the jobs: per agent its executions, busy time and utilisation ------------

TIMELINE_STATUSES = ('succeeded', 'failed', 'timed_out', 'cancelled', 'requeued', 'running')


@dataclass
class Timeline:
    """Every execution of a real job as a bar: ``agent``, ``start_ns``, ``end_ns`` (int64
    arrays, wall clock) and ``status`` (one of ``TIMELINE_STATUSES``) and ``key`` by bar.

    A JobResult is a bar from its started to its finished stamp (its status); a start
    followed by a requeue of the job (its worker lost) a bar to the requeue ('requeued'); a
    start with neither a result nor a requeue after it a bar to the end of the bag
    ('running'). ``span_start_ns`` / ``span_end_ns``: the run's span of real work, from the
    first submission to the last end of a bar; ``concurrency``: agent -> the jobs its worker
    runs at once (its ``worker_concurrency`` from the bag's NodeParameters, else the most
    bars it had at once, at least 1)."""

    agent: np.ndarray
    start_ns: np.ndarray
    end_ns: np.ndarray
    status: list[str]
    key: list[str]
    span_start_ns: int
    span_end_ns: int
    concurrency: dict[int, int] = field(default_factory=dict)

    @property
    def span_s(self) -> float:
        return max(0, self.span_end_ns - self.span_start_ns) / 1e9


def _bag_end_ns(run: Run, real: RealRecords) -> int:
    """The latest stamp of the bag's loads and real jobs' messages."""
    ends = [int(run.stamp_ns.max()) if run.stamp_ns.size else 0]
    for rec in (real.submitted, real.started, real.requeued):
        if len(rec['stamp_ns']):
            ends.append(int(rec['stamp_ns'].max()))
    R = real.results
    if len(R['id']):
        ends += [int(R['stamp_ns'].max()), int(R['finished_ns'].max())]
    return max(ends)


def _start_bars(real: RealRecords, ended: set[int],
                end_ns: int) -> list[tuple[int, int, int, str, int]]:
    """(agent, start, end, status, id) of each start that a requeue ended, and of each start
    of a job without a result that is still on (no requeue after it)."""
    events = [(int(s), 1, int(j), int(a)) for s, j, a in zip(
        real.started['stamp_ns'].tolist(), real.started['id'].tolist(),
        real.started['agent'].tolist())]
    events += [(int(s), 0, int(j), int(a)) for s, j, a in zip(
        real.requeued['stamp_ns'].tolist(), real.requeued['id'].tolist(),
        real.requeued['agent'].tolist())]
    open_: dict[int, tuple[int, int]] = {}  # id -> (agent, start) of its open start
    bars: list[tuple[int, int, int, str, int]] = []
    for stamp, is_start, j, a in sorted(events):
        if is_start:
            open_[j] = (a, stamp)
        elif j in open_:
            sa, s0 = open_.pop(j)
            bars.append((sa, s0, stamp, 'requeued', j))
    bars += [(a, s0, max(s0, end_ns), 'running', j) for j, (a, s0) in open_.items()
             if j not in ended]
    return bars


def _param_concurrency(run: Run) -> dict[int, int]:
    """agent -> its worker_concurrency, from the bag's first NodeParameters of each node."""
    from lb_consensus.analysis.segments import parameter_sections

    return {int(p['agent_id']): max(1, int(p['worker_concurrency'])) for p in parameter_sections(
        run.initial_parameters.values(), lambda p: isinstance(p.get('agent_id'), int) and
        isinstance(p.get('worker_concurrency'), int))}


def _most_at_once(start: np.ndarray, end: np.ndarray) -> int:
    """The most intervals [start, end) open at one time."""
    if not len(start):
        return 0
    ev = sorted([(int(s), 1) for s in start.tolist()] + [(int(e), -1) for e in end.tolist()])
    now = best = 0
    for _, d in ev:
        now += d
        best = max(best, now)
    return best


def job_timeline(run: Run) -> Timeline | None:
    """The bars of every execution of the run's real jobs (None: no real jobs)."""
    real = run.real
    if real is None:
        return None
    R = real.results
    end_ns = _bag_end_ns(run, real)
    # (a result without a started stamp, or one after its finish: a bar of no length)
    rows = [(int(a), int(s) if 0 < s <= f else int(f), int(f),
             STATUSES.get(int(st), 'failed'), int(j))
            for a, s, f, st, j in zip(R['agent'].tolist(), R['started_ns'].tolist(),
                                      R['finished_ns'].tolist(), R['status'].tolist(),
                                      R['id'].tolist()) if f > 0]
    rows += _start_bars(real, {int(j) for j in R['id'].tolist()}, end_ns)
    rows.sort(key=lambda r: (r[0], r[1]))
    keys = {int(j): k for j, k in zip(real.submitted['id'].tolist(), real.keys)}
    keys.update({int(j): k for j, k in zip(R['id'].tolist(), real.result_keys)})
    agent = np.asarray([r[0] for r in rows], dtype=np.int64)
    start = np.asarray([r[1] for r in rows], dtype=np.int64)
    end = np.asarray([r[2] for r in rows], dtype=np.int64)
    firsts = [int(real.submitted['stamp_ns'].min())] if len(real.submitted['stamp_ns']) else []
    span0 = min(firsts + ([int(start.min())] if len(start) else []), default=end_ns)
    span1 = int(end.max()) if len(end) else span0
    conc = _param_concurrency(run)
    for a in sorted(set(agent.tolist()) | set(range(run.n))):
        if a not in conc:
            mine = agent == a
            conc[a] = max(1, _most_at_once(start[mine], end[mine]))
    return Timeline(agent, start, end, [r[3] for r in rows],
                    [keys.get(r[4], job_name(r[4])) for r in rows], span0, span1, conc)


def _union_ns(start: np.ndarray, end: np.ndarray) -> int:
    """The length of the union of the intervals [start, end)."""
    total, cur_s, cur_e = 0, None, None
    for s, e in sorted(zip(start.tolist(), end.tolist())):
        if cur_e is None or s > cur_e:
            if cur_e is not None and cur_s is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    if cur_e is not None and cur_s is not None:
        total += cur_e - cur_s
    return int(total)


class AgentBusy(TypedDict):
    """One agent's time on its worker, over the timeline's span."""

    busy_s: float  # the executions' durations, summed (clipped to the span)
    occupied_s: float  # time with at least one execution on its worker
    concurrency: int  # jobs its worker runs at once
    utilisation: float | None  # busy_s / (span_s * concurrency) (None: an empty span)


def agent_busy(tl: Timeline, agent: int) -> AgentBusy:
    """Busy time and utilisation of ``agent`` over the timeline's span."""
    mine = tl.agent == agent
    s = np.clip(tl.start_ns[mine], tl.span_start_ns, tl.span_end_ns)
    e = np.clip(tl.end_ns[mine], tl.span_start_ns, tl.span_end_ns)
    busy = float((e - s).sum()) / 1e9
    c = tl.concurrency.get(agent, 1)
    span = tl.span_s
    return {'busy_s': busy, 'occupied_s': _union_ns(s, e) / 1e9, 'concurrency': c,
            'utilisation': busy / (span * c) if span > 0 else None}

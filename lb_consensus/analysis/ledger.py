"""The job ledger of a run: every job completed once, queued or in flight.

Real jobs (``Run.real``) are jobs like the others here: they arrive when an agent accepts
them, move in transfers and end on ``lb/agent_<i>/completed``. Three differences: a real job
that is running (started on its worker, not requeued nor ended) has left its agent's queue,
so an agent's reported ``jobs_queued`` is checked against the jobs waiting in its queue (or
waiting and running: either count is taken); a running job is never a lost one; and a real
job that ends twice (run again: at least once) is not a double completion here, the real
jobs' section (``analysis.realjobs``) counts its results by key. :func:`ledger_states` also
returns where each job is at the end (:class:`JobStates`).
"""


from __future__ import annotations

import math
from typing import Literal, NamedTuple, NotRequired, TypedDict

import numpy as np

from lb_consensus.analysis.run import (_last_rows, _submitted_before, ArrivedJobs, job_name,
                                       real_ids, RealRecords, Run)
from lb_consensus.core.realjobs import REAL_BIT

__all__ = ['AgentCheck', 'BatchCounts', 'FINDINGS', 'Finding', 'FindingCounts', 'FindingLists',
           'HeldAtEnd', 'JobLedger', 'JobStates', 'Ledger', 'LedgerStatus', 'MissingMessages',
           'TransferCounts', 'WorkLedger', 'ledger', 'ledger_states']


# -- the results ----------------------------------------------------------------------------

class WorkLedger(TypedDict):
    """Paper (fluid) mode: where the work went (the fluid protocol creates and destroys it)."""

    kind: Literal['work']  # 'work': the fluid work ledger
    mode: Literal['paper']  # the run was in paper (fluid) mode
    note: str  # why work is not conserved, in words
    initial_work: float  # sum of the initial queues (scenario), work units
    arrived_work: float  # work of batches applied before each agent's last LoadStamped
    completed_work: float  # work served, from each agent's last LoadStamped, work units
    queued_work: float  # sum of the queues in each agent's last LoadStamped, work units
    created_work: float  # queued + completed - initial - arrived, work units
    sum_of_controls: float  # sum of the controls the agents applied (LoadStamped.control)
    clipped_work: float  # created - sum of controls: the clipping at 0
    per_agent_created: list[float]  # created_work per agent
    balanced: bool  # always True: work is not conserved by design
    problems: list[str]  # always empty


# what the job-by-job replay can find wrong with a job
Finding = Literal['double_completion', 'wrong_agent', 'lost', 'from_nowhere',
                  'moved_by_non_holder']
FINDINGS: tuple[Finding, ...] = ('double_completion', 'wrong_agent', 'lost', 'from_nowhere',
                                 'moved_by_non_holder')


class FindingCounts(TypedDict):
    """Per kind of finding, how many."""

    double_completion: int  # a job completed more than once
    wrong_agent: int  # a job completed by an agent that did not hold it (or in flight)
    lost: int  # a job neither completed, in flight nor in its holder's reported queue
    from_nowhere: int  # a job sent or completed (or reported queued) that never arrived
    moved_by_non_holder: int  # a job sent by an agent that did not hold it (or done)


class FindingLists(TypedDict):
    """Per kind of finding, the first ``max_listed`` of them (one line each, by job id)."""

    double_completion: list[str]  # the first 50, one line each
    wrong_agent: list[str]  # the first 50, one line each
    lost: list[str]  # the first 50, one line each
    from_nowhere: list[str]  # the first 50, one line each
    moved_by_non_holder: list[str]  # the first 50, one line each


class LedgerStatus(TypedDict):
    """Where the jobs are at the end of the bag."""

    arrived: int  # jobs that arrived: initial + new
    initial: int  # jobs of the initial queues
    new: int  # jobs of arrival batches
    completed: int  # jobs completed at least once
    in_flight: int  # jobs in a transfer not yet accepted at the end
    queued: int  # jobs in a queue at the end (less the lost ones; real jobs running included)
    accounted: int  # completed + in flight + queued + lost


class HeldAtEnd(TypedDict):
    """One agent at the end of the bag: jobs it holds queued, and in its pending transfers."""

    agent: int  # agent id
    queued: int  # jobs in its queue
    in_flight_from: int  # jobs in transfers it sent, not yet accepted


class AgentCheck(TypedDict):
    """One agent's last LoadStamped against the queue and pending count the bag gives it."""

    agent: int  # agent id
    tick: int | None  # of its last LoadStamped (None: it published none)
    reported_queued: int | None  # jobs_queued in that LoadStamped (None: none or no value)
    reconstructed_queued: int  # jobs queued then, rebuilt from the bag's events (waiting)
    running: NotRequired[int]  # real jobs running then (a bag with real jobs)
    reported_pending: int | None  # transfers_pending in that LoadStamped (None: none or no value)
    pending_low: int  # fewest transfers pending the bag allows then
    pending_high: int  # most transfers pending the bag allows then
    pending_ok: bool  # reported_pending in [pending_low, pending_high] (True if None)
    ok: bool  # reported_queued == reconstructed_queued (+ running) and pending_ok


class MissingMessages(TypedDict):
    """JobTransfer and JobArrivals the bag misses (ids are 0, 1, .. per sender / run)."""

    missing_transfers: int  # JobTransfer ids missing below each sender's largest id
    missing_batches: int  # JobArrivals batch ids missing below the largest id
    transfers_by_sender: list[str]  # per sender, 'agent S: ids a-b,c' of the missing transfers
    batch_ids: list[int]  # the first 1000 missing batch ids
    text: str  # '' when nothing is missing


class TransferCounts(TypedDict):
    """The JobTransfer messages and their TransferAcks."""

    sent: int  # distinct (sender, transfer_id)
    copies: int  # JobTransfer messages, copies included
    accepted: int  # transfers whose first ack accepted them
    refused: int  # transfers refused (their first ack, no accepting one)
    acks_total: int  # TransferAck messages, all
    jobs_moved: int  # jobs in the accepted transfers the bag holds


class BatchCounts(TypedDict):
    """The JobArrivals batches and their ArrivalAcks."""

    sent: int  # JobArrivals batches in the bag
    acked: int  # distinct batch ids with an ArrivalAck
    unacked: int  # batches in the bag without an ArrivalAck


class JobLedger(TypedDict):
    """Jobs mode: every job completed once, queued or in flight (``balanced`` says all)."""

    kind: Literal['jobs']  # 'jobs': the job-by-job ledger
    mode: Literal['jobs']  # the run was in jobs mode
    balanced: bool  # no finding and no problem: every job accounted for
    status: LedgerStatus  # where the jobs are at the end of the bag
    bag_complete: bool  # no JobTransfer / JobArrivals missing, no ArrivalAck inferred
    arrival_acks_inferred: int  # arrival batches applied whose ArrivalAck the bag misses
    unverified: list[str]  # agents that stopped early: their last report, not checked
    held_at_end: list[HeldAtEnd]  # per agent, the jobs it holds at the end
    missing: MissingMessages  # messages the bag misses
    counts: FindingCounts  # per kind of finding, how many
    listed: FindingLists  # per kind of finding, the first 50
    problems: list[str]  # one line each: missing messages, duplicate ids, unknown acks, pending
    per_agent: list[AgentCheck]  # per agent, its last LoadStamped against the bag
    transfers: TransferCounts  # JobTransfer / TransferAck counts
    arrival_batches: BatchCounts  # JobArrivals / ArrivalAck counts


Ledger = WorkLedger | JobLedger


class JobStates(NamedTuple):
    """Where each job of ``Run.arrived_jobs`` (by its index) is at the end of the bag."""

    index_of: dict[int, int]  # job id -> its index in Run.arrived_jobs
    holder: np.ndarray  # (J,) int64 the agent that holds it (the sender while in flight)
    in_flight: np.ndarray  # (J,) bool: in a transfer not yet accepted
    completed: np.ndarray  # (J,) int64 how many times it was completed
    running: np.ndarray  # (J,) bool: a real job on its holder's worker at the end
    lost: np.ndarray  # (J,) bool: found lost (its holder reports fewer jobs)


# -- the ledger -----------------------------------------------------------------------------

def ledger(run: Run, *, max_listed: int = 50) -> Ledger:
    """The job ledger (jobs mode) or the work ledger (paper mode); ``balanced`` says all."""
    return ledger_states(run, max_listed=max_listed)[0]


def ledger_states(run: Run, *, max_listed: int = 50) -> tuple[Ledger, JobStates | None]:
    """:func:`ledger`, and in jobs mode where each job is at the end (None in paper mode)."""
    if run.mode != 'jobs':
        return _work_ledger(run), None
    led, replay = _job_ledger(run, max_listed)
    return led, JobStates(replay.index, replay.holder, replay.in_flight >= 0,
                          replay.completed, replay.running_end, replay.lost)


def _work_ledger(run: Run) -> WorkLedger:
    n = run.n
    last = _last_rows(run)
    ok = last >= 0
    cols = np.arange(n)
    li = np.where(ok, last, 0)
    q_last = np.where(ok, run.loads['queue_length'][li, cols], 0.0)
    done = np.where(ok, run.loads['work_completed'][li, cols], 0.0)
    stamp = np.where(ok, run.stamp_ns[li, cols], 0)
    initial = np.asarray(run.scenario.agents.initial_queue, dtype=float)
    jobs = run.arrived_jobs
    acks = run.arrival_acks
    arrived = np.zeros(n)
    if len(jobs['id']):
        # a batch counts when the agent applied it before its last LoadStamped
        A = run.arrivals
        ack_stamp = dict(zip(acks['batch_id'].tolist(), acks['stamp_ns'].tolist()))
        for b, tgt, row in zip(A['batch_id'].tolist(), A['target'].tolist(),
                               range(len(A['batch_id']))):
            s = ack_stamp.get(b)
            if s is not None and 0 <= tgt < n and s < stamp[tgt]:
                arrived[tgt] += float(A['job_complexity'][A['job_batch'] == row].sum())
    created = q_last + done - initial - arrived
    # the sum of the controls applied (LoadStamped of tick t carries the control of t - 1)
    ctrl = np.nan_to_num(run.loads['control'])
    steps = np.array([ctrl[1:last[i] + 1, i].sum() if last[i] > 0 else 0.0 for i in range(n)])
    return {
        'kind': 'work', 'mode': 'paper',
        'note': ('fluid (paper) mode: each agent changes its own queue by p_i u_i, so the '
                 'protocol creates or destroys work; created = queued + completed - initial '
                 '- arrived (clipping at 0 included)'),
        'initial_work': float(initial.sum()), 'arrived_work': float(arrived.sum()),
        'completed_work': float(done.sum()), 'queued_work': float(q_last.sum()),
        'created_work': float(created.sum()), 'sum_of_controls': float(steps.sum()),
        'clipped_work': float(created.sum() - steps.sum()),
        'per_agent_created': [float(v) for v in created],
        'balanced': True,  # work is not conserved by design; nothing to flag
        'problems': [],
    }


def _first_accepted_acks(run: Run) -> dict[str, np.ndarray]:
    """The first accepted ack of each (sender, transfer_id), and refused ones."""
    A = run.acks
    if not len(A['sender']):
        return {k: v[:0] for k, v in A.items()}
    acc = A['accepted'] == 1
    key = A['sender'] * (1 << 40) + A['transfer_id']
    order = np.lexsort((A['stamp_ns'], ~acc, key))
    k2 = key[order]
    first = np.r_[True, k2[1:] != k2[:-1]]
    sel = order[first]
    return {k: v[sel] for k, v in A.items()}


# -- the job ledger: the bag's events replayed job by job -----------------------------------

def _key(sender: np.ndarray, transfer_id: np.ndarray) -> np.ndarray:
    """The key of a transfer: (sender, transfer_id) as one int64."""
    return sender * (1 << 40) + transfer_id


class _Transfers:
    """The run's transfers, each with its first accepted ack (else its first refusal).

    ``sent`` is ``Run.transfers`` (a row per transfer), ``acks`` the rows of
    :func:`_first_accepted_acks`; ``jobs_of`` maps a row of ``sent`` to its job ids.
    """

    def __init__(self, run: Run) -> None:
        self.sent = run.transfers
        self.acks = _first_accepted_acks(run)
        self.ack_key = _key(self.acks['sender'], self.acks['transfer_id'])
        self.ack_of = {int(k): r for r, k in enumerate(self.ack_key.tolist())}
        self.row_of = {int(k): r for r, k in enumerate(
            _key(self.sent['sender'], self.sent['transfer_id']).tolist())}
        self.jobs_of: dict[int, list[int]] = {}
        TJ = run.transfer_jobs
        for r, j in zip(TJ['transfer'].tolist(), TJ['id'].tolist()):
            self.jobs_of.setdefault(r, []).append(j)

    def row_of_ack(self, ack: int) -> int | None:
        """The transfer (row of ``sent``) an ack answers; None: the bag misses it."""
        return self.row_of.get(int(self.ack_key[ack]))

    def jobs_of_ack(self, ack: int) -> list[int]:
        """The job ids of the transfer an ack answers (none when the bag misses it)."""
        r = self.row_of_ack(ack)
        return self.jobs_of.get(r, []) if r is not None else []

    def accept_ticks(self) -> np.ndarray:
        """Per ack its tick, but not before its transfer was sent (a late receiver's tick lags
        the sender's)."""
        sent_tick = np.array([self.sent['tick'][self.row_of[k]] if k in self.row_of else -1
                              for k in self.ack_key.tolist()], dtype=np.int64)
        return np.maximum(self.acks['tick'], sent_tick)

    def unknown_acks(self, max_listed: int) -> list[str]:
        """Problems: acks of transfers the bag misses."""
        A = self.acks
        unknown = [k for k in self.ack_of if k not in self.row_of]
        out = []
        for k in unknown[:max_listed]:
            r = self.ack_of[k]
            out.append(f'transfer {int(A["transfer_id"][r])} of agent {int(A["sender"][r])}: '
                       f'acknowledged but not in the bag ({int(A["job_count"][r])} jobs unknown)')
        return out

    def counts(self, run: Run, refused: np.ndarray) -> TransferCounts:
        TR, A = self.sent, self.acks
        accepted = A['accepted'] == 1
        return {'sent': int(len(TR['sender'])),
                'copies': int(TR['copies'].sum()) if len(TR['copies']) else 0,
                'accepted': int(accepted.sum()),
                'refused': int(len(refused)),
                'acks_total': int(len(run.acks['sender'])),
                'jobs_moved': int(sum(len(self.jobs_of.get(self.row_of.get(int(k), -1), ()))
                                      for k in self.ack_key[accepted].tolist()))}


class _Findings:
    """Per kind of finding how many, and the first ``max_listed`` texts."""

    def __init__(self, max_listed: int) -> None:
        self.max_listed = max_listed
        self.listed: FindingLists = {'double_completion': [], 'wrong_agent': [], 'lost': [],
                                     'from_nowhere': [], 'moved_by_non_holder': []}
        self.counts: FindingCounts = {'double_completion': 0, 'wrong_agent': 0, 'lost': 0,
                                      'from_nowhere': 0, 'moved_by_non_holder': 0}

    def note(self, kind: Finding, text: str) -> None:
        self.counts[kind] += 1
        if len(self.listed[kind]) < self.max_listed:
            self.listed[kind].append(text)

    def any(self) -> bool:
        return any(self.counts.values())


# the replay's events, in this order within a tick (then by stamp)
SEND, ACCEPT, COMPLETE = 0, 1, 2


def _events(tr: _Transfers, C: dict[str, np.ndarray]) -> list[tuple[int, int, int]]:
    """(kind, row, tick) of every event in replay order (tick, kind, stamp); the row is one of
    ``tr.sent`` (SEND), of ``tr.acks`` (ACCEPT: the first accepted ack) or of ``C``
    (COMPLETE: a completion)."""
    parts: list[tuple[int, np.ndarray, np.ndarray]] = []   # (kind, ticks, stamps)
    if len(tr.sent['sender']):
        parts.append((SEND, tr.sent['tick'], tr.sent['recv_ns']))
    if len(tr.acks['sender']):
        parts.append((ACCEPT, tr.accept_ticks(), tr.acks['stamp_ns']))
    if len(C['id']):
        parts.append((COMPLETE, C['tick'], C['stamp_ns']))
    if not parts:
        return []
    tick = np.concatenate([t for _, t, _ in parts])
    kind = np.concatenate([np.full(len(t), k, dtype=np.int64) for k, t, _ in parts])
    row = np.concatenate([np.arange(len(t)) for _, t, _ in parts])
    order = np.lexsort((np.concatenate([s for _, _, s in parts]), kind, tick))
    return list(zip(kind[order].tolist(), row[order].tolist(), tick[order].tolist()))


class _JobReplay:
    """The jobs replayed through the bag's events: who holds each, in flight, completed.

    Per job (index k, in the order of ``Run.arrived_jobs``): ``holder`` the agent that holds
    it, ``in_flight`` the transfer (row of ``tr.sent``) carrying it (-1: none),
    ``completed`` how many times it was completed, by whom and when first.
    """

    def __init__(self, run: Run, jobs: ArrivedJobs, tr: _Transfers, found: _Findings) -> None:
        self.tr = tr
        self.completions = run.completions
        self.found = found
        self.index = {int(j): k for k, j in enumerate(jobs['id'].tolist())}
        J = len(jobs['id'])
        self.holder = jobs['agent'].copy()
        self.in_flight = np.full(J, -1, dtype=np.int64)
        self.completed = np.zeros(J, dtype=np.int64)
        self.completed_by = np.full(J, -1, dtype=np.int64)
        self.completed_tick = np.full(J, -1, dtype=np.int64)
        self.running_end = np.zeros(J, dtype=bool)  # real jobs running at the end
        self.lost = np.zeros(J, dtype=bool)  # found lost by the agents' last reports
        self._accepted: set[int] = set()   # acks applied
        # (job, receiver) -> its accepted transfers (acks): an agent that took a job in and
        # sent it on (or completed it) within one tick, or whose tick lags, has events in an
        # order the ticks do not show; its acceptance comes first
        self._accepted_into: dict[tuple[int, int], list[int]] = {}
        for ack in np.flatnonzero(tr.acks['accepted'] == 1).tolist():
            r = tr.row_of_ack(ack)
            if r is None:
                continue
            for j in tr.jobs_of.get(r, []):
                self._accepted_into.setdefault((j, int(tr.sent['receiver'][r])), []).append(ack)

    def replay(self) -> None:
        """Every event of the bag in order, then the refused transfers' jobs returned."""
        for kind, row, tick in _events(self.tr, self.completions):
            if kind == SEND:
                self.send(row, tick)
            elif kind == ACCEPT:
                if self.tr.acks['accepted'][row] != 1:
                    self.refuse(row)  # back to the sender now (it may send them again)
                elif row not in self._accepted:
                    self.accept(row)
            else:
                self.complete(row, tick)

    def send(self, row: int, tick: int) -> None:
        """A transfer sent: its jobs leave the sender's queue."""
        s = int(self.tr.sent['sender'][row])
        for j in self.tr.jobs_of.get(row, []):
            k = self.index.get(j)
            if k is None:
                self.found.note('from_nowhere', f'job {job_name(j)}: in transfer '
                                f'{int(self.tr.sent["transfer_id"][row])} of agent {s} at tick '
                                f'{tick}, but it never arrived')
                continue
            if self.holder[k] != s:
                self._accept_early(j, s)
            if self.holder[k] != s or self.completed[k]:
                self.found.note('moved_by_non_holder',
                                f'job {job_name(j)}: sent by agent {s} at tick {tick}, held '
                                f'by agent {int(self.holder[k])}'
                                + (' (already completed)' if self.completed[k] else ''))
            self.in_flight[k] = row

    def accept(self, ack: int) -> None:
        """The first accepted ack of a transfer: its jobs are in the receiver's queue."""
        self._accepted.add(ack)
        r = self.tr.row_of_ack(ack)
        if r is None:
            return
        for j in self.tr.jobs_of.get(r, []):
            k = self.index.get(j)
            if k is not None:
                self.holder[k] = int(self.tr.sent['receiver'][r])
                self.in_flight[k] = -1

    def refuse(self, ack: int) -> None:
        """A transfer refused (its first answer, none accepting): its jobs are the
        sender's again."""
        r = self.tr.row_of_ack(ack)
        if r is None:
            return
        for j in self.tr.jobs_of.get(r, []):
            k = self.index.get(j)
            if k is not None and self.in_flight[k] == r:
                self.in_flight[k] = -1

    def _accept_early(self, job: int, agent: int) -> None:
        """Apply the first pending acceptance of ``job`` by ``agent`` (it acts on the job)."""
        for ack in self._accepted_into.get((job, agent), ()):
            if ack not in self._accepted:
                self.accept(ack)
                return

    def complete(self, row: int, tick: int) -> None:
        """A completion (row of Run.completions)."""
        a, j = int(self.completions['agent'][row]), int(self.completions['id'][row])
        k = self.index.get(j)
        if k is None:
            self.found.note('from_nowhere', f'job {job_name(j)}: completed by agent {a} at '
                            f'tick {tick}, but it never arrived')
            return
        if self.holder[k] != a or self.in_flight[k] >= 0:
            self._accept_early(j, a)
        self.completed[k] += 1
        if self.completed[k] > 1:
            if j & REAL_BIT:  # a real job run again (at least once): results count by key
                return
            self.found.note('double_completion', f'job {job_name(j)}: completed again by '
                            f'agent {a} at tick {tick} (first by agent '
                            f'{int(self.completed_by[k])} at tick {int(self.completed_tick[k])})')
            return
        if self.holder[k] != a or self.in_flight[k] >= 0:
            self.found.note('wrong_agent', f'job {job_name(j)}: completed by agent {a} at '
                            f'tick {tick}, but held by agent {int(self.holder[k])}'
                            + (' (in flight)' if self.in_flight[k] >= 0 else ''))
        self.completed_by[k], self.completed_tick[k] = a, tick

    def return_refused(self) -> np.ndarray:
        """Refused transfers: their jobs go back to the sender; the refusing acks' rows."""
        A = self.tr.acks
        if not len(A['sender']):
            return np.zeros(0, dtype=np.int64)
        refused = np.flatnonzero(A['accepted'] == 0)
        for ack in refused.tolist():
            r = self.tr.row_of_ack(ack)
            if r is None:
                continue
            for j in self.tr.jobs_of.get(r, []):
                k = self.index.get(j)
                if k is not None and self.in_flight[k] == r:
                    self.in_flight[k] = -1
        return refused

    @property
    def queued_end(self) -> np.ndarray:
        """Per job: in a queue at the end (neither completed nor in flight)."""
        return (self.completed == 0) & (self.in_flight < 0)

    @property
    def in_flight_end(self) -> np.ndarray:
        return (self.completed == 0) & (self.in_flight >= 0)


def _duplicate_ids(jid: np.ndarray, max_listed: int) -> list[str]:
    """Problems: job ids that arrived more than once (they must be unique)."""
    uid, cnt = np.unique(jid, return_counts=True)
    return [f'job {job_name(j)}: arrived {int(cnt[uid == j][0])} times'
            for j in uid[cnt > 1][:max_listed]]


def _running_end(run: Run, replay: _JobReplay) -> np.ndarray:
    """Per job: a real job running at the end: started more often than requeued, last
    started by the agent that holds it, not in flight nor completed. (A restarted agent puts
    the jobs that were running back in its queue without a requeued record; one that moved
    since is not running.)"""
    out = np.zeros(len(replay.completed), dtype=bool)
    if run.real is None:
        return out
    count: dict[int, int] = {}
    last: dict[int, int] = {}  # job -> the agent of its last start
    S = run.real.started
    for r in np.argsort(S['stamp_ns'], kind='stable').tolist():
        j = int(S['id'][r])
        count[j] = count.get(j, 0) + 1
        last[j] = int(S['agent'][r])
    for j in run.real.requeued['id'].tolist():
        count[j] = count.get(j, 0) - 1
    for j, c in count.items():
        k = replay.index.get(j)
        if (k is not None and c > 0 and not replay.completed[k] and replay.in_flight[k] < 0
                and last.get(j) == replay.holder[k]):
            out[k] = True
    return out


def _running_at(real: RealRecords, C: dict[str, np.ndarray], agent: int, stamp: int) -> int:
    """Real jobs running at ``agent`` before ``stamp`` (ns, its own clock): those whose last
    event there (started, requeued, completed) is a start."""
    parts = [(kind, rec['id'][sel], rec['stamp_ns'][sel]) for kind, rec in
             ((0, real.started), (1, real.requeued))
             for sel in [(rec['agent'] == agent) & (rec['stamp_ns'] < stamp)]]
    sel = (C['agent'] == agent) & (C['stamp_ns'] < stamp) & real_ids(C['id'])
    parts.append((2, C['id'][sel], C['stamp_ns'][sel]))
    ids = np.concatenate([p[1] for p in parts])
    if not len(ids):
        return 0
    stamps = np.concatenate([p[2] for p in parts])
    kinds = np.concatenate([np.full(len(p[1]), p[0]) for p in parts])
    order = np.lexsort((kinds, stamps, ids))
    ids = ids[order]
    last = np.r_[ids[1:] != ids[:-1], True]
    return int(np.sum(kinds[order][last] == 0))


def _job_ledger(run: Run, max_listed: int) -> tuple[JobLedger, _JobReplay]:
    jobs = run.arrived_jobs
    problems = _duplicate_ids(jobs['id'], max_listed)
    tr = _Transfers(run)
    problems += tr.unknown_acks(max_listed)
    found = _Findings(max_listed)
    replay = _JobReplay(run, jobs, tr, found)
    replay.replay()
    refused = replay.return_refused()
    replay.running_end = _running_end(run, replay)
    # per agent: reconstructed against the last LoadStamped
    per_agent = _cross_check(run, jobs, tr)
    gaps = _missing_messages(run, tr.acks)
    incomplete = bool(gaps['missing_transfers'] or gaps['missing_batches'])
    if incomplete:
        problems.insert(0, gaps['text'])
    unverified = _check_last_reports(run, jobs, replay, per_agent, incomplete, problems)
    queued_end, in_flight_end = replay.queued_end, replay.in_flight_end
    lost = found.counts['lost']
    completed, in_flight = int((replay.completed > 0).sum()), int(in_flight_end.sum())
    queued = int(queued_end.sum()) - lost
    status: LedgerStatus = {
        'arrived': len(jobs['id']), 'initial': int(jobs['initial'].sum()),
        'new': int((~jobs['initial']).sum()), 'completed': completed, 'in_flight': in_flight,
        'queued': queued, 'accounted': completed + in_flight + queued + lost}
    holder = replay.holder
    return {
        'kind': 'jobs', 'mode': 'jobs', 'balanced': bool(not found.any() and not problems),
        'status': status,
        'bag_complete': not (gaps['missing_transfers'] or gaps['missing_batches']
                             or len(jobs['acks_inferred'])),
        'arrival_acks_inferred': int(len(jobs['acks_inferred'])),
        'unverified': unverified,
        # per agent at the end of the bag: jobs it holds queued, and in its pending transfers
        'held_at_end': [{'agent': i, 'queued': int((queued_end & (holder == i)).sum()),
                         'in_flight_from': int((in_flight_end & (holder == i)).sum())}
                        for i in range(run.n)],
        'missing': gaps,
        'counts': found.counts, 'listed': found.listed, 'problems': problems,
        'per_agent': per_agent, 'transfers': tr.counts(run, refused),
        'arrival_batches': {'sent': int(len(run.arrivals['batch_id'])),
                            'acked': int(len(np.unique(run.arrival_acks['batch_id']))),
                            'unacked': int(len(np.setdiff1d(run.arrivals['batch_id'],
                                                            run.arrival_acks['batch_id'])))},
    }, replay


def _check_last_reports(run: Run, jobs: ArrivedJobs, replay: _JobReplay,
                        per_agent: list[AgentCheck], incomplete: bool,
                        problems: list[str]) -> list[str]:
    """The agents' last reports against the replay: lost jobs, jobs from nowhere, pending
    counts out of bounds (``replay.found``, ``problems``); returns the reports not checked.

    An agent that stopped publishing before the end (killed) may have reported, in its last
    LoadStamped, jobs it applied but never committed nor acknowledged (their senders still
    hold them): its last report is not checked against the bag.
    """
    why = ' (the bag is incomplete: probably moved by a transfer missing from it)' \
        if incomplete else ''
    stopped = {a['agent'] for a in per_agent if a['tick'] is not None
               and a['tick'] < run.ticks - 1}
    unverified = [f'agent {a["agent"]}: stopped at tick {a["tick"]} (of {run.ticks}); its '
                  f'last report ({a["reported_queued"]} jobs queued) is not checked, the bag '
                  f'gives {a["reconstructed_queued"]}' for a in per_agent
                  if a['agent'] in stopped and not a['ok']]
    checked = [a for a in per_agent if a['agent'] not in stopped]
    for a in checked:
        _lost_jobs(a, jobs, replay, why)
    for a in checked:
        rep, waiting, running = a['reported_queued'], a['reconstructed_queued'], \
            a.get('running', 0)
        extra = rep - waiting - running if rep is not None else 0
        if extra > 0:
            replay.found.note('from_nowhere', f'agent {a["agent"]}: reports {rep} jobs queued '
                              f'at tick {a["tick"]}, the bag accounts for '
                              f'{waiting + running} ({extra} from nowhere)')
        elif rep is not None and waiting < rep < waiting + running:
            problems.append(f'agent {a["agent"]}: reports {rep} jobs queued at tick '
                            f'{a["tick"]}, the bag gives {waiting} waiting and {running} '
                            'running (neither the waiting nor all of them)')
    for a in checked:
        if not a['pending_ok']:
            problems.append(f'agent {a["agent"]}: reports {a["reported_pending"]} transfers '
                            f'pending at tick {a["tick"]}, the bag gives {a["pending_low"]}..'
                            f'{a["pending_high"]}')
    return unverified


def _lost_jobs(a: AgentCheck, jobs: ArrivedJobs, replay: _JobReplay, why: str) -> None:
    """Lost: the agent reports fewer jobs than the bag gives it; the candidates are the jobs
    it holds at the end that FIFO would have served first (arrived earliest)."""
    rep = a['reported_queued']
    if rep is None:
        return
    short = a['reconstructed_queued'] - rep
    if short <= 0:
        return
    cand = np.flatnonzero(replay.queued_end & ~replay.running_end
                          & (replay.holder == a['agent']))
    cand = cand[np.argsort(jobs['tick'][cand], kind='stable')][:short]
    for k in cand.tolist():
        replay.lost[k] = True
        replay.found.note(
            'lost', f'job {job_name(jobs["id"][k])}: arrived at agent {int(jobs["agent"][k])} at '
            f'tick {int(jobs["tick"][k])}, held by agent {a["agent"]}, neither completed nor in '
            f'flight nor in its queue (agent {a["agent"]} reports {rep} jobs queued, the bag '
            f'gives {a["reconstructed_queued"]}){why}')


def _ranges(ids: list[int]) -> str:
    out: list[str] = []
    k = 0
    while k < len(ids):
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(f'{ids[k]}' if j == k else f'{ids[k]}-{ids[j]}')
        k = j + 1
    return ','.join(out)


def _missing_messages(run: Run, first: dict[str, np.ndarray]) -> MissingMessages:
    """JobTransfer and JobArrivals missing from the bag (ids are 0, 1, .. per sender / run)."""
    TR = run.transfers
    parts: list[str] = []
    total = 0
    for s in sorted(set(TR['sender'].tolist()) | set(first['sender'].tolist())):
        have = set(TR['transfer_id'][TR['sender'] == s].tolist())
        acked = set(first['transfer_id'][first['sender'] == s].tolist())
        top = max(have | acked)
        miss = sorted(set(range(top + 1)) - have)
        if miss:
            total += len(miss)
            parts.append(f'agent {s}: ids {_ranges(miss)}')
    A = run.arrivals
    have_b = set(A['batch_id'].tolist())
    all_b = have_b | set(run.arrival_acks['batch_id'].tolist())
    miss_b = sorted(set(range(max(all_b) + 1)) - have_b) if all_b else []
    text = ''
    if total or miss_b:
        text = ('the bag is incomplete (the recorder missed messages, e.g. the first ones on a '
                'topic whose publisher appeared after it subscribed): '
                + (f'{total} JobTransfer missing ({"; ".join(parts[:8])})' if total else '')
                + ('; ' if total and miss_b else '')
                + (f'{len(miss_b)} JobArrivals batches missing (ids {_ranges(miss_b)[:200]})'
                   if miss_b else '')
                + '; the job-by-job findings below follow from the missing messages')
    return {'missing_transfers': total, 'missing_batches': len(miss_b),
            'transfers_by_sender': parts, 'batch_ids': miss_b[:1000], 'text': text}


def _cross_check(run: Run, jobs: ArrivedJobs, tr: _Transfers) -> list[AgentCheck]:
    """Per agent: jobs queued and transfers pending rebuilt from the bag at its last LoadStamped.

    Every term is an event of the agent itself, before its LoadStamped (its tick or, for
    acks it sent, its own clock), so the count is exact; the pending count is bounded by
    the acks stamped before / after (the sender hears an ack after it is stamped).
    """
    last = _last_rows(run)
    A = run.arrivals
    batch_size = np.bincount(A['job_batch'], minlength=len(A['batch_id'])) \
        if len(A['batch_id']) else np.zeros(0, dtype=np.int64)
    batch_row = {int(b): r for r, b in enumerate(A['batch_id'].tolist())}
    out: list[AgentCheck] = []
    for i in range(run.n):
        t = int(last[i])
        if t < 0:
            none: AgentCheck = {'agent': i, 'tick': None, 'reported_queued': None,
                                'reconstructed_queued': 0, 'reported_pending': None,
                                'pending_low': 0, 'pending_high': 0, 'pending_ok': True,
                                'ok': False}
            if run.real is not None:
                none['running'] = 0
            out.append(none)
            continue
        stamp = int(run.stamp_ns[t, i])
        taken = _jobs_taken_in(run, jobs, tr, (batch_size, batch_row), i, t, stamp)
        left, low, high = _jobs_sent_out(run, tr, i, t, stamp)
        running = _running_at(run.real, run.completions, i, stamp) if run.real else 0
        q = taken - left - running
        rq = run.loads['jobs_queued'][t, i]
        rp = run.loads['transfers_pending'][t, i]
        rep_q = int(rq) if not math.isnan(rq) else None
        rep_p = int(rp) if not math.isnan(rp) else None
        pend_ok = rep_p is None or low <= rep_p <= high
        check: AgentCheck = {
            'agent': i, 'tick': t, 'reported_queued': rep_q, 'reconstructed_queued': int(q),
            'reported_pending': rep_p, 'pending_low': int(low), 'pending_high': int(high),
            'pending_ok': bool(pend_ok), 'ok': bool(rep_q in (q, q + running) and pend_ok)}
        if run.real is not None:
            check['running'] = running
        out.append(check)
    return out


def _jobs_taken_in(run: Run, jobs: ArrivedJobs, tr: _Transfers,
                   batches: tuple[np.ndarray, dict[int, int]], i: int, t: int,
                   stamp: int) -> int:
    """Jobs agent i took in before its LoadStamped of tick t (stamped ``stamp``); ``batches``:
    the size of each arrival batch (row of Run.arrivals) and the row of each batch id."""
    A, arr_acks, first = run.arrivals, run.arrival_acks, tr.acks
    batch_size, batch_row = batches
    q = int(np.sum(jobs['initial'] & (jobs['agent'] == i)))
    q += _submitted_before(run, i, stamp)  # real jobs it accepted
    # arrival batches applied before the LoadStamped (first ack of each batch)
    sel = (arr_acks['agent'] == i) & (arr_acks['stamp_ns'] < stamp)
    for b in np.unique(arr_acks['batch_id'][sel]).tolist():
        r = batch_row.get(b)
        if r is not None:
            q += int(batch_size[r])
    # batches applied whose ack the bag misses: by their tick
    for r in jobs['acks_inferred'].tolist():
        if int(A['target'][r]) == i and int(A['tick'][r]) <= t:
            q += int(batch_size[r])
    # transfers received (first accepted ack by i, stamped before)
    recv = (first['receiver'] == i) & (first['accepted'] == 1) & (first['stamp_ns'] < stamp)
    akey = tr.ack_key
    for k in akey[recv].tolist():
        row = tr.row_of.get(int(k))
        q += len(tr.jobs_of.get(row, ())) if row is not None else int(
            first['job_count'][akey == k][0])
    return q


def _jobs_sent_out(run: Run, tr: _Transfers, i: int, t: int,
                   stamp: int) -> tuple[int, int, int]:
    """Jobs that left agent i's queue before its LoadStamped of tick t: sent in ticks < t
    (a refused one, its refusal stamped before, comes back) or completed; and the bounds of
    its pending transfers (low, high)."""
    TR, first, akey = tr.sent, tr.acks, tr.ack_key
    sent = np.flatnonzero((TR['sender'] == i) & (TR['tick'] < t))
    left = sum(len(tr.jobs_of.get(r, ())) for r in sent.tolist())
    acked_before = set()
    acked_after = set()
    for r in sent.tolist():
        k = int(TR['sender'][r]) * (1 << 40) + int(TR['transfer_id'][r])
        hit = np.flatnonzero(akey == k)
        if hit.size:
            a = hit[0]
            if first['stamp_ns'][a] < stamp:
                acked_before.add(r)
                if first['accepted'][a] == 0:
                    left -= len(tr.jobs_of.get(r, ()))
            else:
                acked_after.add(r)
    C = run.completions
    done = (C['agent'] == i) & (C['tick'] < t)
    real = real_ids(C['id'])
    left += int(np.sum(done & ~real))
    left += int(len(np.unique(C['id'][done & real])))  # a real job run again: once
    unacked = len(sent) - len(acked_before) - len(acked_after)
    low = unacked + len(acked_after)
    high = low + len(acked_before)
    return left, low, high

"""One agent's protocol state and rules, without ROS: what the LoadAgent node runs.

The node turns messages into calls on :class:`AgentCore` and publishes what it returns; all
decisions are here, in plain Python and numpy, so they are tested without rclpy. A tick t
has three phases (the node calls them at start + t * period, a quarter and half a period
later), so that every flow the step of tick t asks for is in the queues the agents
report for tick t + 1, as in the paper's model and the simulator (docs/theory.md):

1. ``publish_state(t)``: the state q_t the agent reports (LoadStamped), and the snapshot
   it will use as its own measurement;
2. ``step(t)``: for each in-link j -> i open in tick t (TopologyUpdate), the newest
   measurement of j no older than the injected delay d ~ p_k and than d_max ticks, with
   noise; the local voting step (``protocol``) with weights b_ij; then

   - mode ``paper`` (fluid, Nat_12): q_i += p_i u_i;
   - mode ``jobs``: link flows f = alpha p_i b (y_j - y_i): f < 0 pushes whole jobs to j
     (taken from the queue in phase 3, a JobTransfer), f > 0 asks j for work (a
     TransferRequest, sent now);
3. ``finish(t)``: the pushes take their jobs, the pulls heard in this tick are answered
   (whole jobs from the tail, capped at what the requester's step can ask), unacknowledged
   transfers resent; then the agent serves p_i from the FIFO head. With a journal the node
   commits here, before any of the tick's transfers, acknowledgements or completions leave.

Balancing ``steal`` (work stealing, the decentralised baseline) replaces the local voting
flows of phase 2: an agent whose work is about to run out (waiting and running work below
``STEAL_LOOKAHEAD`` ticks of its productivity) sends one pull to the open in-neighbour with
the largest measured queue, for half the difference (the giver rounds up to a whole job);
at most one steal is outstanding, retried after ``retry_ticks`` without jobs received.

Exactly once. A transfer leaves the queue into ``pending`` (still this agent's) until the
receiver acknowledges it; it is resent every ``retry_ticks`` until then. The receiver applies
each (sender, transfer_id) once and acknowledges every copy; the sender's ``acked_below``
lets it forget old ids. A refused transfer goes back to the sender's queue. Arrival batches
(JobArrivals) are applied once per batch id and acknowledged. So every job is in exactly one
queue, in one pending transfer, or completed.
"""

from __future__ import annotations

import base64
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
import math
from typing import Any, NamedTuple

import numpy as np

from lb_consensus.core import protocol
from lb_consensus.core.productivity import ProductivityEstimator
from lb_consensus.core.realjobs import check_submission, job_id, Limits
from lb_consensus.core.scenario import (Mode, NoiseKind, Scenario, ScenarioError, StepKind,
                                        WeightRule)

__all__ = ['AgentConfig', 'AgentCore', 'AgentQueue', 'JobRecord', 'Ack', 'EndedJob',
           'OutTransfer', 'TickActions', 'MeasurementRefused', 'Tuning', 'job_data',
           'job_from_data', 'BALANCING', 'STEAL_LOOKAHEAD']

BALANCING = ('consensus', 'steal')  # AgentConfig.balancing: local voting, or work stealing
STEAL_LOOKAHEAD = 2.0  # ticks of its own productivity: with less work left, an agent steals


class JobRecord(NamedTuple):
    """A job as it travels: id, complexity (work units), arrival stamp (ns), arrival tick;
    a real job (``core.realjobs``) also its client's key, the executions started so far and
    its payload."""

    id: int
    complexity: float
    arrival_ns: int
    arrival_tick: int
    key: str = ''
    attempts: int = 0
    payload: bytes = b''


def job_data(job: JobRecord) -> list[Any]:
    """A job as JSON-able data (the journal): four numbers, and for a real job its key,
    attempts and payload (base64)."""
    if not job.key:
        return [job.id, job.complexity, job.arrival_ns, job.arrival_tick]
    return [job.id, job.complexity, job.arrival_ns, job.arrival_tick, job.key, job.attempts,
            base64.b64encode(job.payload).decode('ascii')]


def job_from_data(data: Sequence[Any]) -> JobRecord:
    """``job_data``'s inverse."""
    if len(data) == 4:
        i, c, ns, t = data
        return JobRecord(int(i), float(c), int(ns), int(t))
    i, c, ns, t, key, attempts, payload = data
    return JobRecord(int(i), float(c), int(ns), int(t), str(key), int(attempts),
                     base64.b64decode(payload))


class MeasurementRefused(ValueError):
    """A LoadStamped that the agent does not use; the message says why (for the counters)."""


class AgentQueue:
    """One agent's FIFO queue, with the rules of ``jobs.JobQueues`` for a single agent.

    The head job is in service (may be partly served, never moves); ``take`` moves whole
    jobs from the tail while they fit in the amount, then the next one with probability
    (amount left) / complexity when a uniform ``u`` is given (unbiased rounding).
    """

    def __init__(self) -> None:
        self._jobs: deque[JobRecord] = deque()
        self._moved_tick: dict[int, int] = {}
        self.head_remaining = 0.0  # remaining work of the head job
        self.work = 0.0

    def __len__(self) -> int:
        return len(self._jobs)

    def ids(self) -> list[int]:
        return [j.id for j in self._jobs]

    def records(self) -> list[JobRecord]:
        return list(self._jobs)

    def add(self, jobs: list[JobRecord]) -> None:
        for job in jobs:
            if not self._jobs:
                self.head_remaining = job.complexity
            self._jobs.append(job)
            self.work += job.complexity

    def pop_head(self, count: int) -> list[JobRecord]:
        """Remove up to ``count`` jobs from the head (FIFO): the jobs a worker runs next."""
        out: list[JobRecord] = []
        while self._jobs and len(out) < count:
            job = self._jobs.popleft()
            self._moved_tick.pop(job.id, None)
            out.append(job)
            self.work -= self.head_remaining
            self.head_remaining = self._jobs[0].complexity if self._jobs else 0.0
        if not self._jobs:
            self.work = 0.0
        return out

    def serve(self, capacity: float,
              records: list[JobRecord] | None = None) -> tuple[list[int], float]:
        """Serve ``capacity`` work units from the head; return (completed ids, work served).
        ``records`` collects the completed jobs' records."""
        done: list[int] = []
        served = 0.0
        while self._jobs and capacity > 0.0:
            if self.head_remaining <= capacity:
                capacity -= self.head_remaining
                served += self.head_remaining
                job = self._jobs.popleft()
                self._moved_tick.pop(job.id, None)
                done.append(job.id)
                if records is not None:
                    records.append(job)
                self.head_remaining = self._jobs[0].complexity if self._jobs else 0.0
            else:
                self.head_remaining -= capacity
                served += capacity
                capacity = 0.0
        self.work = max(self.work - served, 0.0) if self._jobs else 0.0
        return done, served

    def take(self, amount: float, tick: int, u: float | None = None) -> list[JobRecord]:
        """Remove whole jobs from the tail for a flow of ``amount`` work units (oldest first)."""
        taken: list[JobRecord] = []
        left = amount
        while len(self._jobs) > 1:
            job = self._jobs[-1]
            if self._moved_tick.get(job.id) == tick:
                break
            if job.complexity <= left:
                left -= job.complexity
            elif u is not None and u < left / job.complexity:
                left = 0.0
                u = None  # at most one job rounded up per link
            else:
                break
            self._jobs.pop()
            self.work -= job.complexity
            taken.append(job)
            if left <= 0.0:
                break
        taken.reverse()
        return taken

    def take_waiting(self, amount: float, keep_head: bool) -> list[JobRecord]:
        """Whole jobs from the tail up to ``amount`` work units, at least one, keeping the
        head when it is in service (``keep_head``): a planned shutdown's hand-off."""
        taken: list[JobRecord] = []
        left = amount
        while len(self._jobs) > (1 if keep_head else 0) and (not taken or
                                                            self._jobs[-1].complexity <= left):
            job = self._jobs.pop()
            self._moved_tick.pop(job.id, None)
            left -= job.complexity
            self.work -= job.complexity
            taken.append(job)
        if not self._jobs:
            self.work, self.head_remaining = 0.0, 0.0
        taken.reverse()
        return taken

    def snapshot(self) -> dict[str, Any]:
        """The queue as plain data (jobs head first, the head's remaining work)."""
        return {'jobs': [job_data(j) for j in self._jobs],
                'head_remaining': self.head_remaining, 'work': self.work,
                'moved': [[k, v] for k, v in self._moved_tick.items()]}

    @classmethod
    def from_snapshot(cls, snap: dict[str, Any]) -> AgentQueue:
        q = cls()
        q._jobs = deque(job_from_data(j) for j in snap['jobs'])
        q.head_remaining = float(snap['head_remaining'])
        q.work = float(snap['work'])
        q._moved_tick = {int(k): int(v) for k, v in snap['moved']}
        return q

    def put_back(self, jobs: list[JobRecord], tick: int) -> None:
        """Append jobs (received, or returned from a refused transfer), marked as moved now."""
        self.add(jobs)
        for job in jobs:
            self._moved_tick[job.id] = tick


@dataclass(frozen=True)
class AgentConfig:
    """What one agent needs from the scenario (and its node parameters)."""

    agent_id: int
    n: int
    productivity: float
    in_links: tuple[int, ...]            # agents it hears (sources of links j -> i)
    in_probability: tuple[float, ...]    # their appearance probabilities
    in_delay: tuple[tuple[float, ...], ...]  # p_k per in-link
    out_links: tuple[int, ...]           # agents that hear it (targets of links i -> k)
    weights: WeightRule = 'paper'
    mode: Mode = 'paper'
    step_kind: StepKind = 'constant'
    alpha: float = 0.1
    step_a: float = 1.0
    step_b: float = 1.0
    noise: NoiseKind = 'none'
    sigma_own: float = 0.0
    sigma_neighbor: float = 0.0
    max_delay: int = 0
    retry_ticks: int = 3
    seed: int = 0
    redistribution: bool = True  # False: the paper's baseline, every agent serves its own jobs
    # 'consensus' (the local voting flows) or 'steal' (work stealing, jobs mode): BALANCING
    balancing: str = 'consensus'
    # every agent's productivity, from the scenario (empty: unknown, not checked): a
    # neighbour's LoadStamped must claim its own, and a pull is capped with the requester's
    productivities: tuple[float, ...] = ()
    # who serves the queue: 'simulated' (p_i work units per tick, the paper's service) or
    # 'action' (a worker node: ``dispatch`` / ``on_outcome``, see core.realjobs)
    executor: str = 'simulated'
    max_attempts: int = 3  # executions of a real job before it fails (a lost worker)
    # where p_i comes from: 'configured' (the scenario's) or 'measured' (with the action
    # executor: core.productivity's estimate from the worker's completions, over the last
    # productivity_window ticks); with 'measured' a neighbour's productivity is accepted
    # within a factor productivity_tolerance of the scenario's (and the estimate clamped so)
    productivity_source: str = 'configured'
    productivity_window: int = 20
    productivity_tolerance: float = 4.0
    tick_period: float = 0.1  # seconds per tick: a job's run time in ticks

    @classmethod
    def from_scenario(cls, scenario: Scenario, agent_id: int, *, mode: Mode | None = None,
                      retry_ticks: int = 3, redistribution: bool = True) -> AgentConfig:
        """The agent's view of a scenario (links with a random extra part need the topology)."""
        n = scenario.n
        if not 0 <= agent_id < n:
            raise ScenarioError(f'agent_id: {agent_id!r} is not allowed; expected an agent of '
                                f'the scenario, 0..{n - 1}')
        src, dst, prob = scenario.links.edge_arrays(n)
        meas = scenario.measurement
        overrides = {(s, d): ps for s, d, ps in meas.link_delay_probabilities}
        ins = [(int(s), float(p)) for s, d, p in zip(src, dst, prob) if d == agent_id]
        outs = sorted({int(d) for s, d in zip(src, dst) if s == agent_id})
        if scenario.links.kind == 'ring_random':
            # any agent may become a neighbour through a random extra link
            extra = scenario.links.extra_pair_probability(n)
            fixed = {s for s, _ in ins}
            ins += [(j, extra) for j in range(n) if j != agent_id and j not in fixed]
            outs = [k for k in range(n) if k != agent_id]
        step = scenario.protocol.step
        return cls(
            agent_id=agent_id, n=n, productivity=float(scenario.agents.productivity[agent_id]),
            in_links=tuple(j for j, _ in ins), in_probability=tuple(p for _, p in ins),
            in_delay=tuple(overrides.get((j, agent_id), meas.delay_probabilities)
                           for j, _ in ins),
            out_links=tuple(outs), weights=scenario.protocol.weights,
            mode=mode or scenario.protocol.mode, step_kind=step.kind, alpha=step.alpha,
            step_a=step.a, step_b=step.b, noise=meas.noise, sigma_own=meas.sigma_own,
            sigma_neighbor=meas.sigma_neighbor, max_delay=meas.max_delay,
            retry_ticks=retry_ticks, seed=scenario.seed, redistribution=redistribution,
            productivities=scenario.agents.productivity
            if scenario.agents.productivity_start is None else ())

    def step_at(self, t: int) -> float:
        return self.alpha if self.step_kind == 'constant' else self.step_a / (t + self.step_b)


@dataclass
class _Measurement:
    tick: int
    queue: float
    productivity: float
    stamp_ns: int


@dataclass
class _Pending:
    receiver: int
    jobs: list[JobRecord]
    tick: int
    attempt: int = 0
    last_sent: int = 0

    @property
    def work(self) -> float:
        return sum(j.complexity for j in self.jobs)


@dataclass(frozen=True)
class Ack:
    """The answer to a JobTransfer: accepted (now or before) or refused with a reason."""

    accepted: bool
    job_count: int
    work: float
    reason: str = ''
    duplicate: bool = False


@dataclass(frozen=True)
class OutTransfer:
    """A JobTransfer to send (first time or a retry)."""

    transfer_id: int
    receiver: int
    tick: int
    attempt: int
    acked_below: int
    jobs: tuple[JobRecord, ...]


class Tuning(NamedTuple):
    """A run-wide change (RunTuning) from tick ``from_tick`` on; None: unchanged."""

    sequence: int
    from_tick: int
    step_size: float | None = None
    redistribution: bool | None = None
    fault_drop: float | None = None
    fault_duplicate: float | None = None


class EndedJob(NamedTuple):
    """A real job that ended, with what its worker reported (status: realjobs.STATUSES)."""

    job: JobRecord
    status: int
    reason: str = ''
    worker: str = ''
    exit_code: int = -1
    started_ns: int = 0
    finished_ns: int = 0
    output_bytes: int = 0

    def data(self) -> list[Any]:
        return [job_data(self.job), *self[1:]]

    @classmethod
    def from_data(cls, data: Sequence[Any]) -> EndedJob:
        job, status, reason, worker, code, started, finished, size = data
        return cls(job_from_data(job), int(status), str(reason), str(worker), int(code),
                   int(started), int(finished), int(size))


@dataclass
class TickActions:
    """What the node publishes after ``compute``."""

    transfers: list[OutTransfer] = field(default_factory=list)
    requests: list[tuple[int, float]] = field(default_factory=list)  # (giver, work)
    pushes: list[tuple[int, float]] = field(default_factory=list)  # (receiver, work)
    delays: dict[int, int] = field(default_factory=dict)  # neighbour -> ticks
    completed: list[int] = field(default_factory=list)
    results: list[EndedJob] = field(default_factory=list)  # the real jobs among them
    control: float = 0.0  # work units this tick's step asked for (sum of flows / p_i u_i)
    step_size: float = 0.0


class AgentCore:
    """One agent: its queue, what it heard, its transfers, and the protocol step."""

    def __init__(self, cfg: AgentConfig, *, initial_jobs: Sequence[JobRecord] = (),
                 initial_queue: float | None = None) -> None:
        self.cfg = cfg
        self.id = cfg.agent_id
        self.p = cfg.productivity
        # the agent's own stream: links it sees are drawn by the topology manager
        self.rng = np.random.default_rng([cfg.seed, 1000 + cfg.agent_id])
        self.queue = AgentQueue()
        self.fluid_q = 0.0
        if cfg.mode == 'jobs':
            self.queue.add(list(initial_jobs))
        else:
            self.fluid_q = float(initial_queue if initial_queue is not None
                                 else sum(j.complexity for j in initial_jobs))
        self._in_index = {j: k for k, j in enumerate(cfg.in_links)}
        self._in_set = set(cfg.in_links)
        self._fixed_open = {j for j, p in zip(cfg.in_links, cfg.in_probability) if p >= 1.0}
        self._out = set(cfg.out_links)
        self._heard: dict[int, deque[_Measurement]] = {j: deque(maxlen=cfg.max_delay + 4)
                                                      for j in cfg.in_links}
        self._topology: dict[int, set[int]] = {}   # tick -> open in-links
        self._requests: list[tuple[int, int, float]] = []  # (requester, tick, work)
        self._seen_requests: set[tuple[int, int]] = set()
        self._pending: dict[int, _Pending] = {}
        self._next_tid = 0
        self._applied: dict[int, tuple[int, set[int]]] = {}  # sender -> (floor, ids >= floor)
        self._batches: set[int] = set()
        self._own_snapshot = 0.0
        self.counters = dict.fromkeys((
            'jobs_arrived', 'jobs_completed', 'jobs_sent', 'jobs_received', 'transfers_sent',
            'transfers_retried', 'transfers_refused', 'duplicates', 'requests_served',
            'measurements_used', 'measurements_refused', 'measurements_stale',
            'topology_missing', 'work_clipped', 'requests_capped', 'jobs_submitted',
            'submissions_refused', 'jobs_dispatched', 'jobs_requeued', 'jobs_failed'), 0)
        self._own_recent: deque[float] = deque(maxlen=cfg.max_delay + 2)
        self.work = dict.fromkeys(('arrived', 'completed', 'sent', 'received'), 0.0)
        self._tunings: dict[int, Tuning] = {}  # sequence -> a change not yet applied
        self.tunings_applied: list[int] = []  # sequences, in the order applied
        self.tunings_late: list[int] = []  # applied after their from_tick (heard too late)
        # the injected fault probabilities (the node applies them to what it receives)
        self.faults = {'fault_drop': 0.0, 'fault_duplicate': 0.0}
        self._computed = -1  # the last tick computed
        self._finished = -1  # the last tick finished
        # jobs received in a tick before this agent's finish: they join the queue after its
        # takes, as in the simulator (every transfer of a tick takes from the queues as
        # they were before the tick's transfers), instead of blocking its tail
        self._inbox: list[JobRecord] = []
        # real jobs (core.realjobs): keys accepted here, the next sequence number, the jobs
        # on the worker (id -> (job, tick dispatched)) and those ended since the last finish
        self._keys: set[str] = set()
        self._next_seq = 0
        self._running: dict[int, tuple[JobRecord, int]] = {}
        self._ended: list[EndedJob] = []
        self._tick_now = 0
        self.stopping = False  # a planned shutdown: submissions are refused
        # measured productivity (core.productivity): self.p follows it from each finish
        self.estimator: ProductivityEstimator | None = None
        if cfg.productivity_source == 'measured' and cfg.executor == 'action':
            self.estimator = ProductivityEstimator(cfg.productivity,
                                                   window=cfg.productivity_window,
                                                   tolerance=cfg.productivity_tolerance)
        if cfg.balancing not in BALANCING:
            raise ValueError(f'balancing: {cfg.balancing!r} is not allowed; expected one of '
                             f'{", ".join(BALANCING)}')
        # work stealing: the tick of the outstanding steal (None: none) and the jobs
        # received when it left (more since: it was answered)
        self._steal_tick: int | None = None
        self._steal_received = 0

    # -- durability: everything a restarted agent needs, as plain data ----------------------

    def snapshot(self) -> dict[str, Any]:
        """The agent's state as JSON-able data: queue, pending transfers, what it applied."""
        self._merge_inbox(self._finished)  # (empty after a finish, where the node commits)
        return {
            'version': 1, 'agent_id': self.id, 'mode': self.cfg.mode,
            'queue': self.queue.snapshot(), 'fluid_q': self.fluid_q,
            'pending': [[tid, p.receiver, [job_data(j) for j in p.jobs], p.tick, p.attempt,
                         p.last_sent] for tid, p in self._pending.items()],
            'next_tid': self._next_tid,
            'applied': [[snd, floor, sorted(ids)] for snd, (floor, ids) in
                        self._applied.items()],
            'batches': sorted(self._batches), 'counters': dict(self.counters),
            'work': dict(self.work), 'rng': self.rng.bit_generator.state,
            'tuning': {'applied': list(self.tunings_applied), 'late': list(self.tunings_late),
                       'step_kind': self.cfg.step_kind, 'alpha': self.cfg.alpha,
                       'redistribution': self.cfg.redistribution, 'faults': dict(self.faults),
                       'waiting': [list(x) for x in self._tunings.values()]},
            'real': {'keys': sorted(self._keys), 'next_seq': self._next_seq,
                     'running': [[job_data(j), t] for j, t in self._running.values()],
                     'ended': [e.data() for e in self._ended]},
            'productivity': None if self.estimator is None else
            {'p': self.p, 'estimator': self.estimator.snapshot()},
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Take over a snapshot (a restarted agent): jobs, pending transfers, applied ids."""
        if snap.get('agent_id') != self.id or snap.get('mode') != self.cfg.mode:
            raise ValueError(f'journal: snapshot of agent {snap.get("agent_id")} in mode '
                             f'{snap.get("mode")!r}, not agent {self.id} in mode '
                             f'{self.cfg.mode!r}')
        self.queue = AgentQueue.from_snapshot(snap['queue'])
        self.fluid_q = float(snap['fluid_q'])
        self._pending = {int(tid): _Pending(int(rcv), [job_from_data(j) for j in jobs],
                                            int(tick), int(att), int(last))
                         for tid, rcv, jobs, tick, att, last in snap['pending']}
        self._next_tid = int(snap['next_tid'])
        self._applied = {int(snd): (int(floor), {int(i) for i in ids})
                         for snd, floor, ids in snap['applied']}
        self._batches = {int(b) for b in snap['batches']}
        self.counters.update(snap['counters'])
        self.work.update(snap['work'])
        self.rng.bit_generator.state = snap['rng']
        tuned = snap.get('tuning')  # a journal written before run-wide tuning has none
        if tuned:
            self.cfg = replace(self.cfg, step_kind=tuned['step_kind'], alpha=tuned['alpha'],
                               redistribution=tuned['redistribution'])
            self.tunings_applied = [int(k) for k in tuned['applied']]
            self.tunings_late = [int(k) for k in tuned['late']]
            self.faults.update(tuned['faults'])
            self._tunings = {int(x[0]): Tuning(*x) for x in tuned['waiting']}
        real = snap.get('real')  # a journal written before real jobs has none
        if real:
            self._keys = set(real['keys'])
            self._next_seq = int(real['next_seq'])
            self._ended = [EndedJob.from_data(e) for e in real['ended']]
            # the jobs that were on the worker run again (at least once): back in the queue
            self._running = {}
            for data, _ in real['running']:
                self._requeue(job_from_data(data), self._finished)
        measured = snap.get('productivity')  # a journal of a configured-p run has none
        if measured and self.estimator is not None:
            self.estimator.restore(measured['estimator'])
            self.p = self.estimator.value

    # -- what the agent holds ---------------------------------------------------------------

    def queued_ids(self) -> list[int]:
        """The ids of the jobs this agent holds to serve: its queue, and what it received in
        this tick before its finish."""
        return self.queue.ids() + [j.id for j in self._inbox]

    @property
    def queue_length(self) -> float:
        if self.cfg.mode != 'jobs':
            return self.fluid_q
        return self.queue.work + sum(j.complexity for j in self._inbox) + self.running_work

    @property
    def running_work(self) -> float:
        """The work left of the jobs on the worker, estimated at p_i per tick since their
        dispatch (what the simulated service would have left)."""
        return float(sum(max(j.complexity - (self._tick_now - t) * self.p, 0.0)
                         for j, t in self._running.values()))

    @property
    def running_ids(self) -> list[int]:
        return list(self._running)

    @property
    def pending_work(self) -> float:
        return float(sum(p.work for p in self._pending.values()))

    @property
    def pending_count(self) -> int:
        return len(self._pending)

    @property
    def last_computed(self) -> int:
        """The last tick whose step ran (-1: none yet)."""
        return self._computed

    @property
    def max_attempts(self) -> int:
        """The most retries of a transfer still waiting for its acknowledgement (0: none)."""
        return max((p.attempt for p in self._pending.values()), default=0)

    def pending_jobs(self) -> list[int]:
        return [j.id for p in self._pending.values() for j in p.jobs]

    def pending_transfers(self) -> dict[int, tuple[int, list[int]]]:
        """transfer_id -> (receiver, job ids) of the transfers not yet acknowledged."""
        return {tid: (p.receiver, [j.id for j in p.jobs]) for tid, p in self._pending.items()}

    def has_applied(self, sender: int, transfer_id: int) -> bool:
        """Whether this agent applied (sender, transfer_id): its jobs are then in this queue."""
        floor, ids = self._applied.get(sender, (0, set()))
        return transfer_id < floor or transfer_id in ids

    # -- inputs ---------------------------------------------------------------------------

    def on_load(self, topic_agent: int, agent_id: int, tick: int, queue: float,
                productivity: float, stamp_ns: int) -> None:
        """A neighbour's LoadStamped; raises MeasurementRefused (and counts) if unusable."""
        reason = None
        if agent_id != topic_agent:
            reason = f'agent_id {agent_id} on the topic of agent {topic_agent}'
        elif topic_agent not in self._in_index:
            reason = f'agent {topic_agent} is not a neighbour in E_max'
        elif not (math.isfinite(queue) and queue >= 0):
            reason = f'queue_length {queue!r} is not a finite number >= 0'
        elif not (math.isfinite(productivity) and productivity > 0):
            reason = f'productivity {productivity!r} is not a finite number > 0'
        elif self.cfg.productivities:
            reason = self._check_productivity(topic_agent, productivity)
        if reason is not None:
            self.counters['measurements_refused'] += 1
            raise MeasurementRefused(reason)
        self._heard[topic_agent].append(_Measurement(tick, queue, productivity, stamp_ns))

    def _check_productivity(self, j: int, productivity: float) -> str | None:
        """Why a neighbour's claimed productivity is refused (None: it is not): the
        scenario's exactly, or with measured productivities within a factor
        ``productivity_tolerance`` of it."""
        p_s = self.cfg.productivities[j]
        if self.cfg.productivity_source != 'measured':
            if math.isclose(productivity, p_s, rel_tol=1e-9):
                return None
            return f"productivity {productivity!r} of agent {j} is not the scenario's {p_s!r}"
        tol = self.cfg.productivity_tolerance
        lo, hi = p_s / tol, p_s * tol
        if lo * (1 - 1e-9) <= productivity <= hi * (1 + 1e-9):
            return None
        return (f'productivity {productivity!r} of agent {j} is outside [{lo:.6g}, '
                f"{hi:.6g}] (the scenario's {p_s!r} within a factor {tol:g})")

    def neighbour_p(self, j: int) -> float | None:
        """What this agent takes as agent j's productivity: the scenario's (None: not
        known), or with measured productivities the last one heard from j, else the most j
        may claim (the scenario's times the tolerance: the caps stay upper bounds)."""
        if not self.cfg.productivities:
            return None
        if self.cfg.productivity_source != 'measured':
            return self.cfg.productivities[j]
        heard = self._heard.get(j)
        if heard:
            return heard[-1].productivity
        return self.cfg.productivities[j] * self.cfg.productivity_tolerance

    def on_topology(self, tick: int, sources: Iterable[int] | np.ndarray,
                    targets: Iterable[int] | np.ndarray) -> None:
        """The links open in ``tick`` (all of them): keep the in-links of this agent."""
        src = np.asarray(sources, dtype=np.int64)
        dst = np.asarray(targets, dtype=np.int64)
        self.on_open_links(tick, src[dst == self.id].tolist())

    def on_open_links(self, tick: int, sources: Iterable[int]) -> None:
        """The agents this agent hears over links open in ``tick``."""
        self._topology[tick] = set(sources) & self._in_set
        for old in [t for t in self._topology if t < tick - 4]:
            del self._topology[old]

    def on_request(self, requester: int, tick: int, work: float) -> bool:
        """A pull from an agent that hears this one; served in the next ``compute``."""
        if requester not in self._out or not (math.isfinite(work) and work > 0):
            return False
        key = (requester, tick)
        if key in self._seen_requests:
            return False
        self._seen_requests.add(key)
        self._requests.append((requester, tick, work))
        return True

    def on_transfer(self, sender: int, receiver: int, transfer_id: int, acked_below: int,
                    jobs: list[JobRecord], tick: int) -> Ack:
        """Apply a JobTransfer once; every copy is acknowledged."""
        work = sum(j.complexity for j in jobs)
        if receiver != self.id:
            return Ack(False, len(jobs), work, f'addressed to agent {receiver}')
        if self.cfg.mode != 'jobs':
            return Ack(False, len(jobs), work, 'this agent runs the fluid (paper) mode')
        floor, ids = self._applied.get(sender, (0, set()))
        if self.stopping and not (transfer_id < floor or transfer_id in ids):
            return Ack(False, len(jobs), work, 'agent stopping')  # the sender takes them back
        if sender not in self._in_index and sender not in self._out:
            self.counters['transfers_refused'] += 1
            return Ack(False, len(jobs), work, f'agent {sender} is not a neighbour in E_max')
        if any(not (math.isfinite(j.complexity) and j.complexity > 0) for j in jobs):
            self.counters['transfers_refused'] += 1
            return Ack(False, len(jobs), work, 'a job with a complexity that is not > 0')
        floor, ids = self._applied.get(sender, (0, set()))
        if transfer_id < floor or transfer_id in ids:
            self.counters['duplicates'] += 1
            return Ack(True, len(jobs), work, duplicate=True)
        ids.add(transfer_id)
        if acked_below > floor:
            floor = acked_below
            ids = {i for i in ids if i >= floor}
        self._applied[sender] = (floor, ids)
        if self._finished < tick:
            self._inbox.extend(jobs)
        else:
            self.queue.put_back(jobs, tick)
        self.counters['jobs_received'] += len(jobs)
        self.work['received'] += work
        return Ack(True, len(jobs), work)

    def on_ack(self, transfer_id: int, receiver: int, accepted: bool, tick: int) -> bool:
        """The receiver's answer: forget an accepted transfer, take back a refused one."""
        pending = self._pending.get(transfer_id)
        if pending is None or pending.receiver != receiver:
            return False
        del self._pending[transfer_id]
        if accepted:
            self.counters['jobs_sent'] += len(pending.jobs)
            self.work['sent'] += pending.work
        else:
            self.counters['transfers_refused'] += 1
            self.queue.put_back(pending.jobs, tick)
        return True

    def on_arrivals(self, batch_id: int, jobs: list[JobRecord]) -> bool:
        """New jobs from the job source; a batch id is applied once (True: it was new)."""
        if batch_id in self._batches:
            self.counters['duplicates'] += 1
            return False
        self._batches.add(batch_id)
        if self.cfg.mode == 'jobs':
            self.queue.add(jobs)
        else:
            self.fluid_q += sum(j.complexity for j in jobs)
        self.counters['jobs_arrived'] += len(jobs)
        self.work['arrived'] += sum(j.complexity for j in jobs)
        return True

    # -- real jobs (core.realjobs) ----------------------------------------------------------

    def submit(self, jobs: Sequence[tuple[str, float | None, bytes]], *, limits: Limits,
               default_cost: float, tick: int,
               now_ns: int) -> tuple[list[tuple[bool, int, str]], list[JobRecord]]:
        """A client's batch of (key, cost or None, payload): per job (accepted, id, reason)
        and the accepted jobs, queued at the tail."""
        answers: list[tuple[bool, int, str]] = []
        accepted: list[JobRecord] = []
        waiting = len(self.queue) + len(self._inbox)
        work = self.queue.work + sum(j.complexity for j in self._inbox)
        for key, cost, payload in jobs:
            c = default_cost if cost is None else cost
            reason = ('this agent runs the fluid (paper) mode' if self.cfg.mode != 'jobs' else
                      check_submission(key, c, len(payload), limits=limits,
                                       queued_jobs=waiting + len(accepted),
                                       queued_work=work, seen=key in self._keys,
                                       stopping=self.stopping))
            if reason:
                answers.append((False, 0, reason))
                self.counters['submissions_refused'] += 1
                continue
            job = JobRecord(job_id(self.id, self._next_seq), float(c), now_ns, tick, key, 0,
                            bytes(payload))
            self._next_seq += 1
            self._keys.add(key)
            accepted.append(job)
            work += job.complexity
            answers.append((True, job.id, ''))
        self.queue.add(accepted)
        self.counters['jobs_submitted'] += len(accepted)
        self.counters['jobs_arrived'] += len(accepted)
        self.work['arrived'] += sum(j.complexity for j in accepted)
        return answers, accepted

    def dispatch(self, count: int) -> list[JobRecord]:
        """Up to ``count`` waiting jobs from the head for the worker (an execution each);
        when the queue has fewer, jobs received this tick (the inbox, which joins the queue
        at the finish) go too: a worker does not wait for the finish to get them."""
        if count <= 0 or self.cfg.executor != 'action':
            return []
        taken = self.queue.pop_head(count)
        if len(taken) < count and self._inbox:
            more = count - len(taken)
            taken += self._inbox[:more]
            del self._inbox[:more]
        jobs = [j._replace(attempts=j.attempts + 1) for j in taken]
        for j in jobs:
            self._running[j.id] = (j, self._tick_now)
        self.counters['jobs_dispatched'] += len(jobs)
        return jobs

    def on_outcome(self, job: int, ended: EndedJob | None) -> str:
        """The worker's outcome of a running job ('ended'), or None for a lost execution
        (the worker died or refused the goal): the job waits again ('requeued') or, after
        ``max_attempts`` executions, fails ('ended'). 'unknown' for a job not running here."""
        entry = self._running.pop(job, None)
        if entry is None:
            return 'unknown'
        record = entry[0]
        if ended is not None:
            self._ended.append(ended._replace(job=record))
            if self.estimator is not None and ended.status == 0 and ended.started_ns:
                run_ticks = (ended.finished_ns - ended.started_ns) / 1e9 / self.cfg.tick_period
                self.estimator.observe(self._tick_now, record.complexity, run_ticks)
            return 'ended'
        return self._requeue(record, self._tick_now)

    def take_ended(self) -> list[EndedJob]:
        """The real jobs ended since the last finish, now (after the run's last tick, when
        no finish comes to report them)."""
        ended, self._ended = self._ended, []
        self.counters['jobs_completed'] += len(ended)
        self.work['completed'] += sum(e.job.complexity for e in ended)
        return ended

    def _requeue(self, job: JobRecord, tick: int) -> str:
        if job.attempts >= self.cfg.max_attempts:
            self._ended.append(EndedJob(job, 1, f'worker lost {job.attempts} times (at most '
                                        f'{self.cfg.max_attempts} executions)'))
            self.counters['jobs_failed'] += 1
            return 'ended'
        self.queue.put_back([job], tick)
        self.counters['jobs_requeued'] += 1
        return 'requeued'

    def handoff(self, t: int, targets: Sequence[int], out: TickActions) -> int:
        """A planned shutdown (``stopping``): every waiting job to ``targets`` (shares of
        the work in proportion to their productivities), as transfers with acknowledgements;
        a refused one comes back and goes again at the next call. Returns the jobs sent."""
        self._merge_inbox(t)
        if not targets or self.cfg.mode != 'jobs':
            return 0
        keep_head = False  # a job in the simulated service moves too (its work restarts)
        weights = [self.neighbour_p(j) or 1.0 for j in targets]
        sent = 0
        total = self.queue.work - (self.queue.head_remaining if keep_head else 0.0)
        for k, (j, w) in enumerate(zip(targets, weights)):
            share = math.inf if k == len(targets) - 1 else total * w / sum(weights)
            jobs = self.queue.take_waiting(share, keep_head)
            if not jobs:
                continue
            tid = self._next_tid
            self._next_tid += 1
            self._pending[tid] = _Pending(j, jobs, t, 0, t)
            self.counters['transfers_sent'] += 1
            out.transfers.append(OutTransfer(tid, j, t, 0, self.acked_below, tuple(jobs)))
            sent += len(jobs)
        return sent

    @property
    def drained(self) -> bool:
        """Nothing left here: no waiting job, no unacknowledged transfer, nothing on the
        worker (a planned shutdown may end)."""
        return not (len(self.queue) or self._inbox or self._pending or self._running)

    # -- the tick ---------------------------------------------------------------------------

    def publish_state(self, t: int) -> float:
        """Phase 1: the queue this agent reports for tick t (also its own measurement)."""
        self._tick_now = t
        self._own_snapshot = self.queue_length
        self._own_recent.append(self._own_snapshot)
        return self._own_snapshot

    def _open_links(self, t: int) -> set[int]:
        if t in self._topology:
            return self._topology[t]
        self.counters['topology_missing'] += 1
        return set(self._fixed_open)

    def _measure(self, j: int, t: int) -> tuple[_Measurement, int] | None:
        """The measurement of j used in tick t, with its delay; None if none is fresh enough."""
        heard = self._heard[j]
        if not heard:
            return None
        pk = self.cfg.in_delay[self._in_index[j]]
        d = int(self.rng.choice(len(pk), p=pk)) if len(pk) > 1 else 0
        # a delay back before tick 0 finds the load of tick 0: as in the models, x_t = x_0
        # for t < 0 (docs/theory.md)
        for m in reversed(heard):
            if m.tick <= max(t - d, 0):
                delay = t - m.tick
                if delay > self.cfg.max_delay:
                    break
                return m, delay
        self.counters['measurements_stale'] += 1
        return None

    def tune(self, change: Tuning) -> bool:
        """Take a run-wide change, to apply from its tick on (once per sequence number);
        False for one applied or waiting already (transient local brings them again)."""
        if change.sequence in self._tunings or change.sequence in self.tunings_applied:
            return False
        if change.step_size is not None and not (math.isfinite(change.step_size) and
                                                 change.step_size > 0):
            raise ValueError(f'tuning {change.sequence}: step_size {change.step_size!r} is '
                             'not a finite number > 0')
        for key in ('fault_drop', 'fault_duplicate'):
            value = getattr(change, key)
            if value is not None and not 0.0 <= value < 1.0:
                raise ValueError(f'tuning {change.sequence}: {key} {value!r} is not in [0, 1)')
        self._tunings[change.sequence] = change
        return True

    def _apply_tunings(self, t: int) -> None:
        """The changes whose tick came, in the order of their sequence numbers."""
        for seq in sorted(k for k, c in self._tunings.items() if c.from_tick <= t):
            c = self._tunings.pop(seq)
            if c.from_tick <= self._computed:
                self.tunings_late.append(seq)  # heard after its tick: applied now
            if c.step_size is not None:
                self.cfg = replace(self.cfg, step_kind='constant', alpha=float(c.step_size))
            if c.redistribution is not None:
                self.cfg = replace(self.cfg, redistribution=bool(c.redistribution))
            for key in ('fault_drop', 'fault_duplicate'):
                value = getattr(c, key)
                if value is not None:
                    self.faults[key] = float(value)
            self.tunings_applied.append(seq)

    def compute(self, t: int) -> TickActions:
        """Both steps of tick t at once (``step`` then ``finish``): the pulls it serves are
        those heard before, as when its neighbours' requests come after its finish."""
        out = self.step(t)
        self.finish(t, out)
        return out

    def step(self, t: int) -> TickActions:
        """Phase 2 of tick t: the protocol step from what it measured. Its pulls
        (``requests``) leave now; its pushes (``pushes``) take their jobs in ``finish``,
        so an agent stopped between the two phases has lost nothing."""
        if self._tunings:
            self._apply_tunings(t)
        self._computed = t
        cfg = self.cfg
        out = TickActions(step_size=cfg.step_at(t))
        used: list[tuple[int, _Measurement]] = []
        for j in sorted(self._open_links(t)):
            got = self._measure(j, t)
            if got is None:
                continue
            m, delay = got
            used.append((j, m))
            out.delays[j] = delay
        self.counters['measurements_used'] += len(used)
        own = self._own_snapshot + protocol.noise(self.rng, cfg.noise, cfg.sigma_own, ())
        y_own = own / self.p
        if used and cfg.redistribution and not self.stopping and cfg.balancing == 'steal':
            self._steal(t, used, out)
        elif used and cfg.redistribution and not self.stopping:
            p_nb = np.array([m.productivity for _, m in used])
            q_nb = np.array([m.queue for _, m in used])
            q_nb = q_nb + protocol.noise(self.rng, cfg.noise, cfg.sigma_neighbor, len(used))
            b = protocol.edge_weights(cfg.weights, p_nb, self.p)
            if cfg.mode == 'jobs':
                flows = protocol.link_flows(out.step_size, self.p, b, q_nb / p_nb, y_own)
                out.control = float(flows.sum())
                for (j, _), f in zip(used, flows):
                    if f > 0:
                        out.requests.append((j, float(f)))
                    elif f < 0:
                        out.pushes.append((j, -float(f)))
            else:
                u = protocol.local_voting(out.step_size, b, q_nb / p_nb, y_own)
                out.control = self.p * u
                q = self.fluid_q + out.control
                if q < 0:
                    self.counters['work_clipped'] += 1
                self.fluid_q = max(q, 0.0)
        return out

    def _steal(self, t: int, used: list[tuple[int, _Measurement]], out: TickActions) -> None:
        """Work stealing in the step of tick t: with less than ``STEAL_LOOKAHEAD`` ticks of
        work left (waiting, received and running), one pull from the in-neighbour with the
        largest measured queue q_j, for (q_j - q_i) / 2 when q_j exceeds q_i by more than
        the noise (4 sigma); one outstanding at a time, again after ``retry_ticks`` ticks
        in which no job came."""
        cfg = self.cfg
        if cfg.mode != 'jobs':
            return
        if self._steal_tick is not None:
            if self.counters['jobs_received'] > self._steal_received:
                self._steal_tick = None  # answered
            elif t - self._steal_tick < cfg.retry_ticks:
                return
        own = self.queue_length
        if own >= STEAL_LOOKAHEAD * self.p:
            return
        q_nb = np.array([m.queue for _, m in used])
        q_nb = q_nb + protocol.noise(self.rng, cfg.noise, cfg.sigma_neighbor, len(used))
        k = int(np.argmax(q_nb))
        if q_nb[k] - own <= 4 * cfg.sigma_neighbor:
            return
        out.control = float(q_nb[k] - own) / 2
        out.requests.append((used[k][0], out.control))
        self._steal_tick, self._steal_received = t, self.counters['jobs_received']

    def finish(self, t: int, out: TickActions) -> TickActions:
        """Phase 3 of tick t: serve the pulls heard (this tick's, from the neighbours'
        ``step``), resend what is unacknowledged, serve the queue. Adds to ``out``."""
        cfg = self.cfg
        for receiver, work in out.pushes:
            self._push(receiver, work, t, out)
        for requester, tick, work in self._requests:
            if tick < t - cfg.max_delay - 2:
                continue  # a stale pull (a restarted agent hears the requesters' history)
            cap = self._request_cap(requester, out.step_size)
            if work > cap:
                self.counters['requests_capped'] += 1
                work = cap
            if cfg.mode == 'jobs' and self._push(requester, work, t, out,
                                                 round_up=cfg.balancing == 'steal'):
                self.counters['requests_served'] += 1
        self._requests.clear()
        self._seen_requests = {k for k in self._seen_requests if k[1] >= t - 4}
        out.transfers.extend(self._retries(t))
        self._merge_inbox(t)
        self._serve(out)
        if self.estimator is not None:
            self.p = self.estimator.tick(t)  # the next tick's loads and step use it
        self._finished = t
        return out

    def _merge_inbox(self, t: int) -> None:
        if self._inbox:
            self.queue.put_back(self._inbox, t)
            self._inbox = []

    def _request_cap(self, requester: int, step: float) -> float:
        """The most a pull from ``requester`` can ask under the protocol: its flow
        alpha p_i b_ij (y_j - y_i) is at most alpha p_i b_ij y_j, with y_j what it may have
        measured of this agent (its largest recent queue, plus noise at 4 sigma)."""
        q = max(self._own_recent, default=self._own_snapshot)
        if self.cfg.balancing == 'steal':  # a steal asks at most half of what it measured
            return (q + 4 * self.cfg.sigma_neighbor) / 2
        p_i = self.neighbour_p(requester)
        if p_i is None:
            return math.inf
        b = float(protocol.edge_weights(self.cfg.weights, self.p, p_i))
        return step * p_i * b * (q + 4 * self.cfg.sigma_neighbor) / self.p

    def _push(self, receiver: int, work: float, t: int, out: TickActions, *,
              round_up: bool = False) -> bool:
        # only the jobs mode moves work between agents (the fluid mode changes q_i alone);
        # ``round_up`` (a steal): the job that does not fit goes too, so at least one moves
        jobs = self.queue.take(work, t, 0.0 if round_up else float(self.rng.random()))
        if not jobs:
            return False
        tid = self._next_tid
        self._next_tid += 1
        self._pending[tid] = _Pending(receiver, jobs, t, 0, t)
        self.counters['transfers_sent'] += 1
        out.transfers.append(OutTransfer(tid, receiver, t, 0, self.acked_below, tuple(jobs)))
        return True

    @property
    def acked_below(self) -> int:
        return min(self._pending) if self._pending else self._next_tid

    def _retries(self, t: int) -> list[OutTransfer]:
        again = []
        for tid, p in self._pending.items():
            if t - p.last_sent >= self.cfg.retry_ticks and p.tick < t:
                p.attempt += 1
                p.last_sent = t
                self.counters['transfers_retried'] += 1
                again.append(OutTransfer(tid, p.receiver, p.tick, p.attempt, self.acked_below,
                                         tuple(p.jobs)))
        return again

    def _serve(self, out: TickActions) -> None:
        if self.cfg.mode == 'jobs' and self.cfg.executor == 'action':
            ended, self._ended = self._ended, []  # served by the worker, as results came
            out.completed = [e.job.id for e in ended]
            out.results = ended
            self.counters['jobs_completed'] += len(ended)
            self.work['completed'] += sum(e.job.complexity for e in ended)
        elif self.cfg.mode == 'jobs':
            records: list[JobRecord] = []
            done, served = self.queue.serve(self.p, records)
            out.completed = done
            out.results = [EndedJob(j, 0, worker='simulated', exit_code=0) for j in records
                           if j.key]
            self.counters['jobs_completed'] += len(done)
            self.work['completed'] += served
        else:
            served = min(self.fluid_q, self.p)
            self.fluid_q -= served
            self.work['completed'] += served

"""A recorded run read back from its bag: arrays per tick and agent, the scenario.

Besides the per-tick arrays, a run holds what its bag says about run-wide changes: the
``RunTuning`` messages of ``lb/tuning`` (``Run.tunings``: one :class:`Tuning` per sequence,
sorted by ``from_tick``) and the ``NodeParameters`` of ``lb/parameters``
(``Run.parameters``: node -> the newest parameters file text; ``Run.initial_parameters``:
the first). A bag without these topics (recorded before they existed) has none of them and
loads exactly as before.

Real jobs (submitted by clients, run by workers; ``lb_consensus.core.realjobs``): the
accepted copies of ``lb/agent_<i>/submitted`` (JobArrivals) enter ``Run.arrived_jobs`` as
arrivals do (no ArrivalAck: the agent's acceptance applies them); the id lists of
``lb/agent_<i>/started`` and ``lb/agent_<i>/requeued`` (JobsCompleted-typed: they are not
completions) and the JobResults of ``lb/results`` are kept in ``Run.real``
(:class:`RealRecords`; None for a bag without any message on these topics). A real job's id
has ``realjobs.REAL_BIT`` set (:func:`real_ids` tells them apart); ids are int64 here (a
uint64 id beyond it, which no agent makes, wraps; :func:`job_name` prints it as sent).
"""


from __future__ import annotations

from array import array
import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, NamedTuple, TypedDict

import numpy as np
import yaml

from lb_consensus import bags
from lb_consensus.core import workload
from lb_consensus.core.realjobs import REAL_BIT
from lb_consensus.core.scenario import MODES, parse_scenario, Scenario, ScenarioError

__all__ = ['AnalysisError', 'ArrivedJobs', 'Run', 'LOAD_FIELDS', 'MIN_LINK_SAMPLES',
           'RealRecords', 'Tuning', 'job_name', 'load_run', 'real_ids']

PKG = bags.INTERFACE_PACKAGE + '/msg/'

# LoadStamped fields kept per agent and tick (float64 arrays (T, n), NaN where missing)
LOAD_FIELDS = ('queue_length', 'productivity', 'load', 'jobs_queued', 'jobs_arrived',
               'jobs_completed', 'jobs_sent', 'jobs_received', 'work_completed', 'work_sent',
               'work_received', 'transfers_pending', 'work_pending', 'step_size', 'control')

# per-link samples below this give no per-link delay override in the estimated scenario
MIN_LINK_SAMPLES = 20


class AnalysisError(Exception):
    """A bag cannot be analysed; the message is one line naming the bag and what is missing."""


_U64 = (1 << 64) - 1


def _i64(v: int) -> int:
    """A uint64 id as the int64 the run's arrays hold (one beyond 2^63 - 1 wraps)."""
    v = int(v)
    return v - (1 << 64) if v >= 1 << 63 else v


def job_name(job: int) -> str:
    """A job id as the agents and lb-submit print it (the uint64)."""
    return str(int(job) & _U64)


def real_ids(ids: np.ndarray) -> np.ndarray:
    """Per job id (int64 array): a real job's (``realjobs.REAL_BIT`` set)."""
    return (np.asarray(ids, dtype=np.int64) & REAL_BIT) != 0


# -- the run --------------------------------------------------------------------------------

class ArrivedJobs(TypedDict):
    """Every job that arrived: the initial ones (jobs mode), then those of applied batches."""

    id: np.ndarray             # (J,) int64
    agent: np.ndarray          # (J,) int64 the agent it arrived at
    complexity: np.ndarray     # (J,) float64
    tick: np.ndarray           # (J,) int64 arrival tick
    acks_inferred: np.ndarray  # rows of Run.arrivals applied without an ArrivalAck in the bag
    initial: np.ndarray        # (J,) bool: an initial job


class Tuning(TypedDict):
    """A RunTuning of the bag: a run-wide change from ``from_tick`` on (None: unchanged)."""

    sequence: int  # 1, 2, ... per run (a copy of a sequence the recorder got twice is dropped)
    from_tick: int  # the first tick whose step uses the new values
    step_size: float | None  # the new constant step alpha; None: unchanged (or not valid)
    redistribution: bool | None  # the protocol on (True) or off (False); None: unchanged
    fault_drop: float | None  # the new injected loss probability; None: unchanged
    fault_duplicate: float | None  # the new injected duplication probability; None: unchanged
    requested_by: str  # who asked (a parameter client's node, or 'run_coordinator')
    stamp_ns: int  # its header.stamp (ns)


@dataclass
class RealRecords:
    """The real jobs' messages of a bag; job ids as int64.

    ``submitted``: per accepted copy (the first message of each (agent, batch_id)): agent,
    batch_id, tick, stamp_ns (the acceptance: the job's submitted stamp), id, complexity,
    attempts; ``keys`` the client keys by row. ``started`` / ``requeued``: agent, tick, id,
    stamp_ns per job id of each message (a copy the recorder got twice is kept once).
    ``results``: per execution's JobResult (its copies once): id, agent, status, attempts,
    exit_code, stamp_ns, submitted_ns, started_ns, finished_ns, cost, measured_cost,
    output_bytes; ``result_keys``, ``workers``, ``reasons`` by row.
    """

    submitted: dict[str, np.ndarray]
    keys: list[str]
    started: dict[str, np.ndarray]
    requeued: dict[str, np.ndarray]
    results: dict[str, np.ndarray]
    result_keys: list[str]
    workers: list[str]
    reasons: list[str]


@dataclass
class Run:
    """A recorded run as numpy arrays (see the module docstring)."""

    path: Path
    scenario: Scenario          # as in the bag, with protocol.mode set to the run's mode
    mode: str
    tick_period: float
    start_ns: int
    ticks: int                  # T: 1 + the largest tick of a LoadStamped
    n: int
    loads: dict[str, np.ndarray]  # LOAD_FIELDS -> (T, n) float64, NaN where missing
    present: np.ndarray         # (T, n) bool
    stamp_ns: np.ndarray        # (T, n) int64 header.stamp (0: missing)
    recv_ns: np.ndarray         # (T, n) int64 bag (receive) timestamp (0: missing)
    duplicate_loads: int
    topo_present: np.ndarray    # (T,) bool: a TopologyUpdate for the tick is in the bag
    topo_tick: np.ndarray       # (L,) int64 per open link
    topo_src: np.ndarray
    topo_dst: np.ndarray
    arrivals: dict[str, np.ndarray]   # batch_id, target, tick; jobs: batch, id, complexity
    arrival_acks: dict[str, np.ndarray]  # batch_id, agent, tick, stamp_ns, job_count
    transfers: dict[str, np.ndarray]  # first copy of each (sender, transfer_id)
    transfer_jobs: dict[str, np.ndarray]  # transfer (row in transfers), id, complexity
    acks: dict[str, np.ndarray]       # every TransferAck
    completions: dict[str, np.ndarray]  # agent, tick, id, stamp_ns
    delays: dict[str, np.ndarray]     # agent, tick, neighbor, delay
    control_count: int
    message_count: int
    topics: dict[str, int]
    warnings: list[str] = field(default_factory=list)
    reindexed: str = ''
    tunings: tuple[Tuning, ...] = ()  # the RunTunings, by from_tick then sequence
    parameters: dict[str, str] = field(default_factory=dict)  # node -> newest parameters_yaml
    initial_parameters: dict[str, str] = field(default_factory=dict)  # node -> the first one
    real: RealRecords | None = None  # the real jobs' messages (None: the bag has none)

    @property
    def missing_ticks(self) -> int:
        return int((~self.present).sum())

    @property
    def missing_per_agent(self) -> list[int]:
        return [int(v) for v in (~self.present).sum(axis=0)]

    @cached_property
    def arrived_jobs(self) -> ArrivedJobs:
        """Every job that arrived (computed once: the metrics and the ledger both use it)."""
        return _arrived_jobs(self)

    def filled(self, name: str) -> np.ndarray:
        """A LoadStamped field with missing ticks filled by the agent's previous value."""
        return _ffill(self.loads[name])


def _ffill(a: np.ndarray) -> np.ndarray:
    """Forward fill NaN along axis 0 (leading NaN are filled backwards from the first value)."""
    a = np.array(a, dtype=float)
    if a.size == 0:
        return a
    ok = ~np.isnan(a)
    idx = np.where(ok, np.arange(a.shape[0])[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    out = a[idx, np.arange(a.shape[1])[None, :]]
    first = np.argmax(ok, axis=0)
    for j in np.flatnonzero(np.isnan(out[0])):
        if ok[:, j].any():
            out[:first[j], j] = a[first[j], j]
    return out


def _arrays(spec: dict[str, str]) -> dict[str, array]:
    return {k: array(t) for k, t in spec.items()}


def _np(buf: dict[str, array]) -> dict[str, np.ndarray]:
    return {k: np.frombuffer(v, dtype=np.int64 if v.typecode == 'q' else
                             np.float64 if v.typecode == 'd' else np.uint8).copy()
            if len(v) else np.zeros(0, dtype=np.int64 if v.typecode == 'q' else
                                    np.float64 if v.typecode == 'd' else np.uint8)
            for k, v in buf.items()}


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _reader_path(path: Path) -> tuple[Path, str, list[str]]:
    """Checks that name the bag's fault in one line; repairs an unclosed bag (reindex)."""
    warnings: list[str] = []
    note = ''
    try:
        complete = bags.is_complete(path)
    except bags.BagError as err:
        raise AnalysisError(str(err)) from None
    if not complete:
        try:
            rep = bags.reindex(path)
        except bags.BagError as err:
            raise AnalysisError(f'{path}: bag was not closed and cannot be repaired: {err}') \
                from None
        note = (f'bag was not closed (recorder killed?): reindexed, kept {rep.messages} '
                f'messages in {rep.chunks} chunks, dropped {rep.dropped_bytes} bytes'
                + (f' ({rep.reason})' if rep.reason else ''))
        warnings.append(note)
        if rep.messages == 0:
            raise AnalysisError(f'{path}: bag was not closed and holds no complete chunk '
                                '(nothing to analyse)')
    return path, note, warnings


def load_run(path: str | Path) -> Run:
    """Read a bag into a :class:`Run`; AnalysisError (one line) if it cannot be analysed."""
    path, note, warnings = _reader_path(Path(path))
    info = _bag_info(path)
    lb_topics = _lb_topics(path, info)
    kinds = {t: i.msgtype[len(PKG):] for t, i in lb_topics.items()}
    dec = _read_messages(path, kinds)
    scenario = _scenario(path, info, dec.control, warnings)
    n = scenario.n
    grid = _load_grid(path, dec.release_loads(), n, warnings)
    T = grid.ticks
    topo_present = _topology_ticks(dec.topo_ticks, T, warnings)
    tick_period, start_ns = _clock(dec.control, grid)
    _topic_warnings(kinds, scenario.protocol.mode, warnings)
    topo = _np(dec.topo)
    return Run(
        path=path, scenario=scenario, mode=scenario.protocol.mode,
        tick_period=float(tick_period), start_ns=int(start_ns), ticks=T, n=n,
        loads=grid.loads, present=grid.present, stamp_ns=grid.stamp_ns, recv_ns=grid.recv_ns,
        duplicate_loads=grid.duplicates, topo_present=topo_present, topo_tick=topo['tick'],
        topo_src=topo['src'], topo_dst=topo['dst'],
        arrivals={**_np(dec.batches), **{f'job_{k}': v for k, v in _np(dec.batch_jobs).items()}},
        arrival_acks=_np(dec.arrival_acks), transfers=_np(dec.transfers),
        transfer_jobs=_np(dec.transfer_jobs), acks=_np(dec.acks),
        completions=_np(dec.completions), delays=_np(dec.delays),
        control_count=dec.control_count, message_count=dec.count,
        topics={t: i.count for t, i in lb_topics.items()}, warnings=warnings, reindexed=note,
        tunings=_tunings(dec, T, warnings), parameters=dict(dec.parameters),
        initial_parameters=dict(dec.initial_parameters), real=dec.real_records())


def _bag_info(path: Path) -> bags.BagInfo:
    try:
        return bags.bag_info(path)
    except bags.BagError as err:
        raise AnalysisError(str(err)) from None


def _lb_topics(path: Path, info: bags.BagInfo) -> dict[str, bags.TopicInfo]:
    """The lb/ topics of lb_consensus_msgs types, of one run (one namespace: /lb/... or
    /<namespace>/lb/...); AnalysisError without a LoadStamped one or with several runs."""
    lb_topics = {t: i for t, i in info.topics.items()
                 if _run_namespace(t) is not None and i.msgtype.startswith(PKG)}
    if not lb_topics:
        names = ', '.join(sorted(info.topics)[:5]) or 'none'
        raise AnalysisError(f'{path}: not an lb_consensus bag: no lb/ topic of '
                            f'{bags.INTERFACE_PACKAGE} (topics: {names})')
    spaces = sorted({_run_namespace(t) or '/' for t in lb_topics})
    if len(spaces) > 1:
        raise AnalysisError(f'{path}: the bag holds the lb/ topics of several runs (namespaces '
                            f'{", ".join(spaces)}); record one run per bag')
    if not any(i.msgtype == PKG + 'LoadStamped' for i in lb_topics.values()):
        raise AnalysisError(f'{path}: no LoadStamped topic (lb/agent_<i>/load): nothing to '
                            'analyse')
    return lb_topics


def _run_namespace(topic: str) -> str | None:
    """'' for /lb/..., '/ns' for /ns/lb/..., None for a topic that is not a run's."""
    head, sep, _ = ('/' + topic.lstrip('/')).partition('/lb/')
    return head if sep else None


# -- reading the bag: one decoder per message kind ------------------------------------------

class _Control(NamedTuple):
    """The first RunControl of the bag."""

    scenario_yaml: str
    scenario_name: str
    mode: str
    tick_period: float
    ticks: int
    start_ns: int


# a RunTuning as sent: sequence, from_tick, step_size, redistribution, fault_drop,
# fault_duplicate, requested_by, stamp_ns
_RawTuning = tuple[int, int, float, int, float, float, str, int]


class _Decoder:
    """The bag's messages reduced to numbers in ``array.array`` buffers (no message is kept).

    One method per message kind (:data:`_DECODERS`); copies a recorder received twice (the
    topology every host draws, a restarted agent's last completions, a resent transfer or
    arrival batch) are kept once.
    """

    def __init__(self) -> None:
        self.loads = _arrays({'agent': 'q', 'tick': 'q', 'stamp': 'q', 'recv': 'q',
                              **{f: 'd' for f in LOAD_FIELDS}})
        self.topo = _arrays({'tick': 'q', 'src': 'q', 'dst': 'q'})
        self.topo_ticks = array('q')
        self.batches = _arrays({'batch_id': 'q', 'target': 'q', 'tick': 'q'})
        self.batch_jobs = _arrays({'batch': 'q', 'id': 'q', 'complexity': 'd',
                                   'arrival_tick': 'q'})
        self.arrival_acks = _arrays({'batch_id': 'q', 'agent': 'q', 'tick': 'q',
                                     'stamp_ns': 'q', 'job_count': 'q'})
        self.transfers = _arrays({'sender': 'q', 'transfer_id': 'q', 'receiver': 'q',
                                  'tick': 'q', 'recv_ns': 'q', 'copies': 'q'})
        self.transfer_jobs = _arrays({'transfer': 'q', 'id': 'q', 'complexity': 'd'})
        self.acks = _arrays({'sender': 'q', 'transfer_id': 'q', 'receiver': 'q', 'tick': 'q',
                             'accepted': 'q', 'job_count': 'q', 'work': 'd', 'stamp_ns': 'q'})
        self.completions = _arrays({'agent': 'q', 'tick': 'q', 'id': 'q', 'stamp_ns': 'q'})
        self.delays = _arrays({'agent': 'q', 'tick': 'q', 'neighbor': 'q', 'delay': 'q'})
        self.control: _Control | None = None
        self.control_count = 0
        # RunTuning per sequence (the first copy): (sequence, from_tick, step_size,
        # redistribution, fault_drop, fault_duplicate, requested_by, stamp_ns) as sent
        self.tunings: dict[int, _RawTuning] = {}
        self.tuning_conflicts = 0  # copies of a sequence with another from_tick
        self.parameters: dict[str, str] = {}  # node -> newest parameters_yaml
        self.initial_parameters: dict[str, str] = {}  # node -> first parameters_yaml
        self.count = 0          # every message read, duplicates included
        self._load_append = [self.loads[f].append for f in LOAD_FIELDS]
        self._seen_batches: set[int] = set()
        self._seen_topo: set[int] = set()  # every host's topology manager draws the same links
        # a restarted agent resends its last completions: (agent, tick, the ids' digest); a
        # real job ends as its result arrives, so one agent may send several in one tick
        self._seen_done: set[tuple[int, int, int]] = set()
        self._seen_transfers: dict[tuple[int, int], int] = {}
        # real jobs: accepted copies, started / requeued ids, results (RealRecords)
        self.submitted = _arrays({'agent': 'q', 'batch_id': 'q', 'tick': 'q', 'stamp_ns': 'q',
                                  'id': 'q', 'complexity': 'd', 'attempts': 'q'})
        self.submitted_keys: list[str] = []
        self.started = _arrays({'agent': 'q', 'tick': 'q', 'id': 'q', 'stamp_ns': 'q'})
        self.requeued = _arrays({'agent': 'q', 'tick': 'q', 'id': 'q', 'stamp_ns': 'q'})
        self.results = _arrays({'id': 'q', 'agent': 'q', 'status': 'q', 'attempts': 'q',
                                'exit_code': 'q', 'stamp_ns': 'q', 'submitted_ns': 'q',
                                'started_ns': 'q', 'finished_ns': 'q', 'cost': 'd',
                                'measured_cost': 'd', 'output_bytes': 'q'})
        self.result_text: dict[str, list[str]] = {'key': [], 'worker': [], 'reason': []}
        self.real_messages = 0  # messages on the real jobs' topics (copies included)
        self._seen_submitted: set[tuple[int, int]] = set()  # (agent, batch_id)
        self._seen_real: set[tuple[int, int, int, int]] = set()  # (started?, agent, tick, ids)
        self._seen_results: set[tuple[int, int, int, int]] = set()  # id, agent, attempts,
        # status: one execution's result

    def read(self, path: Path, kinds: dict[str, str]) -> None:
        """Every message of the topics ``kinds`` (topic -> message kind) through its decoder."""
        decoders = {topic: _decoder_of(topic, kind) for topic, kind in kinds.items()}
        for item in bags.iter_messages(path, topics=list(kinds)):
            self.count += 1
            decode = decoders[item.topic]
            if decode is not None:
                decode(self, item.msg, item.timestamp)

    def release_loads(self) -> dict[str, np.ndarray]:
        """The LoadStamped columns as numpy arrays; the buffers are freed."""
        out = _np(self.loads)
        self.loads = {}
        self._load_append = []
        return out

    def load_stamped(self, m: Any, timestamp: int) -> None:
        ls = self.loads
        ls['agent'].append(m.agent_id)
        ls['tick'].append(m.tick)
        ls['stamp'].append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
        ls['recv'].append(timestamp)
        for app, v in zip(self._load_append, (
                m.queue_length, m.productivity, m.load, m.jobs_queued, m.jobs_arrived,
                m.jobs_completed, m.jobs_sent, m.jobs_received, m.work_completed,
                m.work_sent, m.work_received, m.transfers_pending, m.work_pending,
                m.step_size, m.control)):
            app(v)

    def link_delay(self, m: Any, timestamp: int) -> None:
        dl = self.delays
        k = len(m.neighbors)
        dl['agent'].extend([m.agent_id] * k)
        dl['tick'].extend([m.tick] * k)
        dl['neighbor'].extend(np.asarray(m.neighbors, dtype=np.int64).tolist())
        dl['delay'].extend(np.asarray(m.delay_ticks, dtype=np.int64).tolist())

    def topology_update(self, m: Any, timestamp: int) -> None:
        if m.tick in self._seen_topo:
            return
        self._seen_topo.add(int(m.tick))
        topo = self.topo
        k = len(m.source_agents)
        self.topo_ticks.append(m.tick)
        topo['tick'].extend([m.tick] * k)
        topo['src'].extend(np.asarray(m.source_agents, dtype=np.int64).tolist())
        topo['dst'].extend(np.asarray(m.target_agents, dtype=np.int64).tolist())

    def jobs_completed(self, m: Any, timestamp: int) -> None:
        key = (int(m.agent_id), int(m.tick), _digest(m.job_ids))
        if key in self._seen_done:
            return
        self._seen_done.add(key)
        done = self.completions
        ids = np.asarray(m.job_ids, dtype=np.uint64).astype(np.int64).tolist()
        k = len(ids)
        done['agent'].extend([m.agent_id] * k)
        done['tick'].extend([m.tick] * k)
        done['id'].extend(ids)
        done['stamp_ns'].extend([_stamp(m.header)] * k)

    def job_transfer(self, m: Any, timestamp: int) -> None:
        tr, tr_j = self.transfers, self.transfer_jobs
        key = (int(m.sender), int(m.transfer_id))
        row = self._seen_transfers.get(key)
        if row is not None:
            tr['copies'][row] += 1
            return
        row = self._seen_transfers[key] = len(tr['sender'])
        tr['sender'].append(m.sender)
        tr['transfer_id'].append(m.transfer_id)
        tr['receiver'].append(m.receiver)
        tr['tick'].append(m.tick)
        tr['recv_ns'].append(timestamp)
        tr['copies'].append(1)
        for j in m.jobs:
            tr_j['transfer'].append(row)
            tr_j['id'].append(_i64(j.id))
            tr_j['complexity'].append(j.complexity)

    def transfer_ack(self, m: Any, timestamp: int) -> None:
        for name, v in (('sender', m.sender), ('transfer_id', m.transfer_id),
                        ('receiver', m.receiver), ('tick', m.tick),
                        ('accepted', int(bool(m.accepted))), ('job_count', m.job_count),
                        ('work', m.work), ('stamp_ns', _stamp(m.header))):
            self.acks[name].append(v)

    def job_arrivals(self, m: Any, timestamp: int) -> None:
        if m.batch_id in self._seen_batches:
            return
        self._seen_batches.add(int(m.batch_id))
        arr_b, arr_j = self.batches, self.batch_jobs
        row = len(arr_b['batch_id'])
        arr_b['batch_id'].append(m.batch_id)
        arr_b['target'].append(m.target_agent)
        arr_b['tick'].append(m.tick)
        for j in m.jobs:
            arr_j['batch'].append(row)
            arr_j['id'].append(_i64(j.id))
            arr_j['complexity'].append(j.complexity)
            arr_j['arrival_tick'].append(j.arrival_tick)

    def arrival_ack(self, m: Any, timestamp: int) -> None:
        for name, v in (('batch_id', m.batch_id), ('agent', m.agent_id),
                        ('tick', m.tick), ('stamp_ns', _stamp(m.header)),
                        ('job_count', m.job_count)):
            self.arrival_acks[name].append(v)

    def job_submitted(self, m: Any, timestamp: int) -> None:
        """A JobArrivals on lb/agent_<i>/submitted: the copies agent i accepted."""
        self.real_messages += 1
        key = (int(m.target_agent), int(m.batch_id))
        if key in self._seen_submitted:
            return
        self._seen_submitted.add(key)
        sub, stamp = self.submitted, _stamp(m.header)
        for j in m.jobs:
            for name, v in (('agent', m.target_agent), ('batch_id', m.batch_id),
                            ('tick', m.tick), ('stamp_ns', stamp), ('id', _i64(j.id)),
                            ('complexity', j.complexity), ('attempts', j.attempts)):
                sub[name].append(v)
            self.submitted_keys.append(str(j.key))

    def _id_list(self, m: Any, started: bool) -> None:
        self.real_messages += 1
        key = (int(started), int(m.agent_id), int(m.tick), _digest(m.job_ids))
        if key in self._seen_real:
            return
        self._seen_real.add(key)
        out = self.started if started else self.requeued
        ids = np.asarray(m.job_ids, dtype=np.uint64).astype(np.int64).tolist()
        k = len(ids)
        out['agent'].extend([m.agent_id] * k)
        out['tick'].extend([m.tick] * k)
        out['id'].extend(ids)
        out['stamp_ns'].extend([_stamp(m.header)] * k)

    def job_started(self, m: Any, timestamp: int) -> None:
        """A JobsCompleted on lb/agent_<i>/started: jobs dispatched to the worker."""
        self._id_list(m, True)

    def job_requeued(self, m: Any, timestamp: int) -> None:
        """A JobsCompleted on lb/agent_<i>/requeued: running jobs back to the queue."""
        self._id_list(m, False)

    def job_result(self, m: Any, timestamp: int) -> None:
        """A JobResult (lb/results). One execution's result is kept once: a copy the recorder
        got twice, or the one a restarted agent publishes again from its journal's outbox
        (restamped), has the same job, agent, attempts and status; an execution run again
        has one more attempt."""
        self.real_messages += 1
        key = (_i64(m.job_id), int(m.agent_id), int(m.attempts), int(m.status))
        if key in self._seen_results:
            return
        self._seen_results.add(key)
        for name, v in (('id', key[0]), ('agent', m.agent_id), ('status', m.status),
                        ('attempts', m.attempts), ('exit_code', m.exit_code),
                        ('stamp_ns', _stamp(m.header)),
                        ('submitted_ns', _time_ns(m.submitted)),
                        ('started_ns', _time_ns(m.started)),
                        ('finished_ns', _time_ns(m.finished)),
                        ('cost', m.cost), ('measured_cost', m.measured_cost),
                        ('output_bytes', _i64(m.output_bytes))):
            self.results[name].append(v)
        for name, text in (('key', m.key), ('worker', m.worker), ('reason', m.reason)):
            self.result_text[name].append(str(text))

    def real_records(self) -> RealRecords | None:
        """The real jobs' messages (None: the bag holds none)."""
        if not self.real_messages:
            return None
        return RealRecords(submitted=_np(self.submitted), keys=self.submitted_keys,
                           started=_np(self.started), requeued=_np(self.requeued),
                           results=_np(self.results), result_keys=self.result_text['key'],
                           workers=self.result_text['worker'],
                           reasons=self.result_text['reason'])

    def run_tuning(self, m: Any, timestamp: int) -> None:
        seq = int(m.sequence)
        if seq in self.tunings:
            if self.tunings[seq][1] != int(m.from_tick):
                self.tuning_conflicts += 1
            return
        self.tunings[seq] = (seq, int(m.from_tick), float(m.step_size), int(m.redistribution),
                             float(m.fault_drop), float(m.fault_duplicate),
                             str(m.requested_by), _stamp(m.header))

    def node_parameters(self, m: Any, timestamp: int) -> None:
        node, text = str(m.node), str(m.parameters_yaml)
        self.initial_parameters.setdefault(node, text)
        self.parameters[node] = text  # the bag is read in timestamp order: the newest wins

    def run_control(self, m: Any, timestamp: int) -> None:
        self.control_count += 1
        if self.control is None:
            start = int(m.start_time.sec) * 1_000_000_000 + int(m.start_time.nanosec)
            self.control = _Control(str(m.scenario_yaml), str(m.scenario_name), str(m.mode),
                                    float(m.tick_period), int(m.ticks), start)


# message kind (the type name in lb_consensus_msgs) -> its decoder; other kinds are counted
_DECODERS: dict[str, Callable[[_Decoder, Any, int], None]] = {
    'LoadStamped': _Decoder.load_stamped,
    'LinkDelay': _Decoder.link_delay,
    'TopologyUpdate': _Decoder.topology_update,
    'JobsCompleted': _Decoder.jobs_completed,
    'JobTransfer': _Decoder.job_transfer,
    'TransferAck': _Decoder.transfer_ack,
    'JobArrivals': _Decoder.job_arrivals,
    'ArrivalAck': _Decoder.arrival_ack,
    'RunControl': _Decoder.run_control,
    'RunTuning': _Decoder.run_tuning,
    'NodeParameters': _Decoder.node_parameters,
    'JobResult': _Decoder.job_result,
}


# the real jobs' topics whose kind other topics share, by (kind, the topic's last name):
# the copies an agent accepted, and the ids it dispatched / put back (not completions)
_TOPIC_DECODERS: dict[tuple[str, str], Callable[[_Decoder, Any, int], None]] = {
    ('JobArrivals', 'submitted'): _Decoder.job_submitted,
    ('JobsCompleted', 'started'): _Decoder.job_started,
    ('JobsCompleted', 'requeued'): _Decoder.job_requeued,
}


def _decoder_of(topic: str, kind: str) -> Callable[[_Decoder, Any, int], None] | None:
    """The decoder of a topic's messages: by the topic for the real jobs' id topics, else by
    its message kind (None: counted only)."""
    last = topic.rstrip('/').rsplit('/', 1)[-1]
    return _TOPIC_DECODERS.get((kind, last)) or _DECODERS.get(kind)


def _digest(ids: Any) -> int:
    """A hash of a uint64 id list (the same list, the same number)."""
    return hash(np.asarray(ids, dtype=np.uint64).tobytes())


def _time_ns(t: Any) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _read_messages(path: Path, kinds: dict[str, str]) -> _Decoder:
    """The bag read once; a bag or value fault is an AnalysisError."""
    dec = _Decoder()
    try:
        dec.read(path, kinds)
    except bags.BagError as err:
        raise AnalysisError(str(err)) from None
    except (OverflowError, ValueError, TypeError) as err:
        raise AnalysisError(f'{path}: a message has a value out of range: {err}') from None
    return dec


def _scenario(path: Path, info: bags.BagInfo, control: _Control | None,
              warnings: list[str]) -> Scenario:
    """The run's scenario (RunControl, else metadata.yaml) with protocol.mode the run's mode."""
    custom = info.custom_data or {}
    text = control.scenario_yaml if control else custom.get(bags.SCENARIO_KEYS['yaml'], '')
    if not text:
        raise AnalysisError(f'{path}: no scenario in the bag (no RunControl on /lb/control '
                            f'and no {bags.SCENARIO_KEYS["yaml"]} in metadata.yaml)')
    if not control:
        warnings.append('no RunControl message: scenario from metadata.yaml, tick period '
                        'and start time guessed from the loads')
    try:
        scenario = parse_scenario(yaml.safe_load(text), source=text)
    except (ScenarioError, yaml.YAMLError) as err:
        raise AnalysisError(f'{path}: the scenario in the bag is not valid: '
                            f'{str(err).splitlines()[0]}') from None
    given = (control.mode if control else '') or custom.get(bags.SCENARIO_KEYS['mode'], '') \
        or scenario.protocol.mode
    mode = next((m for m in MODES if m == given), None)
    if mode is None:
        warnings.append(f'mode {given!r} in the bag is not paper or jobs: the scenario\'s '
                        f'{scenario.protocol.mode!r} is used')
        mode = scenario.protocol.mode
    return replace(scenario, protocol=replace(scenario.protocol, mode=mode))


@dataclass
class _LoadGrid:
    """The LoadStamped as (T, n) arrays, the first of duplicates kept."""

    ticks: int                     # T
    loads: dict[str, np.ndarray]   # LOAD_FIELDS -> (T, n) float64, NaN where missing
    present: np.ndarray            # (T, n) bool
    stamp_ns: np.ndarray           # (T, n) int64, 0 where missing
    recv_ns: np.ndarray            # (T, n) int64, 0 where missing
    duplicates: int


def _load_rows(path: Path, L: dict[str, np.ndarray], n: int,
               warnings: list[str]) -> dict[str, np.ndarray]:
    """The LoadStamped of agents 0..n-1 (the others dropped with a warning)."""
    agents = L['agent']
    bad = (agents < 0) | (agents >= n)
    if bad.any():
        warnings.append(f'{int(bad.sum())} LoadStamped of agents outside 0..{n - 1} '
                        f'(e.g. agent {int(agents[bad][0])}) ignored')
        keep = ~bad
        L = {k: v[keep] for k, v in L.items()}
    if not len(L['tick']):
        raise AnalysisError(f'{path}: no LoadStamped of the scenario\'s agents 0..{n - 1}')
    return L


def _load_grid(path: Path, L: dict[str, np.ndarray], n: int,
               warnings: list[str]) -> _LoadGrid:
    """The LoadStamped rows (LOAD_FIELDS, agent, tick, stamp, recv) on the (T, n) grid."""
    L = _load_rows(path, L, n, warnings)
    agents, ticks = L['agent'], L['tick']
    T = int(ticks.max()) + 1
    if T > 50_000_000 // max(n, 1) + 1:
        raise AnalysisError(f'{path}: LoadStamped tick {T - 1} is implausibly large for '
                            f'{n} agents')
    flat = ticks * n + agents
    order = np.argsort(flat, kind='stable')
    uniq, first = np.unique(flat[order], return_index=True)
    dup = int(len(flat) - len(uniq))
    if dup:
        warnings.append(f'{dup} duplicate LoadStamped (same agent and tick): the first is used')
    sel = order[first]
    present = np.zeros(T * n, dtype=bool)
    present[uniq] = True
    loads: dict[str, np.ndarray] = {}
    for f in LOAD_FIELDS:
        a = np.full(T * n, np.nan)
        a[uniq] = L[f][sel]
        loads[f] = a.reshape(T, n)
    stamp = np.zeros(T * n, dtype=np.int64)
    stamp[uniq] = L['stamp'][sel]
    recv = np.zeros(T * n, dtype=np.int64)
    recv[uniq] = L['recv'][sel]
    grid = _LoadGrid(T, loads, present.reshape(T, n), stamp.reshape(T, n),
                     recv.reshape(T, n), dup)
    missing = int((~grid.present).sum())
    if missing:
        per = (~grid.present).sum(axis=0)
        worst = int(per.argmax())
        warnings.append(f'{missing} of {T * n} agent-ticks have no LoadStamped in the bag '
                        f'(agent {worst}: {int(per[worst])}); metrics carry the last value')
    return grid


def _tunings(dec: _Decoder, T: int, warnings: list[str]) -> tuple[Tuning, ...]:
    """The RunTunings as :class:`Tuning` records by (from_tick, sequence); a value out of its
    range is taken as unchanged (None) with a warning, and a tuning from beyond the bag's last
    tick is kept with a warning (no segment starts there)."""
    if dec.tuning_conflicts:
        warnings.append(f'{dec.tuning_conflicts} RunTuning copies name another from_tick than '
                        'the first message of their sequence: the first is used')
    out = [_tuning(raw, warnings) for raw in dec.tunings.values()]
    for u in out:
        if u['from_tick'] >= T:
            warnings.append(f'RunTuning {u["sequence"]} from tick {u["from_tick"]}: after the '
                            f'last tick of the bag ({T - 1}), no segment starts there')
    return tuple(sorted(out, key=lambda u: (u['from_tick'], u['sequence'])))


def _tuning(raw: _RawTuning, warnings: list[str]) -> Tuning:
    """One RunTuning as sent (NaN / -1: unchanged) as a Tuning (None: unchanged)."""
    seq, tick, step, redis, drop, dup, who, stamp = raw
    bad: list[str] = []
    step_size: float | None = None
    if not math.isnan(step):
        if math.isfinite(step) and step > 0:
            step_size = step
        else:
            bad.append(f'step_size {step!r} (expected a number > 0)')
    if redis not in (-1, 0, 1):
        bad.append(f'redistribution {redis} (expected -1, 0 or 1)')
    faults: list[float | None] = []
    for name, v in (('fault_drop', drop), ('fault_duplicate', dup)):
        ok = math.isnan(v) or 0.0 <= v < 1.0
        if not ok:
            bad.append(f'{name} {v!r} (expected a probability in [0, 1))')
        faults.append(None if math.isnan(v) or not ok else v)
    if bad:
        warnings.append(f'RunTuning {seq}: {", ".join(bad)} ignored (taken as unchanged)')
    return {'sequence': seq, 'from_tick': tick, 'step_size': step_size,
            'redistribution': None if redis not in (0, 1) else bool(redis),
            'fault_drop': faults[0], 'fault_duplicate': faults[1], 'requested_by': who,
            'stamp_ns': stamp}


def _topology_ticks(topo_ticks: array, T: int, warnings: list[str]) -> np.ndarray:
    """(T,) bool: the ticks with a TopologyUpdate in the bag."""
    tk = np.frombuffer(topo_ticks, dtype=np.int64) if len(topo_ticks) else \
        np.zeros(0, dtype=np.int64)
    topo_present = np.zeros(T, dtype=bool)
    topo_present[tk[(tk >= 0) & (tk < T)]] = True
    if not len(tk):
        warnings.append('no TopologyUpdate in the bag: link frequencies are not estimated')
    elif not topo_present.all():
        warnings.append(f'{int((~topo_present).sum())} of {T} ticks have no TopologyUpdate')
    return topo_present


def _clock(control: _Control | None, grid: _LoadGrid) -> tuple[float, int]:
    """Tick period (s) and start time (ns): RunControl's, else guessed from agent 0's stamps."""
    if control:
        return control.tick_period, control.start_ns
    ok = grid.present[:, 0]
    st = grid.stamp_ns[:, 0]
    tick_period = float(np.median(np.diff(st[ok.nonzero()[0]]))) / 1e9 if ok.sum() > 1 \
        else 0.1
    start_ns = int(st[ok][0]) if ok.any() else 0
    return tick_period, start_ns


def _topic_warnings(kinds: dict[str, str], mode: str, warnings: list[str]) -> None:
    """What the analysis cannot estimate for lack of a topic."""
    if 'LinkDelay' not in kinds.values():
        warnings.append('no LinkDelay topic: delays and the noise level are not estimated')
    if mode == 'jobs' and 'JobsCompleted' not in kinds.values():
        warnings.append('no JobsCompleted topic: the job ledger cannot be checked')


def _last_rows(run: Run) -> np.ndarray:
    """Per agent the tick of its last LoadStamped (-1: none)."""
    T = run.ticks
    last = np.where(run.present.any(axis=0), T - 1 - np.argmax(run.present[::-1], axis=0), -1)
    return last


def _arrived_jobs(run: Run) -> ArrivedJobs:
    """Every job that arrived: id, agent, complexity, arrival tick, initial (or a batch)."""
    init = workload.initial_jobs(run.scenario) if run.mode == 'jobs' else None
    ids = [np.arange(init.count, dtype=np.int64)] if init is not None else []
    agent = [init.agents.astype(np.int64)] if init is not None else []
    comp = [init.complexities] if init is not None else []
    tick = [np.zeros(init.count, dtype=np.int64)] if init is not None else []
    # batches applied: those with an ArrivalAck from their target, or (the recorder missed
    # the ack) one of whose jobs was later sent on or completed: only the target can have
    # applied it
    A, acks = run.arrivals, run.arrival_acks
    applied = np.isin(A['batch_id'], acks['batch_id']) if len(A['batch_id']) else \
        np.zeros(0, dtype=bool)
    rows = A['job_batch']
    inferred = np.zeros(0, dtype=np.int64)
    if len(rows) and not applied.all():
        later = np.isin(A['job_id'], np.concatenate([run.transfer_jobs['id'],
                                                     run.completions['id']]))
        seen = np.zeros(len(applied), dtype=bool)
        seen[rows[later]] = True
        # the rest: an agent's own count of the jobs it took in (jobs_arrived in its last
        # LoadStamped) beyond what the bag shows is the oldest of its unacknowledged batches
        size = np.bincount(rows, minlength=len(applied))
        last = _last_rows(run)
        for i in range(run.n):
            if last[i] < 0:
                continue
            reported = run.loads['jobs_arrived'][last[i], i]
            mine = A['target'] == i
            extra = int(reported) - int(size[mine & (applied | seen)].sum()) \
                if not math.isnan(reported) else 0
            todo = np.flatnonzero(mine & ~(applied | seen) & (A['tick'] <= last[i]))
            todo = todo[np.argsort(A['tick'][todo], kind='stable')]
            cum = np.cumsum(size[todo])
            # the agents count the real jobs they accept as arrived too
            real = _submitted_before(run, i, int(run.stamp_ns[last[i], i]))
            extra = extra - real if real and extra - real in cum else extra
            if extra > 0 and extra in cum:
                seen[todo[:int(np.searchsorted(cum, extra)) + 1]] = True
        inferred = np.flatnonzero(seen & ~applied)  # rows of A
        applied = applied | seen
    if len(rows):
        use = applied[rows]
        ids.append(A['job_id'][use])
        agent.append(A['target'][rows][use])
        comp.append(A['job_complexity'][use])
        tick.append(A['job_arrival_tick'][use])
    if run.real is not None:  # real jobs: accepted (and so applied) by the agent
        sub = run.real.submitted
        ids.append(sub['id'])
        agent.append(sub['agent'])
        comp.append(sub['complexity'])
        tick.append(sub['tick'])

    def cat(xs: list[np.ndarray], dt: type) -> np.ndarray:
        return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dtype=dt)

    initial = np.zeros(sum(len(v) for v in ids), dtype=bool)
    if init is not None:
        initial[:init.count] = True
    return {'id': _frozen(cat(ids, np.int64)), 'agent': _frozen(cat(agent, np.int64)),
            'complexity': _frozen(cat(comp, np.float64)), 'tick': _frozen(cat(tick, np.int64)),
            'acks_inferred': _frozen(inferred), 'initial': _frozen(initial)}


def _submitted_before(run: Run, agent: int, stamp: int) -> int:
    """Real jobs agent ``agent`` accepted before ``stamp`` (ns, its own clock)."""
    if run.real is None:
        return 0
    sub = run.real.submitted
    return int(np.sum((sub['agent'] == agent) & (sub['stamp_ns'] < stamp)))


def _frozen(a: np.ndarray) -> np.ndarray:
    """``a`` made read only (Run.arrived_jobs is shared by the metrics and the ledger)."""
    a.flags.writeable = False
    return a

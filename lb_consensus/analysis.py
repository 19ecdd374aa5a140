"""Analysis of a recorded lb_consensus run (a rosbag2 bag): metrics, ledgers, estimates, theory.

Pure: numpy, scipy and the package's own pure modules (no rclpy), so a bag is analysed on
any machine. The steps, each a function of the previous one's result:

1. :func:`load_run` reads the bag once (``bags.iter_messages``) into numpy arrays: per agent
   and tick the LoadStamped fields (NaN where a tick is missing), the topology per tick, the
   arrivals and their acks, the transfers and their acks, the completions and the delays
   the agents used. Every message is reduced to a few numbers appended to ``array.array``
   buffers (no per-message Python object is kept), so 10^6 messages fit in well under 1 GB.
2. :func:`metrics`: xbar_t = sum q / sum p, Err(t), |D(t)|, jobs in queue, makespan and
   job sojourn times (the definitions of ``lb_consensus.sim``).
3. :func:`ledger`: jobs mode, job by job (every job completed once, queued or in flight;
   double completions, completions by an agent that did not hold it, lost jobs, jobs from
   nowhere; per agent counts against the last LoadStamped). Paper (fluid) mode: the work
   ledger (the fluid protocol creates and destroys work).
4. :func:`estimates`: delay distribution p_k (per link and overall), link frequencies, the
   measurement noise (from the residual of the published control against the control
   recomputed from the true queues, the delays used and the weights), the network latency.
5. :func:`compare_theory`: measured against averaged trajectories (nominal scenario and the
   scenario rebuilt from the estimates), time to eps-consensus against T(eps), the step
   condition and the paper's assumptions A1-A3.

Conventions as in ``lb_consensus.scenario``: agents 0..n-1, link (source j, target i) means
i hears j; ticks 0..T-1 are the ticks of the LoadStamped in the bag.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field, replace
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lb_consensus import bags, paper, protocol, sim, theory
from lb_consensus.scenario import parse_scenario, Scenario, ScenarioError

__all__ = [
    'AnalysisError', 'Run', 'LOAD_FIELDS', 'load_run', 'metrics', 'ledger', 'estimates',
    'estimated_scenario', 'compare_theory', 'analyse_run', 'summary_rows',
]

PKG = bags.INTERFACE_PACKAGE + '/msg/'

# LoadStamped fields kept per agent and tick (float64 arrays (T, n), NaN where missing)
LOAD_FIELDS = ('queue_length', 'productivity', 'load', 'jobs_queued', 'jobs_arrived',
               'jobs_completed', 'jobs_sent', 'jobs_received', 'work_completed', 'work_sent',
               'work_received', 'transfers_pending', 'work_pending', 'step_size', 'control')

# per-link samples below this give no per-link delay override in the estimated scenario
MIN_LINK_SAMPLES = 20


class AnalysisError(Exception):
    """A bag cannot be analysed; the message is one line naming the bag and what is missing."""


# -- the run --------------------------------------------------------------------------------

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

    @property
    def missing_ticks(self) -> int:
        return int((~self.present).sum())

    @property
    def missing_per_agent(self) -> list[int]:
        return [int(v) for v in (~self.present).sum(axis=0)]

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
    path = Path(path)
    path, note, warnings = _reader_path(path)
    try:
        info = bags.bag_info(path)
    except bags.BagError as err:
        raise AnalysisError(str(err)) from None
    lb_topics = {t: i for t, i in info.topics.items()
                 if t.lstrip('/').startswith('lb/') and i.msgtype.startswith(PKG)}
    if not lb_topics:
        names = ', '.join(sorted(info.topics)[:5]) or 'none'
        raise AnalysisError(f'{path}: not an lb_consensus bag: no lb/ topic of '
                            f'{bags.INTERFACE_PACKAGE} (topics: {names})')
    if not any(i.msgtype == PKG + 'LoadStamped' for i in lb_topics.values()):
        raise AnalysisError(f'{path}: no LoadStamped topic (lb/agent_<i>/load): nothing to '
                            'analyse')

    ls = _arrays({'agent': 'q', 'tick': 'q', 'stamp': 'q', 'recv': 'q',
                  **{f: 'd' for f in LOAD_FIELDS}})
    topo = _arrays({'tick': 'q', 'src': 'q', 'dst': 'q'})
    topo_ticks = array('q')
    arr_b = _arrays({'batch_id': 'q', 'target': 'q', 'tick': 'q'})
    arr_j = _arrays({'batch': 'q', 'id': 'q', 'complexity': 'd', 'arrival_tick': 'q'})
    arr_a = _arrays({'batch_id': 'q', 'agent': 'q', 'tick': 'q', 'stamp_ns': 'q',
                     'job_count': 'q'})
    tr = _arrays({'sender': 'q', 'transfer_id': 'q', 'receiver': 'q', 'tick': 'q',
                  'recv_ns': 'q', 'copies': 'q'})
    tr_j = _arrays({'transfer': 'q', 'id': 'q', 'complexity': 'd'})
    ack = _arrays({'sender': 'q', 'transfer_id': 'q', 'receiver': 'q', 'tick': 'q',
                   'accepted': 'q', 'job_count': 'q', 'work': 'd', 'stamp_ns': 'q'})
    done = _arrays({'agent': 'q', 'tick': 'q', 'id': 'q', 'stamp_ns': 'q'})
    dl = _arrays({'agent': 'q', 'tick': 'q', 'neighbor': 'q', 'delay': 'q'})
    seen_batches: set[int] = set()
    seen_topo: set[int] = set()  # every host's topology manager draws the same links
    seen_done: set[tuple[int, int]] = set()  # a restarted agent resends its last completions
    seen_transfers: dict[tuple[int, int], int] = {}
    control: Any = None
    control_count = 0
    count = 0
    counts: dict[str, int] = {}
    kinds = {t: i.msgtype[len(PKG):] for t, i in lb_topics.items()}
    ls_append = [ls[f].append for f in LOAD_FIELDS]
    try:
        for item in bags.iter_messages(path, topics=list(lb_topics)):
            count += 1
            kind = kinds[item.topic]
            m = item.msg
            if kind == 'LoadStamped':
                ls['agent'].append(m.agent_id)
                ls['tick'].append(m.tick)
                ls['stamp'].append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
                ls['recv'].append(item.timestamp)
                for app, v in zip(ls_append, (
                        m.queue_length, m.productivity, m.load, m.jobs_queued, m.jobs_arrived,
                        m.jobs_completed, m.jobs_sent, m.jobs_received, m.work_completed,
                        m.work_sent, m.work_received, m.transfers_pending, m.work_pending,
                        m.step_size, m.control)):
                    app(v)
            elif kind == 'LinkDelay':
                k = len(m.neighbors)
                dl['agent'].extend([m.agent_id] * k)
                dl['tick'].extend([m.tick] * k)
                dl['neighbor'].extend(np.asarray(m.neighbors, dtype=np.int64).tolist())
                dl['delay'].extend(np.asarray(m.delay_ticks, dtype=np.int64).tolist())
            elif kind == 'TopologyUpdate':
                if m.tick in seen_topo:
                    continue
                seen_topo.add(int(m.tick))
                k = len(m.source_agents)
                topo_ticks.append(m.tick)
                topo['tick'].extend([m.tick] * k)
                topo['src'].extend(np.asarray(m.source_agents, dtype=np.int64).tolist())
                topo['dst'].extend(np.asarray(m.target_agents, dtype=np.int64).tolist())
            elif kind == 'JobsCompleted':
                if (m.agent_id, m.tick) in seen_done:
                    continue
                seen_done.add((int(m.agent_id), int(m.tick)))
                ids = np.asarray(m.job_ids, dtype=np.int64).tolist()
                k = len(ids)
                done['agent'].extend([m.agent_id] * k)
                done['tick'].extend([m.tick] * k)
                done['id'].extend(ids)
                done['stamp_ns'].extend([_stamp(m.header)] * k)
            elif kind == 'JobTransfer':
                key = (int(m.sender), int(m.transfer_id))
                row = seen_transfers.get(key)
                if row is not None:
                    tr['copies'][row] += 1
                    continue
                row = seen_transfers[key] = len(tr['sender'])
                tr['sender'].append(m.sender)
                tr['transfer_id'].append(m.transfer_id)
                tr['receiver'].append(m.receiver)
                tr['tick'].append(m.tick)
                tr['recv_ns'].append(item.timestamp)
                tr['copies'].append(1)
                for j in m.jobs:
                    tr_j['transfer'].append(row)
                    tr_j['id'].append(j.id)
                    tr_j['complexity'].append(j.complexity)
            elif kind == 'TransferAck':
                for key, v in (('sender', m.sender), ('transfer_id', m.transfer_id),
                               ('receiver', m.receiver), ('tick', m.tick),
                               ('accepted', int(bool(m.accepted))), ('job_count', m.job_count),
                               ('work', m.work), ('stamp_ns', _stamp(m.header))):
                    ack[key].append(v)
            elif kind == 'JobArrivals':
                if m.batch_id in seen_batches:
                    continue
                seen_batches.add(int(m.batch_id))
                row = len(arr_b['batch_id'])
                arr_b['batch_id'].append(m.batch_id)
                arr_b['target'].append(m.target_agent)
                arr_b['tick'].append(m.tick)
                for j in m.jobs:
                    arr_j['batch'].append(row)
                    arr_j['id'].append(j.id)
                    arr_j['complexity'].append(j.complexity)
                    arr_j['arrival_tick'].append(j.arrival_tick)
            elif kind == 'ArrivalAck':
                for key, v in (('batch_id', m.batch_id), ('agent', m.agent_id),
                               ('tick', m.tick), ('stamp_ns', _stamp(m.header)),
                               ('job_count', m.job_count)):
                    arr_a[key].append(v)
            elif kind == 'RunControl':
                control_count += 1
                if control is None:
                    start = int(m.start_time.sec) * 1_000_000_000 + int(m.start_time.nanosec)
                    control = (str(m.scenario_yaml), str(m.scenario_name), str(m.mode),
                               float(m.tick_period), int(m.ticks), start)
            counts[kind] = counts.get(kind, 0) + 1
    except bags.BagError as err:
        raise AnalysisError(str(err)) from None
    except (OverflowError, ValueError, TypeError) as err:
        raise AnalysisError(f'{path}: a message has a value out of range: {err}') from None

    # -- the scenario -----------------------------------------------------------------------
    custom = info.custom_data or {}
    text = control[0] if control else custom.get(bags.SCENARIO_KEYS['yaml'], '')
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
    mode = (control[2] if control else '') or custom.get(bags.SCENARIO_KEYS['mode'], '') \
        or scenario.protocol.mode
    if mode not in ('paper', 'jobs'):
        warnings.append(f'mode {mode!r} in the bag is not paper or jobs: the scenario\'s '
                        f'{scenario.protocol.mode!r} is used')
        mode = scenario.protocol.mode
    scenario = replace(scenario, protocol=replace(scenario.protocol, mode=mode))
    n = scenario.n

    # -- the loads as (T, n) arrays ---------------------------------------------------------
    L = _np(ls)
    agents, ticks = L['agent'], L['tick']
    bad = (agents < 0) | (agents >= n)
    if bad.any():
        warnings.append(f'{int(bad.sum())} LoadStamped of agents outside 0..{n - 1} '
                        f'(e.g. agent {int(agents[bad][0])}) ignored')
        keep = ~bad
        L = {k: v[keep] for k, v in L.items()}
        agents, ticks = L['agent'], L['tick']
    if not len(ticks):
        raise AnalysisError(f'{path}: no LoadStamped of the scenario\'s agents 0..{n - 1}')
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
    present = present.reshape(T, n)
    missing = int((~present).sum())
    if missing:
        per = (~present).sum(axis=0)
        worst = int(per.argmax())
        warnings.append(f'{missing} of {T * n} agent-ticks have no LoadStamped in the bag '
                        f'(agent {worst}: {int(per[worst])}); metrics carry the last value')
    del L, ls

    tk = np.frombuffer(topo_ticks, dtype=np.int64) if len(topo_ticks) else \
        np.zeros(0, dtype=np.int64)
    topo_present = np.zeros(T, dtype=bool)
    topo_present[tk[(tk >= 0) & (tk < T)]] = True
    if not len(tk):
        warnings.append('no TopologyUpdate in the bag: link frequencies are not estimated')
    elif not topo_present.all():
        warnings.append(f'{int((~topo_present).sum())} of {T} ticks have no TopologyUpdate')
    Tp = _np(topo)

    if control:
        tick_period, start_ns = control[3], control[5]
    else:
        ok = present[:, 0]
        st = stamp[:, 0] if T > 1 else np.zeros(1)
        tick_period = float(np.median(np.diff(st[ok.nonzero()[0]]))) / 1e9 if ok.sum() > 1 \
            else 0.1
        start_ns = int(st[ok][0]) if ok.any() else 0
    if not any(k == 'LinkDelay' for k in kinds.values()):
        warnings.append('no LinkDelay topic: delays and the noise level are not estimated')
    if mode == 'jobs' and not counts.get('JobsCompleted') and not any(
            k == 'JobsCompleted' for k in kinds.values()):
        warnings.append('no JobsCompleted topic: the job ledger cannot be checked')

    return Run(
        path=path, scenario=scenario, mode=mode, tick_period=float(tick_period),
        start_ns=int(start_ns), ticks=T, n=n, loads=loads, present=present,
        stamp_ns=stamp.reshape(T, n), recv_ns=recv.reshape(T, n), duplicate_loads=dup,
        topo_present=topo_present, topo_tick=Tp['tick'], topo_src=Tp['src'],
        topo_dst=Tp['dst'], arrivals={**_np(arr_b), **{f'job_{k}': v for k, v in
                                                       _np(arr_j).items()}},
        arrival_acks=_np(arr_a), transfers=_np(tr), transfer_jobs=_np(tr_j), acks=_np(ack),
        completions=_np(done), delays=_np(dl), control_count=control_count,
        message_count=count, topics={t: i.count for t, i in lb_topics.items()},
        warnings=warnings, reindexed=note)


# -- metrics --------------------------------------------------------------------------------

def metrics(run: Run) -> dict[str, Any]:
    """Per-tick metrics (arrays over ticks 0..T-1) and the run's figures (scalars)."""
    q = run.filled('queue_length')
    p = run.filled('productivity')
    if np.isnan(p).any():
        p = np.where(np.isnan(p), np.asarray(run.scenario.agents.productivity)[None, :], p)
    q = np.nan_to_num(q)
    x = q / p
    xbar = q.sum(axis=1) / p.sum(axis=1)
    err = np.sqrt(((x - xbar[:, None]) ** 2).mean(axis=1))
    max_dev = np.abs(x - xbar[:, None]).max(axis=1)
    jobs_queued = np.nan_to_num(run.filled('jobs_queued')).sum(axis=1)
    pending = np.nan_to_num(run.filled('transfers_pending')).sum(axis=1)
    out: dict[str, Any] = {
        'ticks': np.arange(run.ticks), 'x': x, 'q': q, 'xbar': xbar, 'err': err,
        'max_dev': max_dev, 'queued_work': q.sum(axis=1), 'jobs_in_queue': jobs_queued,
        'transfers_pending': pending,
    }
    # makespan: the first tick from which every queue is empty, after the last arrival
    last_arrival = int(run.arrivals['tick'].max()) if len(run.arrivals['tick']) else 0
    empty = (q.sum(axis=1) <= 1e-9) & (pending == 0)
    if run.mode == 'jobs':
        empty &= jobs_queued == 0
    bad = np.flatnonzero(~empty)
    first_empty = 0 if not len(bad) else int(bad[-1]) + 1
    out['makespan'] = max(first_empty, last_arrival) if first_empty < run.ticks else None
    out['sojourn'] = _sojourn(run) if run.mode == 'jobs' else None
    out['final'] = {'err': float(err[-1]), 'max_dev': float(max_dev[-1]),
                    'xbar': float(xbar[-1]), 'queued_work': float(q[-1].sum()),
                    'jobs_in_queue': int(jobs_queued[-1])}
    return out


def _initial_jobs(run: Run) -> sim.Jobs:
    return sim.initial_jobs(run.scenario)


def _arrived_jobs(run: Run) -> dict[str, np.ndarray]:
    """Every job that arrived: id, agent, complexity, arrival tick, initial (or a batch)."""
    init = _initial_jobs(run) if run.mode == 'jobs' else None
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
    def cat(xs: list[np.ndarray], dt: type) -> np.ndarray:
        return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dtype=dt)

    initial = np.zeros(sum(len(v) for v in ids), dtype=bool)
    if init is not None:
        initial[:init.count] = True
    return {'id': cat(ids, np.int64), 'agent': cat(agent, np.int64),
            'complexity': cat(comp, np.float64), 'tick': cat(tick, np.int64),
            'acks_inferred': inferred,  # rows of run.arrivals applied without an ack
            'initial': initial}


def _sojourn(run: Run) -> dict[str, Any] | None:
    jobs = _arrived_jobs(run)
    C = run.completions
    if not len(C['id']) or not len(jobs['id']):
        return {'completed': 0}
    order = np.lexsort((C['tick'], C['id']))
    cid, first = np.unique(C['id'][order], return_index=True)
    ctick = C['tick'][order][first]
    pos = np.searchsorted(jobs['id'], cid) if np.all(np.diff(jobs['id']) > 0) else None
    if pos is None:
        srt = np.argsort(jobs['id'])
        pos_s = np.searchsorted(jobs['id'][srt], cid)
        pos_s = np.minimum(pos_s, len(srt) - 1)
        pos = srt[pos_s]
    else:
        pos = np.minimum(pos, len(jobs['id']) - 1)
    ok = jobs['id'][pos] == cid
    so = (ctick[ok] - jobs['tick'][pos[ok]]).astype(float)
    init = jobs['initial'][pos[ok]]
    if not so.size:
        return {'completed': 0}

    def stats(v: np.ndarray) -> dict[str, Any]:
        if not v.size:
            return {'completed': 0}
        return {'completed': int(v.size), 'mean': float(v.mean()),
                'median': float(np.median(v)), 'p95': float(np.percentile(v, 95)),
                'max': float(v.max())}

    return {**stats(so), 'initial_jobs': stats(so[init]), 'new_jobs': stats(so[~init]),
            'values': so}


# -- the ledger -----------------------------------------------------------------------------

def ledger(run: Run, *, max_listed: int = 50) -> dict[str, Any]:
    """The job ledger (jobs mode) or the work ledger (paper mode); ``balanced`` says all."""
    return _job_ledger(run, max_listed) if run.mode == 'jobs' else _work_ledger(run)


def _last_rows(run: Run) -> np.ndarray:
    """Per agent the tick of its last LoadStamped (-1: none)."""
    T = run.ticks
    last = np.where(run.present.any(axis=0), T - 1 - np.argmax(run.present[::-1], axis=0), -1)
    return last


def _work_ledger(run: Run) -> dict[str, Any]:
    n = run.n
    last = _last_rows(run)
    ok = last >= 0
    cols = np.arange(n)
    li = np.where(ok, last, 0)
    q_last = np.where(ok, run.loads['queue_length'][li, cols], 0.0)
    done = np.where(ok, run.loads['work_completed'][li, cols], 0.0)
    stamp = np.where(ok, run.stamp_ns[li, cols], 0)
    initial = np.asarray(run.scenario.agents.initial_queue, dtype=float)
    jobs = _arrived_jobs(run)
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


def _job_ledger(run: Run, max_listed: int) -> dict[str, Any]:
    jobs = _arrived_jobs(run)
    problems: list[str] = []
    jid = jobs['id']
    # job ids must be unique
    uid, cnt = np.unique(jid, return_counts=True)
    for j in uid[cnt > 1][:max_listed]:
        problems.append(f'job {int(j)}: arrived {int(cnt[uid == j][0])} times')
    index = {int(j): k for k, j in enumerate(jid.tolist())}
    J = len(jid)
    holder = jobs['agent'].copy()
    in_flight = np.full(J, -1, dtype=np.int64)   # transfer row while in flight
    completed = np.zeros(J, dtype=np.int64)
    completed_by = np.full(J, -1, dtype=np.int64)
    completed_tick = np.full(J, -1, dtype=np.int64)

    TR, TJ = run.transfers, run.transfer_jobs
    first = _first_accepted_acks(run)
    tkey = TR['sender'] * (1 << 40) + TR['transfer_id']
    akey = first['sender'] * (1 << 40) + first['transfer_id']
    ack_pos = {int(k): r for r, k in enumerate(akey.tolist())}
    tr_pos = {int(k): r for r, k in enumerate(tkey.tolist())}
    jobs_of: dict[int, list[int]] = {}
    for r, j in zip(TJ['transfer'].tolist(), TJ['id'].tolist()):
        jobs_of.setdefault(r, []).append(j)
    unknown_acks = [k for k in ack_pos if k not in tr_pos]
    for k in unknown_acks[:max_listed]:
        r = ack_pos[k]
        problems.append(f'transfer {int(first["transfer_id"][r])} of agent '
                        f'{int(first["sender"][r])}: acknowledged but not in the bag '
                        f'({int(first["job_count"][r])} jobs unknown)')

    # events: (tick, order, stamp, kind, row); order: send 0, accept 1, complete 2
    ev_tick, ev_ord, ev_stamp, ev_kind, ev_row = [], [], [], [], []
    if len(TR['sender']):
        ev_tick.append(TR['tick'])
        ev_ord.append(np.zeros(len(TR['sender']), dtype=np.int64))
        ev_stamp.append(TR['recv_ns'])
        ev_kind.append(np.zeros(len(TR['sender']), dtype=np.int64))
        ev_row.append(np.arange(len(TR['sender'])))
    # an acceptance happens after its transfer was sent, whatever the receiver's tick says
    # (a late receiver's tick lags the sender's)
    sent_tick = np.array([TR['tick'][tr_pos[k]] if k in tr_pos else -1
                          for k in akey.tolist()], dtype=np.int64)
    acc_tick = np.maximum(first['tick'], sent_tick) if len(first['sender']) else first['tick']
    if len(first['sender']):
        m = len(first['sender'])
        ev_tick.append(acc_tick)
        ev_ord.append(np.ones(m, dtype=np.int64))
        ev_stamp.append(first['stamp_ns'])
        ev_kind.append(np.ones(m, dtype=np.int64))
        ev_row.append(np.arange(m))
    C = run.completions
    if len(C['id']):
        m = len(C['id'])
        ev_tick.append(C['tick'])
        ev_ord.append(np.full(m, 2, dtype=np.int64))
        ev_stamp.append(C['stamp_ns'])
        ev_kind.append(np.full(m, 2, dtype=np.int64))
        ev_row.append(np.arange(m))
    listed = {'double_completion': [], 'wrong_agent': [], 'lost': [], 'from_nowhere': [],
              'moved_by_non_holder': []}
    counts = dict.fromkeys(listed, 0)

    def note(kind: str, text: str) -> None:
        counts[kind] += 1
        if len(listed[kind]) < max_listed:
            listed[kind].append(text)

    if ev_tick:
        tick_a = np.concatenate(ev_tick)
        ord_a = np.concatenate(ev_ord)
        order = np.lexsort((np.concatenate(ev_stamp), ord_a, tick_a))
        kind_a = np.concatenate(ev_kind)[order]
        row_a = np.concatenate(ev_row)[order]
        tick_s = tick_a[order]
        tr_recv = TR['receiver']
        tr_send = TR['sender']
        done_acks: set[int] = set()

        def accept(row: int) -> None:
            done_acks.add(row)
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                k = index.get(j)
                if k is not None:
                    holder[k] = int(tr_recv[r])
                    in_flight[k] = -1

        # (job, receiver) -> its accepted transfers: an agent that took a job in and sent
        # it on (or completed it) within one tick, or whose tick lags, has events in an
        # order the ticks do not show; its acceptance comes first
        accepted_into: dict[tuple[int, int], list[int]] = {}
        for row in np.flatnonzero(first['accepted'] == 1).tolist():
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                accepted_into.setdefault((j, int(tr_recv[r])), []).append(row)

        def early(j: int, agent: int) -> None:
            for row in accepted_into.get((j, agent), ()):
                if row not in done_acks:
                    accept(row)
                    return
        for kind, row, t in zip(kind_a.tolist(), row_a.tolist(), tick_s.tolist()):
            if kind == 0:      # a transfer sent: its jobs leave the sender's queue
                s = int(tr_send[row])
                for j in jobs_of.get(row, ()):
                    k = index.get(j)
                    if k is None:
                        note('from_nowhere', f'job {j}: in transfer {int(TR["transfer_id"][row])}'
                             f' of agent {s} at tick {t}, but it never arrived')
                        continue
                    if holder[k] != s:
                        early(j, s)
                    if holder[k] != s or completed[k]:
                        note('moved_by_non_holder',
                             f'job {j}: sent by agent {s} at tick {t}, held by agent '
                             f'{int(holder[k])}' + (' (already completed)' if completed[k]
                                                    else ''))
                    in_flight[k] = row
            elif kind == 1:    # the first accepted ack: the jobs are in the receiver's queue
                if row not in done_acks:
                    accept(row)
            else:              # a completion
                a, j = int(C['agent'][row]), int(C['id'][row])
                k = index.get(j)
                if k is None:
                    note('from_nowhere', f'job {j}: completed by agent {a} at tick {t}, but '
                         'it never arrived')
                    continue
                if holder[k] != a or in_flight[k] >= 0:
                    early(j, a)
                completed[k] += 1
                if completed[k] > 1:
                    note('double_completion', f'job {j}: completed again by agent {a} at tick '
                         f'{t} (first by agent {int(completed_by[k])} at tick '
                         f'{int(completed_tick[k])})')
                    continue
                if holder[k] != a or in_flight[k] >= 0:
                    note('wrong_agent', f'job {j}: completed by agent {a} at tick {t}, but '
                         f'held by agent {int(holder[k])}'
                         + (' (in flight)' if in_flight[k] >= 0 else ''))
                completed_by[k], completed_tick[k] = a, t
    # refused transfers: the jobs go back to the sender
    refused = np.zeros(0, dtype=np.int64)
    if len(first['sender']):
        refused = np.flatnonzero(first['accepted'] == 0)
        for row in refused.tolist():
            r = tr_pos.get(int(akey[row]))
            for j in jobs_of.get(r, ()) if r is not None else ():
                k = index.get(j)
                if k is not None and in_flight[k] == r:
                    in_flight[k] = -1

    # per agent: reconstructed against the last LoadStamped
    per_agent = _cross_check(run, jobs, index, first, akey, tr_pos, jobs_of)
    gaps = _missing_messages(run, first)
    incomplete = bool(gaps['missing_transfers'] or gaps['missing_batches'])
    if incomplete:
        problems.insert(0, gaps['text'])
    why = ' (the bag is incomplete: probably moved by a transfer missing from it)' \
        if incomplete else ''
    queued_end = (completed == 0) & (in_flight < 0)
    # an agent that stopped publishing before the end (killed) may have reported, in its
    # last LoadStamped, jobs it applied but never committed nor acknowledged (their senders
    # still hold them): its last report is not checked against the bag
    stopped = {a['agent'] for a in per_agent if a['tick'] is not None
               and a['tick'] < run.ticks - 1}
    unverified = [f'agent {a["agent"]}: stopped at tick {a["tick"]} (of {run.ticks}); its '
                  f'last report ({a["reported_queued"]} jobs queued) is not checked, the bag '
                  f'gives {a["reconstructed_queued"]}' for a in per_agent
                  if a['agent'] in stopped and not a['ok']]
    checked = [a for a in per_agent if a['agent'] not in stopped]
    for a in checked:
        short = a['reconstructed_queued'] - a['reported_queued']
        if a['reported_queued'] is None or short <= 0:
            continue
        # lost: the agent reports fewer jobs than the bag gives it; the candidates are the
        # jobs it holds at the end that FIFO would have served first (arrived earliest)
        cand = np.flatnonzero(queued_end & (holder == a['agent']))
        cand = cand[np.argsort(jobs['tick'][cand], kind='stable')][:short]
        for k in cand.tolist():
            note('lost', f'job {int(jid[k])}: arrived at agent {int(jobs["agent"][k])} at '
                 f'tick {int(jobs["tick"][k])}, held by agent {a["agent"]}, neither completed '
                 f'nor in flight nor in its queue (agent {a["agent"]} reports '
                 f'{a["reported_queued"]} jobs queued, the bag gives '
                 f'{a["reconstructed_queued"]}){why}')
    for a in checked:
        extra = a['reported_queued'] - a['reconstructed_queued'] \
            if a['reported_queued'] is not None else 0
        if extra > 0:
            note('from_nowhere', f'agent {a["agent"]}: reports {a["reported_queued"]} jobs '
                 f'queued at tick {a["tick"]}, the bag accounts for '
                 f'{a["reconstructed_queued"]} ({extra} from nowhere)')
    pend_bad = [a for a in checked if not a['pending_ok']]
    for a in pend_bad:
        problems.append(f'agent {a["agent"]}: reports {a["reported_pending"]} transfers pending '
                        f'at tick {a["tick"]}, the bag gives {a["pending_low"]}..'
                        f'{a["pending_high"]}')
    status = {
        'arrived': J, 'initial': int(jobs['initial'].sum()),
        'new': int((~jobs['initial']).sum()),
        'completed': int((completed > 0).sum()),
        'in_flight': int(((completed == 0) & (in_flight >= 0)).sum()),
        'queued': int(queued_end.sum()) - counts['lost'],
    }
    status['accounted'] = status['completed'] + status['in_flight'] + status['queued'] \
        + counts['lost']
    balanced = not any(counts.values()) and not problems
    return {
        'kind': 'jobs', 'mode': 'jobs', 'balanced': bool(balanced), 'status': status,
        'bag_complete': not (gaps['missing_transfers'] or gaps['missing_batches']
                             or len(jobs['acks_inferred'])),
        'arrival_acks_inferred': int(len(jobs['acks_inferred'])),
        'unverified': unverified,
        # per agent at the end of the bag: jobs it holds queued, and in its pending transfers
        'held_at_end': [{'agent': i, 'queued': int((queued_end & (holder == i)).sum()),
                         'in_flight_from': int(((completed == 0) & (in_flight >= 0)
                                                & (holder == i)).sum())}
                        for i in range(run.n)],
        'missing': gaps,
        'counts': counts, 'listed': listed, 'problems': problems, 'per_agent': per_agent,
        'transfers': {'sent': int(len(TR['sender'])),
                      'copies': int(TR['copies'].sum()) if len(TR['copies']) else 0,
                      'accepted': int((first['accepted'] == 1).sum()),
                      'refused': int(len(refused)),
                      'acks_total': int(len(run.acks['sender'])),
                      'jobs_moved': int(sum(len(jobs_of.get(tr_pos.get(int(k), -1), ()))
                                            for k in akey[first['accepted'] == 1].tolist()))},
        'arrival_batches': {'sent': int(len(run.arrivals['batch_id'])),
                            'acked': int(len(np.unique(run.arrival_acks['batch_id']))),
                            'unacked': int(len(np.setdiff1d(run.arrivals['batch_id'],
                                                            run.arrival_acks['batch_id'])))},
    }


def _ranges(ids: list[int]) -> str:
    out, k = [], 0
    while k < len(ids):
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(f'{ids[k]}' if j == k else f'{ids[k]}-{ids[j]}')
        k = j + 1
    return ','.join(out)


def _missing_messages(run: Run, first: dict[str, np.ndarray]) -> dict[str, Any]:
    """JobTransfer and JobArrivals missing from the bag (ids are 0, 1, .. per sender / run)."""
    TR = run.transfers
    parts, total = [], 0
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


def _cross_check(run: Run, jobs: dict[str, np.ndarray], index: dict[int, int],
                 first: dict[str, np.ndarray], akey: np.ndarray, tr_pos: dict[int, int],
                 jobs_of: dict[int, list[int]]) -> list[dict[str, Any]]:
    """Per agent: jobs queued and transfers pending rebuilt from the bag at its last LoadStamped.

    Every term is an event of the agent itself, before its LoadStamped (its tick or, for
    acks it sent, its own clock), so the count is exact; the pending count is bounded by
    the acks stamped before / after (the sender hears an ack after it is stamped).
    """
    n = run.n
    last = _last_rows(run)
    out = []
    TR = run.transfers
    C = run.completions
    arr_acks = run.arrival_acks
    A = run.arrivals
    batch_size = np.bincount(A['job_batch'], minlength=len(A['batch_id'])) \
        if len(A['batch_id']) else np.zeros(0, dtype=np.int64)
    batch_row = {int(b): r for r, b in enumerate(A['batch_id'].tolist())}
    init = jobs['initial']
    for i in range(n):
        t = int(last[i])
        if t < 0:
            out.append({'agent': i, 'tick': None, 'reported_queued': None,
                        'reconstructed_queued': 0, 'reported_pending': None,
                        'pending_low': 0, 'pending_high': 0, 'pending_ok': True, 'ok': False})
            continue
        stamp = int(run.stamp_ns[t, i])
        q = int(np.sum(init & (jobs['agent'] == i)))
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
        recv = (first['receiver'] == i) & (first['accepted'] == 1) & \
            (first['stamp_ns'] < stamp)
        for k in akey[recv].tolist():
            r = tr_pos.get(int(k))
            q += len(jobs_of.get(r, ())) if r is not None else int(
                first['job_count'][akey == k][0])
        # transfers sent in ticks < t leave the queue (a refused one comes back)
        sent = np.flatnonzero((TR['sender'] == i) & (TR['tick'] < t))
        q -= sum(len(jobs_of.get(r, ())) for r in sent.tolist())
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
                        q += len(jobs_of.get(r, ()))
                else:
                    acked_after.add(r)
        q -= int(np.sum((C['agent'] == i) & (C['tick'] < t)))
        unacked = len(sent) - len(acked_before) - len(acked_after)
        low = unacked + len(acked_after)
        high = low + len(acked_before)
        rq = run.loads['jobs_queued'][t, i]
        rp = run.loads['transfers_pending'][t, i]
        rep_q = int(rq) if not math.isnan(rq) else None
        rep_p = int(rp) if not math.isnan(rp) else None
        pend_ok = rep_p is None or low <= rep_p <= high
        out.append({'agent': i, 'tick': t, 'reported_queued': rep_q,
                    'reconstructed_queued': int(q), 'reported_pending': rep_p,
                    'pending_low': int(low), 'pending_high': int(high),
                    'pending_ok': bool(pend_ok), 'ok': bool(rep_q == q and pend_ok)})
    return out


# -- estimates ------------------------------------------------------------------------------

def estimates(run: Run) -> dict[str, Any]:
    """p_k per link and overall, link frequencies, noise level, network latency."""
    return {'delays': _delay_estimate(run), 'links': _link_estimate(run),
            'noise': _noise_estimate(run), 'latency': _latency(run)}


def _delay_estimate(run: Run) -> dict[str, Any]:
    D = run.delays
    nominal = list(run.scenario.measurement.delay_probabilities)
    dmax = run.scenario.measurement.max_delay
    if not len(D['delay']):
        return {'samples': 0, 'nominal': nominal, 'nominal_max': dmax, 'p_k': None,
                'observed_max': None, 'per_link': []}
    d = D['delay']
    neg = int((d < 0).sum())
    d = np.maximum(d, 0)
    kmax = int(d.max())
    counts = np.bincount(d, minlength=max(kmax, dmax) + 1)
    per_link = []
    key = D['neighbor'] * run.n + D['agent']
    for k in np.unique(key).tolist():
        sel = key == k
        c = np.bincount(d[sel], minlength=len(counts))
        per_link.append({'source': int(k // run.n), 'target': int(k % run.n),
                         'samples': int(sel.sum()), 'counts': [int(v) for v in c],
                         'p_k': [float(v) for v in c / c.sum()]})
    return {'samples': int(d.size), 'negative': neg, 'counts': [int(v) for v in counts],
            'p_k': [float(v) for v in counts / counts.sum()], 'nominal': nominal,
            'nominal_max': dmax, 'observed_max': kmax, 'mean': float(d.mean()),
            'nominal_mean': float(np.dot(np.arange(len(nominal)), nominal)),
            'per_link': per_link}


def _link_estimate(run: Run) -> dict[str, Any]:
    scen = run.scenario
    N = int(run.topo_present.sum())
    src, dst, prob = scen.links.edge_arrays(scen.n)
    out: dict[str, Any] = {'ticks_observed': N, 'kind': scen.links.kind, 'edges': []}
    if N == 0:
        return out
    n = scen.n
    tick_ok = (run.topo_tick >= 0) & (run.topo_tick < run.ticks)
    key = run.topo_src[tick_ok] * n + run.topo_dst[tick_ok]
    tks = run.topo_tick[tick_ok]
    emax = {int(s) * n + int(d): e for e, (s, d) in enumerate(zip(src, dst))}
    in_emax = np.isin(key, np.fromiter(emax, dtype=np.int64, count=len(emax)))
    out['links_outside_E_max'] = int((~in_emax).sum()) if scen.links.kind == 'list' else 0
    # open matrix (ticks observed x E_max edges)
    obs_ticks = np.flatnonzero(run.topo_present)
    row_of = np.full(run.ticks, -1)
    row_of[obs_ticks] = np.arange(N)
    E = len(src)
    open_ = np.zeros((N, E), dtype=bool)
    ek = np.array([emax.get(int(k), -1) for k in key[in_emax].tolist()], dtype=np.int64) \
        if E <= 4096 else np.searchsorted(np.array(sorted(emax)), key[in_emax])
    if E > 4096:  # map sorted keys back to edge numbers
        order_keys = np.array(sorted(emax))
        edge_num = np.array([emax[int(k)] for k in order_keys])
        ek = edge_num[ek]
    open_[row_of[tks[in_emax]], ek] = True
    freq = open_.mean(axis=0)
    edges = []
    for e in range(E):
        p = float(prob[e])
        sd = math.sqrt(p * (1 - p) / N) if 0 < p < 1 else 0.0
        z = (freq[e] - p) / sd if sd > 0 else (0.0 if abs(freq[e] - p) < 1e-12 else math.inf)
        edges.append({'source': int(src[e]), 'target': int(dst[e]), 'nominal': p,
                      'frequency': float(freq[e]), 'z': float(z)})
    out['edges'] = edges
    out['max_abs_z'] = float(max((abs(e['z']) for e in edges), default=0.0))
    # A2b: independence of the random links (pairwise and over time)
    rnd = [e for e in range(E) if 0 < prob[e] < 1]
    pairs = []
    for a in range(len(rnd)):
        for b in range(a + 1, len(rnd)):
            x, y = open_[:, rnd[a]].astype(float), open_[:, rnd[b]].astype(float)
            if x.std() > 0 and y.std() > 0:
                pairs.append({'links': [[int(src[rnd[a]]), int(dst[rnd[a]])],
                                        [int(src[rnd[b]]), int(dst[rnd[b]])]],
                              'correlation': float(np.corrcoef(x, y)[0, 1])})
    lag = []
    for e in rnd:
        x = open_[:, e].astype(float)
        if N > 2 and x[1:].std() > 0 and x[:-1].std() > 0:
            lag.append({'link': [int(src[e]), int(dst[e])],
                        'lag1_autocorrelation': float(np.corrcoef(x[1:], x[:-1])[0, 1])})
    bound = 3.0 / math.sqrt(N) if N else math.inf
    out['independence'] = {
        'pairs': pairs[:50], 'lag1': lag[:50], 'bound_3_over_sqrt_N': bound,
        'holds': bool(all(abs(p['correlation']) <= bound for p in pairs)
                      and all(abs(v['lag1_autocorrelation']) <= bound for v in lag)),
        'random_links': len(rnd)}
    if scen.links.kind == 'ring_random':
        extra = int((~in_emax).sum())
        pairs_n = n * (n - 1) / 2
        out['extra_pair_frequency'] = float(extra / 2 / N / pairs_n) if N else None
        out['extra_pair_nominal'] = scen.links.extra_pair_probability(n)
    return out


def _noise_estimate(run: Run) -> dict[str, Any]:
    """sigma from control residuals: r = published - recomputed from true queues and delays.

    The LoadStamped of tick t carries the control of tick t - 1: u = alpha p_i sum_j b_ij
    ((q_j(t-1-d_j) + e_j) / p_j - (q_i(t-1) + e_i) / p_i). So r = alpha p_i (sum_j b_ij e_j
    / p_j - e_i sum_j b_ij / p_i), with Var r = s_nb^2 A + s_own^2 B, A = alpha^2 p_i^2
    sum_j b_ij^2 / p_j^2, B = alpha^2 (sum_j b_ij)^2: least squares for (s_nb^2, s_own^2)
    and the pooled sigma^2 = mean(r^2 / (A + B)) when both are equal (the scenarios' case).
    """
    meas = run.scenario.measurement
    nominal = {'kind': meas.noise, 'sigma_own': meas.sigma_own,
               'sigma_neighbor': meas.sigma_neighbor}
    D = run.delays
    if not len(D['delay']):
        return {'identifiable': False, 'nominal': nominal,
                'note': 'no LinkDelay in the bag: the noise is not identifiable; nominal given'}
    T, n = run.ticks, run.n
    q, p = run.loads['queue_length'], run.loads['productivity']
    ctrl, step = run.loads['control'], run.loads['step_size']
    t = D['tick']
    i, j, d = D['agent'], D['neighbor'], D['delay']
    ok = (t + 1 < T) & (t - d >= 0) & (i < n) & (j < n) & (j >= 0) & (i >= 0)
    t, i, j, d = t[ok], i[ok], j[ok], d[ok]
    qj = q[t - d, j]
    pj = p[t - d, j]
    qi = q[t, i]
    pi = p[t, i]
    b = protocol.edge_weights(run.scenario.protocol.weights, pj, pi)
    term = b * (qj / pj - qi / pi)
    b2 = b * b / (pj * pj)
    # group by (agent, tick)
    g = t * n + i
    order = np.argsort(g, kind='stable')
    gs = g[order]
    uniq, start = np.unique(gs, return_index=True)
    sum_term = np.add.reduceat(term[order], start)
    sum_b = np.add.reduceat(b[order], start)
    sum_b2 = np.add.reduceat(b2[order], start)
    gt, gi = uniq // n, uniq % n
    alpha = step[gt + 1, gi]
    pp = p[gt, gi]
    recomputed = alpha * pp * sum_term
    published = ctrl[gt + 1, gi]
    r = published - recomputed
    A = alpha ** 2 * pp ** 2 * sum_b2
    B = alpha ** 2 * sum_b ** 2
    good = np.isfinite(r) & np.isfinite(A) & np.isfinite(B) & (A + B > 0)
    # in the fluid mode an agent's control is 0 when its queue clip... (kept as published)
    r, A, B = r[good], A[good], B[good]
    if r.size < 3:
        return {'identifiable': False, 'nominal': nominal, 'samples': int(r.size),
                'note': 'too few (agent, tick) samples with both queues in the bag'}
    pooled = float(np.mean(r * r / (A + B)))
    M = np.stack([A, B], axis=1)
    try:
        sol, *_ = np.linalg.lstsq(M, r * r, rcond=None)
        s_nb2, s_own2 = float(sol[0]), float(sol[1])
    except np.linalg.LinAlgError:
        s_nb2 = s_own2 = float('nan')
    z = r / np.sqrt(A + B)
    mean_z = float(z.mean())
    return {
        'identifiable': True, 'nominal': nominal, 'samples': int(r.size),
        'sigma': math.sqrt(max(pooled, 0.0)),
        'sigma_neighbor': math.sqrt(s_nb2) if s_nb2 >= 0 else None,
        'sigma_own': math.sqrt(s_own2) if s_own2 >= 0 else None,
        'residual_mean_over_sd': mean_z,
        'centred_z': float(mean_z * math.sqrt(r.size) / max(float(z.std()), 1e-300)),
        'residual_rms': float(np.sqrt(np.mean(r * r))),
        'note': ('from the residual of LoadStamped.control against the control recomputed '
                 'from the true queues, the delays of LinkDelay and the weights'),
    }


def _latency(run: Run) -> dict[str, Any]:
    ok = run.present & (run.stamp_ns > 0) & (run.recv_ns > 0)
    if not ok.any():
        return {'samples': 0}
    ms = (run.recv_ns[ok] - run.stamp_ns[ok]) / 1e6
    per = [float(np.median((run.recv_ns[ok[:, i], i] - run.stamp_ns[ok[:, i], i]) / 1e6))
           if ok[:, i].any() else None for i in range(run.n)]
    tick_ms = run.tick_period * 1e3
    return {'samples': int(ms.size), 'mean_ms': float(ms.mean()),
            'median_ms': float(np.median(ms)), 'p95_ms': float(np.percentile(ms, 95)),
            'p99_ms': float(np.percentile(ms, 99)), 'max_ms': float(ms.max()),
            'min_ms': float(ms.min()), 'tick_ms': tick_ms,
            'over_half_tick': float((ms > tick_ms / 2).mean()),
            'per_agent_median_ms': per,
            'note': 'bag (recorder receive) time minus LoadStamped.header.stamp',
            'values_ms': ms}


# -- the averaged model from the estimates --------------------------------------------------

def estimated_scenario(run: Run, est: dict[str, Any]) -> Scenario:
    """The scenario with link probabilities and delay probabilities from the bag."""
    scen = run.scenario
    links = scen.links
    lk = est['links']
    if links.kind == 'list' and lk.get('edges'):
        freq = tuple(float(e['frequency']) for e in lk['edges'])
        links = replace(links, probabilities=freq)
    meas = scen.measurement
    de = est['delays']
    if de.get('p_k'):
        pk = tuple(de['p_k'])
        overrides = tuple((e['source'], e['target'], tuple(e['p_k'])) for e in de['per_link']
                          if e['samples'] >= MIN_LINK_SAMPLES and len(e['p_k']) == len(pk))
        meas = replace(meas, delay_probabilities=pk, link_delay_probabilities=overrides)
    ne = est['noise']
    if ne.get('identifiable') and ne.get('sigma') is not None:
        meas = replace(meas, sigma_own=float(ne['sigma']), sigma_neighbor=float(ne['sigma']))
    return replace(scen, name=scen.name + ' (estimated)', links=links, measurement=meas)


def _distance(x: np.ndarray, avg: np.ndarray) -> dict[str, Any]:
    d2 = ((x - avg) ** 2).sum(axis=1)
    # the same without the common level: how far the disagreement is from the model's
    dc = (((x - x.mean(axis=1, keepdims=True)) - (avg - avg.mean(axis=1, keepdims=True)))
          ** 2).sum(axis=1)
    T = len(d2)
    t = np.arange(T)
    half = T // 2
    slope = float(np.polyfit(t, d2, 1)[0]) if T > 2 else 0.0
    return {'max': float(d2.max()), 'tick_of_max': int(d2.argmax()), 'final': float(d2[-1]),
            'mean': float(d2.mean()),
            'mean_first_half': float(d2[:max(half, 1)].mean()),
            'mean_second_half': float(d2[half:].mean()) if T > 1 else float(d2[-1]),
            'slope_per_tick': slope,
            'trend': ('growing' if T > 3 and d2[half:].mean() > 2 * d2[:half].mean()
                      else 'shrinking' if T > 3 and d2[half:].mean() < 0.5 * d2[:half].mean()
                      else 'flat'),
            'series': d2, 'disagreement_max': float(dc.max()),
            'disagreement_final': float(dc[-1]), 'disagreement_series': dc,
            'level_offset_final': float(x[-1].mean() - avg[-1].mean())}


def compare_theory(run: Run, met: dict[str, Any], est: dict[str, Any],
                   eps: tuple[float, ...] = (0.1, 1.0)) -> dict[str, Any]:
    """Measured against the averaged models (nominal and estimated) and the paper's T(eps)."""
    x = met['x']
    T = run.ticks
    models = {'nominal': run.scenario, 'estimated': estimated_scenario(run, est)}
    out: dict[str, Any] = {'eps': list(eps), 'models': {}}
    for name, scen in models.items():
        entry: dict[str, Any] = {}
        try:
            avg = theory.averaged_trajectory(scen, T - 1, kind='discrete', variant='protocol')
            entry['trajectory'] = avg
            entry['distance'] = _distance(x, avg)
            entry['averaged_time_to_eps'] = {
                str(e): paper.measured_time_to_consensus(avg, e) for e in eps}
        except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
            entry['error'] = str(err).splitlines()[0]
        try:
            rep = theory.analyse(scen, eps=eps)
            entry['theory'] = rep
            entry['T'] = {}
            for e in eps:
                row = {}
                for variant, star in (('printed', 'mean_x0'), ('protocol', 'lemma')):
                    hit = next((r for r in rep['variants'][variant]['T']
                                if r['eps'] == e and r['x_star'] == star), None)
                    row[variant] = None if hit is None else {
                        'T_tau': hit['T_tau'], 'T_ticks': hit['T_ticks'],
                        'T_first_tick': hit['T_first_tick'], 'T33_ticks': hit['T33_ticks']}
                entry['T'][str(e)] = row
            entry['abs_re_lambda2'] = {v: rep['variants'][v]['abs_re_lambda2']
                                       for v in ('printed', 'protocol')}
            entry['step_condition'] = {v: rep['variants'][v]['step_condition']
                                       for v in ('printed', 'protocol')}
            entry['a3'] = rep['a3']
        except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
            entry['theory_error'] = str(err).splitlines()[0]
        out['models'][name] = entry
    out['measured_time_to_eps'] = {str(e): paper.measured_time_to_consensus(x, e) for e in eps}
    out['mean_square_floor'] = paper.mean_square_floor(x, tail=min(50, T))
    x0 = theory.initial_loads(run.scenario)
    out['x0_mismatch'] = float(np.abs(x[0] - x0).max()) if T else None
    out['assumptions'] = _assumptions(run, est, out)
    return out


def _assumptions(run: Run, est: dict[str, Any], cmp: dict[str, Any]) -> dict[str, Any]:
    scen = run.scenario
    noise = est['noise']
    links = est['links']
    delays = est['delays']
    nom = cmp['models']['nominal']
    estd = cmp['models']['estimated']
    a: dict[str, Any] = {}
    a['A1'] = {'holds': True,
               'text': ('f(x, u) = u (Lipschitz): the fluid step q += p u' if run.mode == 'paper'
                        else 'f(x, u) = u up to whole-job rounding of the flows (jobs mode)')}
    centred = noise.get('centred_z')
    a['A2a'] = {'holds': scen.measurement.noise in ('none', 'normal', 'uniform'),
                'nominal': noise['nominal'],
                'empirical_centred_z': centred,
                'empirical_holds': None if centred is None else bool(abs(centred) < 4.0),
                'text': f'noise {scen.measurement.noise} is centred by construction'
                        + (f'; residual mean z = {centred:.2f}' if centred is not None else '')}
    ind = links.get('independence') or {}
    a['A2b'] = {'holds': ind.get('holds'), 'max_abs_z_frequency': links.get('max_abs_z'),
                'text': ('link appearances: frequencies vs probabilities (max |z| '
                         f'{links.get("max_abs_z", float("nan")):.2f}), pairwise and lag-1 '
                         f'correlations within 3/sqrt(N) = {ind.get("bound_3_over_sqrt_N", 0):.3f}'
                         if ind else 'no TopologyUpdate: not checked')}
    a['A2c'] = {'holds': True, 'text': f'weights b_ij fixed by rule {scen.protocol.weights!r} '
                '(deterministic, hence independent)'}
    om = delays.get('observed_max')
    a['A2d'] = {'holds': None if om is None else bool(om <= scen.measurement.max_delay),
                'observed_max': om, 'dmax': scen.measurement.max_delay,
                'text': (f'observed max delay {om} vs dmax {scen.measurement.max_delay}'
                         if om is not None else 'no LinkDelay: not checked')}
    a['A3'] = {'holds': nom.get('a3', {}).get('holds'),
               'estimated_holds': estd.get('a3', {}).get('holds'),
               'root': nom.get('a3', {}).get('root'),
               'text': 'spanning tree of E_max and a nonzero A_max entry per link'}
    sc = nom.get('step_condition', {}).get('protocol', {})
    a['step'] = {'holds': sc.get('holds'), 'alpha': sc.get('alpha'), 'bound': sc.get('bound'),
                 'text': 'alpha < 1 / d_max (protocol variant)'}
    a['inside'] = bool(all(v.get('holds') in (True, None) for k, v in a.items()
                           if isinstance(v, dict) and k != 'inside'))
    return a


# -- everything ---------------------------------------------------------------------------

def analyse_run(run: Run, eps: tuple[float, ...] = (0.1, 1.0)) -> dict[str, Any]:
    """metrics, ledger, estimates and the comparison of one run (arrays included)."""
    met = metrics(run)
    led = ledger(run)
    est = estimates(run)
    cmp = compare_theory(run, met, est, eps)
    return {'run': run, 'metrics': met, 'ledger': led, 'estimates': est, 'compare': cmp}


def summary_rows(result: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(figure, predicted, measured) rows of the predicted-against-measured table."""
    run, met, led, est, cmp = (result[k] for k in ('run', 'metrics', 'ledger', 'estimates',
                                                    'compare'))
    nom = cmp['models']['nominal']
    estd = cmp['models']['estimated']
    rows: list[tuple[str, str, str]] = []
    for e in cmp['eps']:
        T = (nom.get('T') or {}).get(str(e), {})
        meas = cmp['measured_time_to_eps'][str(e)]
        avg_t = (nom.get('averaged_time_to_eps') or {}).get(str(e))
        for variant in ('printed', 'protocol'):
            v = T.get(variant) if T else None
            rows.append((f'T({e:g}) [{variant}], ticks',
                         _f(v['T_ticks'] if v else None, '.1f'),
                         _never(meas, T.get('protocol') is not None, run.ticks)))
        rows.append((f'T({e:g}) of the averaged model (nominal), ticks', _f(avg_t, 'd'),
                     _never(meas, True, run.ticks)))
    dn = nom.get('distance', {})
    de = estd.get('distance', {})
    # Theorems 2-4 bound E max_t ||x_t - xbar(tau_t)||^2 by C1 e^{C2 tau} alpha with
    # constants the paper does not give: the prediction is 'small, of order alpha'
    rows.append(('max_t ||x_t - xbar(tau_t)||^2 (nominal / estimated model)',
                 'O(alpha) (Thm. 4; C1, C2 not given)',
                 f'{_f(dn.get("max"), ".4g")} / {_f(de.get("max"), ".4g")} at tick '
                 f'{dn.get("tick_of_max", "?")} ({dn.get("trend", "?")})'))
    rows.append(('last tick ||x_t - xbar(tau_t)||^2 (nominal / estimated)',
                 'O(alpha)', f'{_f(dn.get("final"), ".4g")} / {_f(de.get("final"), ".4g")}'))
    d = est['delays']
    if d.get('p_k'):
        rows.append(('delay p_k', _list(d['nominal']), _list(d['p_k'])))
        rows.append(('max delay (ticks)', str(d['nominal_max']), str(d['observed_max'])))
    lk = est['links']
    for e in lk.get('edges', []):
        if 0 < e['nominal'] < 1:
            rows.append((f'P(link {e["source"]}->{e["target"]})', f'{e["nominal"]:.3f}',
                         f'{e["frequency"]:.3f} (z {e["z"]:+.2f})'))
    nz = est['noise']
    rows.append(('noise sigma', f'{nz["nominal"]["sigma_own"]:g} ({nz["nominal"]["kind"]})',
                 _f(nz.get('sigma'), '.3f') if nz.get('identifiable') else 'not identifiable'))
    lat = est['latency']
    if lat.get('samples'):
        rows.append(('network latency ms (median / p95 / max)', '-',
                     f'{lat["median_ms"]:.2f} / {lat["p95_ms"]:.2f} / {lat["max_ms"]:.2f}'))
    sc = (nom.get('step_condition') or {}).get('protocol', {})
    if sc:
        rows.append(('step condition alpha < 1/d_max', f'{sc["alpha"]:g} < '
                     f'{_f(sc["bound"], ".4g")}', 'holds' if sc['holds'] else 'violated'))
    rows.append(('final Err(t) / |D(t)|', '-',
                 f'{met["final"]["err"]:.4g} / {met["final"]["max_dev"]:.4g}'))
    rows.append(('mean-square floor (last 50 ticks)', '-', f'{cmp["mean_square_floor"]:.4g}'))
    if led['kind'] == 'jobs':
        s = led['status']
        rows.append(('job ledger', 'balanced',
                     ('balanced' if led['balanced'] else 'NOT balanced')
                     + ('' if led.get('bag_complete', True) else ' - bag incomplete')
                     + f' ({s["arrived"]} jobs: {s["completed"]} completed, {s["queued"]} '
                     f'queued, {s["in_flight"]} in flight)'))
    else:
        rows.append(('work created by the fluid protocol', '0 if conserving',
                     f'{led["created_work"]:.4g}'))
    rows.append(('makespan (ticks)', '-', _f(met['makespan'], 'd') if met['makespan']
                 is not None else f'not reached in {run.ticks} ticks'))
    rows.append(('inside the paper\'s assumptions', '-',
                 'yes' if cmp['assumptions']['inside'] else 'no'))
    return rows


def _f(v: Any, spec: str) -> str:
    if v is None:
        return '-'
    try:
        if spec == 'd':
            return f'{int(v)}'
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v)


def _never(meas: int | None, _: bool, ticks: int) -> str:
    return str(meas) if meas is not None else f'not within {ticks} ticks'


def _list(v: list[float]) -> str:
    return '[' + ', '.join(f'{x:.3f}' for x in v) + ']'

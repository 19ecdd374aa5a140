"""A recorded run read back from its bag: arrays per tick and agent, the scenario."""


from __future__ import annotations

from array import array
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lb_consensus import bags
from lb_consensus.core.scenario import parse_scenario, Scenario, ScenarioError

__all__ = ['AnalysisError', 'Run', 'LOAD_FIELDS', 'MIN_LINK_SAMPLES', 'load_run']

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


def _last_rows(run: Run) -> np.ndarray:
    """Per agent the tick of its last LoadStamped (-1: none)."""
    T = run.ticks
    last = np.where(run.present.any(axis=0), T - 1 - np.argmax(run.present[::-1], axis=0), -1)
    return last

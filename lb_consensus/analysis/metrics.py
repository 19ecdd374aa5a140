"""Metrics of a run: its loads against consensus, arrivals, sojourn times."""


from __future__ import annotations

import math
from typing import Any

import numpy as np

from lb_consensus.core import workload
from lb_consensus.analysis.run import _last_rows, Run

__all__ = ['metrics']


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


def _initial_jobs(run: Run) -> workload.Jobs:
    return workload.initial_jobs(run.scenario)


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

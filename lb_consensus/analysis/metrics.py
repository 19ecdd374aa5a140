"""Metrics of a run: its loads against consensus, arrivals, sojourn times."""


from __future__ import annotations

from typing import NotRequired, TypedDict

import numpy as np

from lb_consensus.analysis.run import Run

__all__ = ['FinalFigures', 'Metrics', 'Sojourn', 'SojournStats', 'metrics']


class FinalFigures(TypedDict):
    """The figures of the last tick."""

    err: float  # Err(t) at the last tick, x* = xbar
    max_dev: float  # |D(t)| = max_i |x_i - xbar| at the last tick
    xbar: float  # sum q / sum p at the last tick
    queued_work: float  # sum of the queues at the last tick, work units
    jobs_in_queue: int  # jobs queued at the last tick (0 in paper mode)


class SojournStats(TypedDict):
    """Sojourn times (completion tick - arrival tick) of completed jobs; only ``completed``
    when none completed."""

    completed: int  # jobs completed (first completion of each id, matched to its arrival)
    mean: NotRequired[float]  # mean sojourn, ticks (when completed > 0)
    median: NotRequired[float]  # median sojourn, ticks (when completed > 0)
    p95: NotRequired[float]  # 95th percentile, ticks (when completed > 0)
    max: NotRequired[float]  # longest sojourn, ticks (when completed > 0)


class Sojourn(SojournStats):
    """All completed jobs, and the initial and new ones apart (when any completed)."""

    initial_jobs: NotRequired[SojournStats]  # the initial jobs alone (when some job completed)
    new_jobs: NotRequired[SojournStats]  # the jobs of arrival batches alone (when some completed)
    values: NotRequired[np.ndarray]  # per completed job, float64 ticks (when some completed)


class Metrics(TypedDict):
    """Per-tick arrays over ticks 0..T-1 (``x``, ``q``: (T, n)) and the run's figures."""

    ticks: np.ndarray  # (T,) 0..T-1
    x: np.ndarray  # (T, n) loads q / p
    q: np.ndarray  # (T, n) queues, work units; missing ticks carry the last value
    xbar: np.ndarray  # (T,) sum q / sum p
    err: np.ndarray  # (T,) Err(t), x* = xbar
    max_dev: np.ndarray  # (T,) |D(t)| = max_i |x_i - xbar|
    queued_work: np.ndarray  # (T,) sum of the queues, work units
    jobs_in_queue: np.ndarray  # (T,) jobs queued, all agents (0 in paper mode)
    transfers_pending: np.ndarray  # (T,) transfers sent and not yet acknowledged, all agents
    makespan: int | None  # tick all queues empty, >= last arrival; None: not in the bag
    sojourn: Sojourn | None  # jobs mode only; None in paper mode
    final: FinalFigures  # the figures of the last tick


# -- metrics --------------------------------------------------------------------------------

def metrics(run: Run) -> Metrics:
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
    # makespan: the first tick from which every queue is empty, after the last arrival
    last_arrival = int(run.arrivals['tick'].max()) if len(run.arrivals['tick']) else 0
    empty = (q.sum(axis=1) <= 1e-9) & (pending == 0)
    if run.mode == 'jobs':
        empty &= jobs_queued == 0
    bad = np.flatnonzero(~empty)
    first_empty = 0 if not len(bad) else int(bad[-1]) + 1
    return {
        'ticks': np.arange(run.ticks), 'x': x, 'q': q, 'xbar': xbar, 'err': err,
        'max_dev': max_dev, 'queued_work': q.sum(axis=1), 'jobs_in_queue': jobs_queued,
        'transfers_pending': pending,
        'makespan': max(first_empty, last_arrival) if first_empty < run.ticks else None,
        'sojourn': _sojourn(run) if run.mode == 'jobs' else None,
        'final': {'err': float(err[-1]), 'max_dev': float(max_dev[-1]),
                  'xbar': float(xbar[-1]), 'queued_work': float(q[-1].sum()),
                  'jobs_in_queue': int(jobs_queued[-1])},
    }


def _sojourn(run: Run) -> Sojourn:
    jobs = run.arrived_jobs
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

    def stats(v: np.ndarray) -> SojournStats:
        if not v.size:
            return {'completed': 0}
        return {'completed': int(v.size), 'mean': float(v.mean()),
                'median': float(np.median(v)), 'p95': float(np.percentile(v, 95)),
                'max': float(v.max())}

    return {**stats(so), 'initial_jobs': stats(so[init]), 'new_jobs': stats(so[~init]),
            'values': so}

"""Measured productivity (core.productivity, and AgentCore with productivity_source
'measured'): the estimate of a steady worker, its tracking time after a speed change, the
clamp, the neighbours' range check, the caps and the journal. No ROS."""

from __future__ import annotations

import dataclasses
import heapq
import json
import math

import numpy as np
import pytest

from conftest import REPO
from lb_consensus.core.agent_core import (AgentConfig, AgentCore, EndedJob,
                                          MeasurementRefused, TickActions)
from lb_consensus.core.productivity import ProductivityEstimator, tracking_ticks
from lb_consensus.core.realjobs import Limits
from lb_consensus.core.scenario import load_scenario

SIX = load_scenario(REPO / 'config' / 'six_node_real.yaml')
T = 0.1  # seconds per tick


def worker_run(est: ProductivityEstimator, costs, speeds, concurrency: int,
               ticks: int) -> list[float]:
    """A sleep worker with ``concurrency`` slots, never idle, runs ``costs`` in turn; a job
    runs cost / p ticks at the productivity ``speeds(t)`` of the tick it starts in; its
    outcome is heard in the tick it ends in. The estimate after each tick."""
    jobs = iter(costs)
    slots = [(0.0, k) for k in range(concurrency)]  # (free at, slot)
    done: list[tuple[float, float, float]] = []  # (finish, cost, run)
    out = []
    for t in range(ticks):
        while slots and slots[0][0] < t + 1:
            start, k = heapq.heappop(slots)
            cost = next(jobs)
            run = cost / speeds(math.floor(start))
            heapq.heappush(done, (start + run, cost, run))
            heapq.heappush(slots, (start + run, k))
        while done and done[0][0] < t + 1:
            _, cost, run = heapq.heappop(done)
            est.observe(t, cost, run)
        out.append(est.tick(t))
    return out


@pytest.mark.parametrize('concurrency', [1, 3])
def test_a_steady_worker_gives_its_speed_whatever_its_concurrency(concurrency):
    rng = np.random.default_rng(1)
    est = ProductivityEstimator(1.7, window=20)
    assert est.value == 1.7  # the configured p until a sample
    values = worker_run(est, rng.uniform(2.0, 6.0, 10_000), lambda t: 1.2, concurrency, 200)
    assert values[-1] == pytest.approx(1.2, rel=1e-9)


@pytest.mark.parametrize('p_old, p_new', [(2.0, 1.0), (0.75, 0.375), (1.0, 2.5)])
@pytest.mark.parametrize('window', [10, 20])
def test_after_a_speed_change_the_estimate_follows_within_the_stated_ticks(p_old, p_new,
                                                                          window):
    # the scenario's job sizes: costs of 2 to 6 work units, up to 3 jobs at once
    rng = np.random.default_rng(7)
    t0, cost_max = 100, 6.0
    est = ProductivityEstimator(p_old, window=window)
    values = worker_run(est, rng.uniform(2.0, cost_max, 100_000),
                        lambda t: p_old if t < t0 else p_new, 3, 400)
    n = tracking_ticks(window, cost_max, p_old, p_new)
    assert all(v == pytest.approx(p_old) for v in values[window:t0])
    # within 10 % from t0 + n on (exactly p_new: every sample ran at the new speed)
    assert all(abs(v - p_new) <= 0.1 * p_new for v in values[t0 + n:]), values[t0:t0 + n + 5]
    assert values[t0 + n] == pytest.approx(p_new)
    # and not long before: the bound is not loose by more than the longest job at p_new
    first = next(k for k, v in enumerate(values[t0:]) if abs(v - p_new) <= 0.1 * p_new)
    assert first >= window // 2


def test_an_idle_worker_keeps_the_estimate_and_the_estimate_is_clamped():
    est = ProductivityEstimator(2.0, window=5, tolerance=4.0)
    assert est.observe(0, 3.0, 2.0) and est.value == 1.5
    for t in range(1, 50):  # no completions: the last estimate stands
        assert est.value == 1.5
    est.observe(60, 100.0, 1.0)  # stamps off: 100 per tick, clamped to 2 * 4
    assert est.value == 8.0 and (est.low, est.high) == (0.5, 8.0)
    est.observe(70, 1.0, 100.0)
    assert est.value == 0.5
    assert not est.observe(80, 1.0, 0.0) and not est.observe(80, float('nan'), 1.0)
    assert est.samples == 3
    for bad in (dict(window=0), dict(window=2.5), dict(tolerance=0.5)):
        with pytest.raises(ValueError):
            ProductivityEstimator(1.0, **bad)


def measured_core(agent: int = 0, source: str = 'measured', **kw) -> AgentCore:
    cfg = AgentConfig.from_scenario(SIX, agent, mode='jobs')
    cfg = dataclasses.replace(cfg, executor='action', productivity_source=source,
                              productivity_window=10, tick_period=T, **kw)
    return AgentCore(cfg, initial_jobs=[], initial_queue=0.0)


def run_jobs(c: AgentCore, t: int, count: int, cost: float, p_worker: float) -> None:
    """Tick t: ``count`` jobs of ``cost`` submitted, dispatched and ended after running
    cost / p_worker ticks; then the tick's finish."""
    c.publish_state(t)
    _, jobs = c.submit([(f'k{t}-{k}', cost, b'') for k in range(count)], limits=Limits(),
                       default_cost=1.0, tick=t, now_ns=0)
    for job in c.dispatch(count):
        run_ns = int(cost / p_worker * T * 1e9)
        assert c.on_outcome(job.id, EndedJob(job, 0, '', 'w', 0, 10**9, 10**9 + run_ns)) \
            == 'ended'
    c.finish(t, TickActions(step_size=0.1))


def test_the_agent_uses_and_journals_the_measured_productivity():
    c = measured_core()
    assert c.p == 2.0 and c.estimator is not None
    for t in range(20):
        run_jobs(c, t, 2, 3.0, 1.0)  # the worker runs at p = 1, not the scenario's 2
    assert c.p == pytest.approx(1.0)
    assert c.publish_state(20) == 0.0  # (the node publishes core.p in LoadStamped)
    snap = json.loads(json.dumps(c.snapshot()))
    again = measured_core()
    again.restore(snap)
    assert again.p == pytest.approx(1.0) and again.estimator.snapshot() == \
        c.estimator.snapshot()
    # a failed job, or the configured source, changes nothing
    fixed = measured_core(source='configured')
    assert fixed.estimator is None
    for t in range(20):
        run_jobs(fixed, t, 2, 3.0, 1.0)
    assert fixed.p == 2.0 and fixed.snapshot()['productivity'] is None
    before = c.estimator.samples
    c.publish_state(21)
    _, (job,) = c.submit([('bad', 1.0, b'')], limits=Limits(), default_cost=1.0, tick=21,
                         now_ns=0)
    c.dispatch(1)
    c.on_outcome(job.id, EndedJob(job, 1, 'exit code 3', 'w', 3, 10**9, 10**9 + 1))
    assert c.estimator.samples == before


def test_a_neighbours_productivity_is_range_checked_with_measured_p():
    # agent 0 hears agents 1 (p 0.75) and 2 (p 1.2)
    c = measured_core(productivity_tolerance=4.0)
    for p in (0.75 / 4, 0.5, 0.75, 3.0):
        c.on_load(1, 1, 0, 1.0, p, 0)
    for p in (0.75 / 4 * 0.99, 3.01):
        with pytest.raises(MeasurementRefused, match=r'outside \[0.1875, 3\]'):
            c.on_load(1, 1, 0, 1.0, p, 0)
    assert c.counters['measurements_refused'] == 2
    exact = measured_core(source='configured')
    with pytest.raises(MeasurementRefused, match="not the scenario's 0.75"):
        exact.on_load(1, 1, 0, 1.0, 0.5, 0)


def test_caps_and_handoff_use_the_last_heard_productivity():
    # agent 4 hears 5 (p 2.1): 5's pulls are capped with 5's p as last heard
    c = measured_core(agent=4)
    assert c.neighbour_p(5) == pytest.approx(2.1 * 4)  # unheard: the most it may claim
    c.on_load(5, 5, 0, 0.0, 1.05, 0)
    assert c.neighbour_p(5) == 1.05
    c.publish_state(0)
    c.submit([(f'k{k}', 1.0, b'') for k in range(40)], limits=Limits(), default_cost=1.0,
             tick=0, now_ns=0)
    c.publish_state(1)
    heard = c._request_cap(5, 0.1)
    c.on_load(5, 5, 1, 0.0, 2.1, 0)
    assert c._request_cap(5, 0.1) > heard  # a faster requester may ask more
    fixed = measured_core(agent=4, source='configured')
    assert fixed.neighbour_p(5) == 2.1

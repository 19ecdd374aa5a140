"""Work stealing (AgentConfig.balancing 'steal'): AgentCores wired by hand, no ROS.

An agent about to idle pulls from its most loaded open in-neighbour, one steal at a time;
the giver answers with whole jobs (at least one, its head stays); jobs move by the
acknowledged transfers, so every job is served exactly once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import REPO
from lb_consensus.core.agent_core import (AgentConfig, AgentCore, JobRecord,
                                          STEAL_LOOKAHEAD)
from lb_consensus.core.scenario import load_scenario

SCENARIO = load_scenario(REPO / 'config' / 'six_node_real.yaml')  # jobs mode, noise 0.5


def core(i: int, jobs: list[JobRecord] = (), *, balancing: str = 'steal',
         redistribution: bool = True, noise: bool = True) -> AgentCore:
    cfg = dataclasses.replace(AgentConfig.from_scenario(SCENARIO, i,
                                                        redistribution=redistribution),
                              balancing=balancing)
    if not noise:
        cfg = dataclasses.replace(cfg, noise='none', sigma_own=0.0, sigma_neighbor=0.0)
    return AgentCore(cfg, initial_jobs=list(jobs))


def jobs(first: int, count: int, cost: float = 2.0) -> list[JobRecord]:
    return [JobRecord(first + k, cost, 0, 0) for k in range(count)]


def hear(a: AgentCore, t: int, loads: dict[int, float]) -> None:
    """Agent a hears its in-neighbours' loads of ticks 0..t, every link open."""
    a.on_open_links(t, list(loads))
    for j, q in loads.items():
        for k in range(t + 1):
            a.on_load(j, j, k, q, SCENARIO.agents.productivity[j], 0)


@pytest.mark.parametrize('q1, q2, victim', [(20.0, 60.0, 2), (60.0, 20.0, 1)])
def test_an_idle_agent_steals_half_the_excess_of_its_most_loaded_neighbour(q1, q2, victim):
    a0 = core(0)  # agent 0 hears agents 1 and 2
    a0.publish_state(0)
    hear(a0, 0, {1: q1, 2: q2})
    act = a0.step(0)
    (giver, work), = act.requests
    assert giver == victim and not act.pushes
    # half the difference, with the neighbour's measured queue noisy (sigma 0.5)
    assert work == pytest.approx(max(q1, q2) / 2, abs=4 * 0.5)


def test_no_steal_with_enough_work_and_no_pushes_when_loaded():
    p0 = SCENARIO.agents.productivity[0]
    a0 = core(0, jobs(0, 50))  # 100 work units: far more than its neighbours
    a0.publish_state(0)
    hear(a0, 0, {1: 0.0, 2: 80.0})
    act = a0.step(0)
    assert act.requests == [] and act.pushes == []
    # just enough work left: still no steal; just under the lookahead: a steal
    for work, steals in ((STEAL_LOOKAHEAD * p0, False), (STEAL_LOOKAHEAD * p0 - 0.5, True)):
        a = core(0, [JobRecord(1, work, 0, 0)])
        a.publish_state(0)
        hear(a, 0, {1: 0.0, 2: 80.0})
        assert bool(a.step(0).requests) == steals, work


def test_no_steal_from_neighbours_within_the_noise_or_without_redistribution():
    a0 = core(0)
    a0.publish_state(0)
    hear(a0, 0, {1: 0.0, 2: 0.0})
    assert all(not core_step(a0, t).requests for t in range(20))  # noise alone: nothing
    off = core(0, redistribution=False)
    off.publish_state(0)
    hear(off, 0, {1: 50.0, 2: 80.0})
    assert not off.step(0).requests


def core_step(a: AgentCore, t: int):
    a.publish_state(t)
    hear(a, t, {1: 0.0, 2: 0.0})
    act = a.step(t)
    a.finish(t, act)
    return act


def test_at_most_one_steal_outstanding_and_again_after_retry_ticks_or_an_answer():
    a0 = core(0, noise=False)
    retry = a0.cfg.retry_ticks
    asked = []
    for t in range(2 * retry + 1):
        a0.publish_state(t)
        hear(a0, t, {1: 10.0, 2: 40.0})
        act = a0.step(t)
        asked += [t] * len(act.requests)
        a0.finish(t, act)
    assert asked == [0, retry, 2 * retry]  # unanswered: once per retry_ticks
    # an answer (jobs received) ends the outstanding steal: the next step may steal again
    t = 2 * retry + 1
    assert a0.on_transfer(2, 0, 0, 0, [JobRecord(99, 0.5, 0, 0)], t - 1).accepted
    a0.publish_state(t)
    hear(a0, t, {1: 10.0, 2: 40.0})
    assert a0.step(t).requests == [(2, pytest.approx((40.0 - 0.5) / 2))]


def test_the_giver_grants_the_steal_whole_jobs_at_least_one_and_keeps_its_head():
    giver = core(0, jobs(0, 10, cost=4.0))  # agent 5 hears agent 0: 5 steals from 0
    q = giver.publish_state(0)
    giver.on_open_links(0, [])
    act = giver.step(0)
    assert giver.on_request(5, 0, 1.0)  # less than one job: one job all the same
    assert giver.on_request(5, 1, 1e9)  # more than half its queue: capped
    giver.finish(0, act)
    moved = [j for tr in act.transfers for j in tr.jobs]
    assert [tr.receiver for tr in act.transfers] == [5, 5]
    assert len(act.transfers[0].jobs) == 1
    assert sum(j.complexity for j in moved) <= 4.0 + (q + 4 * 0.5) / 2 + 4.0
    assert giver.counters['requests_capped'] == 1
    assert 0 in giver.queue.ids()  # the head (in service) stays


class Ring:
    """Six AgentCores of six_node_real, with the nodes' three phases and perfect delivery."""

    def __init__(self, initial: list[JobRecord], **kw) -> None:
        self.agents = [core(i, initial if i == 0 else (), **kw) for i in range(SCENARIO.n)]
        self.src, self.dst, self.prob = SCENARIO.links.edge_arrays(SCENARIO.n)
        self.rng = np.random.default_rng(3)
        self.ids = {j.id for j in initial}
        self.done: list[int] = []

    def tick(self, t: int) -> None:
        states = [a.publish_state(t) for a in self.agents]
        open_ = self.rng.random(len(self.prob)) < self.prob
        for a in self.agents:
            a.on_topology(t, self.src[open_], self.dst[open_])
        for s, d in zip(self.src, self.dst):
            self.agents[d].on_load(int(s), int(s), t, states[s],
                                   SCENARIO.agents.productivity[s], 0)
        acts = [a.step(t) for a in self.agents]
        for a, act in zip(self.agents, acts):
            for giver, work in act.requests:
                self.agents[giver].on_request(a.id, t, work)
        for a, act in zip(self.agents, acts):
            a.finish(t, act)
            self.done += act.completed
            for tr in act.transfers:
                ack = self.agents[tr.receiver].on_transfer(a.id, tr.receiver, tr.transfer_id,
                                                           tr.acked_below, list(tr.jobs), t)
                a.on_ack(tr.transfer_id, tr.receiver, ack.accepted, t)

    def held(self) -> list[int]:
        return [j for a in self.agents for j in a.queued_ids() + a.pending_jobs()]


def run(ring: Ring, limit: int = 2000) -> int:
    """Ticks until every job is done, checking the ledger every tick; the makespan."""
    for t in range(limit):
        ring.tick(t)
        held = ring.held()
        assert len(held) == len(set(held)) and not set(held) & set(ring.done)
        assert sorted(held + ring.done) == sorted(ring.ids)  # every job exactly once
        if not held:
            return t + 1
    raise AssertionError(f'{len(ring.held())} jobs left after {limit} ticks')


def test_stealing_conserves_every_job_spreads_them_and_beats_no_redistribution():
    rng = np.random.default_rng(7)
    initial = [JobRecord(k, float(c), 0, 0) for k, c in
               enumerate(rng.exponential(3.0, 300) + 0.1)]
    steal = Ring(initial)
    makespan = run(steal)
    assert len(steal.done) == len(set(steal.done)) == 300
    ran = [a.counters['jobs_completed'] for a in steal.agents]
    assert all(n > 0 for n in ran), ran  # the steals cascade round the ring
    sent = sum(a.counters['jobs_sent'] for a in steal.agents)
    assert sent == sum(a.counters['jobs_received'] for a in steal.agents) > 0
    alone = run(Ring(initial, redistribution=False))
    total = sum(j.complexity for j in initial)
    assert makespan < alone / 2.5 and makespan >= total / sum(SCENARIO.agents.productivity)


def test_an_unknown_balancing_is_refused():
    cfg = dataclasses.replace(AgentConfig.from_scenario(SCENARIO, 0), balancing='central')
    with pytest.raises(ValueError, match="balancing: 'central' is not allowed; expected one "
                       'of consensus, steal'):
        AgentCore(cfg)

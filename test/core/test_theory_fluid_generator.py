"""The averaged model's structured generator (theory._FluidGenerator) against the dense row.

Large fluid scenarios (from theory.STRUCTURED_MIN_N agents) run the discrete averaged model
with the generator applied as sparse links plus a low-rank extra-pair part instead of the
dense n x n (dmax + 1) first row: equal to the dense product up to rounding (1e-12 here)
and the trajectories within 1e-9 relative. Smaller scenarios keep the dense product.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lb_consensus.core import theory
from lb_consensus.core.scenario import Links, load_scenario, parse_scenario

REPO = Path(__file__).resolve().parents[2]


def ring(n=40, *, weights='harmonic', delay=(0.5, 0.5), extra=None, low=0.5, high=1.5,
         link_delays=(), **raw_extra):
    raw = {
        'name': 'ring', 'seed': 3,
        'agents': {'count': n, 'productivity': {'kind': 'uniform', 'low': low, 'high': high},
                   'initial_queue': [float(v) for v in
                                     np.random.default_rng(1).uniform(0, 500, n)]},
        'links': {'kind': 'ring_random', 'extra_links': n if extra is None else extra},
        'protocol': {'weights': weights, 'mode': 'paper', 'step': 0.1},
        'measurement': {'delay': list(delay),
                        'link_delays': [{'source': s, 'target': t, 'delay': list(ps)}
                                        for s, t, ps in link_delays]},
    }
    raw.update(raw_extra)
    return parse_scenario(raw)


def paper_mode(sc):
    return sc.with_changes(protocol=replace(sc.protocol, mode='paper'))


def assert_same_product(sc, seeds=3):
    """_FluidGenerator(z) == dense first row @ z, relative to the largest term."""
    row = theory._first_row(sc, 'protocol')
    gen = theory._FluidGenerator(sc)
    for seed in range(seeds):
        z = np.random.default_rng(seed).uniform(0.0, 100.0, row.shape[1])
        want = row @ z
        scale = np.abs(row).sum(axis=1).max() * np.abs(z).max()
        np.testing.assert_allclose(gen(z), want, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize('weights', ['harmonic', 'paper', 'unit'])
@pytest.mark.parametrize('delay', [(1.0,), (0.5, 0.5), (0.2, 0.3, 0.5)])
def test_ring_random_matches_the_dense_row(weights, delay):
    assert_same_product(ring(weights=weights, delay=delay))


def test_low_rank_weights_are_used_and_the_dense_fallback_agrees(monkeypatch):
    sc = ring(300)
    gen = theory._FluidGenerator(sc)
    assert gen.low is not None and gen.low[0].shape[1] <= 16  # rank <= 16 on [0.5, 1.5]
    assert_same_product(sc)
    monkeypatch.setattr(theory, 'LOW_RANK_RANKS', ())  # no low rank: B applied densely
    gen = theory._FluidGenerator(sc)
    assert gen.low is None and gen.dense is not None
    assert_same_product(sc)


def test_a_random_matrix_has_no_low_rank():
    m = np.random.default_rng(0).uniform(size=(200, 200))
    assert theory._low_rank(m) is None
    q, v = theory._low_rank(np.outer(np.arange(1.0, 201.0), np.ones(200)))
    assert q.shape == (200, 16) and v.shape == (16, 200)


def test_wide_productivities_need_a_higher_rank_or_the_dense_weights():
    assert_same_product(ring(200, low=0.01, high=100.0))


def test_per_link_delays_on_ring_and_on_random_pairs():
    # (0, 1) and (5, 4) are ring links; (3, 17) only a possible random pair
    sc = ring(delay=(0.5, 0.5), link_delays=[(0, 1, (0.9, 0.1)), (5, 4, (0.0, 1.0)),
                                             (3, 17, (0.25, 0.75)), (0, 1, (0.3, 0.7))])
    assert_same_product(sc)


def test_no_extra_links_is_the_ring_alone():
    assert_same_product(ring(extra=0))


@pytest.mark.parametrize('name', ['six_node', 'six_node_arrivals', 'soak_16',
                                  'faults_six_node'])
def test_listed_links_match_the_dense_row(name):
    assert_same_product(paper_mode(load_scenario(REPO / 'config' / f'{name}.yaml')))


def test_repeated_links_and_self_links_count_as_the_dense_matrices_do():
    sc = ring(12, extra=0).with_changes(links=Links(
        kind='list', sources=(0, 1, 2, 0, 3, 4), targets=(1, 2, 3, 1, 3, 0),
        probabilities=(0.5, 1.0, 0.3, 0.8, 1.0, 0.6)))  # (0 -> 1) twice: the last wins
    assert_same_product(sc)


def _dense_and_structured(sc, monkeypatch, **kw):
    new = theory.averaged_trajectory(sc, **kw)
    with monkeypatch.context() as m:
        m.setattr(theory, 'STRUCTURED_MIN_N', 10**9)  # the dense row, as before
        old = theory.averaged_trajectory(sc, **kw)
    return new, old


@pytest.mark.parametrize('name, service', [('ring_1024', False), ('ring_1024_initial', True)])
def test_ring_1024_trajectory_within_1e_9_of_the_dense_model(name, service, monkeypatch):
    sc = paper_mode(load_scenario(REPO / 'config' / f'{name}.yaml'))
    assert sc.n >= theory.STRUCTURED_MIN_N
    new, old = _dense_and_structured(sc, monkeypatch, ticks=300, service=service)
    assert np.abs(old).max() > 100  # not a trivial (all zero) trajectory
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-9 * np.abs(old).max())


def test_a_decreasing_step_and_arrivals_stay_within_1e_9(monkeypatch):
    sc = ring(300, delay=(0.2, 0.3, 0.5), weights='paper',
              arrivals={'kind': 'stream', 'count': 30000, 'window': [1, 100],
                        'mean_interarrival': 0.003})
    sc = sc.with_changes(protocol=replace(sc.protocol, step=replace(
        sc.protocol.step, kind='decreasing', a=1.0, b=5.0)))
    new, old = _dense_and_structured(sc, monkeypatch, ticks=200)
    assert np.abs(old).max() > 10
    np.testing.assert_allclose(new, old, rtol=0, atol=1e-9 * np.abs(old).max())


def test_small_and_jobs_scenarios_keep_the_dense_row(monkeypatch):
    calls = []
    monkeypatch.setattr(theory, '_FluidGenerator', lambda sc: calls.append(sc))
    theory.averaged_trajectory(ring(40), 5)
    jobs = load_scenario(REPO / 'config' / 'ring_1024.yaml')
    assert jobs.protocol.mode == 'jobs'
    theory.averaged_trajectory(jobs, 2)
    theory.averaged_trajectory(paper_mode(jobs), 2, variant='printed')
    assert calls == []

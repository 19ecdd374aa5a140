"""The protocol core: one agent at a time equals the vectorised path; weights; flows conserve."""

from __future__ import annotations

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from conftest import REPO
from lb_consensus.core import protocol
from lb_consensus.core.scenario import load_scenario, ScenarioError
from lb_consensus.core.sim import reference_fluid, simulate

SIX = load_scenario(REPO / 'config' / 'six_node.yaml')


def test_one_agent_loop_equals_vectorised_six_node():
    # the same draws (links 1->0, 2->0 switching, delays, per-link noise), several ticks:
    # protocol.local_voting per agent in Python == protocol.local_voting_all over (R, E)
    loads, queues = reference_fluid(SIX, ticks=40, replicas=3)
    res = simulate(SIX, ticks=40, replicas=3, noise_sampling='link', record_dtype=np.float64,
                   theory=False)
    np.testing.assert_array_equal(res.queues, queues)
    np.testing.assert_array_equal(res.loads, loads)
    # and the run moved work: the loads are far from where they started
    assert np.abs(queues[-1] - queues[0]).max() > 100


def test_one_agent_loop_equals_vectorised_ring_random():
    ring = load_scenario(REPO / 'config' / 'ring_1024.yaml')
    small = ring.with_changes(agents=ring.agents.__class__(
        productivity=ring.agents.productivity[:12], initial_queue=tuple(range(0, 1200, 100))),
        links=ring.links.__class__(kind='ring_random', extra_links=5))
    loads, queues = reference_fluid(small, ticks=15, replicas=2, redistribution=True)
    res = simulate(small, mode='paper', ticks=15, replicas=2, noise_sampling='link',
                   record_dtype=np.float64, theory=False)
    np.testing.assert_array_equal(res.queues, queues)


def test_local_voting_single_equals_all_on_random_links():
    rng = np.random.default_rng(3)
    n, e = 7, 25
    src = rng.integers(0, n, e)
    dst = (src + rng.integers(1, n, e)) % n
    b = rng.uniform(0.2, 3.0, e)
    y_nb = rng.normal(10, 3, e)
    y_own = rng.normal(10, 3, n)
    is_open = rng.random(e) < 0.6
    u_all = protocol.local_voting_all(0.1, b, y_nb, y_own[dst], dst, n, is_open)
    for i in range(n):
        m = dst == i
        u_i = protocol.local_voting(0.1, b[m], y_nb[m], y_own[i], is_open[m])
        assert u_i == pytest.approx(u_all[i], rel=1e-12, abs=1e-12)


def test_weight_rules():
    ps, pt = np.array([2.0, 0.5, 1.0]), np.array([1.0, 4.0, 1.0])
    np.testing.assert_allclose(protocol.edge_weights('paper', ps, pt), ps / pt)
    np.testing.assert_array_equal(protocol.edge_weights('unit', ps, pt), 1.0)
    h = protocol.edge_weights('harmonic', ps, pt)
    back = protocol.edge_weights('harmonic', pt, ps)
    # p_i b_ij is symmetric in i and j (the expected flows are a symmetric Laplacian)
    np.testing.assert_allclose(pt * h, ps * back)
    with pytest.raises(ScenarioError, match='protocol.weights'):
        protocol.edge_weights('bogus', ps, pt)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 9), e=st.integers(1, 30), seed=st.integers(0, 2**31 - 1),
       rule=st.sampled_from(['paper', 'unit', 'harmonic']), reps=st.integers(1, 3))
def test_link_flows_conserve_work(n, e, seed, rule, reps):
    rng = np.random.default_rng(seed)
    src = rng.integers(0, n, e)
    dst = (src + rng.integers(1, n, e)) % n
    p = rng.uniform(0.3, 3.0, n)
    b = protocol.edge_weights(rule, p[src], p[dst])
    y = rng.uniform(0, 100, (reps, n))
    y_nb = y[:, src] + rng.normal(0, 1, (reps, e))
    is_open = rng.random((reps, e)) < 0.7
    alpha = rng.uniform(0.01, 0.5, reps)
    f = protocol.link_flows(alpha, p[dst], b, y_nb, y[:, dst], is_open)
    assert np.all(f[~is_open] == 0)
    net = protocol.net_flows(f, src, dst, n)
    assert net.shape == (reps, n)
    np.testing.assert_allclose(net.sum(axis=-1), 0.0, atol=1e-9 * max(1.0, np.abs(f).sum()))
    # per link: the target gains what the source loses
    one = protocol.net_flows(f[0], src, dst, n)
    np.testing.assert_allclose(one, net[0], rtol=1e-12, atol=1e-12)


def test_fluid_paper_weights_create_work():
    # with b = p_j / p_i the fluid protocol's sum_i p_i u_i is not 0 (documented asymmetry)
    res = simulate(SIX, ticks=30, theory=False)
    created = res.metrics['created'][:, 0]
    assert abs(created[-1]) > 1.0
    total = res.metrics['total_work'][:, 0]
    np.testing.assert_allclose(total - total[0], created + res.metrics['clipped'][:, 0],
                               atol=1e-6)

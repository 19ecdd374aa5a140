"""Tests for the averaged-model theory (lb_consensus.core.theory) and the lb-theory CLI; no ROS."""

from __future__ import annotations

from dataclasses import replace
import json
import math
from pathlib import Path
import subprocess
import sys

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from lb_consensus.core import protocol, theory
from lb_consensus.core.scenario import ScenarioError, load_scenario, parse_scenario
from lb_consensus.cli.theory import main

REPO = Path(__file__).resolve().parents[2]
SIX = REPO / 'config' / 'six_node.yaml'
P6 = [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]
Q6 = [5000, 3500, 2300, 3150, 7400, 1100]
EDGES6 = [[1, 0, 0.5], [2, 0, 0.5], [3, 1], [4, 2], [4, 3], [5, 4], [0, 5]]


@pytest.fixture(scope='module')
def six():
    return load_scenario(SIX)


def scenario(edges=EDGES6, *, p=P6, q=Q6, delay=(0.5, 0.5), alpha=0.1, mode='paper',
             weights='paper', **extra):
    raw = {
        'name': 'test', 'agents': {'productivity': list(p), 'initial_queue': list(q)},
        'links': {'kind': 'list', 'edges': [list(e) for e in edges]},
        'protocol': {'weights': weights, 'mode': mode,
                     'step': {'kind': 'constant', 'alpha': alpha}},
        'measurement': {'delay': list(delay)},
    }
    raw.update(extra)
    return parse_scenario(raw)


def with_alpha(sc, alpha):
    return sc.with_changes(protocol=replace(sc.protocol, step=replace(sc.protocol.step,
                                                                      alpha=alpha)))


def match(computed, expected, tol):
    """Pair every expected eigenvalue with a distinct computed one within tol."""
    computed = [complex(*c) for c in computed]
    assert len(computed) == len(expected)
    for e in (complex(*x) for x in expected):
        k = int(np.argmin([abs(c - e) for c in computed]))
        assert abs(computed[k] - e) < tol, (e, computed[k])
        computed.pop(k)


# -- the paper's printed numbers ---------------------------------------------------------

def test_printed_eigenvalues_match_the_paper(six):
    result = theory.analyse(six)
    printed = result['variants']['printed']
    assert printed['dimension'] == 12
    match(printed['eigenvalues'], theory.PAPER_SIX_NODE['eigenvalues'], 1e-4)
    assert abs(printed['abs_re_lambda2'] - 0.7737) < 1e-4
    assert printed['lambda2'][1] == pytest.approx(0.9522, abs=1e-4)


def test_protocol_variant_differs_from_the_printed_one(six):
    """The Laplacian of A_max is not the printed R: its spectrum is not the paper's."""
    vals = theory.analyse(six)['variants']['protocol']['eigenvalues']
    with pytest.raises(AssertionError):
        match(vals, theory.PAPER_SIX_NODE['eigenvalues'], 1e-2)


def test_printed_K_is_the_papers_H_construction(six):
    """K = [[-I + H/2, H/2], [I/alpha, -I/alpha]] with the paper's H (Sec. IV), by hand."""
    p = np.array(P6)
    h = np.zeros((6, 6))
    h[0, 1], h[0, 2] = 0.5 * p[1] / p[0], 0.5 * p[2] / p[0]
    h[1, 3], h[2, 4], h[3, 4] = p[3] / p[1], p[4] / p[2], p[4] / p[3]
    h[4, 5], h[5, 0] = p[5] / p[4], p[0] / p[5]
    eye = np.eye(6)
    k = np.block([[-eye + h / 2, h / 2], [eye / 0.1, -eye / 0.1]])
    np.testing.assert_allclose(theory.continuous_matrix(six, variant='printed'), k,
                               atol=1e-12)
    np.testing.assert_allclose(theory.collapsed_generator(six, variant='printed'), h - eye,
                               atol=1e-12)


def test_time_to_consensus_matches_the_paper(six):
    x0 = theory.initial_loads(six)
    lam2 = theory.spectrum(six, variant='printed')['lambda2']
    for eps, paper in theory.PAPER_SIX_NODE['T'].items():
        t = theory.time_to_consensus(lam2.real, x0, x0.mean(), eps)
        assert abs(t - paper) < 1e-3
        # the paper rounded |Re lambda2| to 0.7737 before evaluating NL_Teps
        assert abs(theory.time_to_consensus(-0.7737, x0, x0.mean(), eps) - paper) < 1e-4
        # T33-1: the eps/4 version adds ln(4) / (2 |Re lambda2|)
        t33 = theory.time_to_consensus(lam2.real, x0, x0.mean(), eps, quarter=True)
        assert t33 - t == pytest.approx(math.log(4) / (2 * abs(lam2.real)))


def test_analyse_time_entries_and_ticks(six):
    entries = theory.analyse(six, eps=(0.1,))['variants']['printed']['T']
    entry = next(e for e in entries if e['x_star'] == 'mean_x0')
    assert entry['T_tau'] == pytest.approx(12.8883, abs=1e-3)
    assert entry['T_ticks'] == pytest.approx(entry['T_tau'] / 0.1)
    assert entry['T_first_tick'] == math.ceil(entry['T_ticks'])


def test_time_to_consensus_is_zero_at_consensus_and_rejects_bad_eps():
    assert theory.time_to_consensus(-1.0, np.full(4, 3.0), 3.0, 0.1) == 0.0
    with pytest.raises(ScenarioError, match='eps'):
        theory.time_to_consensus(-1.0, np.ones(3), 1.0, 0.0)


def test_ticks_for_a_decreasing_step():
    sc = parse_scenario({'agents': {'productivity': [1, 1]}, 'links': {
        'kind': 'list', 'edges': [[0, 1], [1, 0]]},
        'protocol': {'step': {'kind': 'decreasing', 'a': 1.0, 'b': 2.0}}})
    step = sc.protocol.step
    exact, first = theory.ticks_for_tau(step, 3.0)
    taus = step.tau(first + 1)
    assert exact is None
    assert taus[first] >= 3.0 > taus[first - 1]


# -- conditions -----------------------------------------------------------------------------

def test_step_condition_and_a3_hold_for_six_node(six):
    result = theory.analyse(six)
    assert result['a3']['holds'] and result['a3']['spanning_tree']
    assert result['a3']['links'] == 7
    for variant in theory.VARIANTS:
        cond = result['variants'][variant]['step_condition']
        assert cond['holds'] and cond['d_max'] == pytest.approx(3.5 / 1.2)
        assert result['variants'][variant]['discrete']['converges']


def test_step_condition_fails_for_a_large_step(six):
    cond = theory.step_condition(with_alpha(six, 0.5))
    assert not cond['holds'] and cond['bound'] == pytest.approx(1.2 / 3.5)


def test_a3_fails_without_a_spanning_tree():
    # agent 1 hears 0 and 2, nobody hears 1: two roots (0 and 2), no spanning tree
    sc = scenario([[0, 1], [2, 1]], p=[1, 2, 3], q=[1, 2, 3], delay=[1.0])
    a3 = theory.a3_check(sc)
    assert not a3['spanning_tree'] and not a3['holds'] and a3['source_components'] == 2
    cons = theory.consensus_values(sc)
    assert cons['null_dimension'] == 2 and cons['lemma'] is None
    # a chain 0 -> 1 -> 2 has one, rooted at 0
    chain = theory.a3_check(scenario([[0, 1], [1, 2]], p=[1, 2, 3], q=[1, 2, 3], delay=[1]))
    assert chain['holds'] and chain['root'] == 0


def test_ring_random_a_max_includes_every_pair():
    sc = parse_scenario({'agents': {'count': 8, 'productivity': 1.0},
                         'links': {'kind': 'ring_random', 'extra_links': 4},
                         'measurement': {'delay': [0.25, 0.75]}})
    a = theory.a_max(sc)
    assert a.shape == (8, 16)
    prob = theory.link_probabilities(sc)
    q = 4 / (8 * 7 / 2)
    assert prob[1, 0] == prob[0, 1] == prob[0, 7] == 1.0
    assert prob[3, 0] == pytest.approx(q) and prob[0, 0] == 0.0
    np.testing.assert_allclose(a[:, :8] / 0.25, a[:, 8:] / 0.75)
    assert theory.a3_check(sc)['holds']


# -- the generators ---------------------------------------------------------------------

@pytest.mark.parametrize('weights', ['paper', 'unit', 'harmonic'])
def test_jobs_generator_conserves_work(weights):
    sc = scenario(mode='jobs', weights=weights)
    p = np.array(P6)
    blocks = theory.generator_blocks(sc)
    for g in blocks:  # every delay block: the columns of p^T G_k are zero
        np.testing.assert_allclose(p @ g, 0.0, atol=1e-12)
    row = np.concatenate(list(blocks), axis=1)
    np.testing.assert_allclose(p @ row, 0.0, atol=1e-12)
    np.testing.assert_allclose(theory.collapsed_generator(sc).sum(axis=1), 0.0, atol=1e-12)
    cons = theory.consensus_values(sc)
    assert cons['lemma'] == pytest.approx(sum(Q6) / sum(P6))


def test_fluid_generator_does_not_conserve_work(six):
    """Nat_12 with b = p_j / p_i: sum_i p_i u_i != 0 (the paper assumes sum u = 0)."""
    p = np.array(P6)
    assert np.abs(p @ theory.collapsed_generator(six)).max() > 0.1
    assert not theory.analyse(six)['variants']['protocol']['conserves_work']


def _expected_step(sc, z):
    """E[u] (paper mode) or E[net flow] / p (jobs mode), from lb_consensus.core.protocol."""
    n = sc.n
    p = np.array(sc.agents.productivity)
    src, dst, prob = sc.links.edge_arrays(n)
    b = protocol.edge_weights(sc.protocol.weights, p[src], p[dst])
    x = z.reshape(-1, n)  # x[k] = x_{t-k}
    total = np.zeros(n)
    for k, pk in enumerate(sc.measurement.delay_probabilities):
        y_nb, y_own = x[k][src], x[0][dst]
        if sc.protocol.mode == 'paper':
            u = protocol.local_voting_all(1.0, b * prob, y_nb, y_own, dst, n)
        else:
            f = protocol.link_flows(1.0, p[dst], b * prob, y_nb, y_own)
            u = protocol.net_flows(f, src, dst, n) / p
        total += pk * u
    return total


@pytest.mark.parametrize('mode', ['paper', 'jobs'])
@pytest.mark.parametrize('weights', ['paper', 'harmonic'])
def test_generator_is_the_expected_protocol_step(mode, weights):
    sc = scenario(mode=mode, weights=weights, delay=(0.2, 0.3, 0.5))
    rng = np.random.default_rng(3)
    row = np.concatenate(list(theory.generator_blocks(sc)), axis=1)
    for _ in range(3):
        z = rng.uniform(0, 1000, 18)
        np.testing.assert_allclose(row @ z, _expected_step(sc, z), rtol=1e-10, atol=1e-9)


def test_printed_variant_equalises_queues_not_loads(six):
    """R 1 != 0: the printed model's equilibrium has equal queues p_i x_i, not equal loads."""
    cons = theory.consensus_values(six, variant='printed')
    limit = np.array(cons['limit'])
    assert not cons['limit_is_consensus']
    np.testing.assert_allclose(limit * np.array(P6), (limit * np.array(P6))[0], rtol=1e-9)
    traj = theory.averaged_trajectory(six, 3000, variant='printed', service=False)
    np.testing.assert_allclose(traj[-1], limit, rtol=1e-6)


def test_discrete_and_continuous_spectra_agree(six):
    alpha = six.protocol.step.alpha
    for variant in theory.VARIANTS:
        m = theory.discrete_matrix(six, variant=variant)
        k = theory.continuous_matrix(six, variant=variant)
        np.testing.assert_allclose((m - np.eye(12)) / alpha, k, atol=1e-12)
        radius = theory.spectrum(six, variant=variant)['discrete_radius']
        mu = np.sort(np.abs(np.linalg.eigvals(m)))
        assert mu[-1] == pytest.approx(1.0) and mu[-2] == pytest.approx(radius)


# -- averaged trajectories -------------------------------------------------------------------

@pytest.mark.parametrize('mode', ['paper', 'jobs'])
def test_discrete_averaged_model_converges_to_x_star(mode):
    sc = scenario(mode=mode, weights='harmonic' if mode == 'jobs' else 'paper')
    traj = theory.averaged_trajectory(sc, 2000, service=False)
    cons = theory.consensus_values(sc)
    assert cons['limit_is_consensus']
    np.testing.assert_allclose(traj[-1], cons['limit'], rtol=1e-8)
    if mode == 'jobs':
        np.testing.assert_allclose(traj[-1], sum(Q6) / sum(P6), rtol=1e-8)
        p = np.array(P6)
        np.testing.assert_allclose(traj @ p, sum(Q6), rtol=1e-10)  # work is conserved
    else:  # the delays move the limit O(alpha) away from the Lemma's value
        assert abs(traj[-1][0] - cons['lemma']) < 0.01 * cons['lemma']
    assert np.ptp(traj[0]) > 1000  # it did have to converge


def test_without_delays_the_limit_is_the_lemma_value():
    sc = scenario(delay=[1.0])
    traj = theory.averaged_trajectory(sc, 1500, service=False)
    np.testing.assert_allclose(traj[-1], theory.consensus_values(sc)['lemma'], rtol=1e-8)


def test_ode_and_discrete_agree_for_small_alpha(six):
    errors = []
    for alpha in (0.01, 0.002):
        sc = with_alpha(six, alpha)
        ticks = int(round(15 / alpha))
        disc = theory.averaged_trajectory(sc, ticks, service=False)
        ode = theory.averaged_trajectory(sc, ticks, kind='ode', service=False)
        assert disc.shape == ode.shape == (ticks + 1, 6)
        errors.append(np.abs(disc - ode).max() / np.abs(disc).max())
    assert errors[1] < 2e-3
    assert errors[1] < errors[0] / 3  # the gap shrinks with alpha


def test_service_drift_and_clipping(six):
    free = theory.averaged_trajectory(six, 50, service=False)
    served = theory.averaged_trajectory(six, 50)
    assert served.shape == (51, 6)
    assert np.all(served >= 0)
    # every load loses about one tick of work per tick
    assert np.mean(free[-1] - served[-1]) == pytest.approx(50, rel=0.1)
    long = theory.averaged_trajectory(six, 3000)
    np.testing.assert_array_equal(long[-1], 0.0)


def test_mean_arrivals_add_the_expected_work():
    sc = scenario(delay=[1.0], mode='jobs', arrivals={
        'kind': 'stream', 'count': 100, 'window': [10, 59], 'targets': [0, 0, 1],
        'complexity': {'kind': 'fixed', 'value': 3.0}})
    arr = theory.mean_arrivals(sc, 80)
    assert arr.sum() == pytest.approx(300)
    assert arr[:10].sum() == 0 and arr[60:].sum() == 0
    assert arr[:, 0].sum() == pytest.approx(200)
    traj = theory.averaged_trajectory(sc, 80, service=False)
    p = np.array(P6)
    assert traj[-1] @ p - traj[0] @ p == pytest.approx(300)


def test_bad_arguments_raise_scenario_errors(six):
    with pytest.raises(ScenarioError, match="'sideways'"):
        theory.averaged_trajectory(six, 5, kind='sideways')
    with pytest.raises(ScenarioError, match="'nope'"):
        theory.a_max(six, variant='nope')
    with pytest.raises(ScenarioError, match='-3'):
        theory.averaged_trajectory(six, -3)


@settings(max_examples=25, deadline=None)
@given(st.integers(3, 7), st.data())
def test_jobs_conservation_and_stability_on_random_graphs(n, data):
    p = data.draw(st.lists(st.floats(0.2, 5.0), min_size=n, max_size=n))
    q = data.draw(st.lists(st.floats(0.0, 1e4), min_size=n, max_size=n))
    extra = data.draw(st.sets(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)),
                              max_size=2 * n))
    edges = {(k, (k + 1) % n) for k in range(n)} | {e for e in extra if e[0] != e[1]}
    weights = data.draw(st.sampled_from(['paper', 'unit', 'harmonic']))
    sc = scenario(sorted(edges), p=p, q=q, mode='jobs', weights=weights, alpha=0.01)
    assert theory.a3_check(sc)['holds']  # the ring is a spanning tree
    np.testing.assert_allclose(np.array(p) @ theory.collapsed_generator(sc), 0.0,
                               atol=1e-9 * max(p) * n)
    spec = theory.spectrum(sc)
    assert spec['zero_eigenvalues'] == 1 and spec['unstable_eigenvalues'] == 0


# -- the CLI -------------------------------------------------------------------------------

def test_cli_table(capsys):
    assert main([str(SIX)]) == 0
    out = capsys.readouterr().out
    assert '0.7737' in out and '12.8878' in out and '-10.1419+0.4882i' in out
    assert 'yes (root 0)' in out


def test_cli_json_parses_and_has_the_keys(capsys):
    assert main([str(SIX), '--json', '--eps', '0.1', '1', '0.5']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['eps'] == [0.1, 1.0, 0.5]
    for key in ('a3', 'variants', 'initial_loads', 'paper_six_node', 'n', 'step'):
        assert key in data
    for variant in theory.VARIANTS:
        report = data['variants'][variant]
        for key in ('eigenvalues', 'lambda2', 'abs_re_lambda2', 'x_star', 'T',
                    'step_condition', 'discrete', 'collapsed'):
            assert key in report
        assert all(len(pair) == 2 for pair in report['eigenvalues'])
        assert len(report['T']) == 3 * 3
    assert data['variants']['printed']['abs_re_lambda2'] == pytest.approx(0.7737, abs=1e-4)


def test_cli_single_variant(capsys):
    assert main([str(SIX), '--json', '--variant', 'protocol']) == 0
    assert list(json.loads(capsys.readouterr().out)['variants']) == ['protocol']


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert captured.out == ''
    assert len(err.splitlines()) == 1 and err.startswith('lb-theory: ')
    assert 'Traceback' not in err
    for needle in needles:
        assert needle in err


def test_cli_missing_file(capsys, tmp_path):
    _one_line_error(capsys, [str(tmp_path / 'none.yaml')], 'none.yaml')


def test_cli_bad_field(capsys, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(SIX.read_text().replace('alpha: 0.1', 'alpha: -2'))
    _one_line_error(capsys, [str(bad)], 'protocol.step.alpha', '-2')


def test_cli_bad_yaml_and_bad_arguments(capsys, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('agents: [1, 2\n')
    _one_line_error(capsys, [str(bad)], 'not valid YAML')
    _one_line_error(capsys, [str(SIX), '--eps', '0'], '--eps')
    _one_line_error(capsys, [str(SIX), '--variant', 'other'], '--variant')
    _one_line_error(capsys, [], 'config')


def test_cli_process_exit_status(tmp_path):
    run = subprocess.run([sys.executable, '-m', 'lb_consensus.cli.theory',
                          str(tmp_path / 'missing.yaml')], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2
    assert run.stderr.strip().count('\n') == 0 and run.stderr.startswith('lb-theory: ')

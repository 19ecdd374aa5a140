"""The simulator: consensus in paper mode, exact job conservation, redistribution pays, CLI."""

from __future__ import annotations

from dataclasses import replace
import json
import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

from conftest import REPO
from lb_consensus.cli import sim as sim_cli
from lb_consensus.core.scenario import load_scenario, parse_scenario, ScenarioError
from lb_consensus.core.sim import _categorical, generate_jobs, simulate

SIX = load_scenario(REPO / 'config' / 'six_node.yaml')


def _noise_free(s):
    return s.with_changes(measurement=replace(s.measurement, noise='none', sigma_own=0.0,
                                              sigma_neighbor=0.0))


# -- paper (fluid) mode --------------------------------------------------------------------

def test_six_node_reaches_eps_consensus_within_the_theory_bound():
    theory = pytest.importorskip('lb_consensus.core.theory')
    eps = 5.0  # ||x - mean(x) 1||^2 in ticks^2; the noise floor here is about 4
    rep = theory.analyse(SIX)['variants']['protocol']
    x0 = theory.initial_loads(SIX)
    tau = theory.time_to_consensus(rep['abs_re_lambda2'], x0, float(x0.mean()), eps)
    _, bound = theory.ticks_for_tau(SIX.protocol.step, tau)
    assert 50 < bound < 200
    res = simulate(SIX, replicas=8, theory=False)
    x = res.loads.astype(float)
    d = x - x.mean(axis=2, keepdims=True)
    spread = (d * d).sum(axis=2)  # (T+1, R)
    first = np.argmax(spread <= eps, axis=0)
    assert np.all(spread[first, np.arange(8)] <= eps)
    assert np.all(first <= math.ceil(1.25 * bound)), (first, bound)
    # and it stays there (up to the noise)
    assert spread[2 * bound:].max() <= 2 * eps
    err = res.metrics['err'].mean(axis=1)
    assert err[bound] < err[0] / 100 and err[-1] < err[0] / 1000
    assert np.all(np.diff(err[:60]) < 0)  # Err decreases through the transient


def test_six_node_matches_the_averaged_model_in_mean():
    theory = pytest.importorskip('lb_consensus.core.theory')
    res = simulate(SIX, replicas=64, ticks=120)
    ref = theory.averaged_trajectory(SIX, 120)
    mean = res.loads.astype(float).mean(axis=1)
    # the process is linear in x with independent random coefficients: E x_t = xbar(tau_t)
    scale = np.abs(ref[0] - ref[0].mean()).max()
    assert np.abs(mean - ref).max() < 0.05 * scale
    assert res.theory is not None and res.theory['mse'].shape == (121,)
    assert res.theory['mse_max'] == pytest.approx(res.theory['mse'].max())


def test_fast_path_equals_local_voting_all_path():
    for s in (_noise_free(SIX), _noise_free(load_scenario(REPO / 'config' /
                                                            'six_node_arrivals.yaml'))):
        a = simulate(s, replicas=3, ticks=80, noise_sampling='link', theory=False,
                     record_dtype=np.float64)
        b = simulate(s, replicas=3, ticks=80, theory=False, record_dtype=np.float64)
        np.testing.assert_allclose(a.queues, b.queues, rtol=1e-11, atol=1e-8)


def test_per_agent_noise_has_the_per_link_law():
    # Err at a late tick has the same distribution with either noise sampling
    a = simulate(SIX, replicas=96, ticks=200, noise_sampling='link', theory=False)
    b = simulate(SIX, replicas=96, ticks=200, noise_sampling='agent', theory=False)
    ea, eb = a.metrics['err'][150:].mean(axis=0), b.metrics['err'][150:].mean(axis=0)
    se = math.sqrt(ea.var() / 96 + eb.var() / 96)
    assert abs(ea.mean() - eb.mean()) < 4 * se


def test_same_seed_same_arrays_other_seed_other_arrays():
    a = simulate(SIX, replicas=2, ticks=50, theory=False)
    b = simulate(SIX, replicas=2, ticks=50, theory=False)
    c = simulate(SIX.with_changes(seed=SIX.seed + 1), replicas=2, ticks=50, theory=False)
    np.testing.assert_array_equal(a.loads, b.loads)
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])
    assert not np.array_equal(a.loads, c.loads)
    j1 = simulate(SIX, mode='jobs', ticks=40)
    j2 = simulate(SIX, mode='jobs', ticks=40)
    j3 = simulate(SIX.with_changes(seed=5), mode='jobs', ticks=40)
    np.testing.assert_array_equal(j1.queues, j2.queues)
    assert not np.array_equal(j1.queues, j3.queues)


def test_workers_do_not_change_the_result():
    a = simulate(SIX, replicas=20, ticks=30, theory=False, workers=1)
    b = simulate(SIX, replicas=20, ticks=30, theory=False, workers=2)
    np.testing.assert_array_equal(a.loads, b.loads)
    np.testing.assert_array_equal(a.metrics['err'], b.metrics['err'])


def test_no_redistribution_is_plain_service():
    res = simulate(SIX, ticks=100, redistribution=False, record_dtype=np.float64)
    p = np.asarray(SIX.agents.productivity)
    q0 = np.asarray(SIX.agents.initial_queue)
    np.testing.assert_allclose(res.queues[-1, 0], np.maximum(q0 - 100 * p, 0))
    assert res.metrics['created'][-1, 0] == 0


def test_categorical_is_exact_in_law():
    rng = np.random.default_rng(0)
    for cum in ([[0.5]], [[0.3]], [[0.2], [0.7]], [[1 / 3], [2 / 3]]):
        c = np.asarray(cum)
        d = _categorical(rng, c, 200_000)
        probs = np.diff(np.concatenate([[0.0], c[:, 0], [1.0]]))
        freq = np.bincount(d, minlength=len(probs)) / d.size
        assert np.all(np.abs(freq - probs) < 5 * np.sqrt(probs * (1 - probs) / d.size))
    assert np.all(_categorical(rng, np.array([[0.0]]), 100) == 1)
    assert np.all(_categorical(rng, np.array([[1.0]]), 100) == 0)


# -- jobs mode ----------------------------------------------------------------------------

@st.composite
def small_scenarios(draw):
    n = draw(st.integers(3, 7))
    ring = draw(st.booleans())
    p = draw(st.lists(st.floats(0.3, 3.0), min_size=n, max_size=n))
    q0 = draw(st.lists(st.sampled_from([0.0, 3.5, 10.0, 40.0]), min_size=n, max_size=n))
    if ring:
        links = {'kind': 'ring_random', 'extra_links': draw(st.integers(0, n))}
    else:
        pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
        chosen = draw(st.lists(st.sampled_from(pairs), min_size=1, max_size=2 * n,
                               unique=True))
        links = {'kind': 'list', 'edges': [[i, j, draw(st.sampled_from([0.3, 0.5, 1.0]))]
                                           for i, j in chosen]}
    arrivals = draw(st.sampled_from(['none', 'initial', 'stream']))
    arr: dict = {'kind': arrivals}
    if arrivals != 'none':
        arr.update(count=draw(st.integers(1, 150)),
                   complexity={'kind': draw(st.sampled_from(['exponential', 'fixed'])),
                               'mean': draw(st.sampled_from([0.5, 1.0, 3.0]))})
    if arrivals == 'stream':
        arr['window'] = [draw(st.integers(0, 5)), draw(st.integers(6, 30))]
    raw = {
        'name': 'hyp', 'seed': draw(st.integers(0, 10**6)), 'ticks': draw(st.integers(5, 40)),
        'agents': {'productivity': p, 'initial_queue': q0}, 'links': links,
        'protocol': {'weights': draw(st.sampled_from(['paper', 'unit', 'harmonic'])),
                     'step': draw(st.sampled_from([0.05, 0.1, 0.3])), 'mode': 'jobs'},
        'measurement': {'noise': draw(st.sampled_from(['none', 'normal', 'uniform'])),
                        'sigma': 0.5, 'delay': draw(st.sampled_from([[1.0], [0.5, 0.5],
                                                                     [0.6, 0.3, 0.1]]))},
        'arrivals': arr,
    }
    return parse_scenario(raw)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(s=small_scenarios(), redistribution=st.booleans())
def test_jobs_mode_conserves_every_job(s, redistribution):
    res = simulate(s, redistribution=redistribution, theory=False)
    m = res.metrics
    # at every tick: each job that arrived is queued or completed, never lost or doubled
    np.testing.assert_array_equal(m['jobs_arrived'], m['jobs_in_queue'] + m['jobs_completed'])
    # and the work: queued + served - arrived is the initial work, exactly up to rounding
    initial = sum(s.agents.initial_queue)
    np.testing.assert_allclose(m['total_work'], initial, atol=1e-9 * max(1.0, initial) + 1e-9)
    assert np.all(m['jobs_arrived'][-1] == res.jobs)
    led = res.engines[0].check()
    assert led.arrived_count == res.jobs
    assert led.in_flight_count == 0
    if not redistribution:
        assert np.all(m['jobs_moved'] == 0)


def _heterogeneous(**changes):
    raw = {
        'name': 'hetero', 'seed': 3, 'ticks': 800,
        'agents': {'productivity': [0.5, 1.0, 2.0, 4.0], 'initial_queue': 0.0},
        'links': {'kind': 'list', 'edges': [[0, 1], [1, 0], [1, 2], [2, 1], [2, 3], [3, 2],
                                            [3, 0], [0, 3]]},
        'protocol': {'weights': 'harmonic', 'step': 0.2, 'mode': 'jobs'},
        'measurement': {'noise': 'normal', 'sigma': 0.3, 'delay': [0.5, 0.5]},
        'arrivals': {'kind': 'initial', 'count': 300, 'targets': [0],
                     'complexity': {'kind': 'exponential', 'mean': 1.0}},
    }
    raw.update(changes)
    return parse_scenario(raw)


def test_redistribution_lowers_the_makespan():
    s = _heterogeneous()
    on = simulate(s, theory=False)
    off = simulate(s, redistribution=False, theory=False)
    work = generate_jobs(s).complexities.sum()
    assert off.makespan[0] == pytest.approx(work / 0.5, abs=2)  # all on the slow agent
    assert 0 < on.makespan[0] < off.makespan[0] / 3
    # the best possible is sum of work / sum of p
    assert on.makespan[0] >= work / 7.5 - 1
    so_on, so_off = on.summary()['sojourn'], off.summary()['sojourn']
    assert so_on['mean'] < so_off['mean'] and so_on['completed'] == so_off['completed'] == 300
    assert on.summary()['mean_max_dev'] < off.summary()['mean_max_dev'] / 3


def test_jobs_mode_balances_the_loads():
    res = simulate(_heterogeneous(ticks=60), theory=False)
    err = res.metrics['err'][:, 0]
    assert err[-1] < 0.2 * err[0]


def test_per_link_delays_must_name_fixed_links():
    raw = {'name': 'x', 'agents': {'productivity': [1, 1, 1]},
           'links': {'kind': 'list', 'edges': [[0, 1], [1, 2]]},
           'measurement': {'delay': [0.5, 0.5],
                           'link_delays': [{'source': 2, 'target': 0, 'delay': [0, 1]}]}}
    with pytest.raises(ScenarioError, match='link_delays'):
        simulate(parse_scenario(raw), ticks=3)


# -- results and the CLI -------------------------------------------------------------------

def test_save_writes_npz_and_summary(tmp_path):
    res = simulate(SIX, replicas=2, ticks=20, record_every=5)
    out = res.save(tmp_path / 'run')
    summary = json.loads((out / 'summary.json').read_text())
    for key in ('agents', 'ticks', 'replicas', 'jobs', 'makespan', 'wall_s', 'mode',
                'redistribution', 'seed', 'final_err', 'final_max_dev'):
        assert key in summary
    data = np.load(out / 'sim.npz')
    assert data['loads'].shape == (5, 2, 6)
    assert list(data['record_ticks']) == [0, 5, 10, 15, 20]
    assert data['metric_err'].shape == (21, 2)


@pytest.mark.parametrize(('bands', 'compress'), [(False, False), (True, False), (True, True)])
def test_sim_npz_holds_what_savez_would(bands, compress, tmp_path):
    import zipfile

    from lb_consensus.core.ensemble import ensemble_bands

    res = simulate(SIX, replicas=3, ticks=30, record_every=4)
    # with bands: computed in save()'s thread while the records are written
    out = res.save(tmp_path / 'run', bands=(lambda: ensemble_bands(res)) if bands else None,
                   compress=compress)
    assert (res.bands is not None) == bands
    ref = tmp_path / 'ref.npz'
    arrays = {'record_ticks': res.record_ticks, 'loads': res.loads, 'queues': res.queues,
              'makespan': res.makespan, **{f'metric_{k}': v for k, v in res.metrics.items()},
              'theory_mse': res.theory['mse'], 'theory_trajectory': res.theory['trajectory'],
              **(ensemble_bands(res).arrays() if bands else {})}
    np.savez_compressed(ref, **arrays)
    assert ('bands' in json.loads((out / 'summary.json').read_text())) == bands
    with np.load(out / 'sim.npz') as got, np.load(ref) as want:
        assert got.files == want.files
        for key in want.files:
            assert got[key].dtype == want[key].dtype
            np.testing.assert_array_equal(got[key], want[key])
    with zipfile.ZipFile(out / 'sim.npz') as z:
        assert {i.compress_type for i in z.infolist()} == {
            zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED}


def _cli(argv, capsys):
    code = sim_cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize('argv', [
    ['missing.yaml'],
    [str(REPO / 'config' / 'six_node.yaml'), '--replicas', '0'],
    [str(REPO / 'config' / 'six_node.yaml'), '--mode', 'fluid'],
    [str(REPO / 'config' / 'six_node.yaml'), '--ticks', 'many'],
    [str(REPO / 'config' / 'six_node.yaml'), '--seed', '-1'],
    [],
    ['BAD_YAML'],
    ['BAD_FIELD'],
])
def test_cli_bad_input_is_one_line_exit_2(argv, capsys, tmp_path):
    if argv == ['BAD_YAML']:
        bad = tmp_path / 'bad.yaml'
        bad.write_text('agents: [1,\n')
        argv = [str(bad)]
    elif argv == ['BAD_FIELD']:
        bad = tmp_path / 'field.yaml'
        bad.write_text('agents: {productivity: [1, -2]}\nlinks: {kind: list, edges: [[0, 1]]}\n')
        argv = [str(bad)]
    code, out, err = _cli(argv, capsys)
    assert code == 2
    assert out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('lb-sim: '), err
    assert 'Traceback' not in err


def test_cli_json_summary_and_files(capsys, tmp_path):
    out_dir = tmp_path / 'o'
    code, out, err = _cli([str(REPO / 'config' / 'six_node.yaml'), '--ticks', '30', '--json',
                           '--out', str(out_dir), '--replicas', '2', '--seed', '4',
                           '--no-progress'], capsys)
    assert code == 0, err
    summary = json.loads(out)
    for key in ('agents', 'ticks', 'replicas', 'jobs', 'makespan', 'wall_s', 'mode',
                'redistribution', 'seed', 'final_err', 'final_max_dev', 'peak_max_dev'):
        assert key in summary
    assert summary['seed'] == 4 and summary['ticks'] == 30 and summary['replicas'] == 2
    assert (out_dir / 'sim.npz').is_file() and (out_dir / 'summary.json').is_file()
    code, out, err = _cli([str(REPO / 'config' / 'six_node.yaml'), '--ticks', '20',
                           '--mode', 'jobs', '--no-redistribution', '--out',
                           str(tmp_path / 'j')], capsys)
    assert code == 0 and 'mode jobs' in out and 'redistribution off' in out


@pytest.mark.parametrize('flag', [False, True])
def test_cli_compress_deflates_sim_npz_with_the_same_arrays(flag, capsys, tmp_path):
    import zipfile

    out_dir = tmp_path / 'o'
    argv = [str(REPO / 'config' / 'six_node.yaml'), '--ticks', '20', '--json', '--no-plot',
            '--out', str(out_dir), '--replicas', '2', '--seed', '3']
    code, _, err = _cli(argv + (['--compress'] if flag else []), capsys)
    assert code == 0, err
    with zipfile.ZipFile(out_dir / 'sim.npz') as z:
        kinds = {i.compress_type for i in z.infolist()}
    assert kinds == {zipfile.ZIP_DEFLATED if flag else zipfile.ZIP_STORED}
    ref = simulate(SIX.with_changes(seed=3), replicas=2, ticks=20)
    with np.load(out_dir / 'sim.npz') as got:
        np.testing.assert_array_equal(got['loads'], ref.loads)

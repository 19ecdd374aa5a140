"""Ensemble bands over replicas (core.ensemble) and the jobs mode's replica blocks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lb_consensus.core import sim
from lb_consensus.core.ensemble import (ensemble_bands, FLOOR_TICKS, QUANTILES,
                                        simulate_ensemble, STATS)
from lb_consensus.core.scenario import load_scenario, parse_scenario

CONFIG = Path(__file__).resolve().parents[2] / 'config'
SIX = load_scenario(CONFIG / 'six_node.yaml')
TICKS = 60


@pytest.fixture(scope='module')
def jobs_run():
    return simulate_ensemble(SIX, replicas=9, ticks=TICKS, mode='jobs')


@pytest.fixture(scope='module')
def paper_run():
    return simulate_ensemble(SIX, replicas=20, ticks=TICKS, mode='paper')


def _random_network(**changes):
    """Random extra links, noise on every measurement, delays up to 2, arrivals."""
    raw = {
        'name': 'mixed', 'seed': 4, 'ticks': 40,
        'agents': {'productivity': [0.5, 1.0, 2.0, 4.0, 1.5],
                   'initial_queue': [30, 0, 5, 0, 12]},
        'links': {'kind': 'ring_random', 'extra_links': 2},
        'protocol': {'weights': 'harmonic', 'step': 0.2, 'mode': 'jobs'},
        'measurement': {'noise': 'uniform', 'sigma': 0.3, 'delay': [0.6, 0.3, 0.1]},
        'arrivals': {'kind': 'stream', 'count': 200, 'window': [0, 30],
                     'mean_interarrival': 0.2, 'targets': [0],
                     'complexity': {'kind': 'exponential', 'mean': 1.0}},
    }
    raw.update(changes)
    return parse_scenario(raw)


@pytest.mark.parametrize('name', ['jobs_run', 'paper_run'])
def test_bands_are_ordered_and_shaped(name, request):
    ens = request.getfixturevalue(name)
    b, res = ens.bands, ens.result
    R, n = res.replicas, SIX.n
    assert res.loads.shape == (TICKS + 1, R, n)
    assert b.loads.shape == (TICKS + 1, len(STATS), n)
    for band in (b.err, b.max_dev, b.distance):
        assert band is not None and band.shape == (TICKS + 1, len(STATS))
    values = (res.loads.astype(float), res.metrics['err'], res.metrics['max_dev'],
              res.theory['distance'])
    for band, v in zip((b.loads, b.err, b.max_dev, b.distance), values):
        lo1, lo5, hi95, hi99 = (band[:, b.stat(k)] for k in ('q01', 'q05', 'q95', 'q99'))
        assert np.all(lo1 <= lo5) and np.all(lo5 <= hi95) and np.all(hi95 <= hi99)
        # the quantiles and the mean lie within the replicas' range (up to rounding)
        slack = 1e-12 * np.abs(v).max()
        assert np.all(lo1 >= v.min(axis=1) - slack) and np.all(hi99 <= v.max(axis=1) + slack)
        mean = band[:, b.stat('mean')]
        assert np.all(mean >= v.min(axis=1) - slack) and np.all(mean <= v.max(axis=1) + slack)


@pytest.mark.parametrize('name', ['jobs_run', 'paper_run'])
def test_bands_are_numpys_mean_and_quantiles(name, request):
    ens = request.getfixturevalue(name)
    b, res = ens.bands, ens.result
    loads = res.loads.astype(float)
    np.testing.assert_array_equal(b.loads[:, 0], loads.mean(axis=1))
    q = np.quantile(loads, QUANTILES, axis=1)
    for k in range(4):
        np.testing.assert_array_equal(b.loads[:, 1 + k], q[k])
    for band, values in ((b.err, res.metrics['err']), (b.max_dev, res.metrics['max_dev'])):
        np.testing.assert_array_equal(band[:, 0], values.mean(axis=1))
        np.testing.assert_array_equal(band[:, 1:].T, np.quantile(values, QUANTILES, axis=1))
    # the distance band: each replica against the averaged model's trajectory
    ref = res.theory['trajectory']
    dist = ((res.loads.astype(float) - ref[:, None, :]) ** 2).sum(axis=2)
    # (the stored loads are float32: ~1e-4 of rounding on loads in the thousands)
    np.testing.assert_allclose(res.theory['distance'], dist, rtol=1e-4, atol=0.05)
    np.testing.assert_allclose(res.theory['distance'].mean(axis=1), res.theory['mse'],
                               rtol=1e-12)
    # the pooled floor: per replica mean Err^2 over the last ticks, then over replicas
    floor_r = np.mean(res.metrics['err'][-FLOOR_TICKS:] ** 2, axis=0)
    np.testing.assert_array_equal(b.floor_replicas, floor_r)
    assert b.floor == pytest.approx(floor_r.mean())
    assert (b.floor_q05, b.floor_q95) == tuple(np.quantile(floor_r, (0.05, 0.95)))
    assert floor_r.min() <= b.floor_q05 <= b.floor_q95 <= floor_r.max()


def test_jobs_bands_do_not_depend_on_workers_or_blocks(jobs_run, monkeypatch):
    monkeypatch.setattr(sim, 'JOBS_BLOCK', 4)  # 3 blocks, 2 processes
    other = simulate_ensemble(SIX, replicas=9, ticks=TICKS, mode='jobs', workers=2)
    assert other.result.extra['replica_blocks'] == 3
    a, b = jobs_run.bands, other.bands
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key], err_msg=key)
    for key, value in jobs_run.result.metrics.items():
        np.testing.assert_array_equal(value, other.result.metrics[key], err_msg=key)


def test_paper_bands_do_not_depend_on_workers(paper_run):
    other = simulate_ensemble(SIX, replicas=20, ticks=TICKS, mode='paper', workers=2)
    for key, value in paper_run.bands.arrays().items():
        np.testing.assert_array_equal(value, other.bands.arrays()[key], err_msg=key)


def test_bands_are_reproducible_from_the_seed(jobs_run):
    again = simulate_ensemble(SIX, replicas=9, ticks=TICKS, mode='jobs')
    np.testing.assert_array_equal(jobs_run.bands.loads, again.bands.loads)
    other = simulate_ensemble(SIX, replicas=9, ticks=TICKS, mode='jobs', seed=7)
    assert other.result.seed == 7 and other.bands.seed == 7
    assert not np.array_equal(jobs_run.bands.err, other.bands.err)


def test_a_block_replica_is_the_replica_run_alone():
    """Replica r of a block equals its own lone run (one replica, stream r)."""
    s = _random_network()
    many = sim.simulate(s, replicas=5, ticks=40, theory=False)
    assert many.extra['replica_blocks'] == 1
    lone = sim.simulate(s, replicas=1, ticks=40, theory=False)
    np.testing.assert_array_equal(many.loads[:, :1], lone.loads)
    for r in (1, 3):  # replica r alone: a block of one replica with stream r
        task = sim._JobsTask(scenario=s, first=r, count=1, ticks=40, redistribution=True,
                             record_every=1, theory=False, record_dtype=np.float32,
                             keep_engine=True)
        part = sim._jobs_block(task, sim._jobs_shared(s, 40, False))
        np.testing.assert_array_equal(many.loads[:, r], part['loads'][:, 0])
        np.testing.assert_array_equal(many.makespan[r], part['makespan'][0])
        for key, value in part['metrics'].items():
            np.testing.assert_array_equal(many.metrics[key][:, r], value[:, 0], err_msg=key)


def test_jobs_blocks_conserve_every_job():
    s = _random_network()
    res = sim.simulate(s, replicas=6, ticks=40, theory=False)
    m = res.metrics
    np.testing.assert_array_equal(m['jobs_arrived'], m['jobs_in_queue'] + m['jobs_completed'])
    assert np.all(m['jobs_arrived'][-1] == res.jobs)
    (eng,) = res.engines
    led = eng.check()
    assert led.arrived_count == 6 * res.jobs and led.in_flight_count == 0
    # the replicas really differ (their own streams), the arrivals are shared
    assert not np.array_equal(m['err'][:, 0], m['err'][:, 1])
    np.testing.assert_array_equal(m['arrived'][:, 0], m['arrived'][:, -1])


def test_coverage_of_a_replica_and_of_a_shifted_run(jobs_run):
    b, res = jobs_run.bands, jobs_run.result
    ticks = res.record_ticks
    # the 1-99 % band holds most of the replicas' own points
    share = np.mean([b.coverage(ticks, res.loads[:, r]) for r in range(res.replicas)])
    assert 0.7 <= share <= 1.0
    assert b.coverage(ticks, res.loads[:, 0] + 1e4) == 0.0
    inside = b.inside(ticks[:3], res.loads[:3, 0], low='q05', high='q95')
    assert inside.shape == (3, SIX.n) and inside.dtype == bool
    with pytest.raises(ValueError, match='recorded tick'):
        b.coverage([TICKS + 5], res.loads[:1, 0])
    with pytest.raises(ValueError, match="'q50' is not allowed"):
        b.coverage(ticks, res.loads[:, 0], low='q50')


def test_no_distance_band_without_redistribution():
    ens = simulate_ensemble(SIX, replicas=3, ticks=20, mode='jobs', redistribution=False)
    assert ens.bands.distance is None and 'band_distance' not in ens.bands.arrays()
    assert ens.bands.floor_ticks == 21


def test_bands_are_saved_and_summarised(jobs_run, tmp_path):
    res = jobs_run.result
    res.save(tmp_path)
    with np.load(tmp_path / 'sim.npz') as z:
        assert z['loads'].shape == (TICKS + 1, 9, SIX.n)
        assert list(z['band_stats']) == list(STATS)
        assert z['band_loads'].shape == (TICKS + 1, 5, SIX.n)
        for key in ('band_err', 'band_max_dev', 'band_distance'):
            assert z[key].shape == (TICKS + 1, 5)
        assert z['band_floor_replicas'].shape == (9,)
    summary = res.summary()['bands']
    assert summary['file'] == 'sim.npz' and summary['stats'] == list(STATS)
    assert set(summary['arrays']) == {'band_loads', 'band_err', 'band_max_dev',
                                      'band_distance', 'band_floor_replicas'}
    assert summary['floor'] == pytest.approx(jobs_run.bands.floor)


def test_ensemble_bands_of_a_plain_run():
    res = sim.simulate(SIX, mode='paper', replicas=4, ticks=10, record_every=3)
    b = ensemble_bands(res)
    assert b.loads.shape == (len(res.record_ticks), 5, SIX.n)
    np.testing.assert_array_equal(b.record_ticks, [0, 3, 6, 9, 10])
    with pytest.raises(Exception, match='replicas'):
        simulate_ensemble(SIX, replicas=0, ticks=10)

"""lb-sim with replicas: the ensemble bands in sim.npz, summary.json and bands.png."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lb_consensus.cli import sim as sim_cli

REPO = Path(__file__).resolve().parents[2]
SIX = str(REPO / 'config' / 'six_node.yaml')


def _cli(args, capsys):
    code = sim_cli.main(args)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize('mode, workers', [('jobs', '2'), ('paper', '1')])
def test_replicas_write_the_bands_and_the_plot(mode, workers, capsys, tmp_path):
    out = tmp_path / mode
    code, text, err = _cli([SIX, '--mode', mode, '--ticks', '60', '--replicas', '6',
                            '--workers', workers, '--json', '--out', str(out),
                            '--no-progress'], capsys)
    assert code == 0, err
    summary = json.loads(text)
    assert summary == json.loads((out / 'summary.json').read_text())
    bands = summary['bands']
    assert bands['file'] == 'sim.npz' and bands['plot'] == 'bands.png'
    assert bands['stats'] == ['mean', 'q01', 'q05', 'q95', 'q99']
    assert bands['floor_q05'] <= bands['floor_q95'] and bands['floor_ticks'] == 50
    with np.load(out / 'sim.npz') as z:
        assert z['loads'].shape == (61, 6, 6)  # (ticks, replicas, agents)
        assert set(bands['arrays']) <= set(z.files)
        assert z['band_loads'].shape == (61, 5, 6)
        for key in ('band_err', 'band_max_dev', 'band_distance'):
            assert z[key].shape == (61, 5)
        np.testing.assert_array_equal(z['band_loads'][:, 0],
                                      z['loads'].astype(float).mean(axis=1))
        floor = np.mean(z['metric_err'][-50:] ** 2, axis=0).mean()
        assert bands['floor'] == pytest.approx(floor)
    png = (out / 'bands.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 10_000


def test_one_replica_writes_no_bands(capsys, tmp_path):
    code, text, err = _cli([SIX, '--mode', 'jobs', '--ticks', '10', '--out',
                            str(tmp_path), '--no-progress'], capsys)
    assert code == 0, err
    assert 'ensemble bands' not in text and not (tmp_path / 'bands.png').exists()
    with np.load(tmp_path / 'sim.npz') as z:
        assert not [k for k in z.files if k.startswith('band_')]


def test_the_text_summary_names_the_bands(capsys, tmp_path):
    code, text, err = _cli([SIX, '--mode', 'jobs', '--ticks', '20', '--replicas', '3',
                            '--out', str(tmp_path), '--no-progress'], capsys)
    assert code == 0, err
    assert 'ensemble bands over 3 replicas' in text and 'bands.png' in text


def test_no_plot_keeps_the_bands_without_bands_png(capsys, tmp_path):
    code, text, err = _cli([SIX, '--mode', 'jobs', '--ticks', '20', '--replicas', '3',
                            '--out', str(tmp_path), '--no-progress', '--no-plot'], capsys)
    assert code == 0, err
    assert 'ensemble bands over 3 replicas' in text and 'bands.png' not in text
    assert not (tmp_path / 'bands.png').exists()
    summary = json.loads((tmp_path / 'summary.json').read_text())
    assert 'plot' not in summary['bands'] and summary['replicas'] == 3
    with np.load(tmp_path / 'sim.npz') as z:
        assert z['band_loads'].shape[1] == 5


@pytest.mark.parametrize('option, value', [('--workers', '0'), ('--replicas', '0'),
                                           ('--workers', 'two'), ('--replicas', '-3')])
def test_a_bad_count_is_one_line_and_2(option, value, capsys, tmp_path):
    code, out, err = _cli([SIX, '--mode', 'jobs', option, value, '--out', str(tmp_path)],
                          capsys)
    assert code == 2 and out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('lb-sim: ') and option in lines[0], err
    assert repr(value) in lines[0]
    assert not (tmp_path / 'sim.npz').exists()


def _children():
    import multiprocessing
    return multiprocessing.active_children()  # also reaps the finished ones


def test_the_plot_helper_draws_and_is_gone_after_the_run(capsys, tmp_path):
    code, text, err = _cli([SIX, '--mode', 'paper', '--ticks', '30', '--replicas', '4',
                            '--out', str(tmp_path), '--no-progress'], capsys)
    assert code == 0, err
    assert (tmp_path / 'bands.png').read_bytes()[:4] == b'\x89PNG'
    assert _children() == []


def test_a_plot_that_cannot_be_written_is_one_line_and_2(capsys, tmp_path):
    (tmp_path / 'bands.png').mkdir()  # the helper's savefig fails: IsADirectoryError
    code, out, err = _cli([SIX, '--mode', 'jobs', '--ticks', '20', '--replicas', '3',
                           '--out', str(tmp_path), '--no-progress'], capsys)
    assert code == 2 and out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('lb-sim: ') and 'bands.png' in lines[0]
    assert _children() == []


def test_an_error_after_the_helper_started_stops_it(capsys, tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a directory')
    code, out, err = _cli([SIX, '--mode', 'paper', '--ticks', '20', '--replicas', '3',
                           '--out', str(blocker), '--no-progress'], capsys)
    assert code == 2 and out == '' and err.startswith('lb-sim: ')
    assert _children() == []

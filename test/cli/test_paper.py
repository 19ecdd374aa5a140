"""lb-paper reproduces the paper's figures and numbers (quick versions of the runs)."""

from __future__ import annotations

import json

import pytest

from lb_consensus.cli import paper


@pytest.fixture(scope='module')
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('paper')
    assert paper.main(['--quick', '--out', str(out)]) == 0
    return out, json.loads((out / 'numbers.json').read_text())


def test_figures_and_report_are_written(quick_run):
    out, _ = quick_run
    for name in ('six_special', 'six_compare', 'six_general', 'step_sizes', 'ring_1024'):
        png = out / f'{name}.png'
        assert png.stat().st_size > 10_000, f'{name}.png missing or empty'
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    report = (out / 'report.md').read_text()
    assert '12.8883' in report and 'six_special.png' in report


def test_six_node_figures_match_the_paper(quick_run):
    _, numbers = quick_run
    six = numbers['six_special']
    assert six['abs_re_lambda2']['printed'] == pytest.approx(0.7737, abs=1e-4)
    for eps, paper_T in (('0.1', 12.8883), ('1.0', 11.4003)):
        assert six['eps'][eps]['printed_T_tau'] == pytest.approx(paper_T, abs=1e-3)
    # the run reaches mean-square 1-consensus no later than the theory's T(1) (+25 %)
    e1 = six['eps']['1.0']
    assert e1['measured_ticks'] is not None
    assert e1['measured_ticks'] <= 1.25 * e1['protocol_T_ticks']
    # the noise/drift floor is what keeps eps = 0.1 out of reach, and it is small
    assert 0.0 < six['mean_square_floor']['stochastic'] < 1.0


def test_step_size_study_shows_the_papers_trends(quick_run):
    _, numbers = quick_run
    st = numbers['step_sizes']
    first = [st[f'α = {a:g}']['first_tick_err_below_1'] for a in (0.05, 0.1, 0.2, 0.3)]
    assert all(f is not None for f in first)
    assert first == sorted(first, reverse=True), 'a larger step must converge sooner'
    assert st['α_t = 1/t']['err_at_100'] > st['α = 0.1']['err_at_100']


def test_redistribution_beats_no_redistribution(quick_run):
    _, numbers = quick_run
    initial = numbers['ring_1024_initial']
    assert initial['makespan_ratio_without_over_with'] > 1.2
    for case in ('ring_1024_initial', 'ring_1024'):
        assert numbers[case]['mean_abs_D_ratio_without_over_with'] > 2.0

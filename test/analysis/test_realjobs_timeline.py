"""The real jobs' timeline on synthetic bags (pure: no ROS, seconds): per agent its busy time,
worker concurrency and utilisation over the span of real work, sojourn quantiles, and the
report's Gantt and productivity PNGs.

The bag (``RealBag`` of test_realjobs_ledger) is a known timeline, stamps in seconds from
the submission at tick 0 (every event of a tick is a few microseconds after its start):

- agent 0 (``worker_concurrency: 2`` in its NodeParameters): k1 and k2 start at 0.1 s and end
  at 2.0 and 4.0 s; k3 starts at 0.3 s and is requeued at 0.4 s;
- agent 1 (no NodeParameters: its concurrency is the most bars at once, 1): k4 from 0.1 to
  1.0 s;
- agent 2: k5 starts at 0.5 s and is still running at the end of the bag (the last stamp
  it holds, k2's finish at 4.0 s).

So the span is 4.0 s; agent 0 is busy 1.9 + 3.9 + 0.1 = 5.9 s of 2 x 4.0 (73.75 %), agent 1
0.9 s of 4.0 (22.5 %), agent 2 3.5 s (87.5 %); all agents 10.3 s of 16 (64.375 %).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lb_consensus import analysis
from lb_consensus.analysis import report
from lb_consensus.analysis.realjobs import agent_busy, job_timeline

from test_analysis import START_NS, TICK_NS
from test_realjobs_ledger import RealBag

S = 1_000_000_000
TOL = 1e-3  # seconds: the events' offsets inside a tick are microseconds

AGENT0_PARAMETERS = """\
/agent_0:
  ros__parameters:
    agent_id: 0
    executor: action
    worker_concurrency: 2
"""


def known_timeline(path: Path) -> RealBag:
    """The module docstring's timeline."""
    rb = RealBag(path)
    rb.b.write('/lb/parameters', 'NodeParameters', START_NS - TICK_NS // 2, node='/agent_0',
               parameters_yaml=AGENT0_PARAMETERS)
    for t in range(12):
        rb.tick(t)
        if t == 0:
            a, b, c = rb.submit(0, 'k1', 'k2', 'k3')
            d, = rb.submit(1, 'k4')
            e, = rb.submit(2, 'k5')
        elif t == 1:
            rb.start(0, a, b)
            rb.start(1, d)
        elif t == 2:
            rb.result(0, a, finished_after_ns=2 * S)
            rb.result(0, b, finished_after_ns=4 * S)
            rb.result(1, d, finished_after_ns=1 * S)
        elif t == 3:
            rb.start(0, c)
        elif t == 4:
            rb.requeue(0, c)
        elif t == 5:
            rb.start(2, e)
    rb.close()
    return rb


def _analyse(path: Path) -> analysis.AnalysisResult:
    return analysis.analyse_run(analysis.load_run(path), sim_replicas=0)


def test_the_timeline_has_a_bar_per_execution(tmp_path):
    known_timeline(tmp_path / 'bag')
    tl = job_timeline(analysis.load_run(tmp_path / 'bag'))
    assert tl is not None
    bars = sorted(zip(tl.key, tl.agent.tolist(), tl.status,
                      ((tl.start_ns - tl.span_start_ns) / S).tolist(),
                      ((tl.end_ns - tl.span_start_ns) / S).tolist()))
    want = [('k1', 0, 'succeeded', 0.1, 2.0), ('k2', 0, 'succeeded', 0.1, 4.0),
            ('k3', 0, 'requeued', 0.3, 0.4), ('k4', 1, 'succeeded', 0.1, 1.0),
            ('k5', 2, 'running', 0.5, 4.0)]
    assert [b[:3] for b in bars] == [w[:3] for w in want]
    for b, w in zip(bars, want):
        assert b[3:] == pytest.approx(w[3:], abs=TOL), b
    assert tl.span_s == pytest.approx(4.0, abs=TOL)
    # agent 0's from its NodeParameters; the others the most bars they had at once
    assert tl.concurrency == {0: 2, 1: 1, 2: 1}


def test_utilisation_of_a_known_timeline(tmp_path):
    known_timeline(tmp_path / 'bag')
    rj = _analyse(tmp_path / 'bag')['real_jobs']
    per = {a['agent']: a for a in rj['per_agent']}
    assert [per[i]['busy_s'] for i in range(3)] == pytest.approx([5.9, 0.9, 3.5], abs=TOL)
    assert [per[i]['concurrency'] for i in range(3)] == [2, 1, 1]
    assert [per[i]['utilisation'] for i in range(3)] == pytest.approx(
        [5.9 / 8, 0.9 / 4, 3.5 / 4], abs=TOL)
    # occupied: at least one job on the worker (agent 0's two overlap from 0.1 to 2.0 s)
    assert [per[i]['occupied_s'] for i in range(3)] == pytest.approx([3.9, 0.9, 3.5],
                                                                    abs=TOL)
    assert rj['span_s'] == pytest.approx(4.0, abs=TOL)
    assert rj['utilisation'] == pytest.approx(10.3 / 16, abs=TOL)
    # sojourn (submission to finish) of the counted results: 2, 4 and 1 s
    so = rj['sojourn']
    assert so['count'] == 3
    assert so['p50_s'] == pytest.approx(2.0, abs=TOL)
    assert so['p95_s'] == pytest.approx(2.0 + 0.9 * 2.0, abs=TOL)  # linear, as np.percentile
    assert so['max_s'] == pytest.approx(4.0, abs=TOL)
    assert rj['makespan_s'] == pytest.approx(4.0, abs=TOL)


def test_busy_time_is_clipped_to_the_span(tmp_path):
    known_timeline(tmp_path / 'bag')
    tl = job_timeline(analysis.load_run(tmp_path / 'bag'))
    assert tl is not None
    tl.span_end_ns = tl.span_start_ns + 2 * S  # only the first 2 s
    busy = agent_busy(tl, 0)
    assert busy['busy_s'] == pytest.approx(1.9 + 1.9 + 0.1, abs=TOL)
    assert busy['utilisation'] == pytest.approx(3.9 / 4, abs=TOL)


def test_the_report_has_the_gantt_and_productivity_plots(tmp_path):
    known_timeline(tmp_path / 'bag')
    res = _analyse(tmp_path / 'bag')
    out = tmp_path / 'out'
    html = report.write_report(res, out)
    for name in report.REAL_PLOTS:
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 5000, name
    md = (out / 'report.md').read_text()
    assert '![jobs_gantt.png](jobs_gantt.png)' in md
    assert '![productivity.png](productivity.png)' in md
    assert '| busy s | concurrency | utilisation |' in md
    assert '| 0 | 3 | 1 | 0 | 2 | 2 |' in md and '| 73.8 % |' in md
    assert 'utilisation (busy time / (span x worker concurrency)): 64.4 %' in md
    assert html.read_text().count('data:image/png;base64,') == len(report.PLOTS) + 2
    data = json.loads((out / 'numbers.json').read_text())
    assert data['real_jobs']['per_agent'][0]['utilisation'] == pytest.approx(5.9 / 8, abs=TOL)
    assert data['real_jobs']['span_s'] == pytest.approx(4.0, abs=TOL)


def test_a_bag_without_real_jobs_has_no_timeline(tmp_path):
    from test_analysis import write_jobs_run

    write_jobs_run(tmp_path / 'old', ticks=12)
    run = analysis.load_run(tmp_path / 'old')
    assert job_timeline(run) is None
    report.write_report(analysis.analyse_run(run, sim_replicas=0), tmp_path / 'out')
    assert not any((tmp_path / 'out' / name).exists() for name in report.REAL_PLOTS)


class _SlowingBag(RealBag):
    """Agent 1 publishes a measured productivity: 1.0, then 0.5 from tick 6."""

    def tick(self, t: int) -> None:
        self.t, self.k = t, 0
        for i in range(self.n):
            w, r = self.waiting[i], self.running[i]
            p = 0.5 if i == 1 and t >= 6 else 1.0
            self.b.load(i, t, sum(w.values()) + sum(r.values()), p, jobs_queued=len(w))


@pytest.mark.parametrize('slowing', [False, True])
def test_the_fixed_p_models_are_not_claimed_for_measured_productivities(tmp_path, slowing):
    rb = (_SlowingBag if slowing else RealBag)(tmp_path / 'bag')
    for t in range(12):
        rb.tick(t)
    rb.close()
    fixed = _analyse(tmp_path / 'bag')['compare']['assumptions']
    assert fixed['fixed_p']['holds'] is (not slowing)
    if slowing:
        assert not fixed['inside']
        assert '1: 0.5-1' in fixed['fixed_p']['text'] and 'does not describe' in \
            fixed['fixed_p']['text']

"""The report of an analysed run (``lb_consensus.analysis``): PNG plots, report.md, report.html.

``write_report(result, out)`` writes, under ``out``:

- ``trajectories.png``: the loads x_t^i with T(eps) (printed and protocol variants) marked,
  and a vertical line at the start of each segment (a RunTuning's from_tick) naming the change;
- ``averaged.png``: measured against the averaged model (nominal and estimated scenario),
  and ||x_t - xbar(tau_t)||^2;
- ``err.png``: Err(t) on a log scale; ``max_dev.png``: |D(t)|;
- ``queues.png``: queues q_t^i and the jobs in queue (jobs mode) or queued work;
- ``delays.png``: the observed delay histogram against the nominal p_k, and the network
  latency;
- ``report.md`` and ``report.html`` (self-contained: images base64-embedded) with the table
  of predicted against measured figures and the table of the segments (the run split at its
  run-wide parameter changes, each against its own model); ``numbers.json`` with every number.

With the simulator's ensemble (``result['twin']``, ``analysis.twin``) also:

- ``twin_agents.png``: per agent, the measured load minus the simulator's mean inside the
  simulator's pointwise 1-99 % and 5-95 % bands (symlog), below a panel of the simulator's
  mean loads and the measured ones;
- ``twin_err.png``: Err(t) inside the simulator's bands (log scale), and the mean square
  D2(t) = ||x_t - mean x_t 1||^2 of the run(s) and of the simulator with eps and 10 x the
  floor (where the averaged model's T(eps) applies);
- the report's section "Averaged model vs simulator ensemble vs DDS": T(eps) three ways,
  the floor, the band coverage (ticks 0-100 and the whole run) and which predictions apply.

A bag with real jobs (``result['real_jobs']``, ``analysis.realjobs``) also has the section
"Real jobs" (every accepted copy ended, waiting, running or in transfer; each key's result
counted once; duplicates; sojourn, makespan, utilisation; a table per agent with its busy
time and utilisation), ``real_jobs`` in numbers.json and the REAL_PLOTS:

- ``jobs_gantt.png``: one row per agent, a bar per execution of a job (its worker's
  started to finished stamps; a requeued or still running one too), coloured by status,
  seconds since the first submission; each row names its utilisation;
- ``productivity.png``: each agent's productivity as it published it (LoadStamped) over
  the same seconds (flat for a configured productivity; a measured one varies).

``write_comparison(a, b, out)`` puts two runs side by side (overlaid plots and a table).
``write_ensemble_report(ens, out, reports)`` writes the report of an ensemble of runs
(``summary.analyse_ensemble``): report.md/html, numbers.json (``EnsembleNumbers``) and the
twin plots over all of them.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any, Literal, Mapping, NotRequired, Sequence, TypedDict

import numpy as np

from lb_consensus.analysis import Run, summary_rows
from lb_consensus.analysis.compare import Comparison
from lb_consensus.analysis.estimates import Estimates
from lb_consensus.analysis.ledger import FINDINGS, JobLedger, WorkLedger
from lb_consensus.analysis.metrics import Metrics
from lb_consensus.analysis.realjobs import (AGENT_HEAD, agent_busy, agent_rows, job_timeline,
                                            real_jobs_lines, RealJobs, Timeline)
from lb_consensus.analysis.run import Tuning
from lb_consensus.analysis.segments import Segment
from lb_consensus.analysis.summary import (AnalysisResult, EnsembleResult, segment_label,
                                           switch_text, twin_rows)
from lb_consensus.analysis.twin import sq_norm, inside_band, Twin, TwinSkipped
from lb_consensus.core.ensemble import SimBands

__all__ = ['EnsembleNumbers', 'Numbers', 'NumbersMetrics', 'RunSummary', 'TableRow',
           'ensemble_numbers', 'numbers', 'run_summary', 'write_report', 'write_comparison',
           'write_ensemble_report', 'to_json', 'PLOTS', 'TWIN_PLOTS', 'TWIN_SECTION',
           'REAL_JOBS_SECTION', 'REAL_PLOTS', 'real_jobs_section']

PLOTS = ('trajectories.png', 'averaged.png', 'err.png', 'max_dev.png', 'queues.png',
         'delays.png')
TWIN_PLOTS = ('twin_agents.png', 'twin_err.png')  # with the simulator's ensemble
TWIN_SECTION = 'Averaged model vs simulator ensemble vs DDS'
REAL_JOBS_SECTION = 'Real jobs'  # a bag with real jobs
REAL_PLOTS = ('jobs_gantt.png', 'productivity.png')  # a bag with real jobs
_ARRAY_KEYS = {'series', 'trajectory', 'values', 'values_ms', 'theory',
               'disagreement_series', 'bands', 'sim_sq_norm_series',
               'averaged_sq_norm_series'}


def _plt() -> Any:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def to_json(obj: Any) -> Any:
    """The result without its arrays (and the run object), as JSON-serialisable values."""
    if isinstance(obj, dict):
        return {str(k): to_json(v) for k, v in obj.items()
                if k not in _ARRAY_KEYS and not isinstance(v, (np.ndarray, Run, SimBands))}
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


class RunSummary(TypedDict):
    """The run's identity and warnings."""

    bag: str
    scenario: str
    mode: str
    agents: int
    ticks: int
    tick_period_s: float
    messages: int
    missing_agent_ticks: int
    missing_per_agent: list[int]
    duplicate_loads: int
    warnings: list[str]
    tunings: list[Tuning]  # the RunTunings of the bag, by from_tick ([] for an older bag)


class TableRow(TypedDict):
    """A row of the predicted-against-measured table."""

    figure: str
    predicted: str
    measured: str


class NumbersMetrics(TypedDict):
    final: dict[str, Any]              # AnalysisResult metrics.final as JSON
    makespan: int | None
    sojourn: dict[str, Any] | None     # metrics.sojourn as JSON (without its values)


class Numbers(TypedDict):
    """Every number of the analysis (numbers.json, ``lb-analyze --json``).

    ``ledger``, ``estimates``, ``compare``, ``segments`` and ``real_jobs`` (a bag with
    real jobs only) are the JSON of the AnalysisResult's parts
    (:func:`to_json`: arrays and the theory report dropped, non-finite floats None).
    """

    run: RunSummary
    table: list[TableRow]
    metrics: NumbersMetrics
    ledger: dict[str, Any]
    estimates: dict[str, Any]
    compare: dict[str, Any]
    segments: list[dict[str, Any]]  # AnalysisResult segments as JSON (one without tunings)
    twin: dict[str, Any]  # AnalysisResult twin as JSON (Twin, or {'skipped': why})
    real_jobs: NotRequired[dict[str, Any]]  # AnalysisResult real_jobs (a bag with real jobs)


class EnsembleNumbers(TypedDict):
    """An ensemble of runs (lb-analyze BAG BAG ..., its numbers.json and --json)."""

    bags: list[str]  # the bags, in the order given
    scenario: str  # the scenario's name (the first run's)
    mode: str  # the runs' mode
    agents: int  # n
    reports: list[str]  # each run's report.html, in bag order
    runs: list[Numbers]  # each run's numbers (its twin against the same simulator ensemble)
    twin: dict[str, Any]  # EnsembleResult twin as JSON: the runs together (or skipped)


def run_summary(result: AnalysisResult) -> RunSummary:
    """The run's identity and warnings (JSON)."""
    run = result['run']
    return {'bag': str(run.path), 'scenario': run.scenario.name, 'mode': run.mode,
            'agents': run.n, 'ticks': run.ticks, 'tick_period_s': run.tick_period,
            'messages': run.message_count, 'missing_agent_ticks': run.missing_ticks,
            'missing_per_agent': run.missing_per_agent,
            'duplicate_loads': run.duplicate_loads, 'warnings': list(run.warnings),
            'tunings': list(run.tunings)}


def numbers(result: AnalysisResult) -> Numbers:
    """Every number of the analysis (no arrays), for numbers.json and --json."""
    met = result['metrics']
    out: Numbers = to_json({
        'run': run_summary(result),
        'table': [{'figure': a, 'predicted': b, 'measured': c}
                  for a, b, c in summary_rows(result)],
        'metrics': {'final': met['final'], 'makespan': met['makespan'],
                    'sojourn': met['sojourn']},
        'ledger': result['ledger'], 'estimates': result['estimates'],
        'compare': result['compare'], 'segments': result['segments'],
        'twin': result['twin'],
    })
    if 'real_jobs' in result:
        out['real_jobs'] = to_json(result['real_jobs'])
    return out


def ensemble_numbers(ens: EnsembleResult, reports: Sequence[Path]) -> EnsembleNumbers:
    """Every number of an ensemble of runs (no arrays), for numbers.json and --json."""
    first = ens['results'][0]['run']
    out: EnsembleNumbers = {
        'bags': [str(r['run'].path) for r in ens['results']], 'scenario': first.scenario.name,
        'mode': first.mode, 'agents': first.n, 'reports': [str(p) for p in reports],
        'runs': [numbers(r) for r in ens['results']], 'twin': to_json(ens['twin'])}
    return out


# -- plots --------------------------------------------------------------------------------

# a matplotlib line style: a name or (offset, (on, off))
LineStyle = str | tuple[int, tuple[int, int]]
# the T(eps) marked on the trajectories, and their colour
_MARKS: tuple[tuple[Literal['protocol', 'printed'], str], ...] = (
    ('protocol', 'k'), ('printed', 'tab:red'))


def _t_marks(result: AnalysisResult) -> list[tuple[float, str, LineStyle, str]]:
    cmp = result['compare']
    marks = []
    styles: list[LineStyle] = ['--', ':', '-.', (0, (5, 1))]
    for k, e in enumerate(cmp['eps']):
        row = (cmp['models']['nominal'].get('T') or {}).get(str(e))
        for variant, color in _MARKS:
            v = row.get(variant) if row else None
            ticks = v['T_ticks'] if v else None
            if ticks is not None:
                marks.append((float(ticks), color, styles[k % len(styles)],
                              f'T({e:g}) {variant} = {ticks:.0f}'))
    return marks


def _plot_all(result: AnalysisResult, out: Path) -> list[str]:
    """The PLOTS under ``out``, in that order; returns their names."""
    plt = _plt()
    written = []
    for name, draw in zip(PLOTS, (_plot_trajectories, _plot_averaged, _plot_err,
                                  _plot_max_dev, _plot_queues, _plot_delays)):
        fig = draw(plt, result)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(name)
    tw = result['twin']
    if 'skipped' not in tw:
        written += _twin_plots(plt, tw, [result], out)
    tl = job_timeline(result['run']) if 'real_jobs' in result else None
    if tl is not None:
        for name, real_draw in zip(REAL_PLOTS, (_plot_gantt, _plot_productivity)):
            fig = real_draw(plt, result['run'], tl)
            fig.tight_layout()
            fig.savefig(out / name, dpi=110)
            plt.close(fig)
            written.append(name)
    return written


# a bar's colour by its status (Timeline.status)
_STATUS_COLOURS = {'succeeded': 'tab:green', 'failed': 'tab:red', 'timed_out': 'tab:orange',
                   'cancelled': '0.55', 'requeued': 'tab:purple', 'running': 'tab:blue'}


def _plot_gantt(plt: Any, run: Run, tl: Timeline) -> Any:
    """One row per agent, a bar per execution coloured by status (seconds since the first
    submission); each row's label names its utilisation."""
    agents = sorted(set(range(run.n)) | set(tl.agent.tolist()))
    fig, ax = plt.subplots(figsize=(12, 0.9 + 0.55 * len(agents)))
    t0 = tl.span_start_ns
    y, h = _lanes(tl, agents)
    for status, colour in _STATUS_COLOURS.items():
        sel = np.asarray([s == status for s in tl.status], dtype=bool)
        if not sel.any():
            continue
        left = (tl.start_ns[sel] - t0) / 1e9
        width = np.maximum((tl.end_ns[sel] - tl.start_ns[sel]) / 1e9, 1e-3)
        ax.barh(y[sel], width, left=left, height=h[sel], color=colour, edgecolor='k',
                lw=0.3, label=f'{status} ({int(sel.sum())})')
    labels = []
    for a in agents:
        u = agent_busy(tl, a)['utilisation']
        labels.append(f'agent {a}' + ('' if u is None else f' ({100 * u:.0f} %)'))
    ax.set_yticks(range(len(agents)), labels)
    ax.invert_yaxis()
    ax.set_xlim(0, max(tl.span_s, 1e-3))
    ax.set(xlabel='s since the first submission',
           title=f'{run.scenario.name}: jobs per agent ({len(tl.status)} executions; '
                 'utilisation = busy / (span × worker concurrency))')
    ax.legend(fontsize=7, loc='upper center', bbox_to_anchor=(0.5, -0.5 / len(agents) - 0.12),
              ncol=6, frameon=False)
    return fig


def _lanes(tl: Timeline, agents: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per bar its y (centre) and height: an agent's row split into lanes, so that the
    executions that overlap (a worker running several jobs at once) are side by side."""
    y = np.zeros(len(tl.status))
    h = np.zeros(len(tl.status))
    for row, a in enumerate(agents):
        idx = np.flatnonzero(tl.agent == a)
        idx = idx[np.argsort(tl.start_ns[idx], kind='stable')]
        ends: list[int] = []  # per lane the end of its last bar
        lane = np.zeros(len(idx), dtype=int)
        for k, b in enumerate(idx.tolist()):
            free = [m for m, e in enumerate(ends) if e <= int(tl.start_ns[b])]
            if free:
                lane[k] = free[0]
                ends[free[0]] = int(tl.end_ns[b])
            else:
                lane[k] = len(ends)
                ends.append(int(tl.end_ns[b]))
        n = max(1, len(ends))
        y[idx] = row - 0.4 + (lane + 0.5) * 0.8 / n
        h[idx] = 0.8 / n * 0.9
    return y, h


def _plot_productivity(plt: Any, run: Run, tl: Timeline) -> Any:
    """Each agent's published productivity (LoadStamped) over the timeline's seconds."""
    many, lw = _many(run)
    fig, ax = plt.subplots(figsize=(12, 4.2))
    p = run.loads['productivity']
    t = (run.start_ns + np.arange(run.ticks) * run.tick_period * 1e9 - tl.span_start_ns) / 1e9
    for i in range(run.n):
        ok = run.present[:, i]
        ax.step(t[ok], p[ok, i], where='post', lw=lw, label=None if many else f'agent {i}')
    ax.axvspan(0, tl.span_s, color='0.9', zorder=0, label='real jobs (first submission to '
               'last end)')
    ax.set(xlabel='s since the first submission', ylabel='productivity (work units / tick)',
           title='published productivity (LoadStamped)')
    ax.legend(fontsize=7, ncol=3)
    return fig


def _many(run: Run) -> tuple[bool, float]:
    """More agents than a legend can name, and the line width for one line per agent."""
    many = run.n > 12
    return many, 0.4 if many else 1.2


def _plot_trajectories(plt: Any, result: AnalysisResult) -> Any:
    """The loads x_t^i with T(eps) (printed and protocol variants) marked."""
    run, met = result['run'], result['metrics']
    t, x = met['ticks'], met['x']
    many, lw = _many(run)
    fig, ax = plt.subplots(figsize=(9, 4.6))
    for i in range(run.n):
        ax.plot(t, x[:, i], lw=lw, label=None if many else f'agent {i}')
    ax.plot(t, met['xbar'], 'k', lw=0.8, alpha=0.6, label='x̄_t = Σq / Σp')
    for tick, color, ls, label in _t_marks(result):
        ax.axvline(tick, color=color, ls=ls, lw=1, label=label)
    for seg, label in _segment_marks(result['segments']):
        ax.axvline(seg['start_tick'], color='tab:purple', ls='-', lw=1.4, alpha=0.8)
        ax.annotate(label, (seg['start_tick'], 1.0), xycoords=('data', 'axes fraction'),
                    xytext=(3, -3), textcoords='offset points', rotation=90, va='top',
                    fontsize=7, color='tab:purple')
    ax.set(xlabel='tick t', ylabel='load x = q / p (ticks)',
           title=f'{run.scenario.name} ({run.mode} mode): measured loads, T(ε) marked')
    ax.legend(fontsize=7, ncol=2)
    return fig


def _segment_marks(segs: list[Segment]) -> list[tuple[Segment, str]]:
    """Each segment after the first, labelled with what changed at its start tick."""
    marks = []
    for prev, seg in zip(segs, segs[1:]):
        values = {'α': (prev['step_size'], seg['step_size']),
                  'fault_drop': (prev['fault_drop'], seg['fault_drop']),
                  'fault_duplicate': (prev['fault_duplicate'], seg['fault_duplicate'])}
        words = [f'{name} {old:g}→{new:g}' for name, (old, new) in values.items()
                 if old != new]
        if 'redistribution' in seg['changed']:
            words.append(f'redistribution {"on" if seg["redistribution"] else "off"}')
        if not words:  # a decreasing step made constant at the value it had
            words = [f'{name} {seg["step_kind"]}' for name in seg['changed']]
        marks.append((seg, f't={seg["start_tick"]}: ' + ', '.join(words)))
    return marks


def _plot_averaged(plt: Any, result: AnalysisResult) -> Any:
    """Measured against the averaged models, and ||x_t - xbar(tau_t)||^2."""
    run, met, cmp = result['run'], result['metrics'], result['compare']
    t, x, n = met['ticks'], met['x'], run.n
    many, _ = _many(run)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.6))
    nom = cmp['models']['nominal'].get('trajectory')
    estd = cmp['models']['estimated'].get('trajectory')
    show = range(n) if not many else np.linspace(0, n - 1, 8).astype(int)
    for i in show:
        a1.plot(t, x[:, i], '-', lw=1.0, color=f'C{i % 10}')
        if nom is not None:
            a1.plot(t, nom[:, i], '--', lw=0.9, color=f'C{i % 10}')
        if estd is not None:
            a1.plot(t, estd[:, i], ':', lw=0.9, color=f'C{i % 10}')
    a1.plot([], [], 'k-', label='measured')
    a1.plot([], [], 'k--', label='averaged (nominal)')
    a1.plot([], [], 'k:', label='averaged (estimated)')
    a1.set(xlabel='tick t', ylabel='load', title='measured vs averaged model')
    a1.legend(fontsize=7)
    models = cmp['models']
    for name, model, style in (('nominal', models['nominal'], '-'),
                               ('estimated', models['estimated'], '--')):
        d = model.get('distance')
        if d is not None:
            a2.semilogy(t, np.maximum(d['series'], 1e-3), style,
                        label=f'{name}: max {d["max"]:.3g} at t={d["tick_of_max"]}')
            a2.semilogy(t, np.maximum(d['disagreement_series'], 1e-3), style, lw=0.8,
                        label=f'{name}, common level removed: max '
                              f'{d["disagreement_max"]:.3g}')
    a2.set(xlabel='tick t', ylabel='||x_t - x̄(τ_t)||²', title='distance to the averaged model')
    a2.legend(fontsize=7)
    return fig


def _plot_err(plt: Any, result: AnalysisResult) -> Any:
    """Err(t) on a log scale, with the averaged model's and sqrt(eps)."""
    run, met, cmp = result['run'], result['metrics'], result['compare']
    t = met['ticks']
    nom = cmp['models']['nominal'].get('trajectory')
    fig, ax = plt.subplots(figsize=(8, 4.2))
    ax.semilogy(t, np.maximum(met['err'], 1e-12), label='Err(t) measured')
    if nom is not None:
        p = np.asarray(run.scenario.agents.productivity)
        xb = (nom * p).sum(axis=1) / p.sum()
        ax.semilogy(t, np.maximum(np.sqrt(((nom - xb[:, None]) ** 2).mean(axis=1)), 1e-12),
                    '--', label='averaged model (nominal)')
    for e in cmp['eps']:
        ax.axhline(math.sqrt(e), color='tab:green', lw=0.7, ls=':', label=f'√ε, ε = {e:g}')
    ax.set(xlabel='tick t', ylabel='Err(t) = sqrt(mean (x_i - x̄)²)', title='Err(t), log scale')
    ax.legend(fontsize=7)
    return fig


def _plot_max_dev(plt: Any, result: AnalysisResult) -> Any:
    """|D(t)|."""
    met = result['metrics']
    fig, ax = plt.subplots(figsize=(8, 4.2))
    ax.plot(met['ticks'], met['max_dev'])
    ax.set_yscale('symlog', linthresh=1.0)
    ax.set(xlabel='tick t', ylabel='|D(t)| = max_i |x_i - x̄|', title='|D(t)|')
    return fig


def _plot_queues(plt: Any, result: AnalysisResult) -> Any:
    """The queues q_t^i, and the jobs in queue (jobs mode) or the queued work."""
    run, met = result['run'], result['metrics']
    t = met['ticks']
    many, lw = _many(run)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.2))
    for i in range(run.n):
        a1.plot(t, met['q'][:, i], lw=lw, label=None if many else f'agent {i}')
    a1.set(xlabel='tick t', ylabel='queue q (work units)', title='queues')
    if not many:
        a1.legend(fontsize=7, ncol=2)
    if run.mode == 'jobs':
        a2.plot(t, met['jobs_in_queue'], label='jobs in queue (Σ jobs_queued)')
        a2.set(ylabel='jobs')
        a2b = a2.twinx()
        a2b.plot(t, met['queued_work'], color='tab:orange', lw=0.8, label='queued work')
        a2b.set_ylabel('work units')
        a2b.legend(fontsize=7, loc='upper center')
    else:
        a2.plot(t, met['queued_work'], label='queued work Σq')
        a2.set(ylabel='work units')
    if met['makespan'] is not None:
        a2.axvline(met['makespan'], color='k', ls='--', label=f'makespan {met["makespan"]}')
    a2.set(xlabel='tick t', title='jobs / work in queue')
    a2.legend(fontsize=7)
    return fig


def _plot_delays(plt: Any, result: AnalysisResult) -> Any:
    """The observed delay histogram against the nominal p_k, and the network latency."""
    est = result['estimates']
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.2))
    d = est['delays']
    p_k = d['p_k']
    if d.get('counts') and p_k is not None:
        k = np.arange(len(p_k))
        a1.bar(k - 0.2, p_k, 0.4, label=f'observed ({d["samples"]} samples)')
        nominal = np.asarray(d['nominal'])
        a1.bar(np.arange(len(nominal)) + 0.2, nominal, 0.4, label='nominal p_k')
        for e in d['per_link'][:12]:
            a1.plot(k[:len(e['p_k'])] - 0.2, e['p_k'], '.', ms=4, alpha=0.7)
        a1.set_xticks(k)
        a1.legend(fontsize=7)
    else:
        a1.text(0.5, 0.5, 'no LinkDelay in the bag', ha='center', transform=a1.transAxes)
    a1.set(xlabel='delay (ticks)', ylabel='probability', title='delays used (dots: per link)')
    lat = est['latency']
    if lat.get('samples'):
        a2.hist(lat['values_ms'], bins=60, log=True)
        a2.axvline(lat['median_ms'], color='k', ls='--', label=f'median {lat["median_ms"]:.2f}')
        a2.axvline(lat['p95_ms'], color='tab:red', ls=':', label=f'p95 {lat["p95_ms"]:.2f}')
        a2.legend(fontsize=7)
    a2.set(xlabel='ms', ylabel='LoadStamped', title='network latency (receive - header.stamp)')
    return fig


# -- text -----------------------------------------------------------------------------------

def _md_table(rows: Sequence[Sequence[object]], head: tuple[str, ...]) -> str:
    def esc(s: object) -> str:
        return str(s).replace('|', '\\|')

    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    lines += ['| ' + ' | '.join(esc(c) for c in r) + ' |' for r in rows]
    return '\n'.join(lines)


def _sections(result: AnalysisResult) -> list[tuple[str, str]]:
    """(title, markdown body) of the report's text sections."""
    run, led = result['run'], result['ledger']
    secs = [('Run', _run_section(run)),
            ('Predicted against measured',
             _md_table(summary_rows(result), ('figure', 'predicted', 'measured')))]
    if led['kind'] == 'jobs':
        secs.append(('Job ledger', _job_ledger_section(led, result['metrics'])))
    else:
        secs.append(('Work ledger (fluid mode)', _work_ledger_section(led)))
    if 'real_jobs' in result:
        secs.append((REAL_JOBS_SECTION, real_jobs_section(result['real_jobs'])))
    secs.append(('Segments (run-wide parameter changes)',
                 _segments_section(result['segments'], result['compare']['eps'])))
    secs.append(('Estimates from the bag', _estimates_section(result['estimates'])))
    secs.append(('Assumptions and the averaged model', _assumptions_section(result['compare'])))
    secs.append((TWIN_SECTION, twin_section(result['twin'])))
    return secs


def _run_section(run: Run) -> str:
    info = [f'- bag: `{run.path}` ({run.message_count} messages)',
            f'- scenario: {run.scenario.name}, mode {run.mode}, {run.n} agents, {run.ticks} '
            f'ticks of {run.tick_period:g} s',
            f'- missing agent-ticks: {run.missing_ticks}; duplicate LoadStamped: '
            f'{run.duplicate_loads}']
    info += [f'- **warning**: {w}' for w in run.warnings]
    return '\n'.join(info)


def _job_ledger_section(led: JobLedger, met: Metrics) -> str:
    s = led['status']
    body = [f'- **{"balanced" if led["balanced"] else "NOT balanced"}**: {s["arrived"]} '
            f'jobs arrived ({s["initial"]} initial, {s["new"]} new): {s["completed"]} '
            f'completed, {s["queued"]} queued, {s["in_flight"]} in flight, '
            f'{led["counts"]["lost"]} lost',
            f'- transfers: {led["transfers"]}', f'- arrival batches: '
            f'{led["arrival_batches"]}']
    body += [f'- problem: {p}' for p in led['problems'][:20]]
    for kind in FINDINGS:
        items = led['listed'][kind]
        if items:
            body.append(f'- {kind.replace("_", " ")} ({led["counts"][kind]}):')
            body += [f'    - {x}' for x in items[:20]]
    rows = [(a['agent'], a['tick'], a['reported_queued'], a['reconstructed_queued'],
             a['reported_pending'], f'{a["pending_low"]}..{a["pending_high"]}',
             'ok' if a['ok'] else 'MISMATCH') for a in led['per_agent']]
    body.append('\nPer agent at its last LoadStamped:\n\n' + _md_table(
        rows, ('agent', 'tick', 'jobs_queued', 'from the bag', 'transfers_pending',
               'from the bag', '')))
    so = met.get('sojourn')
    if so and so.get('completed'):
        body.append(f'\nSojourn (arrival tick to completion tick) of {so["completed"]} '
                    f'completed jobs: mean {so["mean"]:.1f}, median {so["median"]:.1f}, '
                    f'p95 {so["p95"]:.1f}, max {so["max"]:.0f} ticks')
    return '\n'.join(body)


def real_jobs_section(rj: RealJobs) -> str:
    """The real jobs' section: where every accepted copy is, the results counted per key."""
    return '\n'.join(real_jobs_lines(rj)) + '\n\nPer agent:\n\n' + _md_table(
        agent_rows(rj), AGENT_HEAD)


def _work_ledger_section(led: WorkLedger) -> str:
    return '\n'.join([
        f'- {led["note"]}',
        f'- initial {led["initial_work"]:.2f} + arrived {led["arrived_work"]:.2f}; '
        f'completed {led["completed_work"]:.2f}; queued at the end '
        f'{led["queued_work"]:.2f}',
        f'- work created by the protocol: {led["created_work"]:.3f} (sum of the '
        f'controls {led["sum_of_controls"]:.3f}, clipping at 0: '
        f'{led["clipped_work"]:.3f})'])


def _segments_section(segs: list[Segment], eps: list[float]) -> str:
    """The segments table: parameters, the switch, distances and T(eps) against the model."""
    rows = []
    for seg in segs:
        d = seg['model']['distance']
        u = seg['unchanged_model']['distance'] if seg['unchanged_model'] is not None else None
        sc = seg['step_condition']
        times = '; '.join(
            f'{e:g}: {_t(seg["measured_time_to_eps"][str(e)])} / '
            f'{_t(seg["model"]["time_to_eps"][str(e)])}' for e in eps)
        rows.append((
            seg['index'], f'{seg["start_tick"]}-{seg["last_tick"]}', segment_label(seg),
            {True: 'holds', False: 'VIOLATED', None: 'n/a'}[sc['holds']]
            + (f' (< {sc["bound"]:.4g})' if sc['bound'] is not None else ''),
            f'{seg["spread_start"]:.4g} → {seg["spread_end"]:.4g}',
            f'{d["max"]:.4g} / {d["final"]:.4g}' if d is not None
            else f'- ({seg["model"]["error"]})',
            f'{u["max"]:.4g} / {u["final"]:.4g}' if u is not None else '-',
            times, switch_text(seg)))
    head = ('#', 'ticks', 'parameters', 'step condition', 'spread start → end',
            'max / final ‖x − model‖²', 'same, unchanged parameters',
            'T(ε) from start: measured / model', 'switch')
    notes = ['', f'- {len(segs)} segment{"s" if len(segs) != 1 else ""}; the model of each '
             'starts from the loads measured at its first tick (the averaged model, discrete, '
             'protocol variant, of the segment\'s step; alpha = 0 with redistribution off)']
    notes += [f'- segment {s["index"]}: {s["source"]}' for s in segs]
    return _md_table(rows, head) + '\n' + '\n'.join(notes)


def _t(v: int | None) -> str:
    return '-' if v is None else str(v)


def _estimates_section(est: Estimates) -> str:
    nz = est['noise']
    lk = est['links']
    body = ['- noise: ' + (f'sigma = {nz["sigma"]:.4f} pooled (neighbour '
                             f'{_g(nz.get("sigma_neighbor"))}, own {_g(nz.get("sigma_own"))})'
                             f' from {nz["samples"]} (agent, tick) residuals; nominal '
                             f'{nz["nominal"]}' if nz.get('identifiable') else
                             f'not identifiable ({nz.get("note")}); nominal {nz["nominal"]}'),
            f'- links: {lk.get("ticks_observed", 0)} ticks of TopologyUpdate; links outside '
            f'E_max: {lk.get("links_outside_E_max", 0)}']
    ind = lk.get('independence')
    if ind:
        pairs = [round(p['correlation'], 3) for p in ind['pairs'][:6]]
        body.append(f'- independence (A2b): pairwise {pairs}'
                    f', lag-1 {[round(v["lag1_autocorrelation"], 3) for v in ind["lag1"][:6]]}'
                    f' (bound {ind["bound_3_over_sqrt_N"]:.3f})')
    d = est['delays']
    p_k = d['p_k']
    if p_k:
        body.append(f'- delays: p_k = {[round(v, 4) for v in p_k]} from {d["samples"]} '
                    f'samples (nominal {d["nominal"]}), mean {d["mean"]:.3f} (nominal '
                    f'{d["nominal_mean"]:.3f}), max {d["observed_max"]}')
    lat = est['latency']
    if lat.get('samples'):
        body.append(f'- network latency: median {lat["median_ms"]:.3f} ms, p95 '
                    f'{lat["p95_ms"]:.3f} ms, p99 {lat["p99_ms"]:.3f} ms, max '
                    f'{lat["max_ms"]:.3f} ms (tick {lat["tick_ms"]:.0f} ms; '
                    f'{100 * lat["over_half_tick"]:.2f} % over half a tick)')
    return '\n'.join(body)


def _assumptions_section(cmp: Comparison) -> str:
    verdict = {True: 'holds', False: 'VIOLATED', None: 'not checked'}
    assumptions: Mapping[str, object] = cmp['assumptions']
    rows = [(k, verdict[v.get('holds')], v.get('text', ''))
            for k, v in assumptions.items() if isinstance(v, dict)]
    body = [_md_table(rows, ('assumption', '', 'how')),
            '\nInside the paper\'s assumptions: '
            f'**{"yes" if cmp["assumptions"]["inside"] else "no"}**']
    for name, m in (('nominal', cmp['models']['nominal']),
                    ('estimated', cmp['models']['estimated'])):
        dist = m.get('distance')
        if dist:
            body.append(f'- {name} model: max_t ||x_t - x̄(τ_t)||² = {dist["max"]:.4g} at t = '
                        f'{dist["tick_of_max"]}, final {dist["final"]:.4g}, first / second half '
                        f'mean {dist["mean_first_half"]:.4g} / {dist["mean_second_half"]:.4g} '
                        f'({dist["trend"]}); common level removed: max '
                        f'{dist["disagreement_max"]:.4g}, final {dist["disagreement_final"]:.4g};'
                        f' final level offset {dist["level_offset_final"]:+.3f}; |Re λ2| '
                        f'{m.get("abs_re_lambda2")}')
    return '\n'.join(body)


def _g(v: Any) -> str:
    return '-' if v is None else f'{v:.4f}'


def write_report(result: AnalysisResult, out: str | Path) -> Path:
    """Plots, report.md, report.html and numbers.json under ``out``; returns report.html."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    images = _plot_all(result, out)
    secs = _sections(result)
    title = f'lb-analyze: {result["run"].scenario.name} ({result["run"].mode} mode)'
    md = [f'# {title}', '']
    for name, body in secs:
        md += [f'## {name}', '', body, '']
    md += ['## Plots', ''] + [f'![{im}]({im})' for im in images]
    (out / 'report.md').write_text('\n'.join(md) + '\n')
    (out / 'numbers.json').write_text(json.dumps(numbers(result), indent=1) + '\n')
    (out / 'report.html').write_text(_html(title, secs, [out / im for im in images]))
    return out / 'report.html'


def _html(title: str, secs: list[tuple[str, str]], images: list[Path]) -> str:
    parts = [f'<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}'
             '</title><style>body{font-family:sans-serif;max-width:1300px;margin:auto}'
             'table{border-collapse:collapse}td,th{border:1px solid #aaa;padding:3px 7px;'
             'font-size:13px}img{max-width:100%}code{background:#eee}</style></head><body>',
             f'<h1>{html.escape(title)}</h1>']
    for name, body in secs:
        parts.append(f'<h2>{html.escape(name)}</h2>')
        parts.append(_md_to_html(body))
    parts.append('<h2>Plots</h2>')
    for im in images:
        data = base64.b64encode(im.read_bytes()).decode()
        parts.append(f'<p><img alt="{im.name}" src="data:image/png;base64,{data}"></p>')
    parts.append('</body></html>')
    return '\n'.join(parts) + '\n'


def _md_to_html(body: str) -> str:
    """The small markdown subset the sections use: tables, bullets, bold, code."""
    import re

    def inline(s: str) -> str:
        s = html.escape(s)
        s = re.sub(r'\*\*(.+?)\*\*', r'<b>\1</b>', s)
        return re.sub(r'`(.+?)`', r'<code>\1</code>', s)

    out: list[str] = []
    table: list[str] = []
    items: list[str] = []

    def flush() -> None:
        if table:
            rows = [r for r in table if not set(r.replace('|', '').strip()) <= set('-')]
            out.append('<table>')
            for k, r in enumerate(rows):
                cells = [c.strip().replace('\\|', '|') for c in
                         re.split(r'(?<!\\)\|', r.strip().strip('|'))]
                tag = 'th' if k == 0 else 'td'
                out.append('<tr>' + ''.join(f'<{tag}>{inline(c)}</{tag}>' for c in cells)
                           + '</tr>')
            out.append('</table>')
            table.clear()
        if items:
            out.append('<ul>' + ''.join(f'<li>{inline(i)}</li>' for i in items) + '</ul>')
            items.clear()

    for line in body.splitlines():
        s = line.strip()
        if s.startswith('|'):
            if items:
                flush()
            table.append(s)
        elif s.startswith('- '):
            if table:
                flush()
            items.append(('↳ ' if line.startswith('    ') else '') + s[2:])
        else:
            flush()
            if s:
                out.append(f'<p>{inline(s)}</p>')
    flush()
    return '\n'.join(out)


# -- two runs -------------------------------------------------------------------------------

def write_comparison(a: AnalysisResult, b: AnalysisResult, out: str | Path) -> Path:
    """Two runs side by side: overlaid plots (compare.png) and a table (compare.md/.html)."""
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [f'A: {r["run"].path.name} ({r["run"].mode})' for r in (a,)] + \
        [f'B: {r["run"].path.name} ({r["run"].mode})' for r in (b,)]
    fig, axes = plt.subplots(2, 2, figsize=(13, 8))
    for r, name, style in ((a, names[0], '-'), (b, names[1], '--')):
        m = r['metrics']
        t = m['ticks']
        axes[0, 0].semilogy(t, np.maximum(m['err'], 1e-12), style, label=name)
        axes[0, 1].plot(t, m['max_dev'], style, label=name)
        jobs = r['run'].mode == 'jobs'
        axes[1, 0].plot(t, m['jobs_in_queue'] if jobs else m['queued_work'], style,
                        label=f'{name}: {"jobs in queue" if jobs else "queued work"}')
        for i in range(min(r['run'].n, 10)):
            axes[1, 1].plot(t, m['x'][:, i], style, color=f'C{i}', lw=0.9)
    axes[0, 0].set(title='Err(t)', xlabel='tick t')
    axes[0, 1].set(title='|D(t)|', xlabel='tick t')
    axes[0, 1].set_yscale('symlog', linthresh=1.0)
    axes[1, 0].set(title='jobs / work in queue', xlabel='tick t')
    axes[1, 1].set(title='loads (solid A, dashed B)', xlabel='tick t')
    for ax in axes.flat[:3]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'compare.png', dpi=110)
    plt.close(fig)
    ra, rb = summary_rows(a), summary_rows(b)
    db = {r[0]: r for r in rb}
    rows = [(r[0], r[1], r[2], db[r[0]][2] if r[0] in db else '-') for r in ra]
    rows += [(r[0], r[1], '-', r[2]) for r in rb if r[0] not in {x[0] for x in ra}]
    rows.insert(0, ('bag', '', str(a['run'].path), str(b['run'].path)))
    rows.insert(1, ('mode / ticks', '', f'{a["run"].mode} / {a["run"].ticks}',
                    f'{b["run"].mode} / {b["run"].ticks}'))
    table = _md_table(rows, ('figure', 'predicted (A)', 'A', 'B'))
    (out / 'compare.md').write_text(f'# lb-analyze: A against B\n\n{table}\n\n'
                                    '![compare](compare.png)\n')
    (out / 'compare.html').write_text(_html('lb-analyze: A against B',
                                            [('Table', table)], [out / 'compare.png']))
    (out / 'compare.json').write_text(json.dumps({'A': numbers(a), 'B': numbers(b)},
                                                 indent=1) + '\n')
    return out / 'compare.html'


# -- the simulator's ensemble (the twin) ----------------------------------------------------

def _twin_plots(plt: Any, tw: Twin, results: Sequence[AnalysisResult], out: Path) -> list[str]:
    """TWIN_PLOTS under ``out`` for the runs ``results`` against the bands of ``tw``."""
    for name, draw in zip(TWIN_PLOTS, (_plot_twin_agents, _plot_twin_err)):
        fig = draw(plt, tw, results)
        fig.tight_layout()  # (constrained layout draws twice: 2x slower)
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
    return list(TWIN_PLOTS)


def _shown_agents(n: int) -> list[int]:
    return list(range(n)) if n <= 12 else sorted({int(round(v)) for v in
                                                  np.linspace(0, n - 1, 12)})


def _run_label(result: AnalysisResult, many: bool) -> str:
    run = result['run']
    return f'DDS {run.path.name} (seed {run.scenario.seed})' if many else 'DDS run'


def _plot_twin_agents(plt: Any, tw: Twin, results: Sequence[AnalysisResult]) -> Any:
    """The simulator's mean loads and the measured ones; per agent, measured - mean in bands."""
    b = tw['bands']
    T = max(r['run'].ticks for r in results)
    t = b.record_ticks[:T]
    show = _shown_agents(b.loads.shape[2])
    cols = 3
    rows = 1 + math.ceil(len(show) / cols)
    fig = plt.figure(figsize=(13, 2.4 * rows + 0.6))
    grid = fig.add_gridspec(rows, cols)
    top = fig.add_subplot(grid[0, :])
    many = len(results) > 1
    early = min(T, 101)  # the transient: after it every line is on the mean
    for i in show:
        top.plot(t[:early], b.loads[:early, 0, i], '--', lw=1.0, color=f'C{i % 10}')
        for r in results:
            x = r['metrics']['x'][:early]
            top.plot(np.arange(len(x)), x[:, i], '-', lw=0.7, alpha=0.8, color=f'C{i % 10}')
    top.plot([], [], 'k--', label=f'simulator mean ({b.replicas} replicas)')
    top.plot([], [], 'k-', label='measured (DDS)' + (f', {len(results)} runs' if many else ''))
    top.set(xlabel='tick t', ylabel='load x = q / p',
            title=f'{b.scenario} ({b.mode} mode): measured loads against the simulator, '
                  f'ticks 0-{early - 1}'
                  + ('' if len(show) == b.loads.shape[2] else f' (agents {show})'))
    top.legend(fontsize=7, loc='upper right')
    for k, i in enumerate(show):
        ax = fig.add_subplot(grid[1 + k // cols, k % cols])
        m = b.loads[:T, 0, i]
        for (lo, hi), alpha, label in ((('q01', 'q99'), 0.18, '1-99 %'),
                                       (('q05', 'q95'), 0.35, '5-95 %')):
            ax.fill_between(t, b.loads[:T, b.stat(lo), i] - m, b.loads[:T, b.stat(hi), i] - m,
                            color='tab:blue', alpha=alpha, lw=0, label=f'simulator {label}')
        ax.axhline(0.0, color='k', ls='--', lw=0.7, label='simulator mean')
        inside = []
        for k_run, r in enumerate(results):
            x = r['metrics']['x']
            ax.plot(np.arange(len(x)), x[:, i] - m[:len(x)], lw=0.7,
                    color=f'C{(k_run + 1) % 10}', label=_run_label(r, many))
            inside.append(inside_band(b, x)[:, i])
        cov = np.concatenate(inside)
        first = np.concatenate([v[:101] for v in inside])
        ax.set_yscale('symlog', linthresh=1.0)
        ax.set_title(f'agent {i}: {100 * first.mean():.0f} % (t ≤ 100) / {100 * cov.mean():.0f} '
                     '% inside 1-99 %', fontsize=9)
        ax.set_xlabel('tick t', fontsize=8)
        ax.set_ylabel('x_i − sim mean', fontsize=8)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.legend(fontsize=6, loc='upper right')
    return fig


def _plot_twin_err(plt: Any, tw: Twin, results: Sequence[AnalysisResult]) -> Any:
    """Err(t) in the simulator's bands; the mean square D2(t) with eps and 10 x the floor."""
    b = tw['bands']
    T = max(r['run'].ticks for r in results)
    t = b.record_ticks[:T]
    many = len(results) > 1
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.6))
    floor = 1e-6
    for (lo, hi), alpha, label in ((('q01', 'q99'), 0.18, '1-99 %'),
                                   (('q05', 'q95'), 0.35, '5-95 %')):
        a1.fill_between(t, np.maximum(b.err[:T, b.stat(lo)], floor),
                        np.maximum(b.err[:T, b.stat(hi)], floor), color='tab:blue',
                        alpha=alpha, lw=0, label=f'simulator {label}')
    a1.semilogy(t, np.maximum(b.err[:T, 0], floor), 'k--', lw=0.9, label='simulator mean')
    for k, r in enumerate(results):
        a1.semilogy(r['metrics']['ticks'], np.maximum(r['metrics']['err'], floor), lw=0.8,
                    color=f'C{(k + 1) % 10}', label=_run_label(r, many))
    a1.set(xlabel='tick t', ylabel='Err(t) = sqrt(mean_i (x_i − Σq/Σp)²)',
           title=f'Err(t) against the simulator ({b.replicas} replicas)')
    a1.legend(fontsize=7, loc='upper right')
    Tc = min(r['run'].ticks for r in results)
    a2.semilogy(t, np.maximum(tw['sim_sq_norm_series'][:T], floor), 'k--', lw=0.9,
                label='simulator: mean over replicas')
    if many:
        dds = np.mean([sq_norm(r['metrics']['x'][:Tc]) for r in results], axis=0)
        a2.semilogy(np.arange(Tc), np.maximum(dds, floor), color='tab:red', lw=1.0,
                    label=f'DDS: mean over {len(results)} runs')
    for k, r in enumerate(results):
        a2.semilogy(r['metrics']['ticks'], np.maximum(sq_norm(r['metrics']['x']), floor),
                    lw=0.5, alpha=0.7, color=f'C{(k + 1) % 10}', label=_run_label(r, many))
    avg = tw['averaged_sq_norm_series']
    if avg is not None:
        a2.semilogy(t, np.maximum(avg[:T], floor), color='0.5', lw=0.9,
                    label='averaged model (its trajectory)')
    for k, row in enumerate(tw['time_to_eps']):
        a2.axhline(row['eps'], color='tab:green', ls=':', lw=0.8,
                   label=f'ε = {row["eps"]:g}' + ('' if row['applies'] else ' (< 10 × floor)'))
    ten = tw['time_to_eps'][0]['ten_floor'] if tw['time_to_eps'] else None
    if ten is not None:
        a2.axhline(ten, color='tab:red', ls='--', lw=0.8,
                   label=f'10 × floor = {ten:.3g}: the averaged model applies above')
    a2.set(xlabel='tick t', ylabel='D2(t) = ||x_t − mean x_t 1||²',
           title='the mean square, T(ε) is judged on it')
    a2.legend(fontsize=7, loc='upper right')
    return fig


def _pct(v: float) -> str:
    return f'{100 * v:.1f} %'


def _tick(v: int | None) -> str:
    return 'never' if v is None else str(v)


def twin_section(tw: Twin | TwinSkipped) -> str:
    """The markdown of the section TWIN_SECTION."""
    if 'skipped' in tw:
        return f'Not compared with the simulator: {tw["skipped"]}.'
    sim, fl = tw['sim'], tw['floor']
    runs = tw['runs']
    body = [f'- simulator: {sim["replicas"]} replicas of the scenario (seed {sim["seed"]}, '
            f'{sim["mode"]} mode, redistribution {"on" if sim["redistribution"] else "off"}, '
            f'{sim["ticks"]} ticks) in {sim["wall_s"]:.1f} s with {sim["workers"]} workers; '
            f'{sim["rule"]}',
            f'- {tw["statistic"]}', '']
    rows: list[tuple[object, ...]] = []
    for r in runs:
        c1, c5 = r['coverage']
        d = r['distance']
        rows.append((f'`{r["bag"]}` (seed {r["seed"]})', _pct(c1['transient']), _pct(c1['whole']),
                     _pct(c5['transient']), _pct(c5['whole']),
                     '-' if d is None else f'{d["run_max"]:.4g} at t = {d["tick_of_max"]} '
                     f'(percentile {d["percentile"]:.1f}, '
                     f'{"inside" if d["inside"] else "OUTSIDE"})',
                     f'{r["floor"]["measured"]:.4g} '
                     f'({"inside" if r["floor"]["inside"] else "OUTSIDE"} 5-95 %)'))
    c1, c5 = tw['coverage']
    if len(runs) > 1:
        rows.append((f'**mean of {len(runs)} runs**', _pct(c1['transient']), _pct(c1['whole']),
                     _pct(c5['transient']), _pct(c5['whole']), '-',
                     f'{fl["measured"]:.4g} (pooled)'))
    d0 = next((r['distance'] for r in runs if r['distance'] is not None), None)
    rows.append(('a run of the simulator (expected)', _pct(c1['faithful']), _pct(c1['faithful']),
                 _pct(c5['faithful']), _pct(c5['faithful']),
                 '-' if d0 is None else f'{d0["replicas_q005"]:.4g} .. '
                 f'{d0["replicas_q995"]:.4g} (0.5-99.5 %), median {d0["replicas_median"]:.4g}',
                 f'{fl["sim"]:.4g} [{fl["sim_q05"]:.4g}, {fl["sim_q95"]:.4g}]'))
    body.append(_md_table(rows, ('run', 'in 1-99 %, t ≤ 100', 'in 1-99 %, whole run',
                                 'in 5-95 %, t ≤ 100', 'in 5-95 %, whole run',
                                 'max_t ‖x_t − x̄(τ_t)‖²', 'floor: mean Err², last 50 ticks')))
    body += ['', f'- floor: measured {fl["measured"]:.4g} against the simulator\'s '
             f'{fl["sim"]:.4g} (ratio {_f3(fl["ratio"])}'
             + ('' if fl['within_30pct'] is None else
                f', {"within" if fl["within_30pct"] else "NOT within"} ± 30 %')
             + f'); in D2 units (the units of ε) {fl["measured_sq_norm"]:.4g} against '
             f'{fl["sim_sq_norm"]:.4g}', '']
    trows = []
    for row in tw['time_to_eps']:
        trows.append((
            f'{row["eps"]:g}', ', '.join(_tick(v) for v in row['paper_single_run']),
            f'{_tick(row["sim_single_run_median"])} [{_tick(row["sim_single_run_q05"])}, '
            f'{_tick(row["sim_single_run_q95"])}]',
            _tick(row['mean_square_dds']) + (f' ({_signed(row["dds_vs_sim"])})'
                                             if row['dds_vs_sim'] is not None else ''),
            _tick(row['mean_square_sim']),
            _tick(row['averaged_model']) + (f' ({_signed(row["averaged_model_error"])})'
                                            if row['averaged_model_error'] is not None else ''),
            _tick(row['averaged_trajectory']), f'{row["ten_floor"]:.3g}',
            'yes' if row['applies'] else 'no'))
    body.append(_md_table(trows, (
        'ε', 'paper T(ε), single run (DDS)', 'same, sim replicas: median [5, 95 %]',
        f'mean-square T(ε), DDS ({len(runs)} run{"s" if len(runs) > 1 else ""}; vs sim)',
        'mean-square T(ε), sim', 'averaged model NL_Teps (vs sim)',
        'averaged trajectory (D2)', '10 × floor', 'averaged model applies')))
    body += [''] + [f'- {note}' for note in tw['notes']]
    return '\n'.join(body)


def _f3(v: float | None) -> str:
    return '-' if v is None else f'{v:.3f}'


def _signed(v: float) -> str:
    return f'{100 * v:+.0f} %'


def write_ensemble_report(ens: EnsembleResult, out: str | Path,
                          reports: Sequence[Path]) -> Path:
    """report.md/html, numbers.json and the twin plots of an ensemble; returns report.html."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = ens['results']
    tw = ens['twin']
    images = [] if 'skipped' in tw else _twin_plots(_plt(), tw, results, out)
    first = results[0]['run']
    rows = [(f'`{r["run"].path}`', r['run'].scenario.seed, r['run'].ticks,
             'balanced' if r['ledger'].get('balanced', True) else 'NOT balanced',
             f'`{p}`') for r, p in zip(results, reports)]
    runs = _md_table(rows, ('bag', 'seed', 'ticks', 'ledger', 'report'))
    table = _md_table(twin_rows(tw), ('figure', 'predicted (simulator / averaged model)',
                                      'measured (DDS)'))
    secs = [('Runs', f'{len(results)} runs of {first.scenario.name} ({first.mode} mode, '
                     f'{first.n} agents), one scenario with different seeds\n\n' + runs),
            ('Predicted against measured', table), (TWIN_SECTION, twin_section(tw))]
    title = f'lb-analyze: an ensemble of {len(results)} runs of {first.scenario.name} ' \
            f'({first.mode} mode)'
    md = [f'# {title}', '']
    for name, body in secs:
        md += [f'## {name}', '', body, '']
    md += ['## Plots', ''] + [f'![{im}]({im})' for im in images]
    (out / 'report.md').write_text('\n'.join(md) + '\n')
    (out / 'numbers.json').write_text(json.dumps(ensemble_numbers(ens, reports), indent=1)
                                      + '\n')
    (out / 'report.html').write_text(_html(title, secs, [out / im for im in images]))
    return out / 'report.html'

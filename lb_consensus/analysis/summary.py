"""The whole analysis of a run (or of an ensemble of runs), and its rows for the report.

``analyse_run(run, eps, sim_replicas=None)``: the run's metrics, ledger, estimates, the
comparison with the averaged models, its segments, its real jobs (``real_jobs``, only for a
bag with real jobs: ``analysis.realjobs``) and ``twin``: the run against the
simulator's ensemble of its scenario (``analysis.twin``; ``sim_replicas`` None: the default
number of replicas, 0: off). ``analyse_ensemble(runs, eps, sim_replicas)``: runs of one
scenario (other seeds) each analysed so, against one simulator ensemble, and the ensemble
of them against it.
"""


from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, NotRequired, Sequence, TypedDict

import numpy as np

from lb_consensus.analysis.compare import Comparison, compare_theory
from lb_consensus.analysis.estimates import Estimates, estimates
from lb_consensus.analysis.ledger import Ledger, ledger_states
from lb_consensus.analysis.metrics import Metrics, metrics
from lb_consensus.analysis.realjobs import real_jobs, RealJobs
from lb_consensus.analysis.run import Run
from lb_consensus.analysis.segments import Segment, SegmentModel, segments
from lb_consensus.analysis import twin as twin_
from lb_consensus.analysis.twin import Twin, TwinRun, TwinSkipped
from lb_consensus.core.scenario import ScenarioError

__all__ = ['AnalysisResult', 'EnsembleResult', 'analyse_ensemble', 'analyse_run',
           'segment_label', 'segment_rows', 'summary_rows', 'switch_text', 'twin_rows']

_VARIANTS: tuple[Literal['printed', 'protocol'], ...] = ('printed', 'protocol')


class AnalysisResult(TypedDict):
    """The whole analysis of a run (arrays included; ``report.numbers`` is its JSON)."""

    run: Run  # the bag read back; the JSON has its RunSummary instead
    metrics: Metrics  # per-tick arrays and figures; the JSON keeps final, makespan, sojourn
    ledger: Ledger  # jobs mode: JobLedger; paper mode: WorkLedger (see 'kind')
    estimates: Estimates  # delays, links, noise and latency the bag shows
    compare: Comparison  # the run against the averaged models and the paper's T(eps)
    segments: list[Segment]  # the run split at its RunTunings (one segment without any)
    twin: Twin | TwinSkipped  # the run against the simulator's ensemble (analysis.twin)
    real_jobs: NotRequired[RealJobs]  # a bag with real jobs (analysis.realjobs): their section


class EnsembleResult(TypedDict):
    """Runs of one scenario (other seeds), each analysed, and together against the sim."""

    results: list[AnalysisResult]  # each run's analysis (its twin against the same sim)
    twin: Twin | TwinSkipped  # the runs together against the simulator's ensemble


# -- everything ---------------------------------------------------------------------------

def analyse_run(run: Run, eps: tuple[float, ...] = (0.1, 1.0), *,
                sim_replicas: int | None = None) -> AnalysisResult:
    """metrics, ledger, estimates, the comparisons and the twin of one run (arrays included).

    ``sim_replicas``: replicas of the simulator's ensemble (None: ``twin.default_replicas``;
    0: no twin, ``{'skipped': ...}``).
    """
    result = _analyse(run, eps)
    sim = _simulate([result], sim_replicas)
    result['twin'] = (twin_.compare([_item(result)], sim, eps) if isinstance(sim, twin_.Sim)
                      else sim)
    return result


def analyse_ensemble(runs: Sequence[Run], eps: tuple[float, ...] = (0.1, 1.0), *,
                     sim_replicas: int | None = None) -> EnsembleResult:
    """Runs of one scenario (else AnalysisError naming the bag): each one's analysis with
    its twin, and the ensemble's twin, all against one simulator ensemble."""
    twin_.check_ensemble(runs)
    results = [_analyse(r, eps) for r in runs]
    sim = _simulate(results, sim_replicas)
    if not isinstance(sim, twin_.Sim):
        for r in results:
            r['twin'] = sim
        return {'results': results, 'twin': sim}
    for r in results:
        r['twin'] = twin_.compare([_item(r)], sim, eps)
    return {'results': results, 'twin': twin_.compare([_item(r) for r in results], sim, eps)}


def _analyse(run: Run, eps: tuple[float, ...]) -> AnalysisResult:
    met = metrics(run)
    led, states = ledger_states(run)
    est = estimates(run)
    cmp = compare_theory(run, met, est, eps)
    result: AnalysisResult = {
        'run': run, 'metrics': met, 'ledger': led, 'estimates': est, 'compare': cmp,
        'segments': segments(run, met, eps), 'twin': {'skipped': 'not compared yet'}}
    rj = real_jobs(run, states)
    if rj is not None:
        result['real_jobs'] = rj
    return result


def _item(result: AnalysisResult) -> TwinRun:
    return TwinRun(result['run'], result['metrics'], result['compare'])


def _simulate(results: list[AnalysisResult],
              replicas: int | None) -> twin_.Sim | TwinSkipped:
    """The simulator's ensemble of the first run's scenario, for the longest run."""
    if replicas == 0:
        return {'skipped': '--sim-replicas 0 (the comparison with the simulator is off)'}
    run = results[0]['run']
    if any(r['run'].real is not None for r in results):
        return {'skipped': 'the run served real jobs (lb-submit): the simulator replays the '
                           "scenario's workload, not the clients' submissions"}
    ticks = max(r['run'].ticks for r in results)
    if ticks < 2:
        return {'skipped': f'the run has {ticks} tick(s): the simulator needs 2 or more'}
    try:
        return twin_.simulate(run.scenario, ticks=ticks, replicas=replicas,
                              redistribution=results[0]['segments'][0]['redistribution'])
    except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
        return {'skipped': f'the simulator cannot run the scenario: '
                           f'{str(err).splitlines()[0]}'}


def summary_rows(result: AnalysisResult) -> list[tuple[str, str, str]]:
    """(figure, predicted, measured) rows of the predicted-against-measured table."""
    run, met, led, est, cmp = (result['run'], result['metrics'], result['ledger'],
                               result['estimates'], result['compare'])
    nom = cmp['models']['nominal']
    estd = cmp['models']['estimated']
    rows: list[tuple[str, str, str]] = []
    for e in cmp['eps']:
        times = (nom.get('T') or {}).get(str(e))
        meas = cmp['measured_time_to_eps'][str(e)]
        avg_t = (nom.get('averaged_time_to_eps') or {}).get(str(e))
        for variant in _VARIANTS:
            v = times.get(variant) if times else None
            rows.append((f'T({e:g}) [{variant}], ticks',
                         _f(v['T_ticks'] if v else None, '.1f'),
                         _never(meas, times is not None and times['protocol'] is not None,
                                run.ticks)))
        rows.append((f'T({e:g}) of the averaged model (nominal), ticks', _f(avg_t, 'd'),
                     _never(meas, True, run.ticks)))
    dn = nom.get('distance', {})
    de = estd.get('distance', {})
    # Theorems 2-4 bound E max_t ||x_t - xbar(tau_t)||^2 by C1 e^{C2 tau} alpha with
    # constants the paper does not give: the prediction is 'small, of order alpha'
    rows.append(('max_t ||x_t - xbar(tau_t)||^2 (nominal / estimated model)',
                 'O(alpha) (Thm. 4; C1, C2 not given)',
                 f'{_f(dn.get("max"), ".4g")} / {_f(de.get("max"), ".4g")} at tick '
                 f'{dn.get("tick_of_max", "?")} ({dn.get("trend", "?")})'))
    rows.append(('last tick ||x_t - xbar(tau_t)||^2 (nominal / estimated)',
                 'O(alpha)', f'{_f(dn.get("final"), ".4g")} / {_f(de.get("final"), ".4g")}'))
    d = est['delays']
    p_k = d['p_k']
    if p_k:
        rows.append(('delay p_k', _list(d['nominal']), _list(p_k)))
        rows.append(('max delay (ticks)', str(d['nominal_max']), str(d['observed_max'])))
    lk = est['links']
    for edge in lk.get('edges', []):
        if 0 < edge['nominal'] < 1:
            rows.append((f'P(link {edge["source"]}->{edge["target"]})',
                         f'{edge["nominal"]:.3f}',
                         f'{edge["frequency"]:.3f} (z {edge["z"]:+.2f})'))
    nz = est['noise']
    rows.append(('noise sigma', f'{nz["nominal"]["sigma_own"]:g} ({nz["nominal"]["kind"]})',
                 _f(nz.get('sigma'), '.3f') if nz.get('identifiable') else 'not identifiable'))
    lat = est['latency']
    if lat.get('samples'):
        rows.append(('network latency ms (median / p95 / max)', '-',
                     f'{lat["median_ms"]:.2f} / {lat["p95_ms"]:.2f} / {lat["max_ms"]:.2f}'))
    sc = (nom.get('step_condition') or {}).get('protocol', {})
    if sc:
        rows.append(('step condition alpha < 1/d_max', f'{sc["alpha"]:g} < '
                     f'{_f(sc["bound"], ".4g")}', 'holds' if sc['holds'] else 'violated'))
    rows.append(('final Err(t) / |D(t)|', '-',
                 f'{met["final"]["err"]:.4g} / {met["final"]["max_dev"]:.4g}'))
    rows.append(('mean-square floor max_i (x_i - mean x)^2, last 50 ticks', '-',
                 f'{cmp["mean_square_floor"]:.4g}'))
    if led['kind'] == 'jobs':
        s = led['status']
        rows.append(('job ledger', 'balanced',
                     ('balanced' if led['balanced'] else 'NOT balanced')
                     + ('' if led.get('bag_complete', True) else ' - bag incomplete')
                     + f' ({s["arrived"]} jobs: {s["completed"]} completed, {s["queued"]} '
                     f'queued, {s["in_flight"]} in flight)'))
    else:
        rows.append(('work created by the fluid protocol', '0 if conserving',
                     f'{led["created_work"]:.4g}'))
    rj = result.get('real_jobs')
    if rj is not None:
        st = rj['status']
        rows.append(('real jobs', 'balanced',
                     ('balanced' if rj['balanced'] else 'NOT balanced')
                     + f' ({rj["keys"]} keys: {rj["succeeded"]} succeeded, {rj["failed"]} '
                     f'failed; {rj["copies"]} copies: {st["waiting"]} waiting, '
                     f'{st["running"]} running, {st["in_transfer"]} in transfer, '
                     f'{st["lost"]} lost; {rj["duplicates"]["results"]} duplicate results)'))
    rows.append(('makespan (ticks)', '-', _f(met['makespan'], 'd') if met['makespan']
                 is not None else f'not reached in {run.ticks} ticks'))
    rows.append(('inside the paper\'s assumptions', '-',
                 'yes' if cmp['assumptions']['inside'] else 'no'))
    return rows + twin_rows(result['twin']) + segment_rows(result['segments'], run.ticks)


def twin_rows(tw: Twin | TwinSkipped) -> list[tuple[str, str, str]]:
    """The table's rows of the twin: the simulator's ensemble predicts, the run(s) measure."""
    if 'skipped' in tw:
        return [('simulator ensemble', '-', f'not compared: {tw["skipped"]}')]
    sim, cov, fl = tw['sim'], tw['coverage'][0], tw['floor']
    runs = tw['runs']
    many = len(runs) > 1
    rows = [('in the sim\'s 1-99 % band: ticks 0-100 / all',
             f'{100 * cov["faithful"]:.1f} % (a sim run, {sim["replicas"]} replicas)',
             f'{100 * cov["transient"]:.1f} % / {100 * cov["whole"]:.1f} %'
             + (f' (mean of {len(runs)} runs)' if many else ''))]
    for r in runs:
        d = r['distance']
        if d is not None:
            rows.append(('max ||x_t - xbar(tau_t)||^2 vs the sim'
                         + (f' ({Path(r["bag"]).name})' if many else ''),
                         f'{d["replicas_q005"]:.4g} .. {d["replicas_q995"]:.4g} (0.5-99.5 %)',
                         f'{d["run_max"]:.4g} at tick {d["tick_of_max"]}: '
                         f'{"inside" if d["inside"] else "OUTSIDE"} ({d["percentile"]:.1f} %)'))
    rows.append(('floor mean Err^2, last 50 ticks (sim: [5-95 %])',
                 f'{fl["sim"]:.4g} [{fl["sim_q05"]:.4g}, {fl["sim_q95"]:.4g}]',
                 f'{fl["measured"]:.4g} (ratio {_f(fl["ratio"], ".3f")})'))
    for row in tw['time_to_eps']:
        single = ', '.join(_t_or_never(v) for v in row['paper_single_run'])
        rows.append((f'T({row["eps"]:g}) of D2, ticks: sim mean-square / averaged',
                     f'{_t_or_never(row["mean_square_sim"])} / '
                     f'{_t_or_never(row["averaged_model"])}'
                     + ('' if row['applies'] else ' (eps < 10 x floor)'),
                     (f'mean-square {_t_or_never(row["mean_square_dds"])}; runs {single}'
                      if many else f'{single} (single run)')))
    return rows


def _t_or_never(v: int | None) -> str:
    return 'never' if v is None else str(v)


def segment_label(seg: Segment) -> str:
    """A segment's parameters in a few words: 'alpha 0.2, redistribution on[, drop 0.1]'."""
    faults = ''.join(f', {name} {v:g}' for name, v in
                     (('drop', seg['fault_drop']), ('duplicate', seg['fault_duplicate'])) if v)
    return (f'alpha {seg["step_size"]:g}'
            + (' (decreasing)' if seg['step_kind'] == 'decreasing' else '')
            + f', redistribution {"on" if seg["redistribution"] else "off"}{faults}')


def switch_text(seg: Segment) -> str:
    """Whether every agent switched at the segment's start tick, in words."""
    if seg['index'] == 0:
        return 'start of the run'
    late = ', '.join(f'{x["agent"]} (from {x["switched_at"]})' if x['switched_at'] is not None
                     else f'{x["agent"]} (not within the segment)' for x in seg['switched_late'])
    unknown = ', '.join(str(i) for i in seg['switch_unverified'])
    parts = ([f'LATE: {_agents(seg["switched_late"])} {late}'] if late else []) + \
        ([f'not in the bag: {_agents(seg["switch_unverified"])} {unknown}'] if unknown else [])
    return '; '.join(parts) or f'all agents switched at tick {seg["start_tick"]}'


def _agents(items: list[Any]) -> str:
    return 'agent' if len(items) == 1 else 'agents'


def segment_rows(segs: list[Segment], ticks: int) -> list[tuple[str, str, str]]:
    """The table's rows of each segment (none for a run of one segment: no change)."""
    if len(segs) < 2:
        return []
    rows: list[tuple[str, str, str]] = []
    for seg in segs:
        k, a = seg['index'], seg['start_tick']
        rows.append((f'segment {k}: ticks {a}-{seg["last_tick"]}, {segment_label(seg)}',
                     f'switch at tick {a}' if k else '-', switch_text(seg)))
        unchanged = seg['unchanged_model']
        rows.append((f'segment {k}: max / final ||x_t - model||^2'
                     + (' (own; unchanged)' if k else ''),
                     'O(alpha)', _max_final(seg['model'])
                     + (f'; {_max_final(unchanged)}' if unchanged is not None else '')))
        for e, meas in seg['measured_time_to_eps'].items():
            model_t = seg['model']['time_to_eps'].get(e)
            rows.append((f'segment {k}: T({float(e):g}) from tick {a} (model), ticks',
                         _f(model_t, 'd') if model_t is not None else 'not in the segment',
                         str(meas) if meas is not None else 'not in the segment'))
    return rows


def _max_final(model: SegmentModel) -> str:
    d = model['distance']
    return f'{d["max"]:.4g} / {d["final"]:.4g}' if d is not None else f'- ({model["error"]})'


def _f(v: Any, spec: str) -> str:
    if v is None:
        return '-'
    try:
        if spec == 'd':
            return f'{int(v)}'
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v)


def _never(meas: int | None, _: bool, ticks: int) -> str:
    return str(meas) if meas is not None else f'not within {ticks} ticks'


def _list(v: list[float]) -> str:
    return '[' + ', '.join(f'{x:.3f}' for x in v) + ']'

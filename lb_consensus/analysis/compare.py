"""The run against the averaged model (the scenario's and the estimated one)."""


from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from lb_consensus.core import measures, theory
from lb_consensus.core.scenario import Scenario, ScenarioError
from lb_consensus.analysis.run import MIN_LINK_SAMPLES, Run

__all__ = ['estimated_scenario', 'compare_theory']


# -- the averaged model from the estimates --------------------------------------------------

def estimated_scenario(run: Run, est: dict[str, Any]) -> Scenario:
    """The scenario with link probabilities and delay probabilities from the bag."""
    scen = run.scenario
    links = scen.links
    lk = est['links']
    if links.kind == 'list' and lk.get('edges'):
        freq = tuple(float(e['frequency']) for e in lk['edges'])
        links = replace(links, probabilities=freq)
    meas = scen.measurement
    de = est['delays']
    if de.get('p_k'):
        pk = tuple(de['p_k'])
        overrides = tuple((e['source'], e['target'], tuple(e['p_k'])) for e in de['per_link']
                          if e['samples'] >= MIN_LINK_SAMPLES and len(e['p_k']) == len(pk))
        meas = replace(meas, delay_probabilities=pk, link_delay_probabilities=overrides)
    ne = est['noise']
    if ne.get('identifiable') and ne.get('sigma') is not None:
        meas = replace(meas, sigma_own=float(ne['sigma']), sigma_neighbor=float(ne['sigma']))
    return replace(scen, name=scen.name + ' (estimated)', links=links, measurement=meas)


def _distance(x: np.ndarray, avg: np.ndarray) -> dict[str, Any]:
    d2 = ((x - avg) ** 2).sum(axis=1)
    # the same without the common level: how far the disagreement is from the model's
    dc = (((x - x.mean(axis=1, keepdims=True)) - (avg - avg.mean(axis=1, keepdims=True)))
          ** 2).sum(axis=1)
    T = len(d2)
    t = np.arange(T)
    half = T // 2
    slope = float(np.polyfit(t, d2, 1)[0]) if T > 2 else 0.0
    return {'max': float(d2.max()), 'tick_of_max': int(d2.argmax()), 'final': float(d2[-1]),
            'mean': float(d2.mean()),
            'mean_first_half': float(d2[:max(half, 1)].mean()),
            'mean_second_half': float(d2[half:].mean()) if T > 1 else float(d2[-1]),
            'slope_per_tick': slope,
            'trend': ('growing' if T > 3 and d2[half:].mean() > 2 * d2[:half].mean()
                      else 'shrinking' if T > 3 and d2[half:].mean() < 0.5 * d2[:half].mean()
                      else 'flat'),
            'series': d2, 'disagreement_max': float(dc.max()),
            'disagreement_final': float(dc[-1]), 'disagreement_series': dc,
            'level_offset_final': float(x[-1].mean() - avg[-1].mean())}


def compare_theory(run: Run, met: dict[str, Any], est: dict[str, Any],
                   eps: tuple[float, ...] = (0.1, 1.0)) -> dict[str, Any]:
    """Measured against the averaged models (nominal and estimated) and the paper's T(eps)."""
    x = met['x']
    T = run.ticks
    models = {'nominal': run.scenario, 'estimated': estimated_scenario(run, est)}
    out: dict[str, Any] = {'eps': list(eps), 'models': {}}
    for name, scen in models.items():
        entry: dict[str, Any] = {}
        try:
            avg = theory.averaged_trajectory(scen, T - 1, kind='discrete', variant='protocol')
            entry['trajectory'] = avg
            entry['distance'] = _distance(x, avg)
            entry['averaged_time_to_eps'] = {
                str(e): measures.measured_time_to_consensus(avg, e) for e in eps}
        except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
            entry['error'] = str(err).splitlines()[0]
        try:
            rep = theory.analyse(scen, eps=eps)
            entry['theory'] = rep
            entry['T'] = {}
            for e in eps:
                row = {}
                for variant, star in (('printed', 'mean_x0'), ('protocol', 'lemma')):
                    hit = next((r for r in rep['variants'][variant]['T']
                                if r['eps'] == e and r['x_star'] == star), None)
                    row[variant] = None if hit is None else {
                        'T_tau': hit['T_tau'], 'T_ticks': hit['T_ticks'],
                        'T_first_tick': hit['T_first_tick'], 'T33_ticks': hit['T33_ticks']}
                entry['T'][str(e)] = row
            entry['abs_re_lambda2'] = {v: rep['variants'][v]['abs_re_lambda2']
                                       for v in ('printed', 'protocol')}
            entry['step_condition'] = {v: rep['variants'][v]['step_condition']
                                       for v in ('printed', 'protocol')}
            entry['a3'] = rep['a3']
        except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
            entry['theory_error'] = str(err).splitlines()[0]
        out['models'][name] = entry
    out['measured_time_to_eps'] = {str(e): measures.measured_time_to_consensus(x, e) for e in eps}
    out['mean_square_floor'] = measures.mean_square_floor(x, tail=min(50, T))
    x0 = theory.initial_loads(run.scenario)
    out['x0_mismatch'] = float(np.abs(x[0] - x0).max()) if T else None
    out['assumptions'] = _assumptions(run, est, out)
    return out


def _assumptions(run: Run, est: dict[str, Any], cmp: dict[str, Any]) -> dict[str, Any]:
    scen = run.scenario
    noise = est['noise']
    links = est['links']
    delays = est['delays']
    nom = cmp['models']['nominal']
    estd = cmp['models']['estimated']
    a: dict[str, Any] = {}
    a['A1'] = {'holds': True,
               'text': ('f(x, u) = u (Lipschitz): the fluid step q += p u' if run.mode == 'paper'
                        else 'f(x, u) = u up to whole-job rounding of the flows (jobs mode)')}
    centred = noise.get('centred_z')
    a['A2a'] = {'holds': scen.measurement.noise in ('none', 'normal', 'uniform'),
                'nominal': noise['nominal'],
                'empirical_centred_z': centred,
                'empirical_holds': None if centred is None else bool(abs(centred) < 4.0),
                'text': f'noise {scen.measurement.noise} is centred by construction'
                        + (f'; residual mean z = {centred:.2f}' if centred is not None else '')}
    ind = links.get('independence') or {}
    a['A2b'] = {'holds': ind.get('holds'), 'max_abs_z_frequency': links.get('max_abs_z'),
                'text': ('link appearances: frequencies vs probabilities (max |z| '
                         f'{links.get("max_abs_z", float("nan")):.2f}), pairwise and lag-1 '
                         f'correlations within 3/sqrt(N) = {ind.get("bound_3_over_sqrt_N", 0):.3f}'
                         if ind else 'no TopologyUpdate: not checked')}
    a['A2c'] = {'holds': True, 'text': f'weights b_ij fixed by rule {scen.protocol.weights!r} '
                '(deterministic, hence independent)'}
    om = delays.get('observed_max')
    a['A2d'] = {'holds': None if om is None else bool(om <= scen.measurement.max_delay),
                'observed_max': om, 'dmax': scen.measurement.max_delay,
                'text': (f'observed max delay {om} vs dmax {scen.measurement.max_delay}'
                         if om is not None else 'no LinkDelay: not checked')}
    a['A3'] = {'holds': nom.get('a3', {}).get('holds'),
               'estimated_holds': estd.get('a3', {}).get('holds'),
               'root': nom.get('a3', {}).get('root'),
               'text': 'spanning tree of E_max and a nonzero A_max entry per link'}
    sc = nom.get('step_condition', {}).get('protocol', {})
    a['step'] = {'holds': sc.get('holds'), 'alpha': sc.get('alpha'), 'bound': sc.get('bound'),
                 'text': 'alpha < 1 / d_max (protocol variant)'}
    a['inside'] = bool(all(v.get('holds') in (True, None) for k, v in a.items()
                           if isinstance(v, dict) and k != 'inside'))
    return a

"""The run against the averaged model (the scenario's and the estimated one)."""


from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping, TypedDict

import numpy as np

from lb_consensus.core import measures, theory
from lb_consensus.core.scenario import Scenario, ScenarioError
from lb_consensus.analysis.estimates import Estimates, NominalNoise
from lb_consensus.analysis.metrics import Metrics
from lb_consensus.analysis.run import MIN_LINK_SAMPLES, Run

__all__ = ['A3Assumption', 'Assumption', 'Assumptions', 'Comparison', 'DelayAssumption',
           'Distance', 'LinkAssumption', 'ModelComparison', 'Models', 'NoiseAssumption',
           'StepAssumption', 'TimeToEps', 'TimesToEps', 'compare_theory', 'estimated_scenario']


# -- the results ----------------------------------------------------------------------------

class Distance(TypedDict):
    """||x_t - xbar(tau_t)||^2 of the measured loads to an averaged model's trajectory."""

    max: float  # max over ticks of ||x_t - xbar(tau_t)||^2 (loads^2)
    tick_of_max: int  # the tick of that max
    final: float  # at the last tick
    mean: float  # mean over the ticks
    mean_first_half: float  # mean over the first half of the ticks
    mean_second_half: float  # mean over the second half of the ticks
    slope_per_tick: float  # least-squares slope of the series, per tick (0: T <= 2)
    trend: str  # 'growing' (2nd half > 2x 1st), 'shrinking' (< 0.5x) or 'flat'
    series: np.ndarray  # (T,) per tick
    disagreement_max: float  # the same without the common level (mean load removed)
    disagreement_final: float  # at the last tick, without the common level
    disagreement_series: np.ndarray  # (T,) per tick, without the common level
    level_offset_final: float  # mean measured load - mean model load at the last tick


class TimeToEps(TypedDict):
    """The paper's T(eps) for one variant (from the theory report)."""

    T_tau: float | None  # T(eps), tau units; None: no lambda2 or no x*
    T_ticks: float | None  # T_tau / alpha, ticks; None: decreasing step, or as T_tau
    T_first_tick: int | None  # first tick with tau_t >= T_tau; None as T_tau
    T33_ticks: float | None  # T33-1's T(eps / 4) in ticks; None as T_ticks


class TimesToEps(TypedDict):
    """The paper's T(eps) of each variant, each with the x* the report uses for it."""

    printed: TimeToEps | None  # x* = mean x0 (None: eps not in the report)
    protocol: TimeToEps | None  # x* of the Lemma (None: eps not in the report)


class ModelComparison(TypedDict, total=False):
    """The run against one averaged model; ``error`` / ``theory_error`` when one part failed.

    ``theory`` is the theory report (``lb_consensus.core.theory.analyse``), ``a3`` and the
    values of ``step_condition`` (per variant) are parts of it.
    """

    trajectory: np.ndarray  # (T, n) averaged loads (discrete, protocol variant); unless error
    distance: Distance  # measured loads to the trajectory; unless error
    averaged_time_to_eps: dict[str, int | None]  # str(eps) -> model's T(eps), ticks; unless error
    error: str  # why the trajectory failed (then none of the 3 keys above)
    theory: Mapping[str, Any]  # the lb-theory --json report; unless theory_error
    T: dict[str, TimesToEps]  # str(eps) -> the paper's T(eps) per variant (with theory)
    abs_re_lambda2: dict[str, Any]  # variant -> |Re lambda2| or None (with theory)
    step_condition: dict[str, Mapping[str, Any]]  # variant -> StepConditionReport (with theory)
    a3: Mapping[str, Any]  # the A3Check of the report (with theory)
    theory_error: str  # why the theory report failed (then none of the 5 keys above)


class Models(TypedDict):
    """The run against the averaged model of the nominal and of the estimated scenario."""

    nominal: ModelComparison  # the scenario in the bag
    estimated: ModelComparison  # the scenario rebuilt from the estimates


class Assumption(TypedDict):
    """One of the paper's assumptions: holds (None: not checked) and how it was checked."""

    holds: bool | None  # None: not checked (missing data)
    text: str  # how it was checked, in words


class NoiseAssumption(Assumption):
    """A2a: the measurement noise centred; ``holds`` by construction of its kind."""

    nominal: NominalNoise  # the scenario's noise
    empirical_centred_z: float | None  # NoiseEstimate.centred_z; None: not identifiable
    empirical_holds: bool | None  # |centred_z| < 4; None: not identifiable


class LinkAssumption(Assumption):
    """A2b: the random links independent; ``holds``: ``Independence.holds``."""

    max_abs_z_frequency: float | None  # LinkEstimate.max_abs_z; None: no TopologyUpdate


class DelayAssumption(Assumption):
    """A2d: the delays used within the scenario's max_delay."""

    observed_max: int | None  # largest delay used, ticks; None: no LinkDelay
    dmax: int  # the scenario's max_delay, ticks


class A3Assumption(Assumption):
    """A3: a spanning tree of E_max; ``holds`` for the nominal scenario."""

    estimated_holds: bool | None  # A3 of the estimated scenario; None: its theory failed
    root: int | None  # A3Check.root of the nominal scenario; None: no tree / theory failed


class StepAssumption(Assumption):
    """The step condition alpha < 1 / d_max (nominal, protocol variant)."""

    alpha: float | None  # alpha_0 of the protocol variant; None: theory failed
    bound: float | None  # 1 / d_max; None: d_max = 0 or theory failed


class Assumptions(TypedDict):
    """A1-A3 and the step condition; ``inside``: none of them violated."""

    A1: Assumption  # f(x, u) = u: always holds
    A2a: NoiseAssumption  # the noise centred
    A2b: LinkAssumption  # links independent; holds: Independence.holds
    A2c: Assumption  # the weights b_ij deterministic: always holds
    A2d: DelayAssumption  # delays within max_delay
    A3: A3Assumption  # spanning tree (nominal scenario)
    step: StepAssumption  # alpha < 1 / d_max (protocol variant, nominal)
    fixed_p: Assumption  # every published p_i the scenario's (not so with measured p)
    inside: bool  # no holds is False (None counts as inside)


class Comparison(TypedDict):
    """The run against the averaged models and the paper's T(eps)."""

    eps: list[float]  # the eps values compared
    models: Models  # the run against each averaged model
    measured_time_to_eps: dict[str, int | None]  # str(eps) -> measured T(eps), ticks; None: never
    mean_square_floor: float  # max_i E(x_i - mean x)^2 over the last 50 ticks (loads^2)
    x0_mismatch: float | None  # max_i |x_i(0) - x0_i|, measured vs scenario; None: no ticks
    assumptions: Assumptions  # the paper's assumptions, checked


# -- the averaged model from the estimates --------------------------------------------------

def estimated_scenario(run: Run, est: Estimates) -> Scenario:
    """The scenario with link probabilities and delay probabilities from the bag."""
    scen = run.scenario
    links = scen.links
    lk = est['links']
    if links.kind == 'list' and lk.get('edges'):
        freq = tuple(float(e['frequency']) for e in lk['edges'])
        links = replace(links, probabilities=freq)
    meas = scen.measurement
    de = est['delays']
    p_k = de['p_k']
    if p_k:
        pk = tuple(p_k)
        overrides = tuple((e['source'], e['target'], tuple(e['p_k'])) for e in de['per_link']
                          if e['samples'] >= MIN_LINK_SAMPLES and len(e['p_k']) == len(pk))
        meas = replace(meas, delay_probabilities=pk, link_delay_probabilities=overrides)
    ne = est['noise']
    if ne.get('identifiable') and ne.get('sigma') is not None:
        meas = replace(meas, sigma_own=float(ne['sigma']), sigma_neighbor=float(ne['sigma']))
    return replace(scen, name=scen.name + ' (estimated)', links=links, measurement=meas)


def _distance(x: np.ndarray, avg: np.ndarray) -> Distance:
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


def compare_theory(run: Run, met: Metrics, est: Estimates,
                   eps: tuple[float, ...] = (0.1, 1.0)) -> Comparison:
    """Measured against the averaged models (nominal and estimated) and the paper's T(eps)."""
    x = met['x']
    T = run.ticks
    scenarios = (run.scenario, estimated_scenario(run, est))
    models: Models = {'nominal': _model(x, scenarios[0], T, eps),
                      'estimated': _model(x, scenarios[1], T, eps)}
    x0 = theory.initial_loads(run.scenario)
    return {
        'eps': list(eps), 'models': models,
        'measured_time_to_eps': {str(e): measures.measured_time_to_consensus(x, e)
                                 for e in eps},
        'mean_square_floor': measures.mean_square_floor(x, tail=min(50, T)),
        'x0_mismatch': float(np.abs(x[0] - x0).max()) if T else None,
        'assumptions': _assumptions(run, est, models),
    }


def _model(x: np.ndarray, scen: Scenario, T: int, eps: tuple[float, ...]) -> ModelComparison:
    """The run's loads ``x`` against the averaged model of ``scen`` and its theory report."""
    entry: ModelComparison = {}
    try:
        avg = theory.averaged_trajectory(scen, T - 1, kind='discrete', variant='protocol')
        entry['trajectory'] = avg
        entry['distance'] = _distance(x, avg)
        entry['averaged_time_to_eps'] = {
            str(e): measures.measured_time_to_consensus(avg, e) for e in eps}
    except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
        entry['error'] = str(err).splitlines()[0]
    try:
        rep: Mapping[str, Any] = theory.analyse(scen, eps=eps)
        entry['theory'] = rep
        entry['T'] = {}
        for e in eps:
            entry['T'][str(e)] = {'printed': _time_to_eps(rep, e, 'printed', 'mean_x0'),
                                  'protocol': _time_to_eps(rep, e, 'protocol', 'lemma')}
        entry['abs_re_lambda2'] = {v: rep['variants'][v]['abs_re_lambda2']
                                   for v in ('printed', 'protocol')}
        entry['step_condition'] = {v: rep['variants'][v]['step_condition']
                                   for v in ('printed', 'protocol')}
        entry['a3'] = rep['a3']
    except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
        entry['theory_error'] = str(err).splitlines()[0]
    return entry


def _time_to_eps(rep: Mapping[str, Any], e: float, variant: str,
                 star: str) -> TimeToEps | None:
    """T(eps) of a variant of the theory report with the given x* (None: not in it)."""
    hit = next((r for r in rep['variants'][variant]['T']
                if r['eps'] == e and r['x_star'] == star), None)
    return None if hit is None else {
        'T_tau': hit['T_tau'], 'T_ticks': hit['T_ticks'],
        'T_first_tick': hit['T_first_tick'], 'T33_ticks': hit['T33_ticks']}


def _assumptions(run: Run, est: Estimates, models: Models) -> Assumptions:
    scen = run.scenario
    noise = est['noise']
    links = est['links']
    delays = est['delays']
    nom = models['nominal']
    estd = models['estimated']
    a1: Assumption = {
        'holds': True,
        'text': ('f(x, u) = u (Lipschitz): the fluid step q += p u' if run.mode == 'paper'
                 else 'f(x, u) = u up to whole-job rounding of the flows (jobs mode)')}
    centred = noise.get('centred_z')
    a2a: NoiseAssumption = {
        'holds': scen.measurement.noise in ('none', 'normal', 'uniform'),
        'nominal': noise['nominal'],
        'empirical_centred_z': centred,
        'empirical_holds': None if centred is None else bool(abs(centred) < 4.0),
        'text': f'noise {scen.measurement.noise} is centred by construction'
                + (f'; residual mean z = {centred:.2f}' if centred is not None else '')}
    ind = links.get('independence')
    a2b: LinkAssumption = {
        'holds': ind['holds'] if ind else None,
        'max_abs_z_frequency': links.get('max_abs_z'),
        'text': ('link appearances: frequencies vs probabilities (max |z| '
                 f'{links.get("max_abs_z", float("nan")):.2f}), pairwise and lag-1 '
                 f'correlations within 3/sqrt(N) = {ind["bound_3_over_sqrt_N"]:.3f}'
                 if ind else 'no TopologyUpdate: not checked')}
    a2c: Assumption = {'holds': True, 'text': f'weights b_ij fixed by rule '
                       f'{scen.protocol.weights!r} (deterministic, hence independent)'}
    om = delays.get('observed_max')
    a2d: DelayAssumption = {
        'holds': None if om is None else bool(om <= scen.measurement.max_delay),
        'observed_max': om, 'dmax': scen.measurement.max_delay,
        'text': (f'observed max delay {om} vs dmax {scen.measurement.max_delay}'
                 if om is not None else 'no LinkDelay: not checked')}
    a3: A3Assumption = {
        'holds': nom.get('a3', {}).get('holds'),
        'estimated_holds': estd.get('a3', {}).get('holds'),
        'root': nom.get('a3', {}).get('root'),
        'text': 'spanning tree of E_max and a nonzero A_max entry per link'}
    sc = nom.get('step_condition', {}).get('protocol', {})
    step: StepAssumption = {
        'holds': sc.get('holds'), 'alpha': sc.get('alpha'), 'bound': sc.get('bound'),
        'text': 'alpha < 1 / d_max (protocol variant)'}
    fixed = _fixed_productivity(run)
    inside = all(v['holds'] in (True, None) for v in (a1, a2a, a2b, a2c, a2d, a3, step, fixed))
    return {'A1': a1, 'A2a': a2a, 'A2b': a2b, 'A2c': a2c, 'A2d': a2d, 'A3': a3,
            'step': step, 'fixed_p': fixed, 'inside': bool(inside)}


def _fixed_productivity(run: Run) -> Assumption:
    """The models take the scenario's p_i, fixed: does every published p_i equal it? (No
    for an agent that measures its productivity, ``productivity_source: measured``: then the
    averaged model's figures do not describe the run.)"""
    p = run.loads['productivity']
    nominal = np.asarray(run.scenario.agents.productivity, dtype=float)
    seen = np.isfinite(p)
    if not seen.any() or p.shape[1] != nominal.size:
        return {'holds': None, 'text': 'no published productivity: not checked'}
    off = np.abs(p - nominal[None, :]) > 1e-9 * np.abs(nominal[None, :])
    if not (off & seen).any():
        return {'holds': True, 'text': "every published p_i is the scenario's (fixed)"}
    lo, hi = np.nanmin(p, axis=0), np.nanmax(p, axis=0)
    spans = ', '.join(f'{i}: {a:.3g}-{b:.3g}' for i, (a, b) in enumerate(zip(lo, hi)))
    return {'holds': False, 'text': ('the published p_i vary (measured productivities; '
                                     f'agent: min-max {spans}): the averaged model assumes '
                                     "the scenario's fixed p_i and does not describe this run")}

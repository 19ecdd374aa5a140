"""A run split at its run-wide parameter changes (RunTuning), each segment against its own model.

A ``RunTuning`` (``Run.tunings``) names the tick ``from_tick`` from which every agent uses the
new values: its step of that tick and every later one. :func:`segments` splits the run at
each such tick inside the bag where the parameters in effect change: the step size or
redistribution (the averaged model changes), or a fault probability (only the ledger is
concerned, but it starts a segment too). The parameters in effect at tick t are the first
segment's with every tuning of ``from_tick <= t`` applied in sequence order (as the agents
apply them). A run without tunings is one segment, ticks [0, T).

Ticks. Segment k covers the steps of ticks [a, b) (``start_tick``, ``end_tick``: the next
segment's start, or T); since LoadStamped t is the state before the step of tick t, its
loads are x_a .. x_b (``last_tick`` = b, or T - 1 for the last segment): x_a is where the
segment starts, x_b what its last step produced (and where the next segment starts).

Per segment:

- its parameters: the step (``step_kind``, ``step_size`` = alpha at a), ``redistribution``,
  ``fault_drop``, ``fault_duplicate``, and ``changed``, what differs from the segment before.
  The first segment has the scenario's step and the agents' first NodeParameters
  (``redistribution``, ``fault_drop``, ``fault_duplicate``; without NodeParameters in the bag:
  on, 0, 0); ``source`` says which;
- ``model``: the loads against the averaged model of the segment's own parameters
  (``theory.averaged_trajectory``, discrete, protocol variant, as ``compare_theory``'s) on
  the scenario with, ``dataclasses.replace``d: the initial queues the loads measured at a
  (times p), the segment's step (with redistribution off alpha = 0: each agent only serves
  and takes its arrivals, which is what ``sim.simulate(redistribution=False)`` averages),
  the arrival stream shifted by a (initial jobs are in the measured loads), run for
  ``last_tick - a`` ticks. The delayed history starts as x_a repeated (not the measured
  x_{a-1}, ..). ``unchanged_model``: the same with the previous segment's parameters (what
  the model says had the change not happened; None for the first segment);
- ``measured_time_to_eps`` against the model's ``time_to_eps``: ticks after a from which the
  loads stay in mean-square eps-consensus until ``last_tick`` (None: not within the
  segment), per eps of the analysis;
- ``step_condition``: alpha < 1 / d_max for the segment's step (None with redistribution off);
- ``spread_start`` / ``spread_end``: max_i x_i - min_i x_i at a and at ``last_tick``;
- the switch: every agent must use the new values from the step of tick a, so its
  LoadStamped of tick a + 1 (which carries the step used at tick a) must show the segment's
  step (and, with redistribution off, a control of 0). ``switched_late`` lists the agents
  that did not, with the first tick whose step did (``switched_at``; None: not within the
  segment); ``switch_unverified`` the agents without a LoadStamped of tick a + 1. The first
  segment is not checked.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
from typing import Any, Callable, Iterable, TypedDict

import numpy as np
import yaml

from lb_consensus.analysis.compare import _distance, Distance, StepAssumption
from lb_consensus.analysis.metrics import Metrics
from lb_consensus.analysis.run import Run, Tuning
from lb_consensus.core import measures, theory
from lb_consensus.core.scenario import Arrivals, Scenario, ScenarioError, StepKind, StepSize

__all__ = ['LateSwitch', 'Segment', 'SegmentModel', 'parameter_sections', 'segment_scenario',
           'segments']

_FIELDS = ('step_size', 'redistribution', 'fault_drop', 'fault_duplicate')


class SegmentModel(TypedDict):
    """The segment's loads against one averaged model started from the loads at its start."""

    step_size: float  # the model's alpha at the segment's start (0: redistribution off)
    redistribution: bool  # the model's redistribution
    trajectory: np.ndarray | None  # (last_tick - start_tick + 1, n) model loads; None: error
    distance: Distance | None  # the measured loads x_a..x_last against it; None: error
    time_to_eps: dict[str, int | None]  # str(eps) -> model's ticks after a; None: not in it
    error: str | None  # why the model failed; None: it did not


class LateSwitch(TypedDict):
    """An agent that did not use a segment's values from the step of its start tick."""

    agent: int  # the agent
    switched_at: int | None  # the first tick whose step used them; None: not within the segment


class Segment(TypedDict):
    """One stretch of the run with one set of run-wide parameters, against its own model."""

    index: int  # 0, 1, .. in tick order
    start_tick: int  # a: the first tick whose step uses the segment's parameters
    end_tick: int  # b: the next segment's start_tick, or T (exclusive)
    last_tick: int  # the last tick compared: b, or T - 1 for the last segment
    tunings: list[Tuning]  # the RunTunings from tick a (the first segment: those from tick 0)
    source: str  # where the parameters come from, in words
    changed: list[str]  # parameters that differ from the previous segment ([] for the first)
    step_kind: StepKind  # 'constant' (a tuned step is constant) or the scenario's 'decreasing'
    step_size: float  # alpha at tick a
    redistribution: bool  # the protocol on (False: every agent serves its own jobs)
    fault_drop: float  # injected loss probability on the exactly-once messages
    fault_duplicate: float  # injected duplication probability
    spread_start: float  # max_i x_i - min_i x_i at tick a
    spread_end: float  # the same at last_tick
    measured_time_to_eps: dict[str, int | None]  # str(eps) -> ticks after a; None: not in it
    model: SegmentModel  # against the averaged model of the segment's parameters
    unchanged_model: SegmentModel | None  # the previous segment's parameters; None: the first
    step_condition: StepAssumption  # alpha < 1 / d_max; holds None with redistribution off
    switched_late: list[LateSwitch]  # agents whose step of tick a did not use the new values
    switch_unverified: list[int]  # agents without a LoadStamped of tick a + 1 (not checked)


@dataclass(frozen=True)
class _Params:
    """The run-wide parameters in effect."""

    step: StepSize
    redistribution: bool
    fault_drop: float
    fault_duplicate: float

    def changed(self, other: _Params) -> list[str]:
        """The names (_FIELDS) whose values differ from ``other``'s."""
        diff = [self.step != other.step, self.redistribution != other.redistribution,
                self.fault_drop != other.fault_drop,
                self.fault_duplicate != other.fault_duplicate]
        return [name for name, d in zip(_FIELDS, diff) if d]


def _apply(par: _Params, u: Tuning) -> _Params:
    """``par`` with a tuning's changed values."""
    step = par.step if u['step_size'] is None else StepSize('constant', u['step_size'])
    return _Params(step=step,
                   redistribution=par.redistribution if u['redistribution'] is None
                   else u['redistribution'],
                   fault_drop=par.fault_drop if u['fault_drop'] is None else u['fault_drop'],
                   fault_duplicate=par.fault_duplicate if u['fault_duplicate'] is None
                   else u['fault_duplicate'])


def _in_effect(first: _Params, tunings: tuple[Tuning, ...], tick: int) -> _Params:
    """The parameters of the step of ``tick``: the tunings from it or before, by sequence."""
    par = first
    for u in sorted((u for u in tunings if u['from_tick'] <= tick),
                    key=lambda u: u['sequence']):
        par = _apply(par, u)
    return par


# -- the first segment's parameters: the scenario and the agents' NodeParameters -----------

def parameter_sections(texts: Iterable[str], keep: Callable[[dict[str, Any]], bool]
                       ) -> list[dict[str, Any]]:
    """The ``ros__parameters`` of every section (of the parameter files ``texts``, at any
    depth) for which ``keep`` holds; a text that is not YAML is skipped."""
    out: list[dict[str, Any]] = []
    for text in texts:
        try:
            stack = [yaml.safe_load(text)]
        except yaml.YAMLError:
            continue
        while stack:
            node = stack.pop()
            if not isinstance(node, dict):
                continue
            params = node.get('ros__parameters')
            if isinstance(params, dict) and keep(params):
                out.append(params)
            stack.extend(v for k, v in node.items() if k != 'ros__parameters')
    return out


def _agent_sections(texts: list[str]) -> list[dict[str, Any]]:
    """The sections that have one of the agent's run-wide parameters (an agent_host has one
    per agent)."""
    return parameter_sections(texts, lambda p: any(
        k in p for k in ('redistribution', 'fault_drop', 'fault_duplicate')))


def _flag(v: Any) -> bool | None:
    if isinstance(v, bool):
        return v
    if isinstance(v, str) and v.strip().lower() in ('true', 'false'):
        return v.strip().lower() == 'true'
    return None


def _first_params(run: Run) -> tuple[_Params, str]:
    """The scenario's step; redistribution and faults from the agents' first parameters."""
    sections = _agent_sections(list(run.initial_parameters.values()))
    flags = [f for f in (_flag(s.get('redistribution')) for s in sections) if f is not None]

    def probability(name: str) -> float:
        vals = [float(s[name]) for s in sections if isinstance(s.get(name), (int, float))
                and not isinstance(s.get(name), bool)]
        return max(vals, default=0.0)

    redistribution = not flags or any(flags)
    if not sections:
        source = ('the scenario\'s step; no NodeParameters of an agent in the bag: '
                  'redistribution on, no injected faults (the defaults)')
    else:
        source = (f'the scenario\'s step; redistribution and faults from {len(sections)} '
                  'agents\' NodeParameters')
        off = flags.count(False)
        if 0 < off < len(flags):
            source += f' (NOT uniform: {off} of {len(flags)} with redistribution off)'
    par = _Params(step=run.scenario.protocol.step, redistribution=redistribution,
                  fault_drop=probability('fault_drop'),
                  fault_duplicate=probability('fault_duplicate'))
    return par, source


# -- the model of a segment ----------------------------------------------------------------

def segment_scenario(scenario: Scenario, x_start: np.ndarray, start: int, ticks: int,
                     step: StepSize, redistribution: bool = True) -> Scenario:
    """The scenario whose averaged model is a segment's: from the loads ``x_start`` at tick
    ``start``, with ``step`` (alpha = 0 without redistribution), for ``ticks`` ticks.

    A decreasing step keeps its schedule (alpha_t = a / (t + b) at the run's tick t); the
    arrival stream is shifted by ``start`` (its expectation from then on); initial jobs are
    dropped (they are in the measured loads).
    """
    p = np.asarray(scenario.agents.productivity, dtype=float)
    agents = replace(scenario.agents,
                     initial_queue=tuple(float(v) for v in np.asarray(x_start) * p))
    arr = scenario.arrivals
    arrivals = replace(arr, window=(arr.window[0] - start, arr.window[1] - start)) \
        if arr.kind == 'stream' else Arrivals()
    if not redistribution:
        step = StepSize('constant', 0.0)
    elif step.kind == 'decreasing':
        step = replace(step, b=step.b + start)
    return replace(scenario, agents=agents, arrivals=arrivals, ticks=max(ticks, 1),
                   protocol=replace(scenario.protocol, step=step))


def _model(x: np.ndarray, scenario: Scenario, start: int, par: _Params,
           eps: tuple[float, ...]) -> SegmentModel:
    """The segment's loads ``x`` (x_a..x_last) against the averaged model of ``par``."""
    ticks = len(x) - 1
    scen = segment_scenario(scenario, x[0], start, ticks, par.step, par.redistribution)
    entry: SegmentModel = {'step_size': float(scen.protocol.step.at(0)),
                           'redistribution': par.redistribution, 'trajectory': None,
                           'distance': None, 'time_to_eps': {str(e): None for e in eps},
                           'error': None}
    try:
        avg = theory.averaged_trajectory(scen, ticks, kind='discrete', variant='protocol')
    except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
        entry['error'] = str(err).splitlines()[0]
        return entry
    entry['trajectory'] = avg
    entry['distance'] = _distance(x, avg)
    entry['time_to_eps'] = {str(e): measures.measured_time_to_consensus(avg, e) for e in eps}
    return entry


def _step_condition(scenario: Scenario, start: int, par: _Params) -> StepAssumption:
    """alpha < 1 / d_max for the segment's step (not applied with redistribution off)."""
    scen = segment_scenario(scenario, np.zeros(scenario.n), start, 1, par.step)
    try:
        sc = theory.step_condition(scen, variant='protocol')
    except (ScenarioError, ValueError, np.linalg.LinAlgError) as err:
        return {'holds': None, 'alpha': float(par.step.at(start)), 'bound': None,
                'text': f'not checked: {str(err).splitlines()[0]}'}
    bound = sc['bound'] if math.isfinite(sc['bound']) else None
    if not par.redistribution:
        return {'holds': None, 'alpha': sc['alpha'], 'bound': bound,
                'text': 'redistribution off: no protocol step is applied'}
    return {'holds': sc['holds'], 'alpha': sc['alpha'], 'bound': bound,
            'text': 'alpha < 1 / d_max (protocol variant) at the segment\'s start'}


# -- the switch ----------------------------------------------------------------------------

def _switch(run: Run, start: int, last: int, par: _Params
            ) -> tuple[list[LateSwitch], list[int]]:
    """Agents whose LoadStamped of tick start + 1 does not show the segment's values used at
    tick start (late, with the first tick whose step did), and those without it."""
    T = run.ticks
    if start + 1 >= T:
        return [], list(range(run.n))
    step = run.loads['step_size']
    control = run.loads['control']
    # row t: the values the agents used in the step of tick t - 1
    rows = np.arange(start + 1, min(last, T - 1) + 1)
    used = np.array([par.step.at(int(t) - 1) for t in rows])[:, None]
    ok = np.isclose(step[rows], used, rtol=1e-9, atol=1e-12)
    if not par.redistribution:
        ok &= np.abs(control[rows]) <= 1e-12
    present = run.present[rows]
    late: list[LateSwitch] = []
    unverified: list[int] = []
    for i in range(run.n):
        if not present[0, i]:
            unverified.append(i)
        elif not ok[0, i]:
            good = np.flatnonzero(ok[:, i] & present[:, i])
            late.append({'agent': i,
                         'switched_at': int(rows[good[0]]) - 1 if len(good) else None})
    return late, unverified


# -- the segments --------------------------------------------------------------------------

def _source(first: str, tunings: list[Tuning]) -> str:
    """Where a segment's parameters come from: ``first`` (the first segment's) and tunings."""
    names = ', '.join(f'{u["sequence"]} (by {u["requested_by"] or "?"})' for u in tunings)
    tuned = f'RunTuning {names}' if tunings else ''
    return '; '.join(t for t in (first, tuned) if t)


def _spread(x: np.ndarray) -> float:
    return float(x.max() - x.min()) if x.size else 0.0


def segments(run: Run, met: Metrics, eps: tuple[float, ...] = (0.1, 1.0)) -> list[Segment]:
    """The run split at its run-wide changes, each segment against its own averaged model."""
    T = run.ticks
    x = met['x']
    first, source = _first_params(run)
    starts = [0]
    params = [_in_effect(first, run.tunings, 0)]
    for tick in sorted({u['from_tick'] for u in run.tunings if 0 < u['from_tick'] < T}):
        par = _in_effect(first, run.tunings, tick)
        if par != params[-1]:
            starts.append(tick)
            params.append(par)
    out: list[Segment] = []
    for k, (a, par) in enumerate(zip(starts, params)):
        b = starts[k + 1] if k + 1 < len(starts) else T
        last = min(b, T - 1)
        xs = x[a:last + 1]
        tunings = [u for u in run.tunings if u['from_tick'] == a]
        late, unverified = _switch(run, a, last, par) if k else ([], [])
        out.append({
            'index': k, 'start_tick': a, 'end_tick': b, 'last_tick': last,
            'tunings': tunings,
            'source': _source(source if k == 0 else '', tunings),
            'changed': par.changed(params[k - 1]) if k else [],
            'step_kind': par.step.kind, 'step_size': float(par.step.at(a)),
            'redistribution': par.redistribution, 'fault_drop': par.fault_drop,
            'fault_duplicate': par.fault_duplicate,
            'spread_start': _spread(xs[0]), 'spread_end': _spread(xs[-1]),
            'measured_time_to_eps': {str(e): measures.measured_time_to_consensus(xs, e)
                                     for e in eps},
            'model': _model(xs, run.scenario, a, par, eps),
            'unchanged_model': _model(xs, run.scenario, a, params[k - 1], eps) if k else None,
            'step_condition': _step_condition(run.scenario, a, par),
            'switched_late': late, 'switch_unverified': unverified,
        })
    return out

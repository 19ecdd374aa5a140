"""The core's typed results and vocabularies: the TypedDicts and Literals say what the code
produces and accepts (keys, value types, optional keys, the validators' tuples); no ROS."""

from __future__ import annotations

import ast
import json
import types
import typing
from typing import Any, get_args, get_origin, get_type_hints, Literal, Union

import numpy as np
import pytest

from conftest import REPO
from lb_consensus.core import agent_core, protocol, scenario as sc, sim, theory
from lb_consensus.core.scenario import load_scenario, ScenarioError

SIX = REPO / 'config' / 'six_node.yaml'
ARRIVALS = REPO / 'config' / 'six_node_arrivals.yaml'


def conforms(value: Any, hint: Any, path: str = 'value') -> None:
    """Assert that ``value`` has type ``hint``: a TypedDict's keys exactly (its required keys
    all there, no key it does not declare), recursively through unions, lists and dicts."""
    origin = get_origin(hint)
    if typing.is_typeddict(hint):
        assert isinstance(value, dict), f'{path}: {type(value).__name__}, not a dict'
        keys, required = set(value), set(hint.__required_keys__)
        allowed = required | hint.__optional_keys__
        assert required <= keys, f'{path}: missing {sorted(required - keys)}'
        assert keys <= allowed, f'{path}: undeclared {sorted(keys - allowed)}'
        hints = get_type_hints(hint)
        for key, item in value.items():
            conforms(item, hints[key], f'{path}.{key}')
    elif origin in (Union, types.UnionType):
        failures = []
        for arm in get_args(hint):
            try:
                conforms(value, arm, path)
                return
            except AssertionError as err:
                failures.append(str(err))
        raise AssertionError(f'{path}: {value!r} is not {hint} ({"; ".join(failures)})')
    elif origin is Literal:
        assert value in get_args(hint), f'{path}: {value!r} is not one of {get_args(hint)}'
    elif origin is list:
        assert isinstance(value, list), f'{path}: {type(value).__name__}, not a list'
        for k, item in enumerate(value):
            conforms(item, get_args(hint)[0], f'{path}[{k}]')
    elif origin is dict:
        assert isinstance(value, dict), f'{path}: {type(value).__name__}, not a dict'
        key_type, item_type = get_args(hint)
        for key, item in value.items():
            conforms(key, key_type, f'{path} key {key!r}')
            conforms(item, item_type, f'{path}[{key!r}]')
    elif hint is type(None):
        assert value is None, f'{path}: {value!r}, not None'
    elif hint in (int, float):  # exactly: no bool for an int, no int for a float
        assert isinstance(value, hint) and not isinstance(value, bool), \
            f'{path}: {value!r} ({type(value).__name__}) is not {hint.__name__}'
    elif hint in (bool, str, complex, np.ndarray):
        assert isinstance(value, hint), f'{path}: {type(value).__name__}, not {hint}'
    else:
        raise AssertionError(f'{path}: the test cannot check {hint!r}')


def test_conforms_catches_a_missing_an_undeclared_and_a_mistyped_key():
    good = {'completed': 3, 'mean': 1.0, 'median': 1.0, 'p95': 2.0, 'max': 2.0}
    conforms(good, sim.Sojourn)
    for bad in ({k: v for k, v in good.items() if k != 'p95'}, {**good, 'min': 0.0},
                {**good, 'completed': 3.0}, {**good, 'mean': True}):
        with pytest.raises(AssertionError):
            conforms(bad, sim.Sojourn)


@pytest.fixture(scope='module')
def six():
    return load_scenario(SIX)


def test_theory_report_is_a_theory_report(six):
    report = theory.analyse(six, eps=(0.1, 1.0, 10.0))
    conforms(report, theory.TheoryReport, 'analyse')
    assert list(report['variants']) == list(theory.VARIANTS)
    for part in report['variants'].values():
        assert len(part['T']) == 3 * 3  # per eps, per x* name
    # what lb-theory --json prints: the same keys after a JSON round trip
    conforms(json.loads(json.dumps(report, allow_nan=False)), theory.TheoryReport, 'json')


def test_theory_parts_are_typed(six):
    conforms(theory.a3_check(six), theory.A3Check, 'a3_check')
    for variant in theory.VARIANTS:
        conforms(theory.spectrum(six, variant=variant), theory.Spectrum, 'spectrum')
        conforms(theory.step_condition(six, variant=variant), theory.StepCondition,
                 'step_condition')
        conforms(theory.consensus_values(six, variant=variant), theory.ConsensusValues,
                 'consensus_values')
    assert theory.PAPER_SIX_NODE.keys() == theory.PaperSixNode.__required_keys__


def test_summary_optional_keys_are_optional_at_run_time():
    # total=False classes, not NotRequired in a string annotation (which 3.11 cannot see)
    assert sim.SimSummary.__optional_keys__ == {
        'final_jobs_in_queue', 'sojourn', 'theory', 'noise_sampling', 'workers',
        'replica_blocks', 'arriving_jobs', 'initial_jobs', 'bands'}
    assert sim.SimExtra.__optional_keys__ == set(get_type_hints(sim.SimExtra))
    assert 'makespan' in sim.SimSummary.__required_keys__


def test_fluid_summary_is_a_summary(six):
    res = sim.simulate(six, replicas=2, ticks=20)
    summary = res.summary()
    conforms(summary, sim.SimSummary, 'summary')
    optional = set(summary) & sim.SimSummary.__optional_keys__
    assert optional == {'theory', 'noise_sampling', 'workers', 'replica_blocks'}
    conforms(res.theory, sim.SimTheory, 'theory')
    conforms(res.extra, sim.SimExtra, 'extra')
    conforms(json.loads(json.dumps(summary)), sim.SimSummary, 'json')
    off = sim.simulate(six, replicas=1, ticks=5, redistribution=False).summary()
    conforms(off, sim.SimSummary, 'summary without redistribution')
    assert 'theory' not in off


def test_jobs_summary_is_a_summary():
    scen = load_scenario(ARRIVALS)
    res = sim.simulate(scen, mode='jobs', replicas=1, ticks=120)
    summary = res.summary()
    conforms(summary, sim.SimSummary, 'summary')
    optional = set(summary) & sim.SimSummary.__optional_keys__
    assert optional == {'final_jobs_in_queue', 'sojourn', 'theory', 'noise_sampling',
                        'arriving_jobs', 'initial_jobs'}
    conforms(res.sojourn, sim.Sojourn, 'sojourn')
    conforms(json.loads(json.dumps(summary)), sim.SimSummary, 'json')


# the Literal of each closed vocabulary and the tuple the code validates with
VOCABULARIES = [
    (sc.Mode, sc.MODES, ('paper', 'jobs')),
    (sc.WeightRule, sc.WEIGHT_RULES, ('paper', 'unit', 'harmonic')),
    (sc.NoiseKind, sc.NOISE_KINDS, ('none', 'normal', 'uniform')),
    (sc.NoiseKind, protocol.NOISE_KINDS, ('none', 'normal', 'uniform')),
    (sc.StepKind, sc.STEP_KINDS, ('constant', 'decreasing')),
    (sc.LinkKind, sc.LINK_KINDS, ('list', 'ring_random')),
    (sc.ArrivalKind, sc.ARRIVAL_KINDS, ('none', 'initial', 'stream')),
    (sc.ComplexityKind, sc.COMPLEXITY_KINDS, ('exponential', 'fixed')),
    (sc.ProductivityKind, sc.PRODUCTIVITY_KINDS, ('uniform',)),
    (sc.Variant, theory.VARIANTS, ('printed', 'protocol')),
    (sc.NoiseSampling, sim.NOISE_SAMPLING, ('auto', 'link', 'agent')),
    (theory.TrajectoryKind, theory.KINDS, ('discrete', 'ode')),
]


@pytest.mark.parametrize('literal, values, expected', VOCABULARIES)
def test_literals_are_the_validation_tuples(literal, values, expected):
    assert get_args(literal) == values == expected


def test_every_choice_validates_against_a_literal():
    """Each _choice(...) in scenario.py checks against a module tuple made from a Literal."""
    tree = ast.parse((REPO / 'lb_consensus' / 'core' / 'scenario.py').read_text())
    calls = [node for node in ast.walk(tree) if isinstance(node, ast.Call)
             and isinstance(node.func, ast.Name) and node.func.id == '_choice']
    assert len(calls) >= 8
    literals = {get_args(v) for v in vars(sc).values() if get_origin(v) is Literal}
    for call in calls:
        allowed = call.args[2]
        assert isinstance(allowed, ast.Name), ast.unparse(call)
        assert getattr(sc, allowed.id) in literals, ast.unparse(call)


@pytest.mark.parametrize('cls, field, literal', [
    (sc.Protocol, 'mode', sc.Mode), (sc.Protocol, 'weights', sc.WeightRule),
    (sc.Measurement, 'noise', sc.NoiseKind), (sc.StepSize, 'kind', sc.StepKind),
    (sc.Links, 'kind', sc.LinkKind), (sc.Arrivals, 'kind', sc.ArrivalKind),
    (sc.Arrivals, 'complexity', sc.ComplexityKind),
    (agent_core.AgentConfig, 'mode', sc.Mode), (agent_core.AgentConfig, 'weights',
                                                sc.WeightRule),
    (agent_core.AgentConfig, 'noise', sc.NoiseKind),
    (agent_core.AgentConfig, 'step_kind', sc.StepKind),
])
def test_dataclass_fields_are_typed_by_the_literals(cls, field, literal):
    assert get_type_hints(cls)[field] == literal


@pytest.mark.parametrize('call, error, allowed', [
    (lambda s: sim.simulate(s, mode='fluid', ticks=2), ScenarioError, 'one of paper, jobs'),
    (lambda s: sim.simulate(s, noise_sampling='often', ticks=2), ValueError,
     'one of auto, link, agent'),
    (lambda s: theory.analyse(s, variants=('both',)), ScenarioError,
     'one of printed, protocol'),
    (lambda s: protocol.edge_weights('inverse', 1.0, 2.0), ScenarioError,
     'one of paper, unit, harmonic'),
    (lambda s: protocol.noise(np.random.default_rng(0), 'cauchy', 1.0, 3), ScenarioError,
     'one of none, normal, uniform'),
])
def test_values_the_type_checker_cannot_see_still_fail_clearly(six, call, error, allowed):
    """A str from outside (a CLI flag, a ROS parameter) that is not in the Literal."""
    with pytest.raises(error) as err:
        call(six)
    assert allowed in str(err.value)
    assert '\n' not in str(err.value)

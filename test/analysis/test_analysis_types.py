"""The typed results of lb_consensus.analysis against real analyses (pure: no ROS, seconds).

Each TypedDict must say what the code produces: the keys of a real result equal the declared
keys (every required one present, nothing undeclared), recursively through typed sub-dicts,
lists and unions, with the leaf values of the declared types; and every NotRequired key is
present in one of the runs below and absent in another (so it is neither a leftover nor
really required).
"""

from __future__ import annotations

import collections.abc
import json
from pathlib import Path
import types
from typing import (Any, get_args, get_origin, get_type_hints, is_typeddict, Literal,
                    NotRequired, Union)

import numpy as np
import pytest

from lb_consensus import analysis
from lb_consensus.analysis import (AnalysisResult, ArrivedJobs, FINDINGS, FindingCounts,
                                   FindingLists, ModelComparison, report)
from lb_consensus.cli.analyze import main as cli

import test_analysis
from test_analysis import FLUID, START_NS, Synth, TICK_NS, write_jobs_run
from test_realjobs_ledger import one_running

# optional keys no run here produces: they need the theory to raise on the scenario
RARE = {(ModelComparison, 'error'), (ModelComparison, 'theory_error')}

RING = FLUID.split('links:')[0] + 'links: {kind: ring_random, extra_links: 1}\n' + \
    'protocol:' + FLUID.split('protocol:')[1].replace('delay: [1.0]', 'delay: [0.5, 0.5]')


def _fluid_ring(path: Path) -> None:
    """Paper mode, a ring plus one random link a tick, LinkDelay with delays 0 and 1."""
    b = Synth(path, RING, mode='paper')
    b.control(30)
    rng = np.random.default_rng(5)
    ring = [(0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)]
    for t in range(30):
        for i in range(3):
            b.load(i, t, 10.0 + 4 * np.sin(t / 3 + i), 1.0 + 0.5 * i, control=0.05 * (i - 1),
                   step_size=0.2)
        for i in range(3):
            b.write(f'/lb/agent_{i}/delay', 'LinkDelay', START_NS + t * TICK_NS, agent_id=i,
                    tick=t, neighbors=[(i + 1) % 3, (i + 2) % 3],
                    delay_ticks=rng.integers(0, 2, size=2).tolist())
        extra = [(0, 1)] if rng.random() < 0.5 else []
        links = ring + extra
        b.write('/lb/topology', 'TopologyUpdate', START_NS + t * TICK_NS, tick=t,
                source_agents=[s for s, _ in links], target_agents=[d for _, d in links])
    b.close()


def _fluid_bare(path: Path) -> None:
    """Paper mode, loads only (no delays, no topology, header stamps 0: no latency): the
    estimates' short forms."""
    b = Synth(path, FLUID, mode='paper')
    b.control(4)
    b.header = lambda ns: b.t['std_msgs/msg/Header'](stamp=b.stamp(0), frame_id='')
    for t in range(4):
        for i in range(3):
            b.load(i, t, 10.0 + t * i, 1.0)
    b.close()


class _Silent(Synth):
    """No completions in the bag, and agent 2 never publishes its LoadStamped."""

    def write(self, topic: str, kind: str, ns: int, **fields: Any) -> None:
        if kind == 'JobsCompleted' or (kind == 'LoadStamped' and fields['agent_id'] == 2):
            return
        super().write(topic, kind, ns, **fields)


@pytest.fixture(scope='module')
def results(tmp_path_factory) -> dict[str, AnalysisResult]:
    root = tmp_path_factory.mktemp('types')
    write_jobs_run(root / 'jobs')
    write_jobs_run(root / 'lost', drop_completion=3, drop_arrival_ack=1)
    write_jobs_run(root / 'short', ticks=3)  # before the first arrival: no new job completed
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(test_analysis, 'Synth', _Silent)
        write_jobs_run(root / 'silent', ticks=12)
    _fluid_ring(root / 'ring')
    _fluid_bare(root / 'bare')
    one_running(root / 'real')  # real jobs: ended, waiting and running at the end
    return {name: analysis.analyse_run(analysis.load_run(root / name), sim_replicas=20)
            for name in ('jobs', 'lost', 'short', 'silent', 'ring', 'bare', 'real')}


# -- checking a value against its declared type -------------------------------------------

def _fields(td: type) -> tuple[set[str], set[str], dict[str, Any]]:
    """Required keys, NotRequired keys and the types of a TypedDict.

    (``__required_keys__`` is wrong for NotRequired under ``from __future__ import
    annotations`` on Python 3.11, so the keys are read from the resolved hints.)
    """
    hints = get_type_hints(td, include_extras=True)
    optional = {k for k, tp in hints.items()
                if get_origin(tp) is NotRequired or not td.__total__}
    types_ = {k: get_args(tp)[0] if get_origin(tp) is NotRequired else tp
              for k, tp in hints.items()}
    return set(hints) - optional, optional, types_


def _fits(value: dict, td: type) -> bool:
    required, optional, _ = _fields(td)
    return required <= set(value) <= required | optional


class Checker:
    """Checks values against types; collects the NotRequired keys seen per TypedDict."""

    def __init__(self) -> None:
        self.seen: dict[type, set[str]] = {}
        self.missed: dict[type, set[str]] = {}
        self.typeddicts: set[type] = set()

    def check(self, value: Any, tp: Any, path: str) -> None:
        origin = get_origin(tp)
        if is_typeddict(tp):
            self._typeddict(value, tp, path)
        elif origin in (Union, types.UnionType):
            self._union(value, get_args(tp), path)
        elif origin is list:
            assert isinstance(value, list), f'{path}: {type(value).__name__}, not a list'
            for k, v in enumerate(value):
                self.check(v, get_args(tp)[0], f'{path}[{k}]')
        elif origin is dict:
            assert isinstance(value, dict), f'{path}: {type(value).__name__}, not a dict'
            key_t, value_t = get_args(tp)
            for k, v in value.items():
                self.check(k, key_t, f'{path} key {k!r}')
                self.check(v, value_t, f'{path}[{k!r}]')
        elif origin is Literal:
            assert value in get_args(tp), f'{path}: {value!r} not in {get_args(tp)}'
        elif origin is collections.abc.Mapping:
            # the theory report and its parts (typed by lb_consensus.core.theory)
            assert isinstance(value, collections.abc.Mapping), f'{path}: not a mapping'
        elif tp is Any:
            pass
        elif tp is float:
            assert isinstance(value, (float, int)) and not isinstance(value, bool), \
                f'{path}: {value!r} is not a float'
        elif tp is int:
            assert isinstance(value, int) and not isinstance(value, bool), \
                f'{path}: {value!r} ({type(value).__name__}) is not an int'
        elif isinstance(tp, type):
            assert isinstance(value, tp), f'{path}: {type(value).__name__}, not {tp.__name__}'
        else:
            raise AssertionError(f'{path}: the test does not know the type {tp!r}')

    def _typeddict(self, value: Any, td: type, path: str) -> None:
        assert isinstance(value, dict), f'{path}: {type(value).__name__}, not {td.__name__}'
        required, optional, hints = _fields(td)
        keys = set(value)
        assert required <= keys, f'{path} ({td.__name__}): missing {sorted(required - keys)}'
        assert keys <= required | optional, \
            f'{path} ({td.__name__}): undeclared {sorted(keys - required - optional)}'
        self.typeddicts.add(td)
        self.seen.setdefault(td, set()).update(keys & optional)
        self.missed.setdefault(td, set()).update(optional - keys)
        for k in value:
            self.check(value[k], hints[k], f'{path}.{k}')

    def _union(self, value: Any, members: tuple, path: str) -> None:
        if value is None and type(None) in members:
            return
        tds = [m for m in members if is_typeddict(m)]
        if isinstance(value, dict) and tds:
            fits = [m for m in tds if _fits(value, m)]
            assert len(fits) == 1, f'{path}: keys {sorted(value)} fit {fits} of {tds}'
            self.check(value, fits[0], path)
            return
        errors = []
        for m in members:
            try:
                self.check(value, m, path)
                return
            except AssertionError as err:
                errors.append(str(err))
        raise AssertionError(f'{path}: {value!r} is none of {members}: {errors}')


@pytest.fixture(scope='module')
def checked(results) -> Checker:
    checker = Checker()
    for name, result in results.items():
        checker.check(result, AnalysisResult, name)
        checker.check(result['run'].arrived_jobs, ArrivedJobs, f'{name}.run.arrived_jobs')
    return checker


# -- the tests --------------------------------------------------------------------------------

def test_the_results_have_the_declared_keys_and_types(checked):
    assert len(checked.typeddicts) >= 30  # the check went all the way down


def test_every_optional_key_occurs_in_some_run(checked):
    never = sorted((td.__name__, k) for td in checked.typeddicts
                   for k in _fields(td)[1] - checked.seen.get(td, set())
                   if (td, k) not in RARE)
    assert not never, f'NotRequired keys no run produced: {never}'


def test_every_optional_key_is_missing_in_some_run(checked):
    always = sorted((td.__name__, k) for td in checked.typeddicts
                    for k in _fields(td)[1] - checked.missed.get(td, set())
                    if td.__total__)
    assert not always, f'NotRequired keys every run produced: {always}'


def test_both_ledgers_and_both_sojourn_shapes_are_covered(results):
    kinds = {r['ledger']['kind'] for r in results.values()}
    assert kinds == {'jobs', 'work'}
    lost = results['lost']['ledger']
    assert lost['kind'] == 'jobs' and lost['counts']['lost'] == 1


def test_an_agent_without_any_loadstamped_is_reported_not_fatal(results):
    # it crashed the job ledger once (its reported queue None minus the bag's count)
    led = results['silent']['ledger']
    assert led['kind'] == 'jobs'
    assert led['per_agent'][2]['tick'] is None and not led['per_agent'][2]['ok']
    assert results['silent']['metrics']['sojourn'] == {'completed': 0}


def test_the_findings_are_listed_in_the_declared_order(results):
    led = results['lost']['ledger']
    assert led['kind'] == 'jobs'
    hints = [list(get_type_hints(td)) for td in (FindingCounts, FindingLists)]
    assert list(led['counts']) == list(led['listed']) == list(FINDINGS) == hints[0] == hints[1]


def test_a_wrong_key_is_caught():
    # the checker itself: a missing, an undeclared and a mistyped key all fail
    good = {'completed': 2, 'mean': 1.0, 'median': 1.0, 'p95': 2.0, 'max': 2.0}
    Checker().check(good, analysis.SojournStats, 's')
    for bad in ({'mean': 1.0}, {**good, 'min': 0.0}, {**good, 'completed': 2.5}):
        with pytest.raises(AssertionError):
            Checker().check(bad, analysis.SojournStats, 's')


def _json_shape(value: Any) -> Any:
    """The keys of a JSON value, recursively (lists by their first item)."""
    if isinstance(value, dict):
        return {k: _json_shape(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_shape(value[0])] if value else []
    return None


def test_numbers_is_the_json_of_the_typed_result(results):
    for name, result in results.items():
        num = report.numbers(result)
        Checker().check(num, report.Numbers, f'{name}.numbers')
        # the parts: the TypedDicts' keys without the arrays and the theory report
        for part in ('ledger', 'estimates', 'compare', 'real_jobs'):
            if part not in result:  # real_jobs: only for a bag with real jobs
                assert part not in num, (name, part)
                continue
            typed = json.loads(json.dumps(report.to_json(result[part])))
            assert _json_shape(num[part]) == _json_shape(typed), (name, part)
        assert set(num['metrics']['final']) == set(analysis.FinalFigures.__annotations__)
        so = result['metrics']['sojourn']
        assert (num['metrics']['sojourn'] is None) == (so is None)
        if so is not None:
            assert set(num['metrics']['sojourn']) == set(so) - {'values'}


def test_cli_json_has_the_numbers_keys(tmp_path, capsys, results):
    bag = results['ring']['run'].path
    assert cli([str(bag), '--out', str(tmp_path / 'out'), '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    required, optional, _ = _fields(report.Numbers)
    assert required | {'report'} <= set(data) <= required | optional | {'report'}
    assert 'real_jobs' in optional and 'real_jobs' not in data  # a bag without real jobs
    assert _json_shape(data['run']) == _json_shape(report.numbers(results['ring'])['run'])


def test_a_bag_without_run_control_guesses_the_clock(tmp_path):
    # found by the type checker: the guess indexed the flat (T * n) stamps as (T, n)
    b = Synth(tmp_path / 'noctl', FLUID, mode='paper')
    b.w.set_scenario(FLUID, name='tiny', mode='paper')
    for t in range(3):
        for i in range(3):
            b.load(i, t, 10.0 + t, 1.0)
    b.close()
    run = analysis.load_run(tmp_path / 'noctl')
    assert run.control_count == 0 and any('no RunControl' in w for w in run.warnings)
    assert run.tick_period == pytest.approx(TICK_NS / 1e9)
    assert run.start_ns == START_NS

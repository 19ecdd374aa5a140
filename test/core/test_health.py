"""The health rules of an agent's /diagnostics status (core.health), and the core's run-wide
tuning: a change applies from its tick, once, and survives a restart from the journal."""

from __future__ import annotations

import pytest

from lb_consensus.core.agent_core import AgentConfig, AgentCore, Tuning
from lb_consensus.core.health import assess, Thresholds, Window
from lb_consensus.core.scenario import parse_scenario


def _window(late: int = 0, phases: int = 200, refused: int = 0,
            latency_ms: tuple[float, ...] = ()) -> Window:
    w = Window(10.0)
    w.add(0.0, {'phases': 0, 'late_phases': 0, 'refused': 0})
    for k, ms in enumerate(latency_ms):
        w.latency(5.0 + k * 1e-3, ms)
    w.add(10.0, {'phases': phases, 'late_phases': late, 'refused': refused})
    return w


def _assess(window: Window, th: Thresholds = Thresholds(), **kw):
    args = dict(running=True, tick_period=0.1, max_delay=1, max_attempts=0,
                ticks_since_heard=0.5, journal_error='')
    args.update(kw)
    return assess(window, th, **args)


def test_a_healthy_agent_is_ok():
    a = _assess(_window(late=2, latency_ms=(3.0,) * 100))
    assert a.level == 0 and a.message == 'ok'


@pytest.mark.parametrize('window, kw, words', [
    (_window(late=3), {}, '3 of 200 phases late'),
    (_window(latency_ms=(10.0,) * 98 + (80.0, 90.0)), {}, 'latency p99'),
    (_window(), {'max_attempts': 4}, 'after 4 retries'),
    (_window(refused=1), {}, '1 measurements refused'),
])
def test_each_warn_rule(window, kw, words):
    a = _assess(window, **kw)
    assert a.level == 1 and words in a.message, a


@pytest.mark.parametrize('kw, words', [
    ({'ticks_since_heard': 3.5}, 'no neighbour heard for 4 ticks (> 3)'),
    ({'journal_error': 'disk full'}, 'journal failed: disk full'),
])
def test_each_error_rule(kw, words):
    a = _assess(_window(late=50), **kw)
    assert a.level == 2 and words in a.message and 'late' in a.message, a  # errors first


def test_the_thresholds_are_what_decides():
    w = _window(late=3, latency_ms=(60.0,) * 10)
    assert _assess(w).level == 1
    assert _assess(w, Thresholds(late_fraction=0.05, latency_fraction=1.0)).level == 0
    assert _assess(_window(), ticks_since_heard=3.5, th=Thresholds(silence_ticks=5)).level == 0
    # silence counts only while the run goes on
    assert _assess(_window(), ticks_since_heard=99.0, running=False).level == 0


def test_the_window_forgets_what_is_older():
    w = Window(10.0)
    for t in range(0, 31):
        w.add(float(t), {'late_phases': 5 * (t < 15), 'phases': 20 * t, 'refused': 0})
    assert w.delta('late_phases') == 0 and w.delta('phases') == 200  # the last 10 s


def _core() -> AgentCore:
    scen = parse_scenario({'name': 't', 'agents': {'productivity': [1.0, 1.0],
                                                   'initial_queue': [10.0, 0.0]},
                           'links': {'kind': 'list', 'edges': [[1, 0], [0, 1]]},
                           'protocol': {'step': {'kind': 'constant', 'alpha': 0.1}},
                           'ticks': 50})
    return AgentCore(AgentConfig.from_scenario(scen, 0), initial_queue=10.0)


def test_a_tuning_applies_from_its_tick_once_and_late_is_counted():
    core = _core()
    assert core.tune(Tuning(1, 3, step_size=0.05, redistribution=False, fault_drop=0.2))
    assert not core.tune(Tuning(1, 3, step_size=0.05))  # again (transient local): ignored
    steps = [core.compute(t).step_size for t in range(5)]
    assert steps == [0.1, 0.1, 0.1, 0.05, 0.05]
    assert core.cfg.redistribution is False and core.faults['fault_drop'] == 0.2
    assert core.tunings_applied == [1] and core.tunings_late == []
    core.tune(Tuning(2, 2, step_size=0.2))  # heard after its tick: applied now, counted late
    assert core.compute(5).step_size == 0.2 and core.tunings_late == [2]
    with pytest.raises(ValueError, match='step_size'):
        core.tune(Tuning(3, 9, step_size=-1.0))


def test_a_restarted_core_keeps_its_tunings():
    core = _core()
    core.tune(Tuning(1, 1, step_size=0.05))
    core.tune(Tuning(2, 40, redistribution=False))
    core.compute(0)
    core.compute(1)
    again = _core()
    again.restore(core.snapshot())
    assert again.cfg.alpha == 0.05 and again.tunings_applied == [1]
    assert not again.tune(Tuning(1, 1, step_size=0.05))  # replayed: already applied
    again.compute(40)
    assert again.cfg.redistribution is False and again.tunings_applied == [1, 2]

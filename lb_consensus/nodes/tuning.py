"""Run-wide tuning: the run coordinator's parameters that change every agent at one tick.

The run coordinator declares ``step_size`` (the constant step alpha, > 0; at start-up the
scenario's, 0 for a decreasing step), ``redistribution`` (bool), ``fault_drop`` and
``fault_duplicate`` (in [0, 1)), and ``tune_at_tick`` (int; 0 = the earliest tick allowed).
Setting any of the first four (``lb-param tune --at-tick 300 step_size=0.05``: one atomic
set with ``tune_at_tick``) publishes a RunTuning on lb/tuning (transient local, every change
kept) that every agent applies from the start of that tick: the whole network switches at
the same tick, as the averaged model assumes, and the bag holds the change (lb-analyze
splits the run at it). A change must name a tick at least ``tune_lead_ticks`` ahead of the
one running (default max(5, d_max + 2, one second of ticks)), so that every agent has heard
it before; an earlier tick, a value out of range or a run that is over is refused with the
reason. A ``step_size`` set at start-up that differs from the scenario's is a change from
tick 0.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from lb_consensus_msgs.msg import RunTuning
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from lb_consensus.core.agent_core import Tuning
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import add_check, declare, ParameterError
from lb_consensus.nodes.qos import TUNING_QOS

if TYPE_CHECKING:
    from lb_consensus.nodes.run_coordinator import RunCoordinator

__all__ = ['RunTuner', 'TUNABLE', 'describe_tuning', 'tuning_from_msg', 'tuning_to_msg']

TUNABLE = ('step_size', 'redistribution', 'fault_drop', 'fault_duplicate')


def tuning_from_msg(msg: RunTuning) -> Tuning:
    """The core's Tuning of a RunTuning message (NaN / -1: unchanged)."""
    def value(x: float) -> float | None:
        return None if math.isnan(x) else float(x)
    return Tuning(int(msg.sequence), int(msg.from_tick), value(msg.step_size),
                  None if msg.redistribution < 0 else bool(msg.redistribution),
                  value(msg.fault_drop), value(msg.fault_duplicate))


def describe_tuning(change: Tuning) -> str:
    """'step_size=0.05, redistribution=false' (what a change sets)."""
    parts = [f'{k}={str(v).lower() if isinstance(v, bool) else f"{v:g}"}'
             for k, v in change._asdict().items()
             if k not in ('sequence', 'from_tick') and v is not None]
    return ', '.join(parts) or 'nothing'


def tuning_to_msg(change: Tuning, requested_by: str) -> RunTuning:
    nan = math.nan
    return RunTuning(sequence=change.sequence, from_tick=change.from_tick,
                     step_size=nan if change.step_size is None else change.step_size,
                     redistribution=-1 if change.redistribution is None
                     else int(change.redistribution),
                     fault_drop=nan if change.fault_drop is None else change.fault_drop,
                     fault_duplicate=nan if change.fault_duplicate is None
                     else change.fault_duplicate,
                     requested_by=requested_by)


class RunTuner:
    """The coordinator's tunable parameters and the RunTuning messages they publish."""

    def __init__(self, node: RunCoordinator) -> None:
        self.node = node
        step = node.scenario.protocol.step
        self.scenario_step = step.alpha if step.kind == 'constant' else 0.0
        declare(node, 'step_size', self.scenario_step, "the constant step alpha (default: the "
                "scenario's; 0: its decreasing step); set while running: a run-wide change",
                float, read_only=False)
        declare(node, 'redistribution', True, 'the protocol applied (false: the baseline); '
                'set while running: a run-wide change', bool, read_only=False)
        for name in ('fault_drop', 'fault_duplicate'):
            declare(node, name, 0.0, f'the agents\' injected {name[6:]} probability; set '
                    'while running: a run-wide change', float, below=1.0, read_only=False)
        declare(node, 'tune_at_tick', 0, 'the tick from which the next change applies (0: '
                'the earliest allowed); give it in the same set as the change', int,
                minimum=0, read_only=False)
        d_max = node.scenario.measurement.max_delay
        self.lead = declare(node, 'tune_lead_ticks', 0, 'the least a change is ahead of the '
                            'running tick (0: max(5, d_max + 2, one second of ticks))', int,
                            minimum=0) or max(5, d_max + 2, math.ceil(1.0 / node.tick_period))
        self._pub = node.create_publisher(RunTuning, topics.TUNING_TOPIC, TUNING_QOS)
        self.published: list[dict[str, Any]] = []
        self._pending: tuple[Tuning, str] | None = None
        add_check(node, self._check)
        node.add_post_set_parameters_callback(self._after)

    def started(self) -> None:
        """At the start: a start-up step_size other than the scenario's is a change at 0."""
        step = float(self.node.get_parameter('step_size').value)
        if step != self.scenario_step and step > 0:
            self._publish(Tuning(len(self.published) + 1, 0, step_size=step),
                          'run_coordinator (start-up parameter)')

    def _check(self, params: list[Parameter]) -> SetParametersResult:
        """Validate a change and fix its tick (published once the set succeeded)."""
        self._pending = None
        values = {p.name: p.value for p in params if p.name in TUNABLE}
        at = next((int(p.value) for p in params if p.name == 'tune_at_tick'), None)
        if not values:
            return SetParametersResult(successful=True)
        try:
            change = self._change(values, at)
        except ParameterError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self._pending = (change, 'a parameter client')
        # rclpy drops the reason of a success: the RunTuning on lb/tuning says the tick
        return SetParametersResult(successful=True)

    def _change(self, values: dict[str, Any], at: int | None) -> Tuning:
        node = self.node
        if 'step_size' in values and not (isinstance(values['step_size'], (int, float)) and
                                          values['step_size'] > 0):
            raise ParameterError(f'parameter step_size: {values["step_size"]!r} is not a '
                                 'finite number > 0')
        now = node.current_tick()
        if node.end is not None and now is not None and now >= node.ticks:
            raise ParameterError(f'the run is over (tick {now} of {node.ticks})')
        earliest = 0 if now is None else max(now, -1) + self.lead
        if at is None or at == 0:
            stored = int(node.get_parameter('tune_at_tick').value)
            at = stored if at is None and stored >= earliest and stored else earliest
        if at < earliest:
            raise ParameterError(
                f'parameter tune_at_tick: {at} is too early: tick {now} is running and a '
                f'change must name a tick >= {earliest} (every agent must hear it first: '
                f'{self.lead} ticks ahead)')
        if node.ticks and at >= node.ticks:
            raise ParameterError(f'parameter tune_at_tick: {at} is not a tick of the run '
                                 f'(0..{node.ticks - 1})')
        return Tuning(len(self.published) + 1, at,
                      step_size=float(values['step_size']) if 'step_size' in values else None,
                      redistribution=values.get('redistribution'),
                      fault_drop=values.get('fault_drop'),
                      fault_duplicate=values.get('fault_duplicate'))

    def _after(self, _params: list[Parameter]) -> None:
        if self._pending is not None:
            change, who = self._pending
            self._pending = None
            self._publish(change, who)

    def _publish(self, change: Tuning, requested_by: str) -> None:
        msg = tuning_to_msg(change, requested_by)
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)
        self.published.append({'sequence': change.sequence, 'from_tick': change.from_tick,
                               'set': describe_tuning(change)})
        self.node.get_logger().info(f'RunTuning {change.sequence}: {describe_tuning(change)} '
                                    f'from tick {change.from_tick}')

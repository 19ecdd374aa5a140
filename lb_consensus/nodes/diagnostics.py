"""/diagnostics of the agents: one DiagnosticStatus per agent, at 1 Hz.

A LoadAgent publishes its own DiagnosticArray; an agent_host publishes one array with a
status per agent it hosts (one writer per process). The status (``name``: the agent node's
fully qualified name, ``hardware_id``: ``agent_<id>``) carries the key/values below and a
level from ``core.health.assess``; its thresholds are the agent's ``diag_*`` parameters,
which may be changed while running (``lb-param set /load_agent_3 diag_late_fraction 0.05``).

Keys: agent, state (waiting | running | done), tick, ticks, queue, load, productivity,
jobs_queued, jobs_completed, work_completed, jobs_sent, jobs_received, work_sent,
work_received (cumulative), late_phases and phases (in the window), late_phases_total,
latency_p99_ms (in the window; '' when none), pending_transfers, max_attempts,
refused_measurements (in the window), refused_total, ticks_since_heard, journal (none | ok |
failed: why), step_size, redistribution, window_s.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from lb_consensus.core.health import Assessment, assess, Thresholds, Window
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import declare
from lb_consensus.nodes.qos import DIAGNOSTICS_QOS

if TYPE_CHECKING:
    from lb_consensus.nodes.load_agent import LoadAgent

__all__ = ['AgentDiagnostics', 'DiagnosticsPublisher', 'declare_thresholds', 'LEVEL_BYTES']

LEVEL_BYTES = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)


def declare_thresholds(node: Node) -> tuple[float, float]:
    """The diag_* parameters of an agent (thresholds: may change while running); returns the
    start-up ones: the period and the window (s)."""
    d = Thresholds()
    declare(node, 'diag_late_fraction', d.late_fraction, 'WARN when more than this fraction '
            'of the phases in the window ran late', float, maximum=1.0, read_only=False)
    declare(node, 'diag_latency_fraction', d.latency_fraction, 'WARN when the p99 link '
            'latency in the window exceeds this fraction of a tick', float, read_only=False)
    declare(node, 'diag_max_retries', d.max_retries, 'WARN when a transfer stays '
            'unacknowledged past this many retries', int, minimum=0, read_only=False)
    declare(node, 'diag_silence_ticks', d.silence_ticks, 'ERROR when no neighbour was heard '
            'for more ticks than this (0: the max delay + 2)', int, minimum=0, read_only=False)
    period = declare(node, 'diag_period', 1.0, 'seconds between two /diagnostics statuses '
                     '(0: none)', float)
    window = declare(node, 'diag_window', d.window_s, 'seconds of history the WARN rules '
                     'look at', float, positive=True)
    return period, window


def _thresholds(node: Node, window_s: float) -> Thresholds:
    get = node.get_parameter
    return Thresholds(late_fraction=float(get('diag_late_fraction').value),
                      latency_fraction=float(get('diag_latency_fraction').value),
                      max_retries=int(get('diag_max_retries').value),
                      silence_ticks=int(get('diag_silence_ticks').value), window_s=window_s)


def _kv(key: str, value: object) -> KeyValue:
    if isinstance(value, bool):
        text = 'true' if value else 'false'
    elif isinstance(value, float):
        text = f'{value:.6g}'
    elif value is None:
        text = ''
    else:
        text = str(value)
    return KeyValue(key=key, value=text)


class AgentDiagnostics:
    """One agent's window and status."""

    def __init__(self, agent: LoadAgent, window_s: float) -> None:
        self.agent = agent
        self.window = Window(window_s)
        self.last: Assessment | None = None
        agent.on_latency = self.window.latency

    def _state(self) -> str:
        a = self.agent
        return 'done' if a.done else ('running' if a.clock is not None else 'waiting')

    def status(self, now_s: float) -> DiagnosticStatus:
        a, core = self.agent, self.agent.core
        clock = a.clock
        self.window.add(now_s, {'phases': clock.next if clock else 0,
                                'late_phases': clock.missed if clock else 0,
                                'refused': core.counters['measurements_refused']})
        state = self._state()
        silence = a.ticks_since_heard(now_s)
        attempts = core.max_attempts
        found = assess(self.window, _thresholds(a, self.window.window_s),
                       running=state == 'running', tick_period=a.tick_period,
                       max_delay=core.cfg.max_delay, max_attempts=attempts,
                       ticks_since_heard=silence, journal_error=a.journal_error)
        self.last = found
        message = found.message if state == 'running' or found.level else {
            'waiting': 'waiting for the start', 'done': 'run over'}.get(state, found.message)
        c, w = core.counters, core.work
        p99 = self.window.latency_p99()
        values = [
            ('agent', a.agent_id), ('state', state), ('tick', a.tick),
            ('ticks', a.max_ticks), ('queue', float(core.queue_length)),
            ('load', float(core.queue_length / core.p)), ('productivity', float(core.p)),
            ('jobs_queued', len(core.queue)), ('jobs_completed', c['jobs_completed']),
            ('work_completed', float(w['completed'])), ('jobs_sent', c['jobs_sent']),
            ('jobs_received', c['jobs_received']), ('work_sent', float(w['sent'])),
            ('work_received', float(w['received'])),
            ('late_phases', int(self.window.delta('late_phases'))),
            ('phases', int(self.window.delta('phases'))),
            ('late_phases_total', clock.missed if clock else 0),
            ('latency_p99_ms', None if p99 is None else float(p99)),
            ('pending_transfers', core.pending_count), ('max_attempts', attempts),
            ('refused_measurements', int(self.window.delta('refused'))),
            ('refused_total', c['measurements_refused']),
            ('ticks_since_heard', None if silence is None else float(round(silence, 1))),
            ('journal', 'none' if a.journal is None else
             (f'failed: {a.journal_error}' if a.journal_error else 'ok')),
            ('step_size', float(core.cfg.step_at(max(a.tick, 0)))),
            ('redistribution', bool(core.cfg.redistribution)),
            ('window_s', float(self.window.window_s))]
        return DiagnosticStatus(level=LEVEL_BYTES[found.level], message=message,
                                name=a.get_fully_qualified_name(),
                                hardware_id=f'agent_{a.agent_id}',
                                values=[_kv(k, v) for k, v in values])


class DiagnosticsPublisher:
    """The /diagnostics writer of one process: an array of its agents' statuses per period."""

    def __init__(self, node: Node, agents: Sequence[LoadAgent], period_s: float,
                 window_s: float) -> None:
        self.node = node
        self.agents = [AgentDiagnostics(a, window_s) for a in agents]
        self._pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC,
                                          DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish) if period_s > 0 else None
        self.published = 0

    def publish(self) -> None:
        now_s = time.monotonic()
        msg = DiagnosticArray(status=[d.status(now_s) for d in self.agents])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)
        self.published += 1

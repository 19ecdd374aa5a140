"""The live view of a run from /diagnostics: what lb-top shows and lb-launch's progress line.

Every agent publishes a ``diagnostic_msgs/DiagnosticStatus`` at 1 Hz on ``/diagnostics``
(``hardware_id`` ``agent_<id>``, ``name`` the node's fully qualified name, so its namespace is
everything before the last ``/``; the values as text: ``state``, ``tick``, ``ticks``,
``queue``, ``load``, ``jobs_completed``, ``work_completed``, ``work_received``, ``work_sent``,
``late_phases``, ``late_phases_total``, ...). Here:

- ``parse_status(status)`` -> ``AgentStatus`` (the values as numbers where numeric), or None
  for a status that is not an lb_consensus agent's;
- ``LiveView(node, namespace='')`` subscribes to /diagnostics on an rclpy node and keeps the
  newest status of each agent of that namespace (and the one before, for the flows: work
  received and sent per second between the two); ``LiveView(None)`` subscribes to nothing and
  is fed with ``receive(array, now)`` (tests, a bag);
- ``progress()`` -> ``Progress`` (tick t of T: the least tick of the running agents; the
  spread of the loads; jobs or, in paper mode, work done; agents per level) and
  ``progress_line(p)``: ``tick 120/400  spread 3.21  jobs done 812  (6 agents; 1 WARN)``;
- ``ProgressPrinter(stream, tty=None, every_s=5.0)``: ``update(line)`` rewrites one live line
  on a terminal, else prints a plain line at most every ``every_s`` seconds; ``message(text)``
  prints a line of its own above the live line; ``finish()`` ends the live line;
- ``render(view, width, now)``: the screen of lb-top as lines, a header and one row per agent
  (tick, queue, load, in/s and out/s in work units per second, late phases in the window and
  in total, level and message). An agent not heard for ``STALE_AFTER_S`` seconds is STALE.

Times are ``time.monotonic()`` seconds unless a ``now`` is given.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import os
import re
import time
from typing import Any, Callable, Mapping, NamedTuple, TextIO

__all__ = ['STALE_AFTER_S', 'AgentStatus', 'Flow', 'LiveView', 'Progress', 'ProgressPrinter',
           'parse_status', 'progress_line', 'render']

STALE_AFTER_S = 3.0  # an agent whose newest status is older than this shows STALE
LEVELS = ('OK', 'WARN', 'ERROR', 'STALE')  # DiagnosticStatus.OK .. STALE (0..3)
_HARDWARE_ID = re.compile(r'agent_(\d+)')
_INT = re.compile(r'[-+]?\d+')

Value = int | float | str


def _value(text: str) -> Value:
    """'12' -> 12, '3.5' / '1e-3' / 'nan' -> float, anything else (also '') the text."""
    t = text.strip()
    if _INT.fullmatch(t):
        return int(t)
    try:
        return float(t)
    except ValueError:
        return text


def _level(raw: Any) -> str:
    """A DiagnosticStatus level (b'\\x01' or 1) -> 'WARN'; an unknown one -> 'ERROR'."""
    if isinstance(raw, (bytes, bytearray)):
        raw = raw[0] if raw else 0
    try:
        n = int(raw)
    except (TypeError, ValueError):
        return 'ERROR'
    return LEVELS[n] if 0 <= n < len(LEVELS) else 'ERROR'


@dataclass(frozen=True)
class AgentStatus:
    """One agent's DiagnosticStatus: who, its level and message, its values."""

    agent: int
    name: str  # the node's fully qualified name, e.g. /run_a/load_agent_3
    namespace: str  # '' (the root namespace) or e.g. /run_a
    level: str  # OK, WARN, ERROR or STALE
    message: str
    values: Mapping[str, Value] = field(default_factory=dict, hash=False)

    def number(self, key: str, default: float | None = None) -> float | None:
        """The value ``key`` as a number; ``default`` when missing, not a number or NaN."""
        v = self.values.get(key)
        return float(v) if isinstance(v, (int, float)) and v == v else default

    @property
    def state(self) -> str:
        """waiting, running or done ('' when not said)."""
        return str(self.values.get('state', ''))

    @property
    def tick(self) -> int | None:
        t = self.number('tick')
        return int(t) if t is not None and math.isfinite(t) else None


def parse_status(status: Any) -> AgentStatus | None:
    """An lb_consensus agent's DiagnosticStatus -> AgentStatus; None for any other status
    (hardware_id not ``agent_<int>``). Missing fields and values are tolerated."""
    found = _HARDWARE_ID.fullmatch(str(getattr(status, 'hardware_id', '') or '').strip())
    if found is None:
        return None
    name = str(getattr(status, 'name', '') or '')
    values: dict[str, Value] = {}
    for kv in getattr(status, 'values', None) or ():
        key = getattr(kv, 'key', None)
        if key:
            values[str(key)] = _value(str(getattr(kv, 'value', '') or ''))
    return AgentStatus(agent=int(found.group(1)), name=name, namespace=name.rpartition('/')[0],
                       level=_level(getattr(status, 'level', 0)),
                       message=str(getattr(status, 'message', '') or ''), values=values)


def _namespace(text: str) -> str:
    return '/' + text.strip('/') if text.strip('/') else ''


class Flow(NamedTuple):
    """Work units per second received and sent, between an agent's two newest samples."""

    received: float
    sent: float


class _Sample(NamedTuple):
    status: AgentStatus
    received: float  # monotonic time of receipt
    stamp: float | None  # the array's header stamp (s), None when unset


@dataclass(frozen=True)
class Progress:
    """Where a run is, from the agents' newest statuses."""

    tick: int | None  # the least tick of the running agents (else the greatest); None: nobody
    ticks: int  # of the run (0: until stopped)
    spread: float | None  # max load - min load of the agents heard lately
    jobs_done: int  # sum of jobs_completed
    work_done: float  # sum of work_completed
    agents: int  # heard
    levels: Mapping[str, int] = field(default_factory=dict, hash=False)  # per level
    states: Mapping[str, int] = field(default_factory=dict, hash=False)  # per state
    jobs: bool = False  # jobs were seen (jobs mode); paper mode moves work only


class LiveView:
    """The newest status of every agent of one namespace on /diagnostics."""

    def __init__(self, node: Any, namespace: str = '',
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.namespace = _namespace(namespace)
        self.clock = clock
        self._latest: dict[int, _Sample] = {}
        self._previous: dict[int, _Sample] = {}
        self._node = node
        self._sub = None
        if node is not None:
            from diagnostic_msgs.msg import DiagnosticArray

            from lb_consensus.nodes.qos import DIAGNOSTICS_QOS
            from lb_consensus.nodes.topics import DIAGNOSTICS_TOPIC

            self._sub = node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                 self.receive, DIAGNOSTICS_QOS)

    def writers(self) -> tuple[int, int]:
        """(writers on /diagnostics in the graph, writers this view's reader has matched);
        (0, 0) without a node."""
        if self._sub is None:
            return 0, 0
        from lb_consensus.nodes.topics import DIAGNOSTICS_TOPIC

        return self._node.count_publishers(DIAGNOSTICS_TOPIC), self._sub.get_publisher_count()

    def receive(self, array: Any, now: float | None = None) -> None:
        """Take a DiagnosticArray (received at ``now``): its statuses of our agents."""
        now = self.clock() if now is None else now
        header = getattr(array, 'header', None)
        stamp = getattr(header, 'stamp', None)
        secs = (stamp.sec + stamp.nanosec * 1e-9) if stamp is not None else 0.0
        for status in getattr(array, 'status', None) or ():
            parsed = parse_status(status)
            if parsed is None or parsed.namespace != self.namespace:
                continue
            new = _Sample(parsed, now, secs or None)
            old = self._latest.get(parsed.agent)
            if old is not None and not _same_time(old, new):
                self._previous[parsed.agent] = old
            self._latest[parsed.agent] = new

    def agents(self) -> list[AgentStatus]:
        """The newest status of each agent heard, by agent id."""
        return [self._latest[k].status for k in sorted(self._latest)]

    def age(self, agent: int, now: float | None = None) -> float:
        """Seconds since agent's newest status arrived (inf if never)."""
        sample = self._latest.get(agent)
        if sample is None:
            return float('inf')
        return (self.clock() if now is None else now) - sample.received

    def level(self, agent: int, now: float | None = None) -> str:
        """The agent's level, STALE when its newest status is older than STALE_AFTER_S."""
        if self.age(agent, now) > STALE_AFTER_S:
            return 'STALE'
        return self._latest[agent].status.level

    def flow(self, agent: int) -> Flow | None:
        """Work received and sent per second between the two newest samples (None: one
        sample only, or counters that went back, i.e. a restarted agent)."""
        new, old = self._latest.get(agent), self._previous.get(agent)
        if new is None or old is None:
            return None
        if new.stamp is not None and old.stamp is not None:
            dt = new.stamp - old.stamp
        else:
            dt = new.received - old.received
        rates = []
        for key in ('work_received', 'work_sent'):
            a, b = old.status.number(key), new.status.number(key)
            if a is None or b is None or b < a or dt <= 0:
                return None
            rates.append((b - a) / dt)
        return Flow(*rates)

    def progress(self, now: float | None = None) -> Progress:
        """The run's progress from the agents' newest statuses (see Progress)."""
        now = self.clock() if now is None else now
        heard = self.agents()
        fresh = [s for s in heard if self.age(s.agent, now) <= STALE_AFTER_S] or heard
        running = [s.tick for s in fresh if s.state == 'running' and s.tick is not None]
        ticks = [s.tick for s in heard if s.tick is not None]
        tick = min(running) if running else (max(ticks) if ticks else None)
        loads = [x for x in (s.number('load') for s in fresh) if x is not None]
        levels = {lv: 0 for lv in LEVELS}
        states: dict[str, int] = {}
        for s in heard:
            levels[self.level(s.agent, now)] += 1
            states[s.state] = states.get(s.state, 0) + 1
        jobs = any((s.number(k) or 0) > 0 for s in heard
                   for k in ('jobs_queued', 'jobs_completed', 'jobs_sent', 'jobs_received'))
        return Progress(
            tick=tick, ticks=int(max([0.0] + _finite(heard, 'ticks'))),
            spread=(max(loads) - min(loads)) if loads else None,
            jobs_done=int(sum(_finite(heard, 'jobs_completed'))),
            work_done=float(sum(_finite(heard, 'work_completed'))),
            agents=len(heard), levels=levels, states=states, jobs=jobs)

    def destroy(self) -> None:
        """Drop the subscription (the node stays the caller's)."""
        if self._sub is not None and self._node is not None:
            self._node.destroy_subscription(self._sub)
        self._sub = None


def _finite(statuses: list[AgentStatus], key: str) -> list[float]:
    """The finite values ``key`` of the statuses that have one."""
    return [x for x in (s.number(key) for s in statuses) if x is not None and math.isfinite(x)]


def _same_time(a: _Sample, b: _Sample) -> bool:
    """The same publication heard twice (or two in one instant): no new sample for flows."""
    if a.stamp is not None and b.stamp is not None:
        return a.stamp == b.stamp
    return a.received == b.received


def _plural(n: int, word: str) -> str:
    return f'{n} {word}' + ('' if n == 1 else 's')


def progress_line(p: Progress) -> str:
    """``tick 120/400  spread 3.21  jobs done 812  (6 agents; 1 WARN)``: jobs done in jobs
    mode, work done in paper mode; ``tick 120`` when the run has no end."""
    if not p.agents:
        return 'no lb_consensus agent heard on /diagnostics yet'
    if p.tick is None or (p.states.get('waiting', 0) == p.agents):
        where = 'waiting for the start'
    else:
        where = f'tick {p.tick}' + (f'/{p.ticks}' if p.ticks > 0 else '')
    spread = f'spread {p.spread:.2f}' if p.spread is not None else 'spread -'
    done = f'jobs done {p.jobs_done}' if p.jobs else f'work done {p.work_done:.1f}'
    bad = [f'{p.levels[lv]} {lv}' for lv in LEVELS[1:] if p.levels.get(lv)]
    who = _plural(p.agents, 'agent') + ('; ' + ', '.join(bad) if bad else '')
    return f'{where}  {spread}  {done}  ({who})'


class ProgressPrinter:
    """A progress line: rewritten in place on a terminal, else printed every ``every_s``."""

    CLEAR_EOL = '\x1b[K'

    def __init__(self, stream: TextIO, tty: bool | None = None, every_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream
        if tty is None:
            try:
                tty = bool(stream.isatty())
            except (AttributeError, ValueError):  # no isatty, or a closed stream
                tty = False
        self.tty = tty
        self.every_s = every_s
        self.clock = clock
        self._line = ''  # the newest line
        self._printed: str | None = None  # the last one printed (None: nothing yet)
        self._at = 0.0  # when
        self._live = False  # a live line is on the terminal, not ended

    def _width(self) -> int | None:
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, ValueError, OSError):
            return None

    def update(self, line: str) -> None:
        """Show ``line``: on a terminal at once, in place; else when it changed, at most every
        ``every_s`` seconds (the first one at once)."""
        self._line = line
        if self.tty:
            width = self._width()
            shown = line[:width - 1] if width and width > 1 else line  # no wrap: \r rewrites
            self.stream.write('\r' + shown + self.CLEAR_EOL)
            self.stream.flush()
            self._live = True
            return
        now = self.clock()
        if self._printed is None or (line != self._printed and now - self._at >= self.every_s):
            self._emit(line, now)

    def _emit(self, line: str, now: float) -> None:
        self.stream.write(line + '\n')
        self.stream.flush()
        self._printed, self._at = line, now

    def message(self, text: str) -> None:
        """Print ``text`` on a line of its own, the live line (if any) below it again."""
        if self.tty and self._live:
            self.stream.write('\r' + self.CLEAR_EOL + text + '\n')
            self.update(self._line)
        else:
            self.stream.write(text + '\n')
            self.stream.flush()

    def finish(self) -> None:
        """End the live line with a newline (else print the newest line if it was not)."""
        if self.tty:
            if self._live:
                self.stream.write('\n')
                self.stream.flush()
            self._live = False
        elif self._line and self._line != self._printed:
            self._emit(self._line, self.clock())


def _fmt(x: float | None, spec: str) -> str:
    return '-' if x is None or x != x else format(x, spec)


COLUMNS = (f'{"agent":>5} {"tick":>6} {"queue":>9} {"load":>7} {"in/s":>7} {"out/s":>7} '
           f'{"late":>9}  {"level":<5}  message')


def _row(view: LiveView, s: AgentStatus, now: float) -> str:
    flow = view.flow(s.agent)
    late, total = s.number('late_phases'), s.number('late_phases_total')
    level = view.level(s.agent, now)
    message = s.message
    if level == 'STALE':
        message = f'last heard {view.age(s.agent, now):.0f} s ago: {message}'
    tick = s.tick
    return (f'{s.agent:>5} {"-" if tick is None else tick:>6} '
            f'{_fmt(s.number("queue"), ".1f"):>9} {_fmt(s.number("load"), ".2f"):>7} '
            f'{_fmt(flow.received if flow else None, ".1f"):>7} '
            f'{_fmt(flow.sent if flow else None, ".1f"):>7} '
            f'{_fmt(late, ".0f") + " (" + _fmt(total, ".0f") + ")":>9}  {level:<5}  {message}')


def render(view: LiveView, width: int = 100, now: float | None = None,
           domain: int | None = None, height: int | None = None) -> list[str]:
    """The lb-top screen as lines of at most ``width`` characters: a header (namespace,
    agents heard, tick t/T, spread, jobs or work done, the time) and one row per agent; with
    ``height``, at most that many lines (the last one says how many agents are not shown)."""
    now = view.clock() if now is None else now
    p = view.progress(now)
    where = f'domain {domain}  ' if domain is not None else ''
    lines = [f'lb-top  {where}namespace {view.namespace or "/"}  '
             f'{_plural(p.agents, "agent")} heard  {time.strftime("%H:%M:%S")}',
             progress_line(p), '']
    heard = view.agents()
    if not heard:
        lines.append(f'waiting for lb_consensus agents of namespace {view.namespace or "/"} '
                     'on /diagnostics ...')
    else:
        lines.append(COLUMNS)
        rows = [_row(view, s, now) for s in heard]
        if height is not None and len(lines) + len(rows) > height:
            keep = max(0, height - len(lines) - 1)
            rows = rows[:keep] + [f'... {len(rows) - keep} more agents (a taller terminal '
                                  'shows them)']
        lines += rows
    return [ln[:width] for ln in lines]

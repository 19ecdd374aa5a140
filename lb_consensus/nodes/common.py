"""What the lb_consensus nodes share: the start-up parameters, the run clock, main()."""

from __future__ import annotations

import faulthandler
import math
import os
import sys
import threading
import time
from typing import Any, Callable, Sequence, TypeVar

from builtin_interfaces.msg import Time
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rcl_interfaces.msg import ParameterDescriptor

from lb_consensus.core.scenario import Mode, MODES

__all__ = ['ParameterError', 'declare', 'declare_scenario', 'mode_parameter', 'stamp_to_ns',
           'ns_to_stamp', 'RunClock', 'run_node', 'flush_publishers', 'exit_watchdog', 'shut_down']

FLUSH_TIMEOUT_S = 5.0  # at exit, how long the reliable readers get to acknowledge the rest
WATCHDOG_S = FLUSH_TIMEOUT_S + 5.0  # at exit, how long shutting down may take in all
# The exit watchdog's C-level backstop fires this long after the watchdog's deadline. It is
# faulthandler's own thread, which needs no GIL: a hang in C that holds the GIL (Fast DDS
# shutting down) keeps the watchdog's Python thread from running, not it. It dumps every
# thread's stack to stderr (the node's log) and leaves with faulthandler's fixed _exit(1):
# exit code 1 after a "Timeout (0:00:15)!" block of stacks is a hung shutdown, as against
# 0 (done, or left by the watchdog) and 2 (a bad parameter).
BACKSTOP_AFTER_S = 5.0
BACKSTOP_EXIT_CODE = 1  # faulthandler.dump_traceback_later(exit=True) always uses 1

NodeT = TypeVar('NodeT', bound=Node)


class ParameterError(ValueError):
    """A node parameter has a value the node cannot run with."""


def stamp_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def declare(node: Node, name: str, default, text: str, kind: type, *,
            minimum: int | None = None, positive: bool = False):
    """Declare a parameter with a typed default and a description, read and check it once."""
    value = node.declare_parameter(
        name, default, ParameterDescriptor(description=text,
                                           dynamic_typing=kind is float)).value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value) or (value <= 0 if positive else value < 0):
            rng = '> 0' if positive else '>= 0'
            raise ParameterError(f'parameter {name}: {value!r} is not a finite number {rng}')
        return float(value)
    if kind is int and (isinstance(value, bool) or not isinstance(value, int) or
                        (minimum is not None and value < minimum)):
        raise ParameterError(f'parameter {name}: {value!r} is not an integer >= {minimum}')
    if kind in (str, bool) and not isinstance(value, kind):
        raise ParameterError(f'parameter {name}: {value!r} is not a {kind.__name__}')
    return value


def mode_parameter(value: str) -> Mode | None:
    """The mode parameter: '' (None: the scenario's) or one of the modes (else ParameterError)."""
    for mode in MODES:
        if value == mode:
            return mode
    if value:
        raise ParameterError(f"parameter mode: {value!r} is not one of '', paper, jobs")
    return None


def declare_scenario(node: Node, *, required: bool = True):
    """The ``scenario`` parameter (a YAML path), loaded and validated; None if empty."""
    from lb_consensus.core.scenario import load_scenario, ScenarioError

    path = declare(node, 'scenario', '', 'scenario YAML file', str)
    if not path:
        if required:
            raise ParameterError('parameter scenario: missing; give the scenario YAML file')
        return None
    try:
        return load_scenario(path)
    except ScenarioError as err:
        raise ParameterError(str(err)) from None


class RunClock:
    """Phases of a run: phase k is due at start + (k + offset) * period / phases_per_tick.

    ``due(now)`` returns the phases that came due since the last call, in order, so a late
    callback catches up instead of skipping. A phase run more than ``late_fraction`` of a
    tick after it was due counts as ``missed`` (its neighbours may see it a tick late).
    Drive it from a timer several times faster than the phases (``poll_period``), so that
    timer jitter alone never makes a phase late.
    """

    POLLS_PER_PHASE = 4

    def __init__(self, start_ns: int, period_s: float, phases_per_tick: int = 2,
                 offset_phases: float = 0.0, late_fraction: float = 0.25) -> None:
        self.start_ns = start_ns
        self.period_s = period_s
        self.step_ns = period_s * 1e9 / phases_per_tick
        self.offset = offset_phases
        self.late_ns = late_fraction * period_s * 1e9
        self.next = 0
        self.missed = 0
        self.max_late_ms = 0.0

    @property
    def poll_period(self) -> float:
        """Seconds between timer polls that keep phases within a fraction of a phase."""
        return self.step_ns / 1e9 / self.POLLS_PER_PHASE

    @classmethod
    def from_control(cls, msg, phases_per_tick: int = 1, offset_phases: float = 0.0):
        """The clock a RunControl message fixes (start time and tick period)."""
        return cls(stamp_to_ns(msg.start_time), float(msg.tick_period), phases_per_tick,
                   offset_phases)

    def skip_to(self, now_ns: int) -> int:
        """Start at the phase due now (not phase 0): a restarted node; returns it."""
        k = math.floor((now_ns - self.start_ns) / self.step_ns - self.offset + 1e-9)
        self.next = max(self.next, k)
        if self.next % 2:  # start on a tick's publish phase
            self.next += 1
        self.skipped = self.next
        return self.next

    def due_ns(self, phase: int) -> float:
        return self.start_ns + (phase + self.offset) * self.step_ns

    def due(self, now_ns: int) -> range:
        k = math.floor((now_ns - self.start_ns) / self.step_ns - self.offset + 1e-9)
        if k < self.next:
            return range(0)
        first, self.next = self.next, k + 1
        late = now_ns - self.due_ns(first)
        self.max_late_ms = max(self.max_late_ms, late / 1e6)
        if late > self.late_ns:
            # phases first..k were due at due_ns(j); late ones are those before now - late_ns
            last_late = math.floor((now_ns - self.late_ns - self.start_ns) / self.step_ns
                                   - self.offset + 1e-9)
            self.missed += min(last_late, k) - first + 1
        return range(first, k + 1)


def flush_publishers(nodes: Sequence[Node], timeout_s: float = FLUSH_TIMEOUT_S) -> bool:
    """Wait until every reliable reader acknowledged what the nodes' publishers sent.

    Called before a node is destroyed: a recorder (or an agent) that fell behind under load
    still gets what this process published in its last ticks, instead of it vanishing with
    the writers. True if all were acknowledged within ``timeout_s`` (in all).
    """
    from rclpy.duration import Duration

    end = time.monotonic() + timeout_s
    ok = True
    for node in nodes:
        for pub in list(node.publishers):
            left = end - time.monotonic()
            try:
                ok = pub.wait_for_all_acked(Duration(nanoseconds=int(max(left, 0) * 1e9))) \
                    and ok
            except Exception:  # a context already shut down (Ctrl-C): nothing to wait for
                return False
    return ok


class _Watchdog(threading.Timer):
    """The exit watchdog's timer; cancelling it cancels its faulthandler backstop too."""

    def cancel(self) -> None:
        faulthandler.cancel_dump_traceback_later()
        super().cancel()


def _arm_backstop(seconds: float) -> None:
    """Dump the stacks to stderr and _exit(1) in ``seconds`` (see BACKSTOP_AFTER_S)."""
    try:
        faulthandler.dump_traceback_later(seconds, exit=True, file=sys.stderr)
    except (AttributeError, ValueError, OSError):  # a stderr without a file descriptor
        pass  # (pytest's capsys): the Python watchdog alone


def exit_watchdog(name: str, seconds: float = WATCHDOG_S,
                  backstop_after: float = BACKSTOP_AFTER_S) -> threading.Timer:
    """Leave the process (exit code 0) if shutting down takes longer than ``seconds``.

    Everything that matters is done before: the journal commits at every tick, the summary
    is printed. Measured once: a Fast DDS writer whose reader was SIGKILLed (the job source)
    kept an agent from exiting for more than 15 s after its last tick. If even the watchdog
    cannot run (the GIL held by a hang in C), faulthandler dumps the stacks and leaves with
    exit code 1 ``backstop_after`` seconds later (BACKSTOP_AFTER_S). ``cancel()`` stops both.
    """
    def leave() -> None:
        print(f'{name}: shutting down took more than {seconds:.0f} s; leaving', file=sys.stderr,
              flush=True)
        os._exit(0)
    _arm_backstop(seconds + backstop_after)
    timer = _Watchdog(seconds, leave)
    timer.daemon = True
    timer.start()
    return timer


def shut_down(name: str, nodes: Sequence[Node]) -> None:
    """The end of a node process: flush the publishers, destroy the nodes, shut rclpy down,
    under the exit watchdog (and its faulthandler backstop)."""
    watchdog = exit_watchdog(name)
    flush_publishers(nodes)
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()
    watchdog.cancel()


def run_node(name: str, build: Callable[[], NodeT], *,
             done: Callable[[NodeT], bool] | None = None,
             grace_s: Callable[[NodeT], float] = lambda node: 0.0,
             at_exit: Callable[[NodeT], Any] | None = None,
             args: list[str] | None = None) -> int:
    """The Jazzy main(): init, build, spin until done (or Ctrl-C), grace period, shut down.

    A ParameterError while building is one line on stderr and exit code 2.
    """
    rclpy.init(args=args)
    node: NodeT | None = None
    try:
        node = build()
        while rclpy.ok() and not (done is not None and done(node)):
            rclpy.spin_once(node, timeout_sec=0.05)
        end = time.monotonic() + grace_s(node)
        while rclpy.ok() and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        return 0
    except ParameterError as err:
        print(f'{name}: {err}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None and at_exit is not None:
            at_exit(node)
        shut_down(name, [node] if node is not None else [])

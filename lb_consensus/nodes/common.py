"""What the lb_consensus nodes share: the start-up parameters, the run clock, main()."""

from __future__ import annotations

import faulthandler
import math
import os
import sys
import threading
import time
from typing import Any, Callable, NamedTuple, Sequence, TypeVar

from builtin_interfaces.msg import Time
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, \
    SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter

from lb_consensus.core.scenario import Mode, MODES

__all__ = ['ParameterError', 'ParameterRecord', 'SIM_TIME_REFUSED', 'add_check', 'declare',
           'declare_scenario', 'mode_parameter', 'parameters_yaml', 'stamp_to_ns', 'ns_to_stamp',
           'RunClock', 'run_node', 'flush_publishers', 'exit_watchdog', 'shut_down']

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


_INT_MAX = 2**63 - 1
_SPECS = '_lb_parameter_specs'  # the node attribute: name -> _Spec of its lb parameters
_CHECKS = '_lb_parameter_checks'  # the node attribute: further checks (add_check)
SIM_TIME_REFUSED = ('parameter use_sim_time: true is not supported: lb_consensus runs on '
                    'wall time (tick t starts at the RunControl start_time + t * tick_period '
                    'on every host); leave use_sim_time false')


class _Spec(NamedTuple):
    """What a parameter may hold: its type, range and whether it may change while running."""

    kind: type
    lo: float | None
    hi: float | None
    open_lo: bool  # > lo rather than >= lo
    open_hi: bool  # < hi rather than <= hi
    read_only: bool

    def allowed(self) -> str:
        if self.kind is bool:
            return 'true or false'
        if self.kind is str:
            return 'a string'
        what = 'a finite number' if self.kind is float else 'an integer'
        parts = []
        if self.lo is not None:
            parts.append(f'{">" if self.open_lo else ">="} {self.lo:g}')
        if self.hi is not None:
            parts.append(f'{"<" if self.open_hi else "<="} {self.hi:g}')
        return what + (' ' + ' and '.join(parts) if parts else '')

    def check(self, name: str, value: Any) -> Any:
        """The value as the node uses it; ParameterError naming the name, value and range."""
        bad = ParameterError(f'parameter {name}: {value!r} is not {self.allowed()}')
        if self.kind in (str, bool):
            if not isinstance(value, self.kind):
                raise bad
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                (self.kind is int and not isinstance(value, int)) or not math.isfinite(value):
            raise bad
        if self.lo is not None and (value <= self.lo if self.open_lo else value < self.lo):
            raise bad
        if self.hi is not None and (value >= self.hi if self.open_hi else value > self.hi):
            raise bad
        return self.kind(value)

    def descriptor(self, text: str) -> ParameterDescriptor:
        """The ROS descriptor: the range (closed: ROS has no open ones; the check is exact)
        and read-only for a start-up parameter, so that a set reports why it cannot."""
        desc = ParameterDescriptor(description=text + ('' if self.read_only else
                                                      ' (may be changed while running)'),
                                   read_only=self.read_only,
                                   additional_constraints=self.allowed(),
                                   # a float also takes an integer (-p alpha:=1)
                                   dynamic_typing=self.kind is float and self.read_only)
        if self.kind is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(self.lo if self.lo is not None else -sys.float_info.max),
                to_value=float(self.hi if self.hi is not None else sys.float_info.max),
                step=0.0)]
        elif self.kind is int:
            desc.integer_range = [IntegerRange(
                from_value=int(self.lo if self.lo is not None else -_INT_MAX),
                to_value=int(self.hi if self.hi is not None else _INT_MAX), step=1)]
        return desc


def declare(node: Node, name: str, default, text: str, kind: type, *,
            minimum: float | None = None, maximum: float | None = None,
            positive: bool = False, below: float | None = None, read_only: bool = True):
    """Declare an lb parameter, read and check its value once; return it.

    Floats default to >= 0 (``positive``: > 0); ``minimum`` / ``maximum`` close the range,
    ``below`` is an open upper bound. The descriptor carries the range and, for a start-up
    parameter (``read_only``, the default), read_only: ``lb-param set`` (or ``ros2 param
    set``) then fails with the reason instead of reporting success and changing nothing. A
    parameter that may change while running (``read_only=False``) is checked again on every
    set (``parameters_callback``), and the node reads it where it uses it.
    """
    if kind is float and minimum is None:
        minimum = 0.0
    spec = _Spec(kind, minimum, below if below is not None else maximum,
                 positive and kind is float, below is not None, read_only)
    specs = node.__dict__.setdefault(_SPECS, {})
    if not specs:
        _install_checks(node)
    specs[name] = spec
    try:
        value = node.declare_parameter(name, default, spec.descriptor(text)).value
    except (InvalidParameterTypeException, InvalidParameterValueException):
        # the value given (-p, --params-file) is in the node's overrides
        given = getattr(node, '_parameter_overrides', {}).get(name)
        value = given.value if given is not None else default
        raise ParameterError(f'parameter {name}: {value!r} is not {spec.allowed()}') from None
    return spec.check(name, value)


def _install_checks(node: Node) -> None:
    """The node's set-parameters check: use_sim_time stays false, and a parameter that may
    change is checked like at start-up (type and range, with the reason on refusal)."""
    if node.get_parameter('use_sim_time').value:
        raise ParameterError(SIM_TIME_REFUSED)

    def check(params: list[Parameter]) -> SetParametersResult:
        specs = node.__dict__.get(_SPECS, {})
        for p in params:
            if p.name == 'use_sim_time' and p.value:
                return SetParametersResult(successful=False, reason=SIM_TIME_REFUSED)
            spec = specs.get(p.name)
            if spec is None or spec.read_only:
                continue
            try:
                spec.check(p.name, p.value)
            except ParameterError as err:
                return SetParametersResult(successful=False, reason=str(err))
        result = SetParametersResult(successful=True)
        for more in node.__dict__.get(_CHECKS, []):
            result = more(params)
            if not result.successful:
                break
        return result
    node.add_on_set_parameters_callback(check)


def add_check(node: Node, check: Callable[[list[Parameter]], SetParametersResult]) -> None:
    """A further set-parameters check of an lb node, run after the type and range checks;
    its result (and reason, also on success) is the set's (rclpy keeps only the last one)."""
    node.__dict__.setdefault(_CHECKS, []).append(check)


def parameters_yaml(nodes: Sequence[Node]) -> str:
    """The parameters in effect of ``nodes`` as a ROS 2 parameter file (one section each)."""
    import yaml

    doc = {}
    for node in nodes:
        values = {name: p.value for name, p in sorted(node._parameters.items())}
        doc[node.get_fully_qualified_name()] = {
            'ros__parameters': {k: (list(v) if isinstance(v, (tuple, list)) or
                                    hasattr(v, 'tolist') else v) for k, v in values.items()}}
    return yaml.safe_dump(doc, sort_keys=False)


class ParameterRecord:
    """Publishes the parameters in effect of a process's nodes on lb/parameters (transient
    local: the bag recorder gets them), now and after every change."""

    def __init__(self, publisher_node: Node, nodes: Sequence[Node] | None = None) -> None:
        from lb_consensus_msgs.msg import NodeParameters
        from lb_consensus.nodes import qos, topics

        self.node = publisher_node
        self.nodes = list(nodes) if nodes is not None else [publisher_node]
        self._msg = NodeParameters
        self._pub = publisher_node.create_publisher(NodeParameters, topics.PARAMETERS_TOPIC,
                                                    qos.PARAMETERS_QOS)
        for node in self.nodes:
            node.add_post_set_parameters_callback(lambda _params: self.publish())
        self.publish()

    def publish(self) -> None:
        msg = self._msg(node=self.node.get_fully_qualified_name(),
                        parameters_yaml=parameters_yaml(self.nodes))
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)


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
    """Phases of a run: phase k is due at start + (k + offset) * period / phases_per_tick,
    or, with ``offsets`` (in ticks, increasing, spanning less than a tick), phase
    k = t * len(offsets) + j at start + (t + offsets[j]) * period.

    ``due(now)`` returns the phases that came due since the last call, in order, so a late
    callback catches up instead of skipping. A phase run more than ``late_fraction`` of a
    tick after it was due counts as ``missed`` (its neighbours may see it a tick late).
    Drive it from a timer several times faster than the phases (``poll_period``), so that
    timer jitter alone never makes a phase late.
    """

    POLLS_PER_PHASE = 4

    def __init__(self, start_ns: int, period_s: float, phases_per_tick: int = 2,
                 offset_phases: float = 0.0, late_fraction: float = 0.25, *,
                 offsets: Sequence[float] | None = None) -> None:
        if offsets is None:
            offsets = [(j + offset_phases) / phases_per_tick for j in range(phases_per_tick)]
        if list(offsets) != sorted(offsets) or offsets[-1] - offsets[0] >= 1:
            raise ValueError(f'offsets {offsets!r}: expected increasing, spanning < 1 tick')
        self.start_ns = start_ns
        self.period_s = period_s
        self.offsets = tuple(float(o) for o in offsets)
        self.phases = len(self.offsets)
        self.late_ns = late_fraction * period_s * 1e9
        self.next = 0
        self.missed = 0
        self.max_late_ms = 0.0

    @property
    def poll_period(self) -> float:
        """Seconds between timer polls that keep phases within a fraction of a phase."""
        gaps = [b - a for a, b in zip(self.offsets, self.offsets[1:] + (self.offsets[0] + 1,))]
        return min(gaps) * self.period_s / self.POLLS_PER_PHASE

    @classmethod
    def from_control(cls, msg, phases_per_tick: int = 1, offset_phases: float = 0.0):
        """The clock a RunControl message fixes (start time and tick period)."""
        return cls(stamp_to_ns(msg.start_time), float(msg.tick_period), phases_per_tick,
                   offset_phases)

    def _last_due(self, now_ns: float) -> int:
        """The last phase due at ``now_ns`` (-1 before the first)."""
        first = self.offsets[0]
        x = (now_ns - self.start_ns) / (self.period_s * 1e9) - first + 1e-9
        t = math.floor(x)
        frac = x - t + first
        return t * self.phases + sum(1 for o in self.offsets if o <= frac) - 1

    def skip_to(self, now_ns: int) -> int:
        """Start at the phase due now (not phase 0): a restarted node; returns it."""
        self.next = max(self.next, self._last_due(now_ns))
        self.next += -self.next % self.phases  # start on a tick's first phase
        self.skipped = self.next
        return self.next

    def due_ns(self, phase: int) -> float:
        t, j = divmod(phase, self.phases)
        return self.start_ns + (t + self.offsets[j]) * self.period_s * 1e9

    def due(self, now_ns: int) -> range:
        k = self._last_due(now_ns)
        if k < self.next:
            return range(0)
        first, self.next = self.next, k + 1
        late = now_ns - self.due_ns(first)
        self.max_late_ms = max(self.max_late_ms, late / 1e6)
        if late > self.late_ns:
            # phases first..k were due at due_ns(j); late ones are those before now - late_ns
            last_late = self._last_due(now_ns - self.late_ns)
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
             args: list[str] | None = None,
             on_sigterm: Callable[[NodeT], Any] | None = None) -> int:
    """The Jazzy main(): init, build, spin until done (or Ctrl-C), grace period, shut down.

    A ParameterError while building is one line on stderr and exit code 2. With
    ``on_sigterm``, SIGTERM calls it (a planned shutdown the node carries out until ``done``)
    instead of stopping at once; a second SIGTERM stops at once.
    """
    import signal

    if on_sigterm is None:
        rclpy.init(args=args)
    else:
        from rclpy.signals import SignalHandlerOptions
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.SIGINT)
    node: NodeT | None = None
    try:
        node = built = build()
        if on_sigterm is not None:
            def planned(signum: int, frame: Any) -> None:
                signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
                on_sigterm(built)
            signal.signal(signal.SIGTERM, planned)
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

"""Workers: nodes that serve the ExecuteJob action of an agent and run its real jobs.

A worker serves ``lb/agent_<i>/execute`` (``topics.execute_action``). A goal carries jobs
(usually one); the worker runs them in order, publishes one feedback per job it ran and
returns one ``JobOutcome`` per job, in order, with its node name. Several goals run at once
(a ReentrantCallbackGroup on a MultiThreadedExecutor), up to ``max_goals``; a goal beyond it
is rejected. ``parallel`` of them run at once (default: all); the others wait, in the order
they came, for one to end, so a client may send the next goal before the last one ended
(prefetch: the worker never idles between goals). A cancel request stops the running job:
it and the jobs after it are CANCELLED and the goal ends CANCELED. SIGINT / SIGTERM stop the
running jobs (a command's process group is killed), end their goals ABORTED (those jobs
CANCELLED, reason 'worker stopping': the agent puts them back in its queue) and leave with
exit code 0.

Shipped workers (console scripts, ROS node executables):

* ``sleep_worker``: sleeps cost / speed seconds per job (the scenario's service, for real).
  Parameter ``speed`` (work units per second, > 0, default 1.0), the one that may be set
  while running (``lb-param set worker_0 speed 1.0``): jobs started after it use it.
* ``command_worker``: runs a command of its allow-list, without a shell. Payload: UTF-8
  JSON ``{"command": "echo", "args": ["a", "b"]}`` (args optional, strings). Parameters
  ``allowed`` (string array: the executables it may run, exactly as payloads name them,
  resolved on PATH at start; empty: it refuses everything) and ``timeout_s`` (> 0, default
  60: then the process group is killed, TIMED_OUT). Returns the exit code (-N: killed by
  signal N; -1: nothing ran), the output size (stdout + stderr; the output itself is
  discarded) and the stamps. A nonzero exit is FAILED; a command not on the list or a
  malformed payload is FAILED with a one-line reason and nothing runs. When the command
  ends, whatever it left running in its process group is killed.

Parameters of every worker (read once at start, read-only but the sleep worker's speed; a
bad one: one line, exit 2):
``agent_id`` (int >= 0: serves that agent's action) | ``max_goals`` (int >= 1, default 16)
| ``parallel`` (int >= 0, default 0: every accepted goal runs at once; k: at most k run, the
others wait).

``python -m lb_consensus.nodes.workers sleep_worker|command_worker [--ros-args ...]`` runs
one without the console scripts. See docs/workers.md (and how to write a worker).
"""

from __future__ import annotations

from collections import deque
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Sequence

from lb_consensus_msgs.action import ExecuteJob
from lb_consensus_msgs.msg import Job, JobOutcome
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rcl_interfaces.msg import ParameterDescriptor

from lb_consensus.nodes import topics
from lb_consensus.nodes.common import declare, ParameterError, ParameterRecord, shut_down

__all__ = ['Worker', 'SleepWorker', 'CommandWorker', 'parse_command', 'run_worker',
           'sleep_main', 'command_main', 'main']

STOP_S = 5.0  # at SIGINT / SIGTERM, how long the running goals get to end (kill included)
KILL_GRACE_S = 1.0  # a command's process group: SIGTERM, this long, then SIGKILL
POLL_S = 0.01  # how often a running command is checked (it ended? cancelled?)
_CANCEL_STATE_S = 1.0  # how long a cancelled goal waits for its CANCELING state


def _outcome(job: Job, status: int, reason: str = '', exit_code: int = -1,
             output_bytes: int = 0) -> JobOutcome:
    return JobOutcome(job_id=job.id, key=job.key, status=status, exit_code=exit_code,
                      reason=reason, output_bytes=output_bytes)


class Worker(Node):
    """The base of a worker: the action server, goals, cancels and stopping.

    A subclass declares its own parameters after ``super().__init__``, then calls
    ``serve()``, and implements ``run_job(job, stop)``: run one job and return its outcome
    (status, exit code, reason, output size; the base adds the id, key and stamps). ``stop``
    is set when the job must end now (a cancel, the worker stopping): return promptly, with
    status CANCELLED if the job did not complete.
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.agent_id: int = declare(self, 'agent_id', 0, 'the agent whose jobs this worker '
                                     'runs (it serves lb/agent_<i>/execute)', int, minimum=0)
        self.max_goals: int = declare(self, 'max_goals', 16, 'goals run at once (a goal '
                                      'beyond it is rejected)', int, minimum=1)
        parallel: int = declare(self, 'parallel', 0, 'goals run at once (0: every accepted '
                                'one; more wait for a free slot, in order)', int, minimum=0)
        self.parallel = parallel or self.max_goals
        self._lock = threading.Lock()
        self._goals = 0  # accepted and not yet ended
        self._running = 0  # goals running their jobs (at most parallel)
        self._turns: deque[threading.Event] = deque()  # goals waiting for a slot, in order
        self._stops: dict[bytes, threading.Event] = {}  # per goal: stop its running job
        self.stopping = False
        self.server: ActionServer | None = None

    def serve(self) -> None:
        """Start serving the action (after every parameter is read)."""
        self.server = ActionServer(
            self, ExecuteJob, topics.execute_action(self.agent_id),
            execute_callback=self._execute, goal_callback=self._goal,
            cancel_callback=self._cancel, callback_group=ReentrantCallbackGroup())
        ParameterRecord(self)
        self.get_logger().info(f'serving {topics.execute_action(self.agent_id)} '
                               f'({self.describe()})')

    def describe(self) -> str:
        """A few words on what this worker runs, for its start-up log line."""
        run = '' if self.parallel >= self.max_goals else f', {self.parallel} run at once'
        return f'up to {self.max_goals} goals{run}'

    def run_job(self, job: Job, stop: threading.Event) -> JobOutcome:
        raise NotImplementedError

    @property
    def idle(self) -> bool:
        """No goal accepted and not yet ended."""
        with self._lock:
            return self._goals == 0

    def stop(self) -> None:
        """Stop every running job; their goals end ABORTED. No more goals are accepted."""
        with self._lock:
            self.stopping = True
            for event in self._stops.values():
                event.set()

    # -- the action server's callbacks (executor threads) ----------------------------------

    def _goal(self, goal: ExecuteJob.Goal) -> GoalResponse:
        with self._lock:
            if self.stopping or self._goals >= self.max_goals:
                return GoalResponse.REJECT
            self._goals += 1
        return GoalResponse.ACCEPT

    def _stop_event(self, goal_handle) -> threading.Event:
        with self._lock:
            event = self._stops.setdefault(bytes(goal_handle.goal_id.uuid), threading.Event())
            if self.stopping:
                event.set()
            return event

    def _cancel(self, goal_handle) -> CancelResponse:
        self._stop_event(goal_handle).set()
        return CancelResponse.ACCEPT

    def _execute(self, goal_handle) -> ExecuteJob.Result:
        stop = self._stop_event(goal_handle)
        slot = self._take_slot(stop)
        try:
            outcomes = self._run_jobs(goal_handle, stop)
            self._end(goal_handle, stop.is_set() and
                      any(o.status == JobOutcome.CANCELLED for o in outcomes))
            return ExecuteJob.Result(worker=self.get_name(), outcomes=outcomes)
        finally:
            with self._lock:
                self._goals -= 1
                self._stops.pop(bytes(goal_handle.goal_id.uuid), None)
                if slot:
                    self._running -= 1
                    while self._turns and self._running < self.parallel:
                        self._running += 1
                        self._turns.popleft().set()  # the next waiting goal runs

    def _take_slot(self, stop: threading.Event) -> bool:
        """Wait (in arrival order) until fewer than ``parallel`` goals run; False if the goal
        was stopped first (its jobs are then CANCELLED without running)."""
        with self._lock:
            if self._running < self.parallel and not self._turns:
                self._running += 1
                return True
            turn = threading.Event()
            self._turns.append(turn)
        while not turn.wait(POLL_S):
            if stop.is_set():
                with self._lock:
                    if turn.is_set():  # given a slot just now: hand it on
                        return True
                    self._turns.remove(turn)
                return False
        return True

    def _run_jobs(self, goal_handle, stop: threading.Event) -> list[JobOutcome]:
        outcomes: list[JobOutcome] = []
        for job in goal_handle.request.jobs:
            if stop.is_set():
                why = 'worker stopping' if self._stopped_not_cancelled(goal_handle) \
                    else 'cancelled'
                outcomes.append(_outcome(job, JobOutcome.CANCELLED, f'{why} (not started)'))
                continue
            started = self.get_clock().now().to_msg()
            try:
                outcome = self.run_job(job, stop)
            except Exception as err:  # a worker's bug fails the job, not the goal
                outcome = _outcome(job, JobOutcome.FAILED, f'{type(err).__name__}: '
                                   f'{str(err).splitlines()[0] if str(err) else ""}')
            outcome.job_id, outcome.key = job.id, job.key
            outcome.started, outcome.finished = started, self.get_clock().now().to_msg()
            if outcome.status == JobOutcome.CANCELLED and not outcome.reason:
                outcome.reason = 'worker stopping' \
                    if self._stopped_not_cancelled(goal_handle) else 'cancelled'
            outcomes.append(outcome)
            goal_handle.publish_feedback(ExecuteJob.Feedback(outcome=outcome,
                                                             worker=self.get_name()))
        return outcomes

    def _stopped_not_cancelled(self, goal_handle) -> bool:
        return self.stopping and not goal_handle.is_cancel_requested

    def _end(self, goal_handle, interrupted: bool) -> None:
        """The goal's terminal state: SUCCEEDED if no job was stopped (the outcomes say how
        each went; also when a cancel came after the last job), else CANCELED after a
        cancel request, ABORTED when the worker stops."""
        if not interrupted:
            goal_handle.succeed()
            return
        # the cancel callback sets the event just before the server moves the goal to
        # CANCELING: wait for that state (a few microseconds) before CANCELED
        end = time.monotonic() + _CANCEL_STATE_S
        while not goal_handle.is_cancel_requested and not self.stopping and \
                time.monotonic() < end:
            time.sleep(0.001)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()


class SleepWorker(Worker):
    """Runs a job of cost c by sleeping c / speed seconds."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(kwargs.pop('node_name', 'sleep_worker'), **kwargs)
        self.speed: float = declare(self, 'speed', 1.0, 'work units per second (may be set '
                                    'while running: the jobs started after it use it)',
                                    float, positive=True, read_only=False)
        self.add_post_set_parameters_callback(self._speed_set)
        self.serve()

    def _speed_set(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name == 'speed':  # checked (> 0) by the node's set-parameters check
                self.speed = float(p.value)
                self.get_logger().info(f'speed {self.speed:g} work units per second from now')

    def describe(self) -> str:
        return f'sleeps cost / {self.speed:g} s; {super().describe()}'

    def run_job(self, job: Job, stop: threading.Event) -> JobOutcome:
        cost = job.complexity
        if not (math.isfinite(cost) and cost >= 0):
            return _outcome(job, JobOutcome.FAILED, f'bad cost: {cost!r}; expected a finite '
                            'number >= 0')
        if stop.wait(cost / self.speed):  # the speed when the job starts
            return _outcome(job, JobOutcome.CANCELLED, exit_code=0)
        return _outcome(job, JobOutcome.SUCCEEDED, exit_code=0)


def parse_command(payload: bytes, allowed: dict[str, str]) -> list[str]:
    """The argv to run for a command_worker payload (the executable resolved); ValueError
    with a one-line reason if the payload is malformed or its command is not allowed."""
    try:
        doc = json.loads(payload.decode('utf-8'))
    except (UnicodeDecodeError, ValueError) as err:
        raise ValueError(f'malformed payload: not UTF-8 JSON ({str(err).splitlines()[0]}); '
                         'expected {"command": NAME, "args": [STRING, ...]}') from None
    if not isinstance(doc, dict):
        raise ValueError(f'malformed payload: a JSON {type(doc).__name__}; expected an object '
                         '{"command": NAME, "args": [STRING, ...]}')
    extra = sorted(set(doc) - {'command', 'args'})
    if extra:
        raise ValueError(f'malformed payload: unknown field {extra[0]!r}; expected only '
                         'command and args')
    command, args = doc.get('command'), doc.get('args', [])
    if not isinstance(command, str) or not command:
        raise ValueError(f'malformed payload: command {command!r} is not a non-empty string')
    if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
        raise ValueError(f'malformed payload: args {args!r} is not a list of strings')
    if any('\0' in a for a in [command, *args]):
        raise ValueError('malformed payload: a NUL character in command or args')
    if command not in allowed:
        names = ', '.join(sorted(allowed)) or 'none'
        raise ValueError(f'command {command!r} is not allowed; allowed: {names}')
    return [allowed[command], *args]


class _Counter(threading.Thread):
    """Reads a pipe to its end, counting the bytes (and discarding them)."""

    def __init__(self, fd: int) -> None:
        super().__init__(daemon=True)
        self.fd = fd
        self.count = 0

    def run(self) -> None:
        with open(self.fd, 'rb', buffering=0) as pipe:
            while chunk := pipe.read(65536):
                self.count += len(chunk)


def _exited(pid: int) -> bool:
    """Whether the child ``pid`` has exited, without reaping it (its pid, which is its
    process group's id, stays taken until ``wait``: a group kill never hits another)."""
    info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    return info is not None


def _kill_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class CommandWorker(Worker):
    """Runs the command a payload names if it is on the allow-list, without a shell."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(kwargs.pop('node_name', 'command_worker'), **kwargs)
        self.allowed = self._allowed()
        self.timeout_s: float = declare(self, 'timeout_s', 60.0, 'seconds a command may run '
                                        '(then its process group is killed)', float,
                                        positive=True)
        self.serve()

    def _allowed(self) -> dict[str, str]:
        """The allow-list: each name as payloads give it -> its resolved path."""
        try:
            self.declare_parameter('allowed', Parameter.Type.STRING_ARRAY, ParameterDescriptor(
                description='the executables this worker may run, as payloads name them '
                '(resolved on PATH at start; empty: refuses everything)', read_only=True))
            param = self.get_parameter_or('allowed', Parameter('allowed', value=[]))
        except (InvalidParameterTypeException, InvalidParameterValueException):
            given = getattr(self, '_parameter_overrides', {}).get('allowed')
            raise ParameterError(f'parameter allowed: {getattr(given, "value", None)!r} is '
                                 'not a list of executables') from None
        names = list(param.value) if param.value is not None else []
        resolved = {}
        for name in names:
            path = shutil.which(name) if name else None
            if path is None:
                raise ParameterError(f'parameter allowed: {name!r} is not an executable '
                                     f'(not found on PATH); give names of executables')
            resolved[name] = os.path.abspath(path)
        return resolved

    def describe(self) -> str:
        names = ', '.join(sorted(self.allowed)) or 'nothing'
        return f'runs {names}; timeout {self.timeout_s:g} s; {super().describe()}'

    def run_job(self, job: Job, stop: threading.Event) -> JobOutcome:
        try:
            argv = parse_command(bytes(job.payload), self.allowed)
        except ValueError as err:
            return _outcome(job, JobOutcome.FAILED, str(err))
        read, write = os.pipe()
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=write, stderr=write,
                                    start_new_session=True)
        except (OSError, ValueError) as err:
            os.close(read)
            return _outcome(job, JobOutcome.FAILED, f'could not start {argv[0]}: {err}')
        finally:
            os.close(write)
        counter = _Counter(read)
        counter.start()
        status, reason = self._wait(proc, stop)
        code = proc.returncode
        counter.join(timeout=KILL_GRACE_S)
        if status == JobOutcome.SUCCEEDED and code != 0:
            status, reason = JobOutcome.FAILED, f'exit code {code}'
        return _outcome(job, status, reason, exit_code=code, output_bytes=counter.count)

    def _wait(self, proc: subprocess.Popen, stop: threading.Event) -> tuple[int, str]:
        """Wait for the command to end, or stop it (timeout, cancel); the status and reason.
        Whatever is left of its process group is killed, then it is reaped."""
        deadline = time.monotonic() + self.timeout_s
        status, reason = JobOutcome.SUCCEEDED, ''
        while not _exited(proc.pid):
            if stop.is_set() or time.monotonic() >= deadline:
                if not stop.is_set():
                    status = JobOutcome.TIMED_OUT
                    reason = f'timed out after {self.timeout_s:g} s; process group killed'
                else:
                    status = JobOutcome.CANCELLED
                _kill_group(proc.pid, signal.SIGTERM)
                end = time.monotonic() + KILL_GRACE_S
                while not _exited(proc.pid) and time.monotonic() < end:
                    time.sleep(POLL_S)
                break
            stop.wait(POLL_S)
        _kill_group(proc.pid, signal.SIGKILL)
        proc.wait()
        return status, reason


def run_worker(name: str, build: Callable[[], Worker], args: Sequence[str] | None = None) -> int:
    """A worker's main(): init, build, spin on a MultiThreadedExecutor until SIGINT or
    SIGTERM, stop the running goals (bounded by STOP_S), shut down.

    rclpy's own signal handlers are not installed: they shut the context down at once, and
    the aborted goals' results could not be sent. A ParameterError while building is one
    line on stderr and exit code 2.
    """
    rclpy.init(args=list(args) if args is not None else None,
               signal_handler_options=SignalHandlerOptions.NO)
    node: Worker | None = None
    stopped = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    try:
        node = build()
        executor = MultiThreadedExecutor(num_threads=node.max_goals + 2)
        executor.add_node(node)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: stopped.set())
        while rclpy.ok() and not stopped.is_set():
            executor.spin_once(timeout_sec=0.05)
        node.stop()
        end = time.monotonic() + STOP_S
        while rclpy.ok() and not node.idle and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(10):  # the results of the goals just ended go out from the executor
            executor.spin_once(timeout_sec=0.01)
        return 0
    except ParameterError as err:
        print(f'{name}: {err}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if node is not None:
            node.stop()
        shut_down(name, [node] if node is not None else [])


def sleep_main(args: Sequence[str] | None = None) -> int:
    return run_worker('sleep_worker', SleepWorker, args)


def command_main(args: Sequence[str] | None = None) -> int:
    return run_worker('command_worker', CommandWorker, args)


WORKERS = {'sleep_worker': sleep_main, 'command_worker': command_main}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lb_consensus.nodes.workers NAME [--ros-args ...]``: run worker NAME."""
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in WORKERS:
        got = repr(argv[1]) if len(argv) > 1 else 'nothing'
        print(f'workers: worker {got} is not one of {", ".join(WORKERS)}', file=sys.stderr)
        return 2
    return WORKERS[argv[1]]([argv[1], *argv[2:]])


if __name__ == '__main__':
    sys.exit(main())

"""The processes of a run and their command lines.

What lb-launch starts, and what lb-faults and lb-demo-exchange start through it (and a ROS
launch file would): the executables, one command line per process.
"""

from __future__ import annotations

from pathlib import Path
import os
import shutil
import sys
from typing import Any, Callable, NamedTuple, Sequence

from lb_consensus.core.scenario import Scenario

__all__ = ['LaunchError', 'Plan', 'Start', 'executable', 'namespace', 'parse_agents', 'plan',
           'shown']


class LaunchError(RuntimeError):
    """The run could not be started (one line for the user)."""


def _installed(name: str) -> Path | None:
    """``<prefix>/lib/lb_consensus/<name>`` of the lb_consensus the ament index knows (a
    sourced colcon install space: what ``ros2 run lb_consensus <name>`` starts)."""
    try:
        from ament_index_python.packages import get_package_prefix, PackageNotFoundError
    except ImportError:
        return None
    try:
        found = Path(get_package_prefix('lb_consensus')) / 'lib' / 'lb_consensus' / name
    except (PackageNotFoundError, ValueError, OSError):  # OSError: AMENT_PREFIX_PATH unset
        return None
    return found if os.access(found, os.X_OK) else None


def executable(name: str) -> str:
    """The executable ``name``: from the ament index (a colcon install space, as ``ros2 run``
    finds it), else the venv's console script next to this interpreter, else one on PATH."""
    installed = _installed(name)
    if installed is not None:
        return str(installed)
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise LaunchError(f'executable {name!r} not found in the ament index, next to '
                          f'{sys.executable} or on PATH; run `make setup` (or source '
                          'install/setup.bash)')
    return found


ALL_NODES = '/**'  # the parameter file's section every node reads
ALL_NAMESPACES = '/**'  # '/**/run_coordinator': that node, in any namespace


class Plan:
    """The processes of a run (name -> command line) and their parameters (file section ->
    name -> value: the run's ROS 2 parameter file)."""

    def __init__(self) -> None:
        self.commands: dict[str, list[str]] = {}
        self.parameters: dict[str, dict[str, Any]] = {}

    def add(self, name: str, cmd: list[str]) -> None:
        self.commands[name] = cmd

    def write_parameters(self, path: Path, title: str = '') -> Path:
        """The parameter file of the run (``--ros-args --params-file`` takes it)."""
        import yaml

        doc = {section: {'ros__parameters': values} for section, values in
               self.parameters.items()}
        head = (f'# {title}\n' if title else '') + (
            '# Every node reads the sections that match its name (/** matches all); a node\n'
            '# takes the parameters it declares and ignores the others.\n')
        path.write_text(head + yaml.safe_dump(doc, sort_keys=False))
        return path


def parse_agents(text: str, n: int) -> list[int]:
    """'3-5' or '0,2,4-5' -> the agent ids, each in 0..n-1 (LaunchError otherwise)."""
    ids: list[int] = []
    for part in text.split(','):
        lo, sep, hi = part.strip().partition('-')
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise LaunchError(f'--agents: {text!r} is not a list of agent ids like 0-2,5')
        ids.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    if not ids or len(set(ids)) != len(ids) or max(ids) >= n:
        raise LaunchError(f'--agents: {text!r} must name distinct agents of 0..{n - 1}')
    return sorted(ids)


def namespace(text: str) -> str:
    """'' or an absolute ROS namespace ('run_a' -> '/run_a'); LaunchError if not valid."""
    if not text.strip('/'):
        return ''
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    ns = '/' + text.strip('/')
    try:
        validate_namespace(ns)
    except InvalidNamespaceException as err:
        raise LaunchError(f'--namespace: {text!r} is not a ROS namespace: '
                          f'{str(err).splitlines()[0]}') from None
    return ns


def _ranges(ids: list[int]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for i in ids:
        if out and out[-1][1] == i - 1:
            out[-1] = (out[-1][0], i)
        else:
            out.append((i, i))
    return out


class Start(NamedTuple):
    """How the run starts: the run coordinator's parameters (see nodes/run_coordinator.py)."""

    ticks: int = 0  # 0: the scenario's
    discovery_timeout: float = 0.0  # 0: 20 + n / 20
    topology_managers: int = 1  # one per host
    readers_elsewhere: int = 0  # lb/control readers not started by this plan (a launcher's)


def plan(scenario: Scenario, config: Path, *, per_process: int, mode: str | None,
         bag: Path | None, tick_period: float, redistribution: bool = True,
         journal: Path | None = None, faults: tuple[float, float] = (0.0, 0.0),
         agents: list[int] | None = None, job_source: bool = True,
         start: Start | None = Start(), run_namespace: str = '',
         params_file: Path | None = None, user_params: Sequence[Path] = (),
         parameter_services: bool = True, executor: str = 'simulated',
         worker_concurrency: int = 1, productivity: str = 'configured',
         balancing: str = 'consensus', central: bool = False) -> Plan:
    """The command lines for every process of the run (of this host: ``agents``).

    ``start``: add the run coordinator that starts the run once all are discovered (None on
    a host that waits for another host's); ``run_namespace``: the whole run under it
    ('run_a' or '/run_a'; LaunchError if it is not a ROS namespace). The parameters go on
    the command lines (``-p``), or, with ``params_file``, into that ROS 2 parameter file
    (``Plan.write_parameters`` writes it; ``Plan.parameters`` is its content), followed by
    the ``user_params`` files, whose values win (rcl applies them in order).

    ``executor``: 'simulated' (the agents serve p_i per tick), 'action' (they dispatch to
    workers that the user starts, docs/workers.md) or 'sleep' (action, and a
    ``sleep_worker`` per agent, ``worker_<i>``, of speed p_i / tick_period: work units per
    second matching the agent's productivity, running ``worker_concurrency`` goals at once;
    the agents keep one more goal there, ``worker_prefetch``). ``productivity``: 'measured'
    has every agent estimate its p_i from its worker's completions (``productivity_source``).
    ``balancing``:
    every agent's 'consensus' (the protocol) or 'steal' (work stealing). ``central``: the
    baseline's ``central_dispatcher`` (``_central``) for the agents and their services.
    """
    ns = namespace(run_namespace)
    run: dict[str, Any] = {'scenario': str(config), 'summary': True, 'wait_for_start': True,
                           'tick_period': float(tick_period)}
    if not redistribution:
        run['redistribution'] = False
    if balancing != 'consensus':
        run['balancing'] = balancing
    if journal is not None:
        run['journal_dir'] = str(journal)
    run.update({k: float(v) for k, v in (('fault_drop', faults[0]),
                                          ('fault_duplicate', faults[1])) if v})
    if mode:
        run['mode'] = mode
    if executor != 'simulated':
        run['executor'] = 'action'
        run['worker_concurrency'] = int(worker_concurrency)
        if executor == 'sleep':  # its workers run C goals at once: one more waits there
            run['worker_prefetch'] = 1
        if productivity != 'configured':
            run['productivity_source'] = productivity
    p = Plan()
    p.parameters[ALL_NODES] = run
    if bag is not None:
        p.parameters[f'{ALL_NAMESPACES}/bag_recorder'] = {'bag': str(bag)}
    head = (['-r', f'__ns:={ns}'] if ns else [])

    def args(*taken: dict[str, Any], node_params: tuple[str, ...] = ()) -> list[str]:
        """The ROS arguments of a process: its namespace, then its parameters: the files,
        or ``-p`` for each of the ``taken`` parameters (those the node declares)."""
        if params_file is not None:
            files = [a for f in (params_file, *user_params) for a in ('--params-file', str(f))]
            return head + files + list(node_params)
        flat = {k: v for d in taken for k, v in d.items()}
        return head + [a for k, v in flat.items() for a in ('-p', f'{k}:={_value(v)}')] + \
            list(node_params)
    if central:
        _central(p, float(((start.ticks if start else 0) or scenario.ticks) * tick_period), args)
    else:
        _agents(p, scenario, agents, per_process, args, parameter_services)
        _services(p, run, journal, job_source, args)
    if bag is not None:
        p.add('bag_recorder', [executable('bag_recorder'), '--ros-args',
                               *args(p.parameters[f'{ALL_NAMESPACES}/bag_recorder'])])
    if start is not None and not central:
        _coordinator(p, start, bag is not None, args)
    if executor == 'sleep':  # after the coordinator: workers do not read lb/control
        _sleep_workers(p, scenario, agents, float(tick_period), int(worker_concurrency), head)
    return p


def _sleep_workers(p: Plan, scenario: Scenario, agents: list[int] | None, tick_period: float,
                   concurrency: int, head: list[str]) -> None:
    """A sleep_worker per agent (of this host), of speed p_i / tick period, running
    ``concurrency`` goals at once (the agents' prefetched one waits there)."""
    for i in (list(range(scenario.n)) if agents is None else agents):
        speed = float(scenario.agents.productivity[i]) / tick_period
        p.add(f'worker_{i}', [executable('sleep_worker'), '--ros-args', *head, '-r',
                              f'__node:=worker_{i}', '-p', f'agent_id:={i}', '-p',
                              f'speed:={speed!r}', '-p', f'max_goals:={max(concurrency, 16)}',
                              '-p', f'parallel:={concurrency}'])


def _coordinator(p: Plan, start: Start, recorder: bool,
                 args: Callable[..., list[str]]) -> None:
    """The run coordinator: it waits for every lb/control reader of the plan (one per agent
    process, the topology manager, the job source, the recorder) and the others."""
    coord: dict[str, Any] = {'control_readers': len(p.commands) + start.readers_elsewhere,
                             'topology_managers': start.topology_managers}
    if start.ticks:
        coord['ticks'] = start.ticks
    if recorder:
        coord['recorder'] = True
    if start.discovery_timeout:
        coord['discovery_timeout'] = float(start.discovery_timeout)
    p.parameters[f'{ALL_NAMESPACES}/run_coordinator'] = coord
    run = {k: v for k, v in p.parameters[ALL_NODES].items() if k not in (
        'wait_for_start', 'journal_dir')}
    p.add('run_coordinator', [executable('run_coordinator'), '--ros-args', *args(run, coord)])


def _services(p: Plan, run: dict[str, Any], journal: Path | None, job_source: bool,
              args: Callable[..., list[str]]) -> None:
    """The agents' topology manager and (``job_source``) job source."""
    common = {k: run[k] for k in ('scenario', 'summary')}
    p.add('topology_manager', [executable('topology_manager'), '--ros-args', *args(common)])
    if job_source:
        source = {'journal_dir': str(journal)} if journal is not None else {}
        p.add('job_source', [executable('job_source'), '--ros-args', *args(common, source)])


def _central(p: Plan, duration: float, args: Callable[..., list[str]]) -> None:
    """The central dispatcher (the benchmark's baseline: one queue, instead of the agents,
    the topology manager, the job source and the run coordinator) for the run's ticks,
    with the run's scenario, tick period and worker concurrency."""
    try:
        cmd = [executable('central_dispatcher')]
    except LaunchError:  # no console script (a venv installed before it): the module
        cmd = [sys.executable, '-m', 'lb_consensus.nodes.central_dispatcher']
    p.add('central_dispatcher', cmd + ['--ros-args', *args(
        p.parameters[ALL_NODES], node_params=('-p', f'duration:={duration!r}'))])


def _agents(p: Plan, scenario: Scenario, agents: list[int] | None, per_process: int,
            args: Callable[..., list[str]], parameter_services: bool) -> None:
    """The agents' processes: one per agent, or agent_host with ``per_process`` each."""
    ids = list(range(scenario.n)) if agents is None else agents
    if per_process <= 1:
        for i in ids:
            p.add(f'agent_{i}', [executable('load_agent'), '--ros-args', '-r',
                                 f'__node:=load_agent_{i}',
                                 *args(p.parameters[ALL_NODES],
                                      node_params=('-p', f'agent_id:={i}'))])
        return
    services = [] if parameter_services else ['--parameter-services', 'off']
    for first, last in _ranges(ids):
        for lo in range(first, last + 1, per_process):
            hi = min(lo + per_process - 1, last)
            p.add(f'agents_{lo}-{hi}', [executable('agent_host'), '--agents', f'{lo}-{hi}',
                                        '--executor', 'events', *services, '--ros-args',
                                        *args(p.parameters[ALL_NODES])])


def _value(v: Any) -> str:
    """A parameter value as ``-p name:=value`` takes it (YAML)."""
    if isinstance(v, bool):
        return 'true' if v else 'false'
    return repr(v) if isinstance(v, float) else str(v)


def shown(cmd: list[str]) -> str:
    exe = Path(cmd[0]).name
    return ' '.join(['ros2 run lb_consensus', exe] + cmd[1:])

"""The processes of a run and their command lines.

What lb-launch starts, and what lb-faults and lb-demo-exchange start through it (and a ROS
launch file would): the executables, one command line per process.
"""

from __future__ import annotations

from pathlib import Path
import os
import shutil
import sys
from typing import NamedTuple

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


class Plan:
    """The processes of a run: name -> command line."""

    def __init__(self) -> None:
        self.commands: dict[str, list[str]] = {}

    def add(self, name: str, cmd: list[str]) -> None:
        self.commands[name] = cmd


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
         start: Start | None = Start(), run_namespace: str = '') -> Plan:
    """The command lines for every process of the run (of this host: ``agents``).

    ``start``: add the run coordinator that starts the run once all are discovered (None on
    a host that waits for another host's); ``run_namespace``: the whole run under it
    ('run_a' or '/run_a'; LaunchError if it is not a ROS namespace).
    """
    ns = namespace(run_namespace)
    common = ['-p', f'scenario:={config}', '-p', 'summary:=true']
    if ns:
        common = ['-r', f'__ns:={ns}'] + common
    agent = common + ['-p', 'wait_for_start:=true', '-p', f'tick_period:={tick_period!r}']
    if journal is not None:
        agent += ['-p', f'journal_dir:={journal}']
    if faults[0]:
        agent += ['-p', f'fault_drop:={faults[0]!r}']
    if faults[1]:
        agent += ['-p', f'fault_duplicate:={faults[1]!r}']
    if mode:
        agent += ['-p', f'mode:={mode}']
    if not redistribution:
        agent += ['-p', 'redistribution:=false']
    p = Plan()
    ids = list(range(scenario.n)) if agents is None else agents
    if per_process <= 1:
        for i in ids:
            p.add(f'agent_{i}', [executable('load_agent'), '--ros-args', '-r',
                                 f'__node:=load_agent_{i}', '-p', f'agent_id:={i}', *agent])
    else:
        for first, last in _ranges(ids):
            for lo in range(first, last + 1, per_process):
                hi = min(lo + per_process - 1, last)
                p.add(f'agents_{lo}-{hi}', [executable('agent_host'), '--agents', f'{lo}-{hi}',
                                            '--executor', 'events', '--ros-args', *agent])
    p.add('topology_manager', [executable('topology_manager'), '--ros-args', *common])
    if job_source:
        source = common + (['-p', f'journal_dir:={journal}'] if journal is not None else [])
        p.add('job_source', [executable('job_source'), '--ros-args', *source])
    if bag is not None:
        recorder = ['-r', f'__ns:={ns}'] if ns else []
        p.add('bag_recorder', [executable('bag_recorder'), '--ros-args', *recorder,
                               '-p', f'bag:={bag}'])
    if start is not None:
        p.add('run_coordinator', _coordinator(p, common, start, mode=mode,
                                              tick_period=tick_period, recorder=bag is not None))
    return p


def _coordinator(p: Plan, common: list[str], start: Start, *, mode: str | None,
                 tick_period: float, recorder: bool) -> list[str]:
    """The run coordinator's command: it waits for every lb/control reader of the plan (one
    per agent process, the topology manager, the job source, the recorder) and the others."""
    readers = len(p.commands) + start.readers_elsewhere
    cmd = [executable('run_coordinator'), '--ros-args', *common,
           '-p', f'tick_period:={tick_period!r}', '-p', f'control_readers:={readers}',
           '-p', f'topology_managers:={start.topology_managers}']
    if start.ticks:
        cmd += ['-p', f'ticks:={start.ticks}']
    if mode:
        cmd += ['-p', f'mode:={mode}']
    if recorder:
        cmd += ['-p', 'recorder:=true']
    if start.discovery_timeout:
        cmd += ['-p', f'discovery_timeout:={start.discovery_timeout!r}']
    return cmd


def shown(cmd: list[str]) -> str:
    exe = Path(cmd[0]).name
    return ' '.join(['ros2 run lb_consensus', exe] + cmd[1:])

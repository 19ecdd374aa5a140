"""lb-launch: run a scenario over DDS, one OS process per agent, and record it.

``lb-launch CONFIG [--duration S] [--bag DIR] [--agents-per-process K] [--mode paper|jobs]
[--tick-period P] [--no-redistribution] [--restart]`` starts the agents (``load_agent``;
with K > 1, ``agent_host`` with K agents per process), the ``topology_manager``, the
``job_source`` and, with ``--bag``, the ``bag_recorder``, each with the command line
``ros2 run lb_consensus <exe> --ros-args ...`` would use (printed). With ``--restart`` every
agent journals its state (``journal_dir``) and one that dies is started again from it;
``--fault-drop`` / ``--fault-duplicate`` make the agents lose or double incoming transfers,
requests and acknowledgements. It waits until every agent hears its neighbours and the
recorder hears everyone, then publishes the RunControl
that fixes tick 0 half a second ahead: every node ticks at start + t * period on its own
clock. When the agents have done their ticks (or ``--duration`` is over, or on Ctrl-C) it
stops the rest, closes the bag, prints where it is and a table of the agents, and exits
non-zero if any child failed. Output (child logs, the agents' summaries) goes next to the
bag, or to runs/launch/<scenario> without one.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

from lb_consensus.scenario import load_scenario, Scenario, ScenarioError

__all__ = ['main', 'Plan', 'plan', 'executable']

DISCOVERY_MARGIN_S = 0.5  # tick 0 this long after everyone is discovered


class LaunchError(RuntimeError):
    """The run could not be started (one line for the user)."""


def executable(name: str) -> str:
    """The venv's console script ``name`` (next to this interpreter), else one on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise LaunchError(f'executable {name!r} not found next to {sys.executable}; '
                          'run `make setup`')
    return found


class Plan:
    """The processes of a run: name -> command line."""

    def __init__(self) -> None:
        self.commands: dict[str, list[str]] = {}

    def add(self, name: str, cmd: list[str]) -> None:
        self.commands[name] = cmd


def plan(scenario: Scenario, config: Path, *, per_process: int, mode: str | None,
         bag: Path | None, tick_period: float, redistribution: bool = True,
         journal: Path | None = None, faults: tuple[float, float] = (0.0, 0.0)) -> Plan:
    """The command lines for every process of the run."""
    common = ['-p', f'scenario:={config}', '-p', 'summary:=true']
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
    n = scenario.n
    if per_process <= 1:
        for i in range(n):
            p.add(f'agent_{i}', [executable('load_agent'), '--ros-args', '-r',
                                 f'__node:=load_agent_{i}', '-p', f'agent_id:={i}', *agent])
    else:
        for lo in range(0, n, per_process):
            hi = min(lo + per_process, n) - 1
            p.add(f'agents_{lo}-{hi}', [executable('agent_host'), '--agents', f'{lo}-{hi}',
                                        '--executor', 'events', '--ros-args', *agent])
    p.add('topology_manager', [executable('topology_manager'), '--ros-args', *common])
    p.add('job_source', [executable('job_source'), '--ros-args', *common])
    if bag is not None:
        p.add('bag_recorder', [executable('bag_recorder'), '--ros-args', '-p', f'bag:={bag}'])
    return p


def _shown(cmd: list[str]) -> str:
    exe = Path(cmd[0]).name
    return ' '.join(['ros2 run lb_consensus', exe] + cmd[1:])


def _stop(procs: dict[str, subprocess.Popen], names: list[str], timeout: float) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, until the named children are gone."""
    for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        alive = [k for k in names if procs[k].poll() is None]
        if not alive:
            return
        for k in alive:
            procs[k].send_signal(sig)
        end = time.monotonic() + wait
        while time.monotonic() < end and any(procs[k].poll() is None for k in alive):
            time.sleep(0.05)


def _recorder_hears_all(node) -> bool:
    """Whether the bag recorder subscribes to every lb topic that has a publisher."""
    for name, _ in node.get_topic_names_and_types():
        if not name.startswith('/lb/') or name == '/lb/control':
            continue
        if not node.count_publishers(name):
            continue
        subs = node.get_subscriptions_info_by_topic(name)
        if not any(info.node_name == 'bag_recorder' for info in subs):
            return False
    return True


def _wait_for_discovery(node, executor, scenario: Scenario, *, recorder: bool,
                        expected_control: int, timeout: float, procs) -> None:
    """Until every agent's load topic has its readers, and every node reads lb/control."""
    from lb_consensus import topics

    src, dst, _ = scenario.links.edge_arrays(scenario.n)
    readers = {i: 0 for i in range(scenario.n)}
    for s in src.tolist():
        readers[s] += 1
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
        failed = [k for k, p in procs.items() if p.poll() is not None and p.returncode != 0]
        if failed:
            raise LaunchError(f'{failed[0]} exited with code {procs[failed[0]].returncode} '
                              'before the start; see its log')
        if node.count_subscribers(topics.CONTROL_TOPIC) < expected_control:
            continue
        if not all(node.count_subscribers(topics.load_topic(i)) >= readers[i] + int(recorder)
                   for i in range(scenario.n)):
            continue
        if not recorder or _recorder_hears_all(node):
            return
    raise LaunchError(f'discovery did not complete within {timeout:.0f} s '
                      f'({node.count_subscribers(topics.CONTROL_TOPIC)} of {expected_control} '
                      'nodes hear lb/control)')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='lb-launch', description=__doc__.splitlines()[0])
    parser.add_argument('config', type=Path, help='scenario YAML file')
    parser.add_argument('--duration', type=float, help='seconds of ticking (default: the '
                        "scenario's ticks)")
    parser.add_argument('--bag', type=Path, help='record a rosbag2 (MCAP) bag into DIR')
    parser.add_argument('--agents-per-process', type=int, default=1, metavar='K')
    parser.add_argument('--mode', choices=('paper', 'jobs'), help="default: the scenario's")
    parser.add_argument('--tick-period', type=float, default=0.1, help='seconds per tick')
    parser.add_argument('--no-redistribution', action='store_true',
                        help='the baseline: agents serve only their own jobs')
    parser.add_argument('--restart', action='store_true',
                        help='journal every agent and restart one that crashes')
    parser.add_argument('--fault-drop', type=float, default=0.0, metavar='P',
                        help='agents drop each transfer, request and ack with probability P')
    parser.add_argument('--fault-duplicate', type=float, default=0.0, metavar='P',
                        help='agents send each of them twice with probability P')
    parser.add_argument('--discovery-timeout', type=float, default=None,
                        help='seconds to wait for discovery (default 20 + n / 20)')
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except (ScenarioError, LaunchError) as err:
        print(f'lb-launch: {err}', file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.config)
    if args.tick_period <= 0 or args.agents_per_process < 1:
        raise LaunchError('--tick-period must be > 0 and --agents-per-process >= 1')
    for flag, value in (('--fault-drop', args.fault_drop),
                        ('--fault-duplicate', args.fault_duplicate)):
        if not 0.0 <= value < 1.0:
            raise LaunchError(f'{flag}: {value} is not in [0, 1)')
    if args.duration is not None and args.duration <= 0:
        raise LaunchError(f'--duration: {args.duration} is not > 0')
    if args.bag is not None and args.bag.exists():
        raise LaunchError(f'--bag: {args.bag} exists already; give a new directory')
    ticks = scenario.ticks
    if args.duration is not None:
        ticks = max(1, int(args.duration / args.tick_period))
    config = args.config.resolve()
    bag = args.bag.resolve() if args.bag else None
    logs = (bag.parent / f'{bag.name}.logs') if bag else Path('runs/launch') / scenario.name
    logs.mkdir(parents=True, exist_ok=True)
    journal = (logs / 'journal').resolve() if args.restart else None
    if journal is not None and journal.exists():
        shutil.rmtree(journal)  # a new run: no agent resumes an older run's state
    p = plan(scenario, config, per_process=args.agents_per_process, mode=args.mode, bag=bag,
             tick_period=args.tick_period, redistribution=not args.no_redistribution,
             journal=journal, faults=(args.fault_drop, args.fault_duplicate))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'lb-launch: {scenario.name}: {scenario.n} agents, {ticks} ticks of '
          f'{args.tick_period:g} s, mode {args.mode or scenario.protocol.mode}, '
          f'ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}; logs in {logs}')
    for cmd in p.commands.values():
        print('  $ ' + _shown(cmd))
    procs: dict[str, subprocess.Popen] = {}
    outs = {}
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from lb_consensus import topics
    from lb_consensus_msgs.msg import RunControl
    from lb_consensus.nodes.common import ns_to_stamp
    from lb_consensus.nodes.qos import RUN_CONTROL_QOS

    context = Context()
    rclpy.init(context=context)
    node = Node('lb_launch', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    interrupted = False
    failed: list[str] = []
    restarts: dict[str, int] = {}
    t0 = time.monotonic()
    try:
        for name, cmd in p.commands.items():
            outs[name] = open(logs / f'{name}.log', 'w')
            procs[name] = subprocess.Popen(cmd, stdout=outs[name], stderr=subprocess.STDOUT,
                                           start_new_session=True)
        agents = [k for k in procs if k.startswith('agent')]
        # who reads lb/control: every agent, or the one host of each agent_host process
        hosts = len([k for k in procs if k.startswith('agents_')])
        expected = (hosts if hosts else scenario.n) + 2
        timeout = args.discovery_timeout or 20.0 + scenario.n / 20
        _wait_for_discovery(node, executor, scenario, recorder=bag is not None,
                            expected_control=expected, timeout=timeout, procs=procs)
        discovered = time.monotonic() - t0
        pub = node.create_publisher(RunControl, topics.CONTROL_TOPIC, RUN_CONTROL_QOS)
        start_ns = node.get_clock().now().nanoseconds + int(DISCOVERY_MARGIN_S * 1e9)
        msg = RunControl(start_time=ns_to_stamp(start_ns), tick_period=args.tick_period,
                         ticks=ticks, scenario_name=scenario.name,
                         scenario_yaml=scenario.source,
                         mode=args.mode or scenario.protocol.mode)
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
        print(f'lb-launch: all {len(procs)} processes discovered in {discovered:.1f} s; '
              f'tick 0 at +{DISCOVERY_MARGIN_S} s')
        end = time.monotonic() + DISCOVERY_MARGIN_S + ticks * args.tick_period + 15.0
        while time.monotonic() < end and any(procs[k].poll() is None for k in agents):
            executor.spin_once(timeout_sec=0.1)
            if args.restart:
                _restart_crashed(procs, agents, p, outs, restarts)
        late = [k for k in agents if procs[k].poll() is None]
        if late:
            failed += [f'{k}: still running after its ticks' for k in late]
    except KeyboardInterrupt:
        interrupted = True
        print('lb-launch: interrupted; stopping', file=sys.stderr)
    finally:
        rest = [k for k in procs if not k.startswith('agent')]
        _stop(procs, [k for k in procs if k.startswith('agent')], 5.0)
        _stop(procs, [k for k in rest if k != 'bag_recorder'], 5.0)
        if 'bag_recorder' in procs:
            time.sleep(0.5)  # the recorder takes the last messages in flight
            _stop(procs, ['bag_recorder'], 10.0)
        for f in outs.values():
            f.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    for name, count in restarts.items():
        print(f'lb-launch: {name} crashed and was restarted {count} time(s) from its journal')
    for name, proc in procs.items():
        if proc.returncode not in (0, -signal.SIGINT) and not interrupted:
            failed.append(f'{name}: exit code {proc.returncode} (log: {logs / (name + ".log")})')
    summaries = _summaries(logs, procs)
    (logs / 'summaries.json').write_text(json.dumps(summaries, indent=2))
    _print_table(summaries)
    if bag is not None:
        print(f'lb-launch: bag written to {bag}')
    for line in failed:
        print(f'lb-launch: FAILED {line}', file=sys.stderr)
    return 130 if interrupted else (1 if failed else 0)


def _restart_crashed(procs, agents, p: Plan, outs, restarts: dict[str, int]) -> None:
    """Start again, with the same command (and journal), every agent process that died."""
    for name in agents:
        code = procs[name].poll()
        if code is None or code == 0:
            continue
        restarts[name] = restarts.get(name, 0) + 1
        outs[name].write(f'\n--- lb-launch: exit code {code}; restart {restarts[name]} ---\n')
        outs[name].flush()
        print(f'lb-launch: {name} exited with code {code}; restarting it from its journal')
        procs[name] = subprocess.Popen(p.commands[name], stdout=outs[name],
                                       stderr=subprocess.STDOUT, start_new_session=True)


def _summaries(logs: Path, procs) -> list[dict]:
    out = []
    for name in procs:
        for line in (logs / f'{name}.log').read_text(errors='replace').splitlines():
            if line.startswith('{'):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
    return out


def _print_table(summaries: list[dict]) -> None:
    agents = sorted((s for s in summaries if 'agent' in s), key=lambda s: s['agent'])
    if not agents:
        return
    print(f'\n{"agent":>5} {"ticks":>6} {"queue":>10} {"sent":>7} {"received":>8} '
          f'{"pending":>7} {"late":>5} {"refused":>7}')
    for s in agents:
        c = s['counters']
        print(f'{s["agent"]:>5} {s["ticks_published"]:>6} {s["queue"]:>10.1f} '
              f'{c["jobs_sent"]:>7} {c["jobs_received"]:>8} {s["pending_jobs"]:>7} '
              f'{s["late_phases"]:>5} {c["measurements_refused"]:>7}')
    for s in summaries:
        if s.get('node'):
            print(f'{s["node"]}: ' + ', '.join(f'{k}={v}' for k, v in s.items()
                                                if k != 'node' and not isinstance(v, dict)))


if __name__ == '__main__':
    sys.exit(main())

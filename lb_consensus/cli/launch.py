"""lb-launch: run a scenario over DDS, one OS process per agent, and record it.

``lb-launch CONFIG [--duration S] [--bag DIR] [--agents-per-process K] [--mode paper|jobs]
[--tick-period P] [--no-redistribution] [--balancing consensus|steal] [--restart | --journal]
[--kill NAME@S] [--agents LO-HI [--hosts H | --secondary]] [--seed S] [--ledger]
[--replicas R [--parallel K]]``
starts the agents (``load_agent``; with K > 1, ``agent_host`` with K agents per process), the
``topology_manager``, the ``job_source`` and, with ``--bag``, the ``bag_recorder``, each with
the command line ``ros2 run lb_consensus <exe> --ros-args ...`` would use (printed).
``--balancing steal`` makes every agent balance by work stealing instead of the protocol
(jobs mode; docs/workers.md). With
``--restart`` every agent and the job source journal their state (``journal_dir``) and one
that dies is started again from it (``--journal``: journals, no restarts); ``--kill NAME@S``
SIGKILLs child NAME S seconds after tick 0 (a crash on purpose); ``--fault-drop`` /
``--fault-duplicate`` make the agents lose or double incoming transfers, requests and
acknowledgements; ``--productivity measured`` (with ``--executor action`` or ``sleep``) has
every agent use and publish the p_i measured from its worker's completions (docs/workers.md).
Several hosts: each runs
one launcher with its share of the agents (``--agents``) and its own topology manager (they
all draw the same links from the seed); the primary also runs the job source and starts the
run, the others (``--secondary``) wait for its RunControl. The ``run_coordinator`` it starts
(nodes/run_coordinator.py) waits until every agent hears its neighbours and the recorder
hears everyone, then publishes the RunControl that fixes tick 0 half a second ahead: every
node ticks at start + t * period on its own clock. ``--namespace NS`` puts the whole run
under NS. ``--central`` (with ``--executor sleep`` or ``action``) runs the benchmark's baseline
instead of the agents: the ``central_dispatcher`` (one queue, nodes/central_dispatcher.py) and
the workers, for the run's ticks, with no topology manager, job source or coordinator (and
no bag: ``--bag DIR`` only places the logs in DIR.logs).
``--seed S`` runs the scenario with the seed S instead of its own: lb-launch writes
the scenario with ``seed: S`` into the logs (``scenario.yaml``, the rest of the text as it
was) and every node reads that file, so the RunControl, and the bag, carry the seed the run
had. When the agents have done their ticks (or ``--duration`` is over, or on Ctrl-C or
SIGTERM) it stops the rest, closes the bag, prints where it is and a table of the agents,
and exits non-zero if any child failed. ``--ledger`` then reads the bag back and checks its
ledger (jobs mode: every job completed once, queued or in flight; analysis/ledger.py), at
the lowest CPU priority, prints it, writes it to ``ledger.json`` in the logs and exits 1 if
it does not balance. Output (child logs, the agents' summaries) goes next to the bag
(``DIR.logs``), or to runs/launch/<scenario> without one. ``--replicas R`` runs R
independent replicas with the seeds S, S + 1, ..., K at once, each in its own DDS domain
(cli/replicas.py).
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
import threading
import time
from typing import Any, Callable

from lb_consensus.core.scenario import load_scenario, Scenario
from lb_consensus.cli.errors import command, Parser
from lb_consensus.nodes.launch_plan import LaunchError, namespace, parse_agents, Plan, plan, \
    shown, Start

__all__ = ['main']

PROGRESS_EVERY_S = 5.0  # the progress line when stdout is not a terminal
# above this many agents, agent_host starts no parameter services (six per agent to discover)
MAX_PARAMETER_SERVICES = 64
# after the last tick, how long agents get to leave before they count as failed: their grace
# period (3 ticks + 0.5 s), the flush of their publishers (5 s) and the exit watchdog (10 s;
# its faulthandler backstop 15 s, nodes/common.py), with room for a busy machine
EXIT_MARGIN_S = 30.0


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


def _wait_exit(proc: subprocess.Popen, timeout: float) -> None:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass


@command('lb-launch')
def main(argv: list[str] | None = None) -> int:
    parser = options()
    args = parser.parse_args(argv)
    with _sigterm_interrupts():
        if args.replicas is not None or args.parallel is not None:
            from lb_consensus.cli import replicas

            replicas.check(args)
            scenario, ticks, _ = _check(args)
            return replicas.run(parser, args, scenario, ticks)
        return _run(args)


def options() -> Parser:
    """The parser of lb-launch's command line."""
    parser = Parser(prog='lb-launch', description=__doc__.splitlines()[0])
    parser.add_argument('config', type=Path, help='scenario YAML file')
    parser.add_argument('--duration', type=float, help='seconds of ticking (default: the '
                        "scenario's ticks)")
    parser.add_argument('--bag', type=Path, help='record a rosbag2 (MCAP) bag into DIR')
    parser.add_argument('--agents-per-process', type=int, default=1, metavar='K')
    parser.add_argument('--mode', choices=('paper', 'jobs'), help="default: the scenario's")
    parser.add_argument('--tick-period', type=float, default=0.1, help='seconds per tick')
    parser.add_argument('--executor', choices=('simulated', 'action', 'sleep'),
                        default='simulated', help="who runs the jobs: 'simulated' (p_i work "
                        "units per tick), 'action' (workers you start, docs/workers.md) or "
                        "'sleep' (a sleep_worker per agent, speed p_i / tick period); "
                        'real jobs: lb-submit')
    parser.add_argument('--worker-concurrency', type=int, default=1, metavar='C',
                        help='jobs each agent runs on its worker at once (executor action '
                        'or sleep)')
    parser.add_argument('--central', action='store_true',
                        help='the baseline: a central dispatcher (one queue, the next job '
                        'to the next free worker) instead of the agents; with --executor '
                        'sleep or action')
    parser.add_argument('--productivity', choices=('configured', 'measured'),
                        default='configured', help="the p_i agents use and publish: the "
                        "scenario's, or measured from their workers' completions (executor "
                        'action or sleep; docs/workers.md)')
    parser.add_argument('--no-redistribution', action='store_true',
                        help='the baseline: agents serve only their own jobs')
    parser.add_argument('--balancing', choices=('consensus', 'steal'), default='consensus',
                        help="'consensus' (the local voting protocol) or 'steal' (work "
                        'stealing: an agent about to idle pulls from its most loaded '
                        'neighbour; jobs mode)')
    parser.add_argument('--restart', action='store_true',
                        help='journal every agent and the job source; restart one that dies')
    parser.add_argument('--journal', action='store_true',
                        help='journal every agent and the job source (without restarting)')
    parser.add_argument('--kill', action='append', default=[], metavar='NAME@S',
                        help='SIGKILL child NAME (agent_2, agents_0-2, job_source, ...) S '
                        'seconds after tick 0; may repeat')
    parser.add_argument('--agents', metavar='LO-HI',
                        help="this host's agents (several hosts: one launcher per host)")
    parser.add_argument('--hosts', type=int, default=1, metavar='H',
                        help='hosts in the run (the primary waits for all their topology '
                        'managers)')
    parser.add_argument('--secondary', action='store_true',
                        help='not the primary host: no job source; wait for its start')
    parser.add_argument('--fault-drop', type=float, default=0.0, metavar='P',
                        help='agents drop each transfer, request and ack with probability P')
    parser.add_argument('--fault-duplicate', type=float, default=0.0, metavar='P',
                        help='agents send each of them twice with probability P')
    parser.add_argument('--namespace', default='', metavar='NS',
                        help='run every node under the ROS namespace NS (e.g. /run_a): '
                        'runs in different namespaces do not hear each other')
    parser.add_argument('--params-file', action='append', default=[], type=Path,
                        metavar='FILE', help='a ROS 2 parameter file for every node, applied '
                        'after the run\'s own (its values win); may repeat')
    parser.add_argument('--discovery-timeout', type=float, default=None,
                        help='seconds to wait for discovery (default 20 + n / 20)')
    parser.add_argument('--seed', type=int, metavar='S',
                        help="the run's seed instead of the scenario's (with --replicas: "
                        'replica k has S + k)')
    parser.add_argument('--workload-seed', type=int, metavar='W',
                        help='the seed of the jobs, arrivals and drawn productivities (default: '
                        "the scenario's workload_seed, else the run's seed); --replicas gives "
                        'every replica the same one')
    parser.add_argument('--ledger', action='store_true',
                        help="after the run, check the bag's ledger; exit 1 if it does not "
                        'balance')
    parser.add_argument('--replicas', type=int, metavar='R',
                        help='R independent runs (seeds S, S + 1, ...) into DIR/replica_KKK '
                        '(needs --bag DIR)')
    parser.add_argument('--parallel', type=int, metavar='K',
                        help='with --replicas: K replicas at once, each in its own DDS domain '
                        '(default: what the CPUs allow)')
    return parser


class _sigterm_interrupts:
    """SIGTERM stops the run as Ctrl-C does (KeyboardInterrupt: the children are stopped, the
    bag closed); a second SIGTERM while it stops is ignored. SIGINT stops it also when it was
    started with SIGINT ignored (a background job of a shell script: ``lb-launch ... &``
    there would not stop on SIGINT, nor would its children). The old handlers afterwards."""

    def __enter__(self) -> None:
        self.old = None
        self.old_int = None
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGTERM, _interrupt)
            if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
                self.old_int = signal.signal(signal.SIGINT, signal.default_int_handler)

    def __exit__(self, *exc: object) -> None:
        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)
        if self.old_int is not None:
            signal.signal(signal.SIGINT, self.old_int)


def _interrupt(signum: int, frame: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def _parse_kills(specs: list[str], names) -> list[tuple[float, str]]:
    out = []
    for spec in specs:
        name, sep, at = spec.rpartition('@')
        try:
            when = float(at)
        except ValueError:
            when = -1.0
        if not sep or name not in names or not when >= 0:
            raise LaunchError(f'--kill: {spec!r} is not NAME@SECONDS with NAME one of '
                              f'{", ".join(names)} and SECONDS >= 0')
        out.append((when, name))
    return sorted(out)


def _check(args: argparse.Namespace) -> tuple[Scenario, int, list[int] | None]:
    """The scenario, the ticks to run and this host's agents; LaunchError for a bad option."""
    scenario = load_scenario(args.config)
    if args.worker_concurrency < 1:
        raise LaunchError(f'--worker-concurrency: {args.worker_concurrency} is not allowed; '
                          'expected an integer >= 1')
    if args.productivity == 'measured' and args.executor == 'simulated':
        raise LaunchError("--productivity: 'measured' is not allowed with --executor "
                          "simulated; expected --executor action or sleep (workers to measure)")
    if args.tick_period <= 0 or args.agents_per_process < 1:
        raise LaunchError('--tick-period must be > 0 and --agents-per-process >= 1')
    for flag, value in (('--fault-drop', args.fault_drop),
                        ('--fault-duplicate', args.fault_duplicate)):
        if not 0.0 <= value < 1.0:
            raise LaunchError(f'{flag}: {value} is not in [0, 1)')
    if args.balancing == 'steal' and (args.mode or scenario.protocol.mode) != 'jobs':
        raise LaunchError("--balancing: 'steal' is not allowed in the paper mode; expected "
                          'the jobs mode (--mode jobs or the scenario\'s)')
    if args.duration is not None and args.duration <= 0:
        raise LaunchError(f'--duration: {args.duration} is not > 0')
    if args.seed is not None and args.seed < 0:
        raise LaunchError(f'--seed: {args.seed} is not an integer >= 0')
    if args.workload_seed is not None and args.workload_seed < 0:
        raise LaunchError(f'--workload-seed: {args.workload_seed} is not an integer >= 0')
    if args.ledger and args.bag is None:
        raise LaunchError('--ledger: needs --bag (it checks the bag)')
    for f in args.params_file:
        _check_params_file(f)
    if args.bag is not None and args.bag.exists():
        raise LaunchError(f'--bag: {args.bag} exists already; give a new directory')
    if args.hosts < 1 or (args.secondary and args.hosts != 1):
        raise LaunchError(f'--hosts: {args.hosts} must be >= 1, and only on the primary')
    if (args.secondary or args.hosts > 1) and not args.agents:
        raise LaunchError('--secondary and --hosts need --agents (this host\'s share)')
    if args.central:
        _check_central(args)
    share = parse_agents(args.agents, scenario.n) if args.agents else None
    args.namespace = namespace(args.namespace)
    ticks = scenario.ticks
    if args.duration is not None:
        ticks = max(1, int(args.duration / args.tick_period))
    return scenario, ticks, share


def _check_central(args: argparse.Namespace) -> None:
    """--central: workers to dispatch to, one host and process (lb-submit --wait measures;
    a --bag is not recorded, its DIR.logs has the logs)."""
    if args.executor == 'simulated':
        raise LaunchError("--central: --executor simulated is not allowed; expected sleep "
                          "(a sleep_worker per agent) or action (workers you start)")
    for flag, given in (('--journal', args.journal), ('--ledger', args.ledger),
                        ('--agents', bool(args.agents)), ('--secondary', args.secondary),
                        ('--hosts', args.hosts != 1), ('--replicas', args.replicas is not None),
                        ('--agents-per-process', args.agents_per_process != 1)):
        if given:
            raise LaunchError(f'--central: {flag} is not allowed with the central dispatcher '
                              '(one process; lb-submit --wait reports the results)')


def _check_params_file(path: Path) -> None:
    """A --params-file the nodes can read (rcl would stop every one of them otherwise)."""
    import yaml

    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise LaunchError(f'--params-file: {path}: {str(err).splitlines()[0]}') from None
    if not isinstance(doc, dict) or not all(
            isinstance(v, dict) and isinstance(v.get('ros__parameters'), dict)
            for v in doc.values()):
        raise LaunchError(f'--params-file: {path} is not a ROS 2 parameter file (NODE: '
                          'ros__parameters: {name: value})')


def seeded_text(text: str, seed: int, origin: str = '', workload_seed: int | None = None) -> str:
    """The scenario YAML ``text`` with its top-level ``seed:`` set to ``seed`` (and
    ``workload_seed:`` to ``workload_seed`` if given; the lines replaced, or added; the rest of
    the text as it was), or, should that not give the same document, the document dumped
    again."""
    import re

    import yaml

    head = f'# lb-launch --seed {seed}' + (f': {origin} with this seed\n' if origin else '\n')
    keys = {'seed': seed} if workload_seed is None else {'seed': seed,
                                                          'workload_seed': workload_seed}
    new = text
    for key, value in keys.items():
        line = f'{key}: {value}'
        new, count = re.subn(rf'^{key}[ \t]*:.*$', line, new, count=1, flags=re.M)
        if not count:
            new = new + ('' if new.endswith('\n') or not new else '\n') + line + '\n'
    old = yaml.safe_load(text)
    try:
        same = isinstance(old, dict) and yaml.safe_load(new) == {**old, **keys}
    except yaml.YAMLError:
        same = False
    return head + (new if same else yaml.safe_dump({**old, **keys}, sort_keys=False))


def _seeded(config: Path, scenario: Scenario, seed: int | None, logs: Path,
            workload_seed: int | None = None) -> tuple[Path, Scenario]:
    """The scenario file the nodes read and its scenario: with ``--seed`` (or
    ``--workload-seed``) another seed than the file's, ``logs/scenario.yaml``, the file with
    those seeds."""
    if (seed is None or seed == scenario.seed) and (
            workload_seed is None or workload_seed == scenario.workload_seed):
        return config, scenario
    derived = logs / 'scenario.yaml'
    derived.write_text(seeded_text(scenario.source, scenario.seed if seed is None else seed,
                                   str(config), workload_seed))
    return derived, load_scenario(derived)


def _run(args: argparse.Namespace) -> int:
    scenario, ticks, share = _check(args)
    bag = args.bag.resolve() if args.bag else None
    logs = (bag.parent / f'{bag.name}.logs') if bag else Path('runs/launch') / scenario.name
    logs.mkdir(parents=True, exist_ok=True)
    if args.central and bag is not None:
        print(f'lb-launch: --central: no bag is recorded (the dispatcher talks to the workers '
              f'only; its summary counts the messages); logs in {logs}')
        bag = None
    config, scenario = _seeded(args.config.resolve(), scenario, args.seed, logs,
                               args.workload_seed)
    journal = (logs / 'journal').resolve() if args.restart or args.journal else None
    if journal is not None and journal.exists():
        shutil.rmtree(journal)  # a new run: no agent resumes an older run's state
    p = plan(scenario, config, per_process=args.agents_per_process,
             mode=args.mode, bag=bag, tick_period=args.tick_period,
             redistribution=not args.no_redistribution, journal=journal,
             faults=(args.fault_drop, args.fault_duplicate), agents=share,
             job_source=not args.secondary, run_namespace=args.namespace,
             start=None if args.secondary else Start(
                 ticks=ticks, discovery_timeout=args.discovery_timeout or 0.0,
                 topology_managers=args.hosts,
                 # this launcher's own reader, and a topology manager per other host
                 readers_elsewhere=1 + args.hosts - 1),
             params_file=(logs / 'params.yaml').resolve(),
             user_params=[f.resolve() for f in args.params_file],
             parameter_services=scenario.n <= MAX_PARAMETER_SERVICES,
             executor=args.executor, worker_concurrency=args.worker_concurrency,
             productivity=args.productivity, balancing=args.balancing,
             central=args.central)
    p.write_parameters(logs / 'params.yaml', f'the parameters of the run {scenario.name}, '
                       f'written by lb-launch')
    kills = _parse_kills(args.kill, list(p.commands))
    role = ' (secondary)' if args.secondary else (f' (primary of {args.hosts} hosts)'
                                                  if args.hosts > 1 else '')
    mine = f', agents {args.agents} here' if share is not None else ''
    print(f'lb-launch: {scenario.name}: {scenario.n} agents{mine}{role}, {ticks} ticks of '
          f'{args.tick_period:g} s, mode {args.mode or scenario.protocol.mode}, seed '
          f'{scenario.seed}, ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}, discovery '
          f'range '
          f'{os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") or "SUBNET (unset)"}'
          f'{", namespace " + args.namespace if args.namespace else ""}; logs in {logs}')
    for cmd in p.commands.values():
        print('  $ ' + shown(cmd))
    (logs / 'commands.json').write_text(json.dumps(p.commands, indent=1))
    print(f'lb-launch: parameters in {logs / "params.yaml"}'
          + ''.join(f', then {f}' for f in args.params_file)
          + ('' if scenario.n <= MAX_PARAMETER_SERVICES or args.agents_per_process <= 1 else
             f'; no parameter services on the agents (more than {MAX_PARAMETER_SERVICES})'))
    run = _Launch(args, scenario, p, logs, bag is not None)
    try:
        run.start_processes()
        if args.central:
            run.supervise_central(ticks, kills)
        else:
            start_ns, ticks = run.start_run(ticks)
            run.supervise(start_ns, ticks, kills)
    except KeyboardInterrupt:
        run.interrupted = True
        print('lb-launch: interrupted; stopping', file=sys.stderr)
    finally:
        run.stop()
    code = run.report(journal, bag)
    if args.ledger and bag is not None and not run.interrupted:
        problem = _check_ledger(bag, logs)
        if problem:
            print(f'lb-launch: FAILED {problem}', file=sys.stderr)
            code = code or 1
    return code


def _check_ledger(bag: Path, logs: Path) -> str | None:
    """--ledger: the bag's ledger, read at the lowest CPU priority (other runs may go on),
    printed and written to ``logs/ledger.json``; what is wrong with it, or None."""
    from lb_consensus.analysis.ledger import ledger
    from lb_consensus.analysis.run import AnalysisError, load_run

    os.nice(19)
    try:
        led: dict[str, Any] = dict(ledger(load_run(bag)))
    except AnalysisError as err:
        led = {'kind': None, 'balanced': False, 'problems': [str(err).splitlines()[0]]}
    keep = ('kind', 'balanced', 'status', 'counts', 'bag_complete', 'problems', 'initial_work',
            'completed_work', 'queued_work', 'created_work')
    (logs / 'ledger.json').write_text(json.dumps({k: led[k] for k in keep if k in led},
                                                 indent=1))
    if led['kind'] == 'work':
        print(f'lb-launch: work ledger (paper mode, work is not conserved): initial '
              f'{led["initial_work"]:.1f}, completed {led["completed_work"]:.1f}, queued '
              f'{led["queued_work"]:.1f}, created {led["created_work"]:.1f} work units')
        return None
    if led['balanced']:
        st = led['status']
        print(f'lb-launch: ledger balanced: {st["arrived"]} jobs, {st["completed"]} completed, '
              f'{st["queued"]} queued, {st["in_flight"]} in flight')
        return None
    found = ', '.join(f'{k} {v}' for k, v in led.get('counts', {}).items() if v)
    first = led['problems'][0] if led['problems'] else ''
    return f'ledger does not balance ({found or "problems"}): {first} (ledger.json in {logs})'


class _Launch:
    """One run's processes, from their start to their exit codes."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario, p: Plan, logs: Path,
                 recorder: bool) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.args, self.scenario, self.plan, self.logs = args, scenario, p, logs
        self.recorder = recorder
        self.procs: dict[str, subprocess.Popen] = {}
        self.outs: dict[str, Any] = {}
        self.interrupted = False
        self.failed: list[str] = []
        self.restarts: dict[str, int] = {}
        self.killed: list[str] = []
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node('lb_launch', namespace=args.namespace or None, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.t0 = time.monotonic()
        self.tick_period = args.tick_period  # until the RunControl says

    @property
    def agents(self) -> list[str]:
        return [k for k in self.procs if k.startswith('agent') or k == 'central_dispatcher']

    def start_processes(self) -> None:
        for name, cmd in self.plan.commands.items():
            self.outs[name] = open(self.logs / f'{name}.log', 'w')
            self.procs[name] = subprocess.Popen(cmd, stdout=self.outs[name],
                                                stderr=subprocess.STDOUT,
                                                start_new_session=True)

    def start_run(self, ticks: int) -> tuple[int, int]:
        """Tick 0 (ns) and the ticks, from the RunControl of the run coordinator (started
        here on the primary host, on another host's launcher with --secondary)."""
        from lb_consensus_msgs.msg import RunControl
        from lb_consensus.nodes.qos import RUN_CONTROL_QOS

        timeout = self.args.discovery_timeout or 20.0 + self.scenario.n / 20
        start_ns, ticks, self.tick_period = _wait_for_start(
            self.node, self.executor, RunControl, RUN_CONTROL_QOS, timeout=timeout,
            procs=self.procs, logs=self.logs)
        who = 'the primary' if self.args.secondary else 'run_coordinator'
        print(f'lb-launch: {who} started the run after {time.monotonic() - self.t0:.1f} s; '
              f'tick 0 at {(start_ns - self.node.get_clock().now().nanoseconds) / 1e9:+.1f} s',
              flush=True)
        return start_ns, ticks

    def supervise(self, start_ns: int, ticks: int, kills: list[tuple[float, str]]) -> None:
        """Until the agents are done: the --kill schedule, restarts from the journals, and the
        progress line (tick t/T, the spread of the loads, jobs done, from /diagnostics)."""
        from lb_consensus.cli.live import LiveView, progress_line, ProgressPrinter

        args, procs, agents = self.args, self.procs, self.agents
        # restarted when they die (--restart): the journaled agents and job source, and the
        # workers (stateless: their lost jobs run again)
        durable = agents + [k for k in procs if k == 'job_source' or k.startswith('worker_')]
        now_ns = self.node.get_clock().now().nanoseconds
        start_mono = time.monotonic() + (start_ns - now_ns) / 1e9
        end = start_mono + ticks * self.tick_period + EXIT_MARGIN_S
        view = LiveView(self.node, args.namespace)
        printer = ProgressPrinter(sys.stdout, every_s=PROGRESS_EVERY_S)
        shown = 0.0
        try:
            while time.monotonic() < end and any(procs[k].poll() is None for k in agents):
                _spin_once(self.executor, self.context)
                if time.monotonic() - shown >= 0.5 and view.agents():
                    printer.update(progress_line(view.progress()))
                    shown = time.monotonic()
                self._kill_due(kills, start_mono, printer)
                if args.restart:
                    _restart_crashed(procs, durable, self.plan, self.outs, self.restarts,
                                     printer.message)
        finally:
            if view.agents():
                printer.update(progress_line(view.progress()))
            printer.finish()
            view.destroy()
        self.failed += [f'{k}: still running after its ticks' for k in agents
                        if procs[k].poll() is None]

    def supervise_central(self, ticks: int, kills: list[tuple[float, str]]) -> None:
        """--central: until the dispatcher is done (the run's ticks) or gone; --kill (from
        the start of the processes) and, with --restart, the workers restarted."""
        from lb_consensus.cli.live import ProgressPrinter

        start = time.monotonic()
        end = start + ticks * self.tick_period + EXIT_MARGIN_S
        workers = [k for k in self.procs if k.startswith('worker_')]
        printer = ProgressPrinter(sys.stdout, every_s=PROGRESS_EVERY_S)
        print(f'lb-launch: central_dispatcher and {len(workers)} workers started; the run '
              f'ends in {ticks * self.tick_period:g} s', flush=True)
        while time.monotonic() < end and self.procs['central_dispatcher'].poll() is None:
            _spin_once(self.executor, self.context)
            self._kill_due(kills, start, printer)
            if self.args.restart:
                _restart_crashed(self.procs, workers, self.plan, self.outs, self.restarts,
                                 printer.message)
        printer.finish()
        if self.procs['central_dispatcher'].poll() is None:
            self.failed.append('central_dispatcher: still running after its ticks')

    def _kill_due(self, kills: list[tuple[float, str]], start_mono: float, printer) -> None:
        """SIGKILL the children whose --kill time came."""
        while kills and time.monotonic() >= start_mono + kills[0][0]:
            when, name = kills.pop(0)
            if self.procs[name].poll() is None:
                self.procs[name].kill()
                self.killed.append(name)
                printer.message(f'lb-launch: --kill: SIGKILL {name} at +{when:g} s (tick '
                                f'{int(when / self.tick_period)})')

    def stop(self) -> None:
        """Agents first, then the rest; the recorder closes its bag by itself."""
        import rclpy

        procs = self.procs
        rest = [k for k in procs if not k.startswith('agent')]
        _stop(procs, self.agents, 5.0)
        _stop(procs, [k for k in rest if k != 'bag_recorder'], 5.0)
        if 'bag_recorder' in procs:
            # it closes the bag by itself once the run is over and the stream is quiet
            _wait_exit(procs['bag_recorder'], 0.5 if self.interrupted else 40.0)
            _stop(procs, ['bag_recorder'], 10.0)
        for f in self.outs.values():
            f.close()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def report(self, journal: Path | None, bag: Path | None) -> int:
        """Restarts, exit codes, the agents' table; the exit code of lb-launch."""
        for name, count in self.restarts.items():
            print(f'lb-launch: {name} crashed and was restarted {count} time(s) from its '
                  'journal')
        for name, proc in self.procs.items():
            if name in self.killed and name not in self.restarts:
                continue  # killed on purpose and not restarted
            if proc.returncode not in (0, -signal.SIGINT) and not self.interrupted:
                self.failed.append(f'{name}: exit code {proc.returncode} '
                                   f'(log: {self.logs / (name + ".log")})')
        summaries = _summaries(self.logs, self.procs)
        (self.logs / 'summaries.json').write_text(json.dumps(summaries, indent=2))
        _print_table(summaries)
        if journal is not None:
            print(f'lb-launch: journals in {journal}')
        if bag is not None:
            print(f'lb-launch: bag written to {bag}')
        for line in self.failed:
            print(f'lb-launch: FAILED {line}', file=sys.stderr)
        return 130 if self.interrupted else (1 if self.failed else 0)


def _wait_for_start(node, executor, kind, qos, *, timeout: float, procs,
                    logs: Path) -> tuple[int, int, float]:
    """The run's RunControl (its start time in ns, its ticks and tick period); LaunchError
    when a child exits first (with the last line of its log) or none comes."""
    from lb_consensus.nodes import topics
    from lb_consensus.nodes.common import stamp_to_ns

    got: list[Any] = []  # the RunControl messages
    sub = node.create_subscription(kind, topics.CONTROL_TOPIC, got.append, qos)
    deadline = time.monotonic() + timeout + 60.0
    try:
        while not got:
            if time.monotonic() > deadline:
                raise LaunchError(f'no RunControl within {timeout + 60:.0f} s')
            failed = [k for k, p in procs.items() if p.poll() is not None and p.returncode != 0]
            if failed:
                raise LaunchError(f'{failed[0]} exited with code {procs[failed[0]].returncode} '
                                  f'before the start: {_last_line(logs / (failed[0] + ".log"))}')
            _spin_once(executor, node.context)
    finally:
        node.destroy_subscription(sub)
    return stamp_to_ns(got[0].start_time), int(got[0].ticks), float(got[0].tick_period)


def _spin_once(executor: Any, context: Any) -> None:
    """One spin of the launcher's executor (0.1 s at most). Ctrl-C (SIGINT) is a
    KeyboardInterrupt also when rclpy's signal handler took it and shut the context down
    instead (which one runs depends on where the signal lands): the run stops either way."""
    from rclpy.executors import ExternalShutdownException

    if not context.ok():
        raise KeyboardInterrupt
    try:
        executor.spin_once(timeout_sec=0.1)
    except ExternalShutdownException:
        raise KeyboardInterrupt from None


def _last_line(log: Path) -> str:
    """The last non-empty line of a child's log (what it said before it left)."""
    try:
        lines = [s for s in log.read_text(errors='replace').splitlines() if s.strip()]
    except OSError:
        lines = []
    return lines[-1].strip() if lines else f'see {log}'


def _restart_crashed(procs, agents, p: Plan, outs, restarts: dict[str, int],
                     say: Callable[[str], None] = print) -> None:
    """Start again, with the same command (and journal), every agent process that died."""
    for name in agents:
        code = procs[name].poll()
        if code is None or code == 0:
            continue
        restarts[name] = restarts.get(name, 0) + 1
        outs[name].write(f'\n--- lb-launch: exit code {code}; restart {restarts[name]} ---\n')
        outs[name].flush()
        say(f'lb-launch: {name} exited with code {code}; restarting it' +
            ('' if name.startswith('worker_') else ' from its journal'))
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
    if agents:
        _print_agents(agents)
    for s in summaries:
        if s.get('node'):
            print(f'{s["node"]}: ' + ', '.join(f'{k}={v}' for k, v in s.items()
                                                if k != 'node' and not isinstance(v, dict)))


def _print_agents(agents: list[dict]) -> None:
    print(f'\n{"agent":>5} {"ticks":>6} {"queue":>10} {"sent":>7} {"received":>8} '
          f'{"pending":>7} {"late":>5} {"refused":>7}')
    for s in agents:
        c = s['counters']
        print(f'{s["agent"]:>5} {s["ticks_published"]:>6} {s["queue"]:>10.1f} '
              f'{c["jobs_sent"]:>7} {c["jobs_received"]:>8} {s["pending_jobs"]:>7} '
              f'{s["late_phases"]:>5} {c["measurements_refused"]:>7}')


if __name__ == '__main__':
    sys.exit(main())

"""LoadAgent: one agent of the network, a thin ROS 2 layer over ``agent_core.AgentCore``.

Every tick it publishes its LoadStamped, keeps the latest measurements of its in-neighbours
with their ticks, and a quarter of a tick later runs the local voting step of the core: in
the ``paper`` mode it changes its own queue (the fluid Nat_12), in the ``jobs`` mode it asks
neighbours for jobs (TransferRequest, sent at once). Half a tick in, it finishes
the tick: it moves whole jobs to neighbours (its pushes and the pulls it heard in this
tick; JobTransfer, exactly once with acknowledgements and retries), serves its queue and,
with a journal, commits before anything of the tick leaves. So the jobs a step moves are
in the loads reported for the next tick (agent_core's phases). It reports completed jobs
and observed link delays.

Parameters (read once at start-up and read-only; a bad value stops the node with one line;
``mode`` defaults to the scenario's):

scenario (path of a scenario YAML; then agent_id is all it needs) | agent_id (int) |
mode ('' = the scenario's, 'paper' or 'jobs') | tick_period (s) | ticks (0 = until stopped) |
wait_for_start (bool: tick 0 comes from the launcher's RunControl on lb/control; otherwise
the agent starts by itself once its neighbours are discovered, or after discovery_timeout) |
retry_ticks | summary (print one JSON line at exit) | balancing ('consensus': the local voting
flows; 'steal': work stealing, jobs mode: an agent about to idle pulls from its most loaded
in-neighbour, agent_core) | productivity_source ('configured': the scenario's p_i;
'measured': estimated from the worker's completions, executor action only,
core/productivity.py) | productivity_window (ticks, >= 1) | productivity_tolerance (a
factor >= 1: with measured p a neighbour's productivity within it of the scenario's).
Without a scenario file: neighbors (int[]), productivity, initial_queue, and the protocol's
alpha and weights describe a one-agent view (links always open, no noise or delay).
The /diagnostics thresholds diag_late_fraction, diag_latency_fraction, diag_max_retries and
diag_silence_ticks may be changed while running (nodes/diagnostics.py). The step size,
redistribution and fault probabilities change run-wide only, from a named tick: the
RunTuning messages of the run coordinator (lb/tuning).
"""

from __future__ import annotations

from collections import deque
import dataclasses
import functools
import json
import math
import sqlite3
import sys
import time
from typing import Any, Callable

from lb_consensus_msgs.msg import (ArrivalAck, Job, JobArrivals, JobsCompleted, JobTransfer,
                                   LinkDelay, LoadStamped, RunControl, RunTuning,
                                   TopologyUpdate, TransferAck, TransferRequest)
import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rcl_interfaces.msg import ParameterDescriptor

from lb_consensus.core import workload
from lb_consensus.core.agent_core import AgentConfig, AgentCore, BALANCING, EndedJob, \
    JobRecord, MeasurementRefused, TickActions, Tuning
from lb_consensus.core.journal import Journal, JournalError
from lb_consensus.core.productivity import SOURCES
from lb_consensus.core.realjobs import EXECUTORS
from lb_consensus.nodes.common import declare, mode_parameter, ns_to_stamp, ParameterError, \
    ParameterRecord, RunClock, run_node, stamp_to_ns
from lb_consensus.nodes.diagnostics import declare_thresholds, DiagnosticsPublisher
from lb_consensus.nodes.qos import CONTROL_QOS, LOAD_QOS, RUN_CONTROL_QOS, TUNING_QOS
from lb_consensus.nodes.tuning import describe_tuning, tuning_from_msg
from lb_consensus.core.scenario import load_scenario, Mode, parse_scenario, Scenario, ScenarioError
from lb_consensus.nodes import topics

__all__ = ['LoadAgent', 'ParameterError', 'main', 'jobs_from_msg', 'jobs_to_msg']



def jobs_to_msg(jobs) -> list[Job]:
    return [Job(id=j.id, complexity=j.complexity, arrival_stamp=ns_to_stamp(j.arrival_ns),
                arrival_tick=max(j.arrival_tick, 0), key=j.key, attempts=j.attempts,
                payload=j.payload) if j.key else
            Job(id=j.id, complexity=j.complexity, arrival_stamp=ns_to_stamp(j.arrival_ns),
                arrival_tick=max(j.arrival_tick, 0)) for j in jobs]


@functools.cache
def _warm_up() -> None:
    """Convert and serialize each message this agent sends once, before tick 0: the first
    JobTransfer of a process costs ~0.25 s (type support set-up), which would make the
    first tick's transfers land a tick late."""
    from rclpy.serialization import deserialize_message, serialize_message
    jobs = jobs_to_msg([JobRecord(0, 1.0, 0, 0)])
    for msg in (JobTransfer(jobs=jobs), JobArrivals(jobs=jobs), TransferAck(),
                TransferRequest(), JobsCompleted(job_ids=[1]), LinkDelay(), LoadStamped()):
        deserialize_message(serialize_message(msg), type(msg))


def jobs_from_msg(jobs: list[Job]) -> list[JobRecord]:
    return [JobRecord(int(j.id), float(j.complexity), stamp_to_ns(j.arrival_stamp),
                      int(j.arrival_tick), str(j.key), int(j.attempts), bytes(j.payload))
            if j.key else
            JobRecord(int(j.id), float(j.complexity), stamp_to_ns(j.arrival_stamp),
                      int(j.arrival_tick)) for j in jobs]


def initial_records(scenario: Scenario, agent_id: int) -> list[JobRecord]:
    """This agent's initial jobs, with the ids the simulator gives them."""
    init = workload.initial_jobs(scenario)
    sel = np.nonzero(init.agents == agent_id)[0]
    return [JobRecord(int(k), float(init.complexities[k]), 0, 0) for k in sel]


LATENCY_SAMPLES = 2000  # newest stamp-to-receipt latencies kept per link
# a tick's phases, in ticks from its start: publish the state, the step (pulls leave), the
# finish (transfers leave). The loads and the requests are small messages; the transfers of
# the finish get half a tick to be in the receivers' queues before they publish t + 1
PHASE_OFFSETS = (0.0, 0.25, 0.5)
PHASES = len(PHASE_OFFSETS)



class LoadAgent(Node):
    """One agent: publishes its load, hears its neighbours, runs the core's step per tick."""

    def __init__(self, *, shared: bool = False, **kwargs: Any) -> None:
        """``shared``: an ``agent_host`` drives this agent (one timer and one topology and
        control subscription per process, fanned out), so the node makes none of its own."""
        kwargs.setdefault('node_name', 'load_agent')
        super().__init__(**kwargs)
        self.shared = shared
        path, mode, retry, redistribution, journal_dir = self._read_parameters()
        cfg = self._make_core(path, mode, retry, redistribution)
        self._open_journal(journal_dir)
        self.tick = 0
        self.done = False
        self.clock: RunClock | None = None
        self.received: dict[int, int] = {j: 0 for j in cfg.in_links}
        # a bounded sample per link (the newest LATENCY_SAMPLES) for the summary
        self.latency_ms: dict[int, deque] = {}
        self._last_heard: dict[int, LoadStamped] = {}
        self.journal_error = ''  # why the last journal commit failed ('' when it did not)
        self.on_latency: Callable[[float, float], None] | None = None  # (time s, ms) heard
        self._heard_s: float | None = None  # when a neighbour's load last arrived (monotonic)
        self._started_s: float | None = None
        self._make_endpoints(cfg)
        self._created_ns = time.monotonic_ns()
        self._timer = None
        if not shared:
            self.create_subscription(TopologyUpdate, topics.TOPOLOGY_TOPIC, self._on_topology,
                                     CONTROL_QOS)
            self.create_subscription(RunControl, topics.CONTROL_TOPIC, self.on_control,
                                     RUN_CONTROL_QOS)
            self.create_subscription(RunTuning, topics.TUNING_TOPIC, self.on_tuning,
                                     TUNING_QOS)
            self._timer = self.create_timer(self._poll_period(), self.on_timer)
            self.diagnostics = DiagnosticsPublisher(self, [self], self.diag_period,
                                                    self.diag_window)
            self.parameter_record = ParameterRecord(self)

    def _read_parameters(self) -> tuple[str, Mode | None, int, bool, str]:
        """The start-up parameters (each checked once); returns those the core is built from.
        Where the scenario has a value (mode), it is the default: an explicit parameter
        overrides it, and the parameter shows the value in effect."""
        self.agent_id = self._param('agent_id', 0, 'this agent\'s id', int, minimum=0)
        path = self._param('scenario', '', 'scenario YAML file (empty: the parameters below)',
                           str)
        self.scenario = self._load_scenario(path)
        mode = mode_parameter(self._param(
            'mode', self.scenario.protocol.mode, "'paper' or 'jobs' (default: the "
            "scenario's; '' = the scenario's)", str))
        self.tick_period = self._param('tick_period', 0.1, 'seconds per tick (lb/control '
                                       'sets it when wait_for_start)', float, positive=True)
        self.max_ticks = self._param('ticks', 0, 'ticks to run, 0 = until stopped', int,
                                     minimum=0)
        self.wait_for_start = self._param('wait_for_start', False,
                                          'take tick 0 from the launcher (lb/control)', bool)
        self.discovery_timeout = self._param('discovery_timeout', 5.0,
                                             'seconds to wait for the neighbours', float)
        retry = self._param('retry_ticks', 3, 'ticks before an unacknowledged transfer is '
                            'sent again', int, minimum=1)
        self.print_summary = self._param('summary', False, 'print a JSON summary at exit', bool)
        redistribution = self._param('redistribution', True, 'apply the protocol (false: the '
                                     'baseline without redistribution); run-wide changes: '
                                     'lb-param tune', bool)
        self.balancing = self._param('balancing', 'consensus', "'consensus' (local voting) or "
                                     "'steal' (work stealing, jobs mode)", str)
        if self.balancing not in BALANCING:
            raise ParameterError(f'parameter balancing: {self.balancing!r} is not allowed; '
                                 "expected 'consensus' or 'steal'")
        journal_dir = self._param('journal_dir', '', 'directory of the durable journal '
                                  '(empty: none); a restarted agent resumes from it', str)
        # injected faults on the exactly-once messages it receives (no netem here)
        self.fault_drop = self._param('fault_drop', 0.0, 'probability to lose an incoming '
                                      'transfer, request, acknowledgement or arrival; '
                                      'run-wide changes: lb-param tune', float, below=1.0)
        self.fault_duplicate = self._param('fault_duplicate', 0.0, 'probability to take one '
                                           'twice; run-wide changes: lb-param tune', float,
                                           below=1.0)
        self.executor_kind = self._param(
            'executor', 'simulated', "who runs the jobs: 'simulated' (p_i work units per "
            "tick) or 'action' (a worker serving ExecuteJob, docs/workers.md)", str)
        if self.executor_kind not in EXECUTORS:
            raise ParameterError(f'parameter executor: {self.executor_kind!r} is not allowed; '
                                 "expected 'simulated' or 'action'")
        self.max_attempts = self._param('max_attempts', 3, 'executions of a real job before '
                                        'it fails (lost workers)', int, minimum=1)
        self._productivity_parameters()
        self.drain_timeout = self._param('drain_timeout', 30.0, 'seconds a planned shutdown '
                                         '(SIGTERM) waits for its hand-off to be '
                                         'acknowledged and its running jobs to end', float,
                                         positive=True)
        self.diag_period, self.diag_window = declare_thresholds(self)
        self._fault_rng = np.random.default_rng([self.agent_id, 4242])
        self.faults = {'dropped': 0, 'duplicated': 0}
        return path, mode, retry, redistribution, journal_dir

    def _productivity_parameters(self) -> None:
        """Where p_i comes from (core.productivity): the scenario's, or measured from the
        worker's completions (executor action only)."""
        self.productivity_source = self._param(
            'productivity_source', 'configured', "p_i used and published: 'configured' (the "
            "scenario's) or 'measured' (from the worker's completions; executor action)", str)
        if self.productivity_source not in SOURCES:
            raise ParameterError(f'parameter productivity_source: {self.productivity_source!r} '
                                 "is not allowed; expected 'configured' or 'measured'")
        if self.productivity_source == 'measured' and self.executor_kind != 'action':
            raise ParameterError("parameter productivity_source: 'measured' is not allowed "
                                 f"with executor {self.executor_kind!r}; expected executor "
                                 "'action' (a worker to measure)")
        self.productivity_window = self._param(
            'productivity_window', 20, 'ticks of completions the measured p_i averages over',
            int, minimum=1)
        self.productivity_tolerance = self._param(
            'productivity_tolerance', 4.0, "measured p: a neighbour's productivity is accepted "
            "within this factor of the scenario's (and the own estimate clamped so)", float,
            minimum=1.0)

    def _load_scenario(self, path: str) -> Scenario:
        try:
            return load_scenario(path) if path else self._scenario_from_parameters()
        except ScenarioError as err:
            raise ParameterError(str(err)) from None

    def _make_core(self, path: str, mode: Mode | None, retry: int,
                   redistribution: bool) -> AgentConfig:
        """The AgentCore the scenario (a file, or the one-agent parameters) gives."""
        try:
            cfg = AgentConfig.from_scenario(self.scenario, self.agent_id, mode=mode,
                                            retry_ticks=retry, redistribution=redistribution)
            if not path:  # a one-agent view: the neighbours' productivities are not known
                cfg = dataclasses.replace(cfg, productivities=())
            cfg = dataclasses.replace(cfg, executor=self.executor_kind,
                                      max_attempts=self.max_attempts, balancing=self.balancing,
                                      productivity_source=self.productivity_source,
                                      productivity_window=self.productivity_window,
                                      productivity_tolerance=self.productivity_tolerance,
                                      tick_period=self.tick_period)
        except ScenarioError as err:
            raise ParameterError(str(err)) from None
        self.mode = cfg.mode
        if cfg.balancing == 'steal' and cfg.mode != 'jobs':
            raise ParameterError("parameter balancing: 'steal' is not allowed in the "
                                 f"{cfg.mode!r} mode; expected the jobs mode")
        self.core = AgentCore(cfg, initial_jobs=initial_records(self.scenario, self.agent_id)
                              if cfg.mode == 'jobs' else [],
                              initial_queue=self.scenario.agents.initial_queue[self.agent_id])
        self.core.faults.update(fault_drop=self.fault_drop, fault_duplicate=self.fault_duplicate)
        self._all_links_open = not path  # a parameter-only agent hears its neighbours always
        return cfg

    def _open_journal(self, journal_dir: str) -> None:
        """The durable journal (with ``journal_dir``), and the state it restores."""
        # durability: with a journal, acknowledgements and everything a tick produced leave
        # only after the tick's snapshot is committed (see lb_consensus/core/journal.py)
        self.journal = None
        self.restored_tick: int | None = None
        self._held: list[tuple[Any, Any]] = []  # (publisher, message) waiting for a commit
        if journal_dir:
            try:
                self.journal = Journal(journal_dir, self.agent_id)
                last = self.journal.load()
                if last is not None:
                    self.restored_tick, snap = last
                    self.core.restore(snap)
                    # the completions of the last committed tick may not have left: again
                    self._outbox = snap.get('outbox')
            except (JournalError, ValueError) as err:
                raise ParameterError(f'parameter journal_dir: {err}') from None
            if self.restored_tick is not None:
                self.get_logger().info(
                    f'restored from {self.journal.path} at tick {self.restored_tick}: '
                    f'{len(self.core.queue)} jobs queued, {self.core.pending_count} transfers '
                    'pending')

    def _make_endpoints(self, cfg: AgentConfig) -> None:
        """The publishers and subscriptions this run uses (discovery grows with their number)."""
        i = self.agent_id
        _warm_up()
        self._pub_load = self.create_publisher(LoadStamped, topics.load_topic(i), LOAD_QOS)
        self._pub_delay = self.create_publisher(LinkDelay, topics.delay_topic(i), LOAD_QOS)
        jobs = cfg.mode == 'jobs'
        arrivals = self.scenario.arrivals.kind != 'none'
        # only the endpoints this run uses: discovery cost grows with their number
        # completions are part of the job ledger: kept like transfers (CONTROL_QOS), so a
        # recorder that matches a restarted agent late still gets them
        self._pub_done = self.create_publisher(JobsCompleted, topics.completed_topic(i),
                                               CONTROL_QOS) if jobs else None
        self._pub_arrival_ack = self.create_publisher(
            ArrivalAck, topics.ARRIVAL_ACK_TOPIC, CONTROL_QOS) if arrivals else None
        self._pubs: dict[tuple[type, str], Any] = {}
        self._load_subs: dict[int, Any] = {}
        if self.scenario.links.kind == 'ring_random':
            n = self.scenario.n
            # the ring is E_max's fixed part; random extra links subscribe while open
            self._ring = {(i - 1) % n, (i + 1) % n}
        else:
            self._ring = set(cfg.in_links)
        # in an agent_host, ring_random loads come from the host's router (one subscription
        # per agent's load topic for the process: agent_host.LoadRouter)
        self.routed_loads = self.shared and self.scenario.links.kind == 'ring_random'
        for j in sorted(self._ring) if not self.routed_loads else ():
            self._subscribe_load(j)
        if jobs:
            self.create_subscription(JobTransfer, topics.transfer_topic(i),
                                     self._faulty(self._on_transfer), CONTROL_QOS)
            self.create_subscription(TransferAck, topics.transfer_ack_topic(i),
                                     self._faulty(self._on_ack), CONTROL_QOS)
            self.create_subscription(TransferRequest, topics.request_topic(i),
                                     self._faulty(self._on_request), CONTROL_QOS)
        self.real = None
        if jobs:
            from lb_consensus.nodes.real_jobs import RealJobs
            self.real = RealJobs(self)
        if arrivals:
            self.create_subscription(JobArrivals, topics.arrivals_topic(i),
                                     self._faulty(self._on_arrivals), CONTROL_QOS)
        if jobs and self.scenario.links.kind == 'list':
            # every publisher before tick 0, so that a recorder (and the receivers) match
            # them before the first transfer: nothing sent is missing from a bag
            for j in sorted(set(cfg.in_links) | set(cfg.out_links)):
                self._publisher(JobTransfer, topics.transfer_topic(j))
                self._publisher(TransferAck, topics.transfer_ack_topic(j))
            for j in cfg.in_links:
                self._publisher(TransferRequest, topics.request_topic(j))

    # -- parameters -------------------------------------------------------------------------

    def _param(self, name: str, default, text: str, kind: type, **checks):
        return declare(self, name, default, text, kind, **checks)

    def _scenario_from_parameters(self) -> Scenario:
        self.declare_parameter('neighbors', Parameter.Type.INTEGER_ARRAY, ParameterDescriptor(
            description='ids of the agents this agent hears (no scenario file)'))
        param = self.get_parameter_or('neighbors', Parameter('neighbors', value=[]))
        neighbors = list(param.value) if param.value is not None else []
        if any(not isinstance(j, int) or j < 0 for j in neighbors):
            raise ParameterError(f'parameter neighbors: {neighbors!r} is not a list of agent '
                                 'ids >= 0')
        if self.agent_id in neighbors:
            raise ParameterError(f'parameter neighbors: {neighbors!r} contains the agent '
                                 f'itself ({self.agent_id})')
        if len(set(neighbors)) != len(neighbors):
            raise ParameterError(f'parameter neighbors: {neighbors!r} repeats an agent')
        p = self._param('productivity', 1.0, 'work units served per tick', float,
                        positive=True)
        q0 = self._param('initial_queue', 0.0, 'work units queued at start', float)
        alpha = self._param('alpha', 0.1, 'step size', float, positive=True)
        weights = self._param('weights', 'paper', 'weight rule: paper, unit, harmonic', str)
        n = max([self.agent_id, *neighbors]) + 1
        prod = [1.0] * n
        prod[self.agent_id] = p
        queues = [0.0] * n
        queues[self.agent_id] = q0
        edges = [[j, self.agent_id] for j in neighbors] or [[self.agent_id, (self.agent_id + 1)
                                                            % max(n, 2)]]
        if n < 2:
            prod.append(1.0)
            queues.append(0.0)
        return parse_scenario({
            'name': f'agent_{self.agent_id}',
            'agents': {'productivity': prod, 'initial_queue': queues},
            'links': {'kind': 'list', 'edges': edges},
            'protocol': {'weights': weights, 'step': alpha},
            'ticks': 1})

    # -- links ------------------------------------------------------------------------------

    def _subscribe_load(self, j: int) -> None:
        if j not in self._load_subs:
            self._load_subs[j] = self.create_subscription(
                LoadStamped, topics.load_topic(j), functools.partial(self._on_load, j), LOAD_QOS)

    def _publisher(self, kind: type, topic: str):
        key = (kind, topic)
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.create_publisher(kind, topic, CONTROL_QOS)
        return pub

    # -- callbacks --------------------------------------------------------------------------

    def _on_load(self, j: int, msg: LoadStamped) -> None:
        try:
            self.core.on_load(j, int(msg.agent_id), int(msg.tick), float(msg.queue_length),
                              float(msg.productivity), stamp_to_ns(msg.header.stamp))
        except MeasurementRefused as err:
            self.get_logger().warning(f'measurement dropped: {err}', throttle_duration_sec=5.0)
            return
        now_ns = self.get_clock().now().nanoseconds
        self.received[j] = self.received.get(j, 0) + 1
        lat = self.latency_ms.get(j)
        if lat is None:
            lat = self.latency_ms[j] = deque(maxlen=LATENCY_SAMPLES)
        ms = (now_ns - stamp_to_ns(msg.header.stamp)) / 1e6
        lat.append(ms)
        self._last_heard[j] = msg
        self._heard_s = time.monotonic()
        if self.on_latency is not None:
            self.on_latency(self._heard_s, ms)

    def ticks_since_heard(self, now_s: float) -> float | None:
        """Ticks since a neighbour's load last arrived (since the start if none did yet);
        None before the start or without in-neighbours."""
        if self._started_s is None or not self._load_subs or now_s < self._started_s:
            return None
        last = self._heard_s if self._heard_s is not None else self._started_s
        return max(now_s - max(last, self._started_s), 0.0) / self.tick_period

    def _on_topology(self, msg: TopologyUpdate) -> None:
        src = np.asarray(msg.source_agents, dtype=np.int64)
        dst = np.asarray(msg.target_agents, dtype=np.int64)
        self.on_open_links(int(msg.tick), src[dst == self.agent_id].tolist())

    def on_open_links(self, tick: int, sources: list[int]) -> None:
        """The agents this agent hears in ``tick`` (from a TopologyUpdate)."""
        self.core.on_open_links(tick, sources)
        if self.scenario.links.kind == 'ring_random' and not self.routed_loads:
            # random extra links: subscribe while open (transient local: the latest load
            # arrives at once), drop the subscription when the link closes
            opened = set(sources)
            for j in opened - set(self._load_subs):
                self._subscribe_load(j)
            for j in set(self._load_subs) - opened - self._ring:
                self.destroy_subscription(self._load_subs.pop(j))

    def _poll_period(self) -> float:
        return RunClock(0, self.tick_period, offsets=PHASE_OFFSETS).poll_period

    def on_control(self, msg: RunControl) -> None:
        """The launcher's RunControl: the start of tick 0, the period and the ticks."""
        if not self.wait_for_start or self.clock is not None:
            return
        self.tick_period = float(msg.tick_period) or self.tick_period
        self.core.cfg = dataclasses.replace(self.core.cfg, tick_period=self.tick_period)
        if msg.ticks:
            self.max_ticks = int(msg.ticks)
        self.clock = RunClock(stamp_to_ns(msg.start_time), self.tick_period,
                              offsets=PHASE_OFFSETS)
        # tick 0 may be ahead (the coordinator's start margin): silence counts from it
        ahead_s = (self.clock.start_ns - self.get_clock().now().nanoseconds) / 1e9
        self._started_s = time.monotonic() + max(ahead_s, 0.0)
        if self.restored_tick is not None:
            # a restarted agent goes on from now: the ticks it was down are a gap in the bag
            self.clock.skip_to(self.get_clock().now().nanoseconds)
        if self._timer is not None:
            self._timer.cancel()
            self._timer = self.create_timer(self._poll_period(), self.on_timer)

    def on_tuning(self, msg: RunTuning) -> None:
        """A RunTuning of the run coordinator (lb/tuning)."""
        self.tune(tuning_from_msg(msg))

    def tune(self, change: Tuning) -> bool:
        """A run-wide change, applied from its tick; True if new (its host logs it once)."""
        try:
            new = self.core.tune(change)
        except ValueError as err:
            self.get_logger().error(f'tuning refused: {err}')
            return False
        if new and not self.shared:
            late = change.from_tick <= self.core.last_computed
            self.get_logger().info(
                f'tuning {change.sequence} from tick {change.from_tick}: '
                f'{describe_tuning(change)}' + (f' (heard at tick {self.tick}: late)'
                                                if late else ''))
        return new

    def _on_transfer(self, msg: JobTransfer) -> None:
        ack = self.core.on_transfer(int(msg.sender), int(msg.receiver), int(msg.transfer_id),
                                    int(msg.acked_below), jobs_from_msg(msg.jobs), self.tick)
        if not ack.accepted:
            self.get_logger().warning(f'transfer {msg.transfer_id} from {msg.sender} refused: '
                                      f'{ack.reason}', throttle_duration_sec=5.0)
        reply = TransferAck(transfer_id=msg.transfer_id, sender=msg.sender,
                            receiver=self.agent_id, tick=self.tick, accepted=ack.accepted,
                            job_count=ack.job_count, work=ack.work, reason=ack.reason)
        reply.header.stamp = self.get_clock().now().to_msg()
        self._send(self._publisher(TransferAck, topics.transfer_ack_topic(int(msg.sender))),
                   reply)
        if ack.accepted and self.real is not None:
            self.real.dispatch()  # an idle worker takes the jobs now, not at the finish

    def _send(self, pub, msg) -> None:
        """Publish now, or, with a journal, after the next commit."""
        if self.journal is None:
            self._emit(pub, msg)
        else:
            self._held.append((pub, msg))

    def _emit(self, pub, msg) -> None:
        pub.publish(msg)

    def _faulty(self, callback):
        """The callback with the injected faults: a message is lost or taken twice on the
        way in (so a recorder still sees everything that was sent)."""
        faults = self.core.faults  # the probabilities in effect (run-wide tuning changes them)

        def wrapped(msg) -> None:
            drop, dup = faults['fault_drop'], faults['fault_duplicate']
            if drop and self._fault_rng.random() < drop:
                self.faults['dropped'] += 1
                return
            callback(msg)
            if dup and self._fault_rng.random() < dup:
                self.faults['duplicated'] += 1
                callback(msg)
        return wrapped

    def _on_ack(self, msg: TransferAck) -> None:
        self.core.on_ack(int(msg.transfer_id), int(msg.receiver), bool(msg.accepted),
                         self.tick)

    def _on_request(self, msg: TransferRequest) -> None:
        if int(msg.giver) == self.agent_id:
            self.core.on_request(int(msg.requester), int(msg.tick), float(msg.work))

    def _on_arrivals(self, msg: JobArrivals) -> None:
        if int(msg.target_agent) != self.agent_id:
            return
        self.core.on_arrivals(int(msg.batch_id), jobs_from_msg(msg.jobs))
        ack = ArrivalAck(batch_id=msg.batch_id, agent_id=self.agent_id, tick=self.tick,
                         job_count=len(msg.jobs))
        ack.header.stamp = self.get_clock().now().to_msg()
        self._send(self._pub_arrival_ack, ack)

    # -- the tick ---------------------------------------------------------------------------

    def _neighbours_discovered(self) -> bool:
        subs = list(self._load_subs)
        return all(self.count_publishers(topics.load_topic(j)) > 0 for j in subs) and (
            self._pub_load.get_subscription_count() >= len(subs))

    def on_timer(self) -> None:
        """Run the tick phases that came due (the node's timer, or its host's)."""
        if self.done:
            return
        now = self.get_clock().now().nanoseconds
        if self.clock is None:
            if self.wait_for_start:
                return
            waited = (time.monotonic_ns() - self._created_ns) / 1e9
            if not self._neighbours_discovered() and waited < self.discovery_timeout:
                return
            self.clock = RunClock(now, self.tick_period, offsets=PHASE_OFFSETS)
            self._started_s = time.monotonic()
        # phase 3t: publish the state of tick t; 3t + 1: its step (pulls leave); 3t + 2: its
        # finish (pulls served, transfers leave): PHASE_OFFSETS. Late callbacks run every
        # phase that came due, in order.
        for phase in self.clock.due(now):
            if self.done:
                break
            t, k = divmod(phase, PHASES)
            if k == 0:
                self._publish_state(t)
            elif k == 1:
                self._step(t)
            else:
                self._finish(t)

    def next_due_ns(self) -> float | None:
        """When the next phase is due (None: the run has not started for this agent)."""
        return None if self.clock is None else self.clock.due_ns(self.clock.next)

    _outbox = None

    def _publish_state(self, t: int) -> None:
        self.tick = t
        if self._outbox is not None:
            box, self._outbox = self._outbox, None
            if box['completed'] and self._pub_done is not None:
                # receivers (and the analysis) take one JobsCompleted per (agent, tick)
                msg = JobsCompleted(agent_id=self.agent_id, tick=int(box['tick']),
                                    job_ids=[int(j) for j in box['completed']])
                msg.header.stamp = self.get_clock().now().to_msg()
                self._pub_done.publish(msg)
            if box.get('results') and self.real is not None:
                self.real.publish_results([EndedJob.from_data(e) for e in box['results']])
        core = self.core
        q = core.publish_state(t)
        msg = LoadStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = f'agent_{self.agent_id}'
        msg.agent_id = self.agent_id
        msg.tick = t
        msg.queue_length = q
        msg.productivity = core.p
        msg.load = q / core.p
        c, w = core.counters, core.work
        msg.jobs_queued = len(core.queue)
        msg.jobs_arrived = c['jobs_arrived']
        msg.jobs_completed = c['jobs_completed']
        msg.jobs_sent = c['jobs_sent']
        msg.jobs_received = c['jobs_received']
        msg.work_completed = w['completed']
        msg.work_sent = w['sent']
        msg.work_received = w['received']
        msg.transfers_pending = core.pending_count
        msg.work_pending = core.pending_work
        msg.step_size = self._last_step
        msg.control = self._last_control
        self._pub_load.publish(msg)

    _last_step = 0.0
    _last_control = 0.0

    _tick_out: TickActions | None = None

    def _step(self, t: int) -> None:
        if self._all_links_open:
            self.core.on_topology(t, list(self.core.cfg.in_links),
                                  [self.agent_id] * len(self.core.cfg.in_links))
        act = self._tick_out = self.core.step(t)
        self._last_step, self._last_control = act.step_size, act.control
        now = self.get_clock().now().to_msg()
        for giver, work in act.requests:
            msg = TransferRequest(requester=self.agent_id, giver=giver, tick=t, work=work)
            msg.header.stamp = now
            self._emit(self._publisher(TransferRequest, topics.request_topic(giver)), msg)
        if act.delays:
            msg = LinkDelay(agent_id=self.agent_id, tick=t, neighbors=list(act.delays),
                            delay_ticks=list(act.delays.values()))
            msg.header.stamp = now
            self._pub_delay.publish(msg)

    def _finish(self, t: int) -> None:
        act, self._tick_out = self._tick_out, None
        if act is None:  # no step in this tick (a restarted agent starts on a publish phase)
            act = TickActions(step_size=self.core.cfg.step_at(t))
        self.core.finish(t, act)
        if self.core.stopping:
            self.core.handoff(t, self._handoff_targets(), act)
        if self.journal is not None:
            self._last_outbox = {'tick': t, 'completed': list(act.completed),
                                 'results': [e.data() for e in act.results]}
            self._commit(t)
            held, self._held = self._held, []
            for pub, msg in held:
                self._emit(pub, msg)
        now = self.get_clock().now().to_msg()
        for tr in act.transfers:
            msg = JobTransfer(transfer_id=tr.transfer_id, sender=self.agent_id,
                              receiver=tr.receiver, tick=tr.tick, attempt=tr.attempt,
                              acked_below=tr.acked_below, jobs=jobs_to_msg(tr.jobs))
            msg.header.stamp = now
            self._emit(self._publisher(JobTransfer, topics.transfer_topic(tr.receiver)), msg)
        if act.completed and self._pub_done is not None:
            msg = JobsCompleted(agent_id=self.agent_id, tick=t, job_ids=act.completed)
            msg.header.stamp = now
            self._pub_done.publish(msg)
        if self.real is not None:
            self.real.publish_results(act.results)
            self.real.on_tick()
        if self.max_ticks and t + 1 >= self.max_ticks:
            self.done = True
        if self.core.stopping and (self.core.drained or
                                   time.monotonic() > self._handoff_deadline):
            self._end_handoff()

    _handoff_deadline = math.inf

    def begin_handoff(self) -> None:
        """A planned shutdown (SIGTERM): refuse submissions and transfers, hand every
        waiting job to the neighbours, wait for the acknowledgements and the running jobs
        (at most ``drain_timeout``), then stop."""
        if self.core.stopping:
            return
        self.core.stopping = True
        self._handoff_deadline = time.monotonic() + self.drain_timeout
        waiting = len(self.core.queued_ids())
        self.get_logger().info(
            f'SIGTERM: handing {waiting} waiting jobs to agents '
            f'{self._handoff_targets()}, then stopping')
        if self.clock is None or self.core.drained:  # not ticking: nothing moves
            self._end_handoff()

    def _end_handoff(self) -> None:
        c = self.core
        left = len(c.queued_ids()) + c.pending_count + len(c.running_ids)
        if left:
            self.get_logger().warning(
                f'planned shutdown after {self.drain_timeout} s with {len(c.queued_ids())} '
                f'jobs waiting, {c.pending_count} transfers unacknowledged and '
                f'{len(c.running_ids)} jobs running' +
                (' (all in the journal)' if self.journal is not None else ''))
        else:
            self.get_logger().info('planned shutdown: every job handed off')
        self.done = True

    def _handoff_targets(self) -> list[int]:
        """The neighbours a planned shutdown hands jobs to (the ring of ring_random)."""
        cfg = self.core.cfg
        return sorted(self._ring if self.scenario.links.kind == 'ring_random' else
                      set(cfg.in_links) | set(cfg.out_links))

    _last_outbox: dict[str, Any] = {'tick': -1, 'completed': [], 'results': []}

    def _commit(self, t: int) -> bool:
        """Commit the core's snapshot (with the last finish's outbox) to the journal."""
        if self.journal is None:
            return False
        snap = self.core.snapshot()
        snap['outbox'] = self._last_outbox
        try:
            self.journal.commit(t, snap)
        except (JournalError, OSError, sqlite3.Error) as err:
            # the run goes on without durability; /diagnostics says ERROR
            if not self.journal_error:
                self.get_logger().error(f'journal commit of tick {t} failed: {err}')
            self.journal_error = str(err)
            return False
        return True

    def report_ended(self, ended: list[EndedJob]) -> None:
        """Jobs that ended after the last tick: commit (as that tick's outbox), then their
        JobsCompleted and JobResults."""
        t = max(self.tick, 0)
        ids = [e.job.id for e in ended]
        if self.journal is not None:
            self._last_outbox = {'tick': t, 'completed': ids,
                                 'results': [e.data() for e in ended]}
            self._commit(t)
        if self._pub_done is not None:
            msg = JobsCompleted(agent_id=self.agent_id, tick=t, job_ids=ids)
            msg.header.stamp = self.get_clock().now().to_msg()
            self._pub_done.publish(msg)
        if self.real is not None:
            self.real.publish_results(ended)

    def commit_now(self) -> bool:
        """Commit between ticks (accepted submissions, before their answer leaves)."""
        return self._commit(max(self.tick, 0))

    def summary(self) -> dict:
        """What this agent did and heard: per neighbour count, last load, latency."""
        heard = {}
        for j in sorted(self.received):
            lat = sorted(self.latency_ms.get(j, []))
            last = self._last_heard.get(j)
            heard[str(j)] = {
                'messages': self.received[j],
                'last_tick': int(last.tick) if last else None,
                'last_load': float(last.load) if last else None,
                'latency_ms_p50': lat[len(lat) // 2] if lat else None,
                'latency_ms_max': lat[-1] if lat else None,
            }
        every = np.sort(np.concatenate([np.asarray(v, float) for v in self.latency_ms.values()]
                                       or [np.zeros(0)]))
        latency = ({'count': int(every.size), 'p50': float(np.percentile(every, 50)),
                    'p99': float(np.percentile(every, 99)), 'max': float(every[-1])}
                   if every.size else {'count': 0})
        return {'agent': self.agent_id, 'latency_ms': latency,
                'ticks_published': self.tick + 1 if self.clock else 0,
                'queue': self.core.queue_length, 'mode': self.mode,
                'late_phases': self.clock.missed if self.clock else 0,
                'max_late_ms': round(self.clock.max_late_ms, 2) if self.clock else None,
                'counters': self.core.counters, 'faults': self.faults,
                'tunings_applied': self.core.tunings_applied,
                'tunings_late': self.core.tunings_late,
                'step_size': self.core.cfg.step_at(max(self.tick, 0)),
                'journal_error': self.journal_error or None,
                'pending_jobs': len(self.core.pending_jobs()), 'heard': heard}


def main(args: list[str] | None = None) -> int:
    def at_exit(node: LoadAgent) -> None:
        if node.print_summary:
            print(json.dumps(node.summary()), flush=True)
    # after the last tick, a grace period: neighbours still hear it, pending acks come back
    return run_node('load_agent', LoadAgent, done=lambda n: n.done,
                    grace_s=lambda n: 3 * n.tick_period + 0.5, at_exit=at_exit, args=args,
                    on_sigterm=lambda n: n.begin_handoff())


if __name__ == '__main__':
    sys.exit(main())

"""ROS benchmark: our agents over DDS against a bare rclpy pub/sub ring of the same size.

    .venv/bin/python bench/bench_ros.py [--out runs/bench/ros.json] [--quick] [--only NAME,..]

Every case runs in its own subprocess(es) with its own ROS_DOMAIN_ID (10..99) and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, on a ring of N agents (each hears its two ring
neighbours; fluid ``paper`` mode, no noise, no delay, no arrivals, written as temporary
scenario YAMLs). Cases:

1. ours, one process per agent (``lb-launch`` default K=1): 16 and 32 agents at 10 Hz;
2. ours, K agents per process (``lb-launch --agents-per-process K``, agent_host on the
   EventsExecutor): 256 agents at 10 Hz and 1024 agents at 1 Hz;
3. bare baselines measured in the same run: N rclpy nodes in one process (EventsExecutor and
   SingleThreadedExecutor), each a timer at the rate publishing a LoadStamped (same QoS as
   ours) and subscribing to its two ring neighbours; and one process per node for the
   small sizes;
4. discovery churn: create a subscription to an existing transient-local publisher until
   its first sample arrives (median of ~50) vs the cost of a message that arrives at a
   gated (ignoring) callback.

Prints the JSON and writes it to --out; targets are reported as booleans (exit code 0 on a
miss). See bench/README.md for the fields.
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # before numpy: no spinning BLAS threads

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import emit, proc_stat, proc_table  # noqa: E402

REPO = Path(__file__).resolve().parent.parent

MISSED_TARGET = 0.01  # missed-tick rate below 1 %
RATIO_TARGET = 0.8  # sustained agent-ticks/s >= 0.8 of the bare baseline's
OURS_DISCOVERY_TIMEOUT_S = 120.0  # lb-launch --discovery-timeout: bounds the big cases
BARE_MARGIN_S = 0.5  # bare runs: tick 0 this long after everyone is matched (as lb-launch)


# -- small helpers ----------------------------------------------------------------------

class Domains:
    """ROS_DOMAIN_IDs for the cases: distinct, in 10..99, starting at a pid-derived offset."""

    def __init__(self) -> None:
        self._next = os.getpid() % 90

    def take(self) -> int:
        d = 10 + self._next % 90
        self._next += 1
        return d


def _env(domain: int) -> dict:
    return {**os.environ, 'ROS_DOMAIN_ID': str(domain),
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'OPENBLAS_NUM_THREADS': '1',
            'PYTHONUNBUFFERED': '1'}


def _pct(values, q: float) -> float | None:
    """The q-th percentile (0..100) of values, linear interpolation; None when empty."""
    v = sorted(values)
    if not v:
        return None
    pos = (len(v) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def _r(x, nd: int = 3):
    return None if x is None else round(float(x), nd)


def ring_scenario(n: int, name: str, initial_queue: float = 100.0) -> dict:
    """A ring of n agents: both directions, probability 1, no noise or delay, paper mode."""
    edges = []
    for i in range(n):
        j = (i + 1) % n
        edges += [[i, j], [j, i]]
    return {'name': name, 'seed': 0, 'ticks': 100,
            'agents': {'count': n, 'productivity': 1.0, 'initial_queue': initial_queue},
            'links': {'kind': 'list', 'edges': edges},
            'protocol': {'weights': 'paper', 'step': 0.1, 'mode': 'paper'},
            'measurement': {'noise': 'none', 'delay': [1.0]},
            'arrivals': {'kind': 'none'}}


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


# -- /proc watching of a process tree ---------------------------------------------------

_proc_table = proc_table


def _proc_cpu_rss(pid: int) -> tuple[float, float] | None:
    """(utime + stime seconds, VmHWM MiB) of a live process, None when gone."""
    got = proc_stat(pid)
    return None if got is None else (got[0], got[2])


def _cmdline(pid: int) -> str:
    try:
        with open(f'/proc/{pid}/cmdline', 'rb') as f:
            return f.read().replace(b'\0', b' ').decode(errors='replace')
    except OSError:
        return ''


class TreeWatch:
    """Samples the CPU time and peak RSS of every descendant of a root pid.

    ``snapshot()`` returns {pid: cpu_s} of the live descendants now; ``peak`` keeps the
    largest VmHWM and ``last_seen`` the last time each descendant was alive; ``kind`` tags
    each by its command line (agent processes vs the rest).
    """

    def __init__(self, root: int, agent_marker=('load_agent', 'agent_host')) -> None:
        self.root = root
        self.marker = agent_marker
        self.peak: dict[int, float] = {}
        self.cpu: dict[int, float] = {}
        self.last_seen: dict[int, float] = {}
        self.is_agent: dict[int, bool] = {}

    def descendants(self) -> list[int]:
        table = _proc_table()
        kids: dict[int, list[int]] = {}
        for pid, ppid in table.items():
            kids.setdefault(ppid, []).append(pid)
        out, todo = [], [self.root]
        while todo:
            p = todo.pop()
            for c in kids.get(p, []):
                out.append(c)
                todo.append(c)
        return out

    def snapshot(self) -> dict[int, float]:
        now = time.monotonic()
        snap = {}
        for pid in [self.root, *self.descendants()]:
            got = _proc_cpu_rss(pid)
            if got is None:
                continue
            cpu, hwm = got
            snap[pid] = cpu
            self.cpu[pid] = cpu
            self.peak[pid] = max(self.peak.get(pid, 0.0), hwm)
            self.last_seen[pid] = now
            if pid not in self.is_agent:
                cmd = _cmdline(pid)
                self.is_agent[pid] = any(m in cmd for m in self.marker)
        return snap


def _cpu_between(a: dict[int, float], b: dict[int, float], pids) -> float:
    return sum(b.get(p, a.get(p, 0.0)) - a.get(p, b.get(p, 0.0)) for p in pids
               if p in a or p in b)


# -- the bare baseline (a worker process) -----------------------------------------------

def bare_worker(args: argparse.Namespace) -> int:
    """N_local bare nodes of a ring of args.ring, one executor; one JSON line on stdout.

    Each node: a publisher of LoadStamped on bare/agent_i/load (LOAD_QOS, as ours), two
    subscriptions (ring neighbours), and once everyone is matched a timer at the rate. The
    timer's k-th call is due at its creation + k * period (rcl keeps the phase and skips
    periods it missed); a call is late when it runs more than half a period after it was
    due (as our RunClock counts a late phase), a period without a call is skipped. Only the
    ticks due in [start, start + duration) count.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    from lb_consensus_msgs.msg import LoadStamped
    from lb_consensus.nodes.qos import LOAD_QOS

    lo, _, hi = args.nodes.partition('-')
    ids = list(range(int(lo), int(hi or lo) + 1))
    n = args.ring
    period_ns = int(round(1e9 / args.rate))
    t_begin = time.monotonic()
    context = Context()
    rclpy.init(context=context, args=[])
    executor = (EventsExecutor(context=context) if args.executor == 'events'
                else SingleThreadedExecutor(context=context))
    nodes = []
    state = {'start_ns': None, 'end_ns': None}

    class Bare:
        __slots__ = ('i', 'node', 'pub', 'subs', 'timer', 't_create', 'calls', 'late',
                     'skipped_slots', 'last_slot', 'received', 'lat', 'clock', 'msg')

    def on_msg(b: Bare, msg) -> None:
        now = b.clock.now().nanoseconds
        st = msg.header.stamp
        sent = st.sec * 1_000_000_000 + st.nanosec
        if state['start_ns'] is not None and state['start_ns'] <= sent < state['end_ns']:
            b.received += 1
            b.lat.append((now - sent) / 1e6)

    def on_timer(b: Bare) -> None:
        now = b.clock.now().nanoseconds
        k = (now - b.t_create) // period_ns
        due = b.t_create + k * period_ns
        if due < state['start_ns'] or due >= state['end_ns']:
            return
        if now - due > period_ns // 2:
            b.late += 1
        if b.last_slot is not None and k > b.last_slot + 1:
            b.skipped_slots += k - b.last_slot - 1
        b.last_slot = k
        b.calls += 1
        m = b.msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(now, 1_000_000_000)
        m.tick = k
        b.pub.publish(m)

    try:
        for i in ids:
            b = Bare()
            b.i = i
            # bare: no parameter services, no rosout (their endpoints make discovery of
            # hundreds of nodes in one participant slow; the pub/sub path is the same)
            b.node = Node(f'bare_{i}', context=context, start_parameter_services=False,
                          enable_rosout=False)
            b.clock = b.node.get_clock()
            b.pub = b.node.create_publisher(LoadStamped, f'bare/agent_{i}/load', LOAD_QOS)
            b.subs = [b.node.create_subscription(
                LoadStamped, f'bare/agent_{j}/load', lambda msg, b=b: on_msg(b, msg), LOAD_QOS)
                for j in sorted({(i - 1) % n, (i + 1) % n})]
            b.timer, b.t_create, b.calls, b.late = None, 0, 0, 0
            b.skipped_slots, b.last_slot, b.received, b.lat = 0, None, 0, []
            b.msg = LoadStamped(agent_id=i, queue_length=100.0, productivity=1.0, load=100.0)
            b.msg.header.frame_id = f'agent_{i}'
            nodes.append(b)
            executor.add_node(b.node)
        need = len({(ids[0] - 1) % n, (ids[0] + 1) % n})
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if all(b.pub.get_subscription_count() >= need and
                   all(s.get_publisher_count() >= 1 for s in b.subs) for b in nodes):
                break
        else:
            print(json.dumps({'error': 'discovery timeout'}), flush=True)
            return 1
        discovery_s = time.monotonic() - t_begin
        print(f'READY {discovery_s:.3f}', flush=True)
        clock = nodes[0].clock
        if args.go:
            go = Path(args.go)
            while not go.exists():
                executor.spin_once(timeout_sec=0.02)
            start_ns = int(go.read_text().split()[0])
        else:
            start_ns = clock.now().nanoseconds + int(BARE_MARGIN_S * 1e9)
        state['start_ns'], state['end_ns'] = start_ns, start_ns + int(args.duration * 1e9)
        for b in nodes:
            b.timer = b.node.create_timer(period_ns / 1e9, lambda b=b: on_timer(b))
            b.t_create = b.clock.now().nanoseconds
        while clock.now().nanoseconds < start_ns:
            executor.spin_once(timeout_sec=0.01)
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        w0 = time.monotonic()
        end_ns = state['end_ns'] + period_ns  # the last tick's messages still arrive
        while clock.now().nanoseconds < end_ns:
            executor.spin_once(timeout_sec=0.05)
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        wall = time.monotonic() - w0
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        expected = 0
        for b in nodes:  # slots due in [start, end) on this timer's phase
            first = -(-(start_ns - b.t_create) // period_ns)
            last = (state['end_ns'] - 1 - b.t_create) // period_ns
            expected += max(0, last - first + 1)
        lat = [x for b in nodes for x in b.lat]
        out = {'nodes': len(nodes), 'expected_ticks': expected,
               'ticks_done': sum(b.calls for b in nodes),
               'late_ticks': sum(b.late for b in nodes),
               'messages_received': sum(b.received for b in nodes),
               'messages_expected': sum(len(b.subs) for b in nodes) * (expected // len(nodes)),
               'discovery_s': round(discovery_s, 3), 'wall_s': round(wall, 3),
               'cpu_s': round(cpu, 3), 'peak_rss_mib': round(
                   resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
        if args.raw_latency:
            out['latency_ms'] = [round(x, 3) for x in lat]
        else:
            out['latency_ms'] = {'count': len(lat), 'p50': _r(_pct(lat, 50)),
                                 'p99': _r(_pct(lat, 99)), 'max': _r(max(lat, default=None))}
        print(json.dumps(out), flush=True)
        sys.stderr.flush()
        # tearing down hundreds of nodes takes longer than the run; nothing is left to say
        os._exit(0)
    finally:
        for b in nodes:
            b.node.destroy_node()
        try:
            executor.shutdown()
        except Exception:  # noqa: BLE001 - shutting down anyway
            pass
        rclpy.try_shutdown(context=context)


# -- discovery churn: re-subscribing vs gating (a worker process) -----------------------

def churn_worker(args: argparse.Namespace) -> int:
    """Subscribe-until-first-sample (median of reps) vs the cost of a gated message.

    In one process (one participant): a publisher of LoadStamped (LOAD_QOS: transient
    local) has published one sample; each repetition creates a subscription to it, spins
    until the sample arrives, then destroys the subscription. The same against a publisher
    in another process (``--churn-publisher``), which is what a link that opens between
    two agent processes costs. Then the gated alternative: the subscription stays, the
    publisher sends M messages, the callback looks at a flag and returns; the process CPU
    per message (publish + delivery + callback) and the callback's own Python cost.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    from lb_consensus_msgs.msg import LoadStamped
    from lb_consensus.nodes.qos import LOAD_QOS

    context = Context()
    rclpy.init(context=context, args=[])
    executor = EventsExecutor(context=context)
    pub_node = Node('churn_pub', context=context)
    sub_node = Node('churn_sub', context=context)
    executor.add_node(pub_node)
    executor.add_node(sub_node)
    remote = subprocess.Popen([sys.executable, __file__, '--churn-publisher'],
                              stdout=subprocess.PIPE, text=True, env=os.environ)
    try:
        pub = pub_node.create_publisher(LoadStamped, 'churn/local', LOAD_QOS)
        pub.publish(LoadStamped(agent_id=1, tick=7))
        got = []

        def cycle(topic: str) -> dict:
            sub_ms, destroy_ms, fails = [], [], 0
            ru0 = resource.getrusage(resource.RUSAGE_SELF)
            for _ in range(args.reps):
                got.clear()
                t0 = time.perf_counter()
                sub = sub_node.create_subscription(LoadStamped, topic, got.append, LOAD_QOS)
                end = t0 + 5.0
                while not got and time.perf_counter() < end:
                    executor.spin_once(timeout_sec=0.01)
                t1 = time.perf_counter()
                if got:
                    sub_ms.append((t1 - t0) * 1e3)
                else:
                    fails += 1
                sub_node.destroy_subscription(sub)
                destroy_ms.append((time.perf_counter() - t1) * 1e3)
                for _ in range(2):  # let the unmatch go through
                    executor.spin_once(timeout_sec=0.005)
            ru1 = resource.getrusage(resource.RUSAGE_SELF)
            cpu_ms = ((ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)) * 1e3
            return {'reps': args.reps, 'failed': fails,
                    'cpu_ms_per_cycle_this_process': _r(cpu_ms / args.reps),
                    'subscribe_to_first_sample_ms_median': _r(statistics.median(sub_ms))
                    if sub_ms else None,
                    'subscribe_to_first_sample_ms_p90': _r(_pct(sub_ms, 90)),
                    'destroy_subscription_ms_median': _r(statistics.median(destroy_ms))}

        local = cycle('churn/local')
        line = remote.stdout.readline()  # 'READY' once the remote sample is published
        remote_res = cycle('churn/remote') if line.startswith('READY') else {
            'error': 'remote publisher did not start'}

        # gated: the subscription stays, messages arrive and are ignored
        state = {'open': False, 'ignored': 0}

        def gated(msg) -> None:
            if not state['open']:
                state['ignored'] += 1
                return

        sub = sub_node.create_subscription(LoadStamped, 'churn/gated', gated, LOAD_QOS)
        gpub = pub_node.create_publisher(LoadStamped, 'churn/gated', LOAD_QOS)
        end = time.perf_counter() + 5.0
        while gpub.get_subscription_count() < 1 and time.perf_counter() < end:
            executor.spin_once(timeout_sec=0.01)
        msg = LoadStamped(agent_id=2)
        m = args.messages
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        for k in range(m):  # one message in flight at a time, as one link per tick
            gpub.publish(msg)
            goal = k + 1
            spin_end = time.perf_counter() + 1.0
            while state['ignored'] < goal and time.perf_counter() < spin_end:
                executor.spin_once(timeout_sec=0.01)
        wall = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        ignored = state['ignored']
        # the callback alone (the gate): a Python call and a dict lookup
        n_call = 200_000
        c0 = time.perf_counter()
        for _ in range(n_call):
            gated(msg)
        call_us = (time.perf_counter() - c0) / n_call * 1e6
        sub_node.destroy_subscription(sub)
        out = {'in_process': local, 'cross_process': remote_res,
               'gated': {'messages': m, 'ignored': ignored,
                         'cpu_us_per_message': _r(cpu / m * 1e6, 1),
                         'wall_us_per_message': _r(wall / m * 1e6, 1),
                         'callback_only_us': _r(call_us, 3)}}
        med = local.get('subscribe_to_first_sample_ms_median')
        med_x = remote_res.get('subscribe_to_first_sample_ms_median')
        out['resubscribe_cost_in_gated_messages'] = {
            'in_process': _r(med * 1e3 / (cpu / m * 1e6), 1) if med else None,
            'cross_process': _r(med_x * 1e3 / (cpu / m * 1e6), 1) if med_x else None}
        print(json.dumps(out), flush=True)
        return 0
    finally:
        remote.terminate()
        try:
            remote.wait(5)
        except subprocess.TimeoutExpired:
            remote.kill()
        executor.shutdown()
        pub_node.destroy_node()
        sub_node.destroy_node()
        rclpy.try_shutdown(context=context)


def churn_publisher() -> int:
    """The remote side of churn_worker: one transient-local sample, then spin until killed."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from lb_consensus_msgs.msg import LoadStamped
    from lb_consensus.nodes.qos import LOAD_QOS

    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    context = Context()
    rclpy.init(context=context, args=[])
    node = Node('churn_remote', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    pub = node.create_publisher(LoadStamped, 'churn/remote', LOAD_QOS)
    pub.publish(LoadStamped(agent_id=3, tick=9))
    print('READY', flush=True)
    end = time.monotonic() + 120.0
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
    return 0


# -- the cases, run from the parent -----------------------------------------------------

class Lines:
    """Reads a child's stdout in a thread; remembers the lines and when each arrived."""

    def __init__(self, stream) -> None:
        self.lines: list[tuple[float, str]] = []
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append((time.monotonic(), line.rstrip('\n')))

    def find(self, prefix: str):
        for t, line in self.lines:
            if line.startswith(prefix):
                return t, line
        return None

    def join(self, timeout: float = 5.0) -> None:
        self._t.join(timeout)


def _kill_tree(proc: subprocess.Popen) -> None:
    """Stop a child we started (its own session) and everything under it."""
    if proc.poll() is not None:
        return
    for sig, wait in ((signal.SIGINT, 8.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def run_ours(n: int, rate: float, k: int, duration: float, domain: int,
             work: Path) -> dict:
    """lb-launch on a ring of n agents, k per process; metrics from summaries and /proc."""
    import yaml

    period = 1.0 / rate
    name = f'bench_ring{n}_k{k}_{int(rate)}hz'
    case_dir = work / name
    case_dir.mkdir(parents=True, exist_ok=True)
    cfg = case_dir / 'scenario.yaml'
    cfg.write_text(yaml.safe_dump(ring_scenario(n, name), default_flow_style=None))
    launch = Path(sys.executable).parent / 'lb-launch'
    cmd = [str(launch), str(cfg), '--duration', str(duration), '--agents-per-process', str(k),
           '--tick-period', repr(period),
           '--discovery-timeout', str(OURS_DISCOVERY_TIMEOUT_S)]
    ticks = max(1, int(duration / period))
    out: dict = {'case': 'ours', 'agents': n, 'rate_hz': rate, 'agents_per_process': k,
                 'processes': -(-n // k), 'executor': 'events' if k > 1 else 'single (spin_once)',
                 'ticks': ticks, 'domain': domain}
    cpu_children0 = _children_cpu_s()
    t_spawn = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=case_dir, env=_env(domain), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = Lines(proc.stdout)
    watch = TreeWatch(proc.pid)
    snap0 = snap1 = None
    tick0 = None
    limit = t_spawn + OURS_DISCOVERY_TIMEOUT_S + duration + 60.0
    try:
        while proc.poll() is None and time.monotonic() < limit:
            snap = watch.snapshot()
            now = time.monotonic()
            if tick0 is None:
                hit = lines.find('lb-launch: all ')
                if hit:
                    tick0 = hit[0] + 0.5  # the RunControl puts tick 0 half a second ahead
            if tick0 is not None and snap0 is None and now >= tick0:
                snap0, t_snap0 = snap, now
            if snap0 is not None and snap1 is None and now >= tick0 + ticks * period - 0.1:
                snap1, t_snap1 = snap, now
            time.sleep(0.1 if tick0 is not None and snap1 is None else 0.25)
    finally:
        if proc.poll() is None:
            out['error'] = 'lb-launch did not finish in time; stopped'
            _kill_tree(proc)
        proc.wait()
        lines.join()
    total_wall = time.monotonic() - t_spawn
    out['exit_code'] = proc.returncode
    out['total_wall_s'] = round(total_wall, 2)
    out['cpu_s_total_all_processes'] = round(_children_cpu_s() - cpu_children0, 2)
    hit = lines.find('lb-launch: all ')
    if hit:
        try:
            out['discovery_s'] = float(hit[1].split(' in ')[1].split(' s')[0])
        except (IndexError, ValueError):
            out['discovery_s'] = round(hit[0] - t_spawn, 2)
    else:
        out['error'] = out.get('error') or 'discovery did not complete'
        out['log_tail'] = [ln for _, ln in lines.lines if not ln.startswith('  $')][-3:]
        out['peak_rss_mib_per_process'] = {'max': _r(max(watch.peak.values(), default=0), 1)}
        return out
    summ_path = case_dir / 'runs' / 'launch' / name / 'summaries.json'
    summaries = json.loads(summ_path.read_text()) if summ_path.exists() else []
    agents = [s for s in summaries if 'agent' in s]
    out['agents_reporting'] = len(agents)
    if not agents:
        out['error'] = 'no agent summaries'
        return out
    done = sum(int(s['ticks_published']) for s in agents)
    late = sum(int(s['late_phases']) for s in agents)
    p50s = [s['latency_ms']['p50'] for s in agents if s['latency_ms'].get('count')]
    p99s = [s['latency_ms']['p99'] for s in agents if s['latency_ms'].get('count')]
    received = sum(h['messages'] for s in agents for h in s.get('heard', {}).values())
    wall = ticks * period
    out['ticks_done'] = done
    out['ticks_expected'] = n * ticks
    out['late_phases'] = late
    out['missed_tick_rate'] = _r(late / (2 * done), 5) if done else None
    out['ticking_wall_s'] = round(wall, 3)
    out['agent_ticks_per_s'] = _r(done / wall, 1)
    out['on_time_agent_ticks_per_s'] = _r((done - late / 2) / wall, 1)
    out['messages_received'] = received
    out['messages_expected'] = 2 * done
    out['latency_ms'] = {'p50': _r(_pct(p50s, 50)), 'p99': _r(_pct(p99s, 50)),
                         'p99_worst_agent': _r(max(p99s, default=None)),
                         'count': sum(s['latency_ms'].get('count', 0) for s in agents)}
    agent_pids = [p for p, a in watch.is_agent.items() if a]
    if snap0 is not None and snap1 is not None:
        win = t_snap1 - t_snap0
        cpu_agents = _cpu_between(snap0, snap1, agent_pids)
        cpu_all = _cpu_between(snap0, snap1, watch.is_agent)
        out['cpu_window_s'] = round(win, 2)
        out['cpu_cores_agents'] = _r(cpu_agents / win, 3)
        out['cpu_cores_all'] = _r(cpu_all / win, 3)
        out['cpu_s_per_agent_per_s'] = _r(cpu_agents / win / n, 6)
    rss = sorted(watch.peak[p] for p in agent_pids)
    if rss:
        out['peak_rss_mib_per_process'] = {'median': _r(_pct(rss, 50), 1),
                                           'max': _r(rss[-1], 1)}
        out['peak_rss_mib_per_agent'] = _r(sum(rss) / n, 2)
    if agent_pids and tick0 is not None:
        out['agents_exited_after_tick0_s'] = _r(max(watch.last_seen[p] for p in agent_pids)
                                                - tick0, 2)
    return out


def _bare_cmd(n: int, nodes: str, rate: float, duration: float, executor: str, **kw) -> list:
    cmd = [sys.executable, __file__, '--bare-worker', '--ring', str(n), '--nodes', nodes,
           '--rate', str(rate), '--duration', str(duration), '--executor', executor]
    if kw.get('go'):
        cmd += ['--go', str(kw['go'])]
    if kw.get('raw'):
        cmd.append('--raw-latency')
    if kw.get('timeout'):
        cmd += ['--timeout', str(kw['timeout'])]
    return cmd


def _bare_result(n: int, rate: float, duration: float, parts: list[dict], *, case: str,
                 executor: str, per_process: int, discovery_s: float | None,
                 total_wall: float, cpu_total: float) -> dict:
    exp = sum(p['expected_ticks'] for p in parts)
    done = sum(p['ticks_done'] for p in parts)
    late = sum(p['late_ticks'] for p in parts)
    out = {'case': case, 'agents': n, 'rate_hz': rate, 'agents_per_process': per_process,
           'processes': len(parts), 'executor': executor,
           'ticks': int(round(duration * rate)), 'ticks_expected': exp, 'ticks_done': done,
           'late_ticks': late, 'missed_tick_rate': _r((exp - done + late) / exp, 5)
           if exp else None}
    wall = duration
    out['ticking_wall_s'] = wall
    out['agent_ticks_per_s'] = _r(done / wall, 1)
    out['on_time_agent_ticks_per_s'] = _r((done - late) / wall, 1)
    out['messages_received'] = sum(p['messages_received'] for p in parts)
    out['messages_expected'] = sum(p['messages_expected'] for p in parts)
    lat = [x for p in parts for x in (p['latency_ms'] if isinstance(p['latency_ms'], list)
                                      else [])]
    if lat:
        out['latency_ms'] = {'p50': _r(_pct(lat, 50)), 'p99': _r(_pct(lat, 99)),
                             'max': _r(max(lat)), 'count': len(lat)}
    else:
        out['latency_ms'] = parts[0]['latency_ms']
    cpu = sum(p['cpu_s'] for p in parts)
    win = statistics.median(p['wall_s'] for p in parts)
    out['cpu_window_s'] = win
    out['cpu_cores'] = _r(cpu / win, 3)
    out['cpu_s_per_agent_per_s'] = _r(cpu / win / n, 6)
    rss = sorted(p['peak_rss_mib'] for p in parts)
    out['peak_rss_mib_per_process'] = {'median': _r(_pct(rss, 50), 1), 'max': rss[-1]}
    out['peak_rss_mib_per_agent'] = _r(sum(rss) / n, 2)
    out['discovery_s'] = _r(discovery_s, 2)
    out['total_wall_s'] = round(total_wall, 2)
    out['cpu_s_total_all_processes'] = round(cpu_total, 2)
    return out


def run_bare_one(n: int, rate: float, duration: float, executor: str, domain: int) -> dict:
    """All n bare nodes in one process on one executor."""
    c0 = _children_cpu_s()
    t0 = time.monotonic()
    timeout = 30.0 + n / 10
    proc = subprocess.Popen(_bare_cmd(n, f'0-{n - 1}', rate, duration, executor,
                                      timeout=timeout),
                            env=_env(domain), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    lines = Lines(proc.stdout)
    try:
        proc.wait(timeout + duration + 30.0)
    except subprocess.TimeoutExpired:
        pass
    finally:
        _kill_tree(proc)
        lines.join()
    wall = time.monotonic() - t0
    res = [json.loads(ln) for _, ln in lines.lines if ln.startswith('{')]
    ready = lines.find('READY')
    if not res or 'error' in res[0] or not ready:
        return {'case': 'bare', 'agents': n, 'rate_hz': rate, 'executor': executor,
                'error': res[0]['error'] if res else 'no result (timed out or crashed)'}
    out = _bare_result(n, rate, duration, res, case='bare', executor=executor,
                       per_process=n, discovery_s=ready[0] - t0, total_wall=wall,
                       cpu_total=_children_cpu_s() - c0)
    out['discovery_after_imports_s'] = res[0]['discovery_s']
    return out


def run_bare_multi(n: int, rate: float, duration: float, domain: int, work: Path) -> dict:
    """One bare node per process; the parent starts everyone together once all matched."""
    go = work / f'bare_go_{n}_{domain}'
    go.unlink(missing_ok=True)
    c0 = _children_cpu_s()
    t0 = time.monotonic()
    timeout = 30.0 + n
    procs, readers = [], []
    try:
        for i in range(n):
            p = subprocess.Popen(_bare_cmd(n, str(i), rate, duration, 'single', go=go,
                                           raw=True, timeout=timeout),
                                 env=_env(domain), stdout=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            procs.append(p)
            readers.append(Lines(p.stdout))
        end = t0 + timeout
        while time.monotonic() < end and not all(r.find('READY') for r in readers):
            if any(p.poll() is not None for p in procs):
                break
            time.sleep(0.05)
        if not all(r.find('READY') for r in readers):
            return {'case': 'bare_process_per_node', 'agents': n, 'rate_hz': rate,
                    'error': 'discovery did not complete'}
        discovery = max(r.find('READY')[0] for r in readers) - t0
        start_ns = time.time_ns() + int(BARE_MARGIN_S * 1e9)
        tmp = go.with_suffix('.tmp')
        tmp.write_text(f'{start_ns}\n')
        tmp.rename(go)
        for p in procs:
            try:
                p.wait(duration + 30.0)
            except subprocess.TimeoutExpired:
                pass
    finally:
        for p in procs:
            _kill_tree(p)
        for r in readers:
            r.join()
    wall = time.monotonic() - t0
    parts = []
    for r in readers:
        for _, ln in r.lines:
            if ln.startswith('{'):
                parts.append(json.loads(ln))
    parts = [p for p in parts if 'error' not in p]
    if len(parts) != n:
        return {'case': 'bare_process_per_node', 'agents': n, 'rate_hz': rate,
                'error': f'{n - len(parts)} of {n} workers gave no result'}
    return _bare_result(n, rate, duration, parts, case='bare_process_per_node',
                        executor='single (one node per process)', per_process=1,
                        discovery_s=discovery, total_wall=wall,
                        cpu_total=_children_cpu_s() - c0)


def run_churn(domain: int, reps: int, messages: int) -> dict:
    t0 = time.monotonic()
    try:
        proc = subprocess.run([sys.executable, __file__, '--churn-worker', '--reps', str(reps),
                               '--messages', str(messages)], env=_env(domain),
                              capture_output=True, text=True, timeout=120.0)
    except subprocess.TimeoutExpired:
        return {'error': 'timed out'}
    res = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith('{')]
    if not res:
        return {'error': proc.stderr.strip()[-300:]}
    res[0]['wall_s'] = round(time.monotonic() - t0, 2)
    return res[0]


def _compare(ours: dict, bare: dict | None) -> dict:
    """Beside one of ours: the bare baseline's rate, the ratio and the target booleans."""
    if bare is None or 'error' in bare or 'error' in ours or 'agent_ticks_per_s' not in ours:
        return {'bare_case': None if bare is None else bare.get('case'), 'pass': False,
                'note': 'a run failed; see its error'}
    ratio = ours['agent_ticks_per_s'] / bare['agent_ticks_per_s']
    ratio_on_time = ours['on_time_agent_ticks_per_s'] / bare['on_time_agent_ticks_per_s']
    missed_ok = ours['missed_tick_rate'] < MISSED_TARGET
    return {'bare_case': f"{bare['case']}/{bare['executor']}",
            'bare_agent_ticks_per_s': bare['agent_ticks_per_s'],
            'bare_on_time_agent_ticks_per_s': bare['on_time_agent_ticks_per_s'],
            'bare_missed_tick_rate': bare['missed_tick_rate'],
            'ratio_ours_over_bare': _r(ratio, 3),
            'ratio_on_time_ours_over_bare': _r(ratio_on_time, 3),
            'missed_under_1pct': missed_ok,
            'ratio_at_least_0_8': ratio_on_time >= RATIO_TARGET,
            'pass': bool(missed_ok and ratio_on_time >= RATIO_TARGET)}


PLAN = {
    # name: (kind, agents, rate, K or executor, duration)
    'ours_16_k1': ('ours', 16, 10.0, 1, 10.0),
    'ours_32_k1': ('ours', 32, 10.0, 1, 10.0),
    'bare_pp_16': ('bare_pp', 16, 10.0, 'single', 10.0),
    'bare_pp_32': ('bare_pp', 32, 10.0, 'single', 10.0),
    'bare_16_events': ('bare', 16, 10.0, 'events', 10.0),
    'bare_32_events': ('bare', 32, 10.0, 'events', 10.0),
    'ours_256_k128': ('ours', 256, 10.0, 128, 10.0),
    'ours_256_k256': ('ours', 256, 10.0, 256, 10.0),
    'bare_256_events': ('bare', 256, 10.0, 'events', 10.0),
    'bare_256_single': ('bare', 256, 10.0, 'single', 10.0),
    'ours_1024_k512': ('ours', 1024, 1.0, 512, 40.0),
    'bare_1024_events': ('bare', 1024, 1.0, 'events', 40.0),
    'bare_1024_single': ('bare', 1024, 1.0, 'single', 10.0),
}
# ours -> the bare baseline it is compared with (same size and rate)
BASELINE = {'ours_16_k1': 'bare_pp_16', 'ours_32_k1': 'bare_pp_32',
            'ours_256_k128': 'bare_256_events', 'ours_256_k256': 'bare_256_events',
            'ours_1024_k512': 'bare_1024_events'}
TARGET_CASES = {'256_at_10hz': ('ours_256_k128', 'ours_256_k256'),
                '1024_at_1hz': ('ours_1024_k512',)}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; JSON on stdout and in --out."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='runs/bench/ros.json')
    ap.add_argument('--quick', action='store_true',
                    help='3 s per case, small sizes and 256 only (a smoke run)')
    ap.add_argument('--only', help='comma-separated case names (see PLAN in the source)')
    ap.add_argument('--keep', action='store_true', help='keep the temporary directory')
    args = ap.parse_args(argv)
    plan = dict(PLAN)
    if args.quick:
        plan = {k: (v[0], v[1], v[2], v[3], 3.0 if v[2] >= 10 else 10.0)
                for k, v in plan.items() if v[1] <= 256 and not k.endswith('k256')}
    if args.only:
        want = args.only.split(',')
        unknown = [w for w in want if w not in PLAN]
        if unknown:
            ap.error(f'--only: unknown case {unknown[0]!r}; cases: {", ".join(PLAN)}')
        plan = {k: v for k, v in plan.items() if k in want}
    t0 = time.monotonic()
    domains = Domains()
    work = Path(tempfile.mkdtemp(prefix='lb_bench_ros_'))
    cases: dict[str, dict] = {}
    try:
        for name, (kind, n, rate, opt, duration) in plan.items():
            domain = domains.take()
            print(f'bench_ros: {name} ({n} agents at {rate:g} Hz, {duration:g} s, '
                  f'domain {domain})', file=sys.stderr, flush=True)
            c = time.monotonic()
            if kind == 'ours':
                res = run_ours(n, rate, opt, duration, domain, work)
            elif kind == 'bare':
                res = run_bare_one(n, rate, duration, opt, domain)
            else:
                res = run_bare_multi(n, rate, duration, domain, work)
            res['case_wall_s'] = round(time.monotonic() - c, 1)
            cases[name] = res
            brief = {k: res[k] for k in ('agent_ticks_per_s', 'missed_tick_rate',
                                         'discovery_s', 'case_wall_s', 'error') if k in res}
            print(f'bench_ros:   {json.dumps(brief)}', file=sys.stderr, flush=True)
        churn_domain = domains.take()
        print(f'bench_ros: churn (domain {churn_domain})', file=sys.stderr, flush=True)
        churn = run_churn(churn_domain, reps=10 if args.quick else 50,
                          messages=200 if args.quick else 2000)
    finally:
        if args.keep:
            print(f'bench_ros: kept {work}', file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    for name, bare in BASELINE.items():
        if name in cases:
            cases[name]['vs_bare'] = _compare(cases[name], cases.get(bare))
    targets = {}
    for tname, names in TARGET_CASES.items():
        ran = [cases[n] for n in names if n in cases]
        if ran:
            best = max(ran, key=lambda c: c.get('on_time_agent_ticks_per_s') or 0)
            targets[tname] = {'best_case_agents_per_process': best.get('agents_per_process'),
                              **{k: v for k, v in best.get('vs_bare', {}).items()
                                 if k in ('missed_under_1pct', 'ratio_at_least_0_8',
                                          'pass')}}
    report = {
        'machine': {'cpus': os.cpu_count(), 'python': platform.python_version(),
                    'processor': platform.processor()},
        'targets': {'missed_tick_rate_below': MISSED_TARGET,
                    'ratio_to_bare_at_least': RATIO_TARGET, **targets},
        'cases': cases,
        'churn': churn,
        'bench_wall_s': round(time.monotonic() - t0, 1),
    }
    emit(report, args.out)
    return 0


def _worker_main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--bare-worker', action='store_true')
    ap.add_argument('--churn-worker', action='store_true')
    ap.add_argument('--churn-publisher', action='store_true')
    ap.add_argument('--ring', type=int)
    ap.add_argument('--nodes')
    ap.add_argument('--rate', type=float)
    ap.add_argument('--duration', type=float)
    ap.add_argument('--executor', choices=('events', 'single'), default='events')
    ap.add_argument('--go')
    ap.add_argument('--timeout', type=float, default=60.0)
    ap.add_argument('--raw-latency', action='store_true')
    ap.add_argument('--reps', type=int, default=50)
    ap.add_argument('--messages', type=int, default=2000)
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    if args.bare_worker:
        return bare_worker(args)
    if args.churn_worker:
        return churn_worker(args)
    return churn_publisher()


if __name__ == '__main__':
    if len(sys.argv) > 1 and sys.argv[1] in ('--bare-worker', '--churn-worker',
                                              '--churn-publisher'):
        sys.exit(_worker_main())
    sys.exit(main())

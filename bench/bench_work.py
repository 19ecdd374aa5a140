"""Real work benchmark: consensus balancing against no redistribution, a central dispatcher,
work stealing and the lower bound, on sleep workers over DDS.

    .venv/bin/python bench/bench_work.py [--out runs/bench/work.json] [--quick]
                                         [--jobs N] [--ideal S] [--cases a,b,c,e]

Six agents of ``config/six_node_real.yaml`` (the paper's links and productivities 2, 0.75,
1.2, 1.7, 3.5, 2.1), each with a ``sleep_worker`` of speed p_i / tick period (0.1 s): 112.5
work units per second in all. ``--jobs`` jobs (default 2000) of exponential cost (seeded),
scaled so the ideal makespan Sum cost / Sum speed is ``--ideal`` seconds (default 60). Each
case is one ``lb-launch ... --executor sleep --bag`` run in its own ROS domain and, once it
runs (its tick 0; the dispatcher: its six workers seen), one ``lb-submit --wait --json`` of
every job at once, then ``lb-analyze --json`` of its bag:

- (a) ``consensus``: the local-voting protocol (the scenario's);
- (b) ``none``: ``--no-redistribution`` (every agent runs what it was given);
- (c) ``central``: ``lb-launch --central``: one queue, each worker takes the next job when
  free (``nodes/central_dispatcher``); the submission target does not matter there, so it
  runs once and stands for both submissions;
- (d) ``bound``: Sum cost / Sum speed, computed;
- (e) ``steal``: ``--balancing steal``: an agent about to idle takes waiting jobs from its
  most loaded neighbour over the same links;

each with every job submitted to agent 0 (``--agents 0``) and with each batch of 5 jobs to
an agent drawn uniformly (``--spread random``). Per case: makespan (lb-submit's: first call
to the last result), sojourn p50 / p95, messages between the balancers per job (LoadStamped,
TransferRequest, JobTransfer, TransferAck in the bag; for the dispatcher none, it talks to
the workers only), jobs moved between agents per job (the ledger's), jobs per agent.

Two more cases measure the real-job path itself: ``latency``: 300 tiny jobs (1e-6 work
units) one per call to the six idle agents in turn; submit-to-start = the worker's start
stamp minus the agent's acceptance stamp (JobResult), p50 / p95; ``throughput``: 6000 tiny
jobs in calls of 500 to all six agents (``worker_batch`` 100: a goal carries up to 100),
jobs per second from the first call to the last result.

The ``targets`` object holds the issue's targets as booleans. Prints the JSON, writes it to
--out and a bar chart of the makespans and p95 sojourns beside it (work.png). Progress on
stderr. About 15-20 minutes (case (b) with every job at agent 0 alone takes ~6).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import emit, proc_table  # noqa: E402

CONFIG = REPO / 'config' / 'six_node_real.yaml'
SPEEDS = (2.0, 0.75, 1.2, 1.7, 3.5, 2.1)  # p_i: work units per tick
TICK_S = 0.1
CAPACITY = sum(SPEEDS) / TICK_S  # work units per second of the six workers
BALANCING_TOPICS = ('load', 'request', 'transfer', 'transfer_ack')
TARGETS = {'consensus_vs_central_at_agent_0': 1.15, 'consensus_vs_central_random': 1.10,
           'consensus_vs_none_at_agent_0': 3.0, 'submit_to_start_p50_s': 0.020,
           'zero_cost_jobs_per_s': 1000.0}


def _bin(name: str) -> list[str]:
    script = Path(sys.executable).parent / name
    if script.exists():
        return [str(script)]
    module = {'lb-launch': 'launch', 'lb-submit': 'submit', 'lb-analyze': 'analyze'}[name]
    return [sys.executable, '-m', f'lb_consensus.cli.{module}']


def make_jobs(count: int, ideal_s: float, seed: int, path: Path, cost: float | None = None
              ) -> float:
    """``count`` jobs of exponential cost scaled to ``ideal_s`` seconds of the six workers
    (or all of ``cost``) as JSON lines; returns the total work."""
    rng = random.Random(seed)
    raw = [rng.expovariate(1.0) for _ in range(count)] if cost is None else [cost] * count
    scale = 1.0 if cost is not None else ideal_s * CAPACITY / sum(raw)
    costs = [c * scale for c in raw]
    with path.open('w') as f:
        for k, c in enumerate(costs):
            f.write(json.dumps({'key': f'w{k}', 'cost': c}) + '\n')
    return sum(costs)


def _domain(k: int) -> str:
    base = int(os.environ.get('ROS_DOMAIN_ID', '30'))
    return str(10 + (base - 10 + k) % 90)


def _log(text: str) -> None:
    print(f'bench-work: {text}', file=sys.stderr, flush=True)


def run_case(*, name: str, launch: list[str], submit: list[str], jobs: Path, work: Path,
             domain: str, duration: float, bag: bool = True, params: Path | None = None
             ) -> dict[str, Any]:
    """One lb-launch run with one lb-submit of ``jobs``; the summary of both (and the bag's
    counts)."""
    env = {**os.environ, 'ROS_DOMAIN_ID': domain, 'PYTHONUNBUFFERED': '1',  # logs as they come
           'ROS_AUTOMATIC_DISCOVERY_RANGE': os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE',
                                                          'LOCALHOST')}
    out = work / name
    out.mkdir(parents=True, exist_ok=True)
    args = _bin('lb-launch') + [str(CONFIG), '--executor', 'sleep', '--duration',
                                str(duration), *launch]
    if bag:
        args += ['--bag', str(out / 'bag')]
    if params is not None:
        args += ['--params-file', str(params)]
    t0 = time.monotonic()
    with open(out / 'launch.log', 'w') as log:
        launcher = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env,
                                    cwd=REPO, start_new_session=True)
        try:
            _wait_ready(out, '--central' in launch, launcher)
            _log(f'{name}: submitting')
            with open(out / 'submit.json', 'w') as sout, open(out / 'submit.err', 'w') as serr:
                subprocess.run(_bin('lb-submit') + [str(jobs), '--wait', '--json', '--progress',
                                                    '--discovery-timeout', '60', '--timeout',
                                                    str(duration), *submit],
                               stdout=sout, stderr=serr, env=env, cwd=REPO,
                               timeout=duration + 120)
            _log(f'{name}: lb-submit done')
        finally:
            if launcher.poll() is None:
                launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(120)
            except subprocess.TimeoutExpired:  # its children live in their own sessions
                _log(f'{name}: lb-launch did not stop in 120 s of SIGINT; killed')
                for pid in [launcher.pid, *_descendants(launcher.pid)]:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                launcher.wait()
    res: dict[str, Any] = {'case': name, 'wall_s': round(time.monotonic() - t0, 1)}
    try:
        summary = json.loads((out / 'submit.json').read_text())
    except (OSError, json.JSONDecodeError):
        err = (out / 'submit.err').read_text(errors='replace').strip().splitlines()
        return {**res, 'error': (err or ['no output'])[-1]}
    res.update({k: summary.get(k) for k in ('accepted', 'succeeded', 'failed', 'duplicates',
                                             'waiting', 'makespan_s', 'sojourn_p50_s',
                                             'sojourn_p95_s', 'ok')})
    if bag and (out / 'bag').exists():
        try:
            res.update(_bag_figures(out / 'bag', env, int(summary.get('accepted') or 0)))
        except Exception as err:  # a bag not closed: the case's figures say so
            res['bag_error'] = str(err)
    elif '--central' in launch:
        res.update(_central_figures(out / 'bag.logs', int(summary.get('accepted') or 0)))
    return res


def _wait_ready(out: Path, central: bool, launcher: subprocess.Popen) -> None:
    """Until the run is up (its tick 0 in the launcher's log; the dispatcher: all six
    workers seen), so every case's makespan starts with a working system; at most 180 s."""
    log, mark = ((out / 'bag.logs' / 'central_dispatcher.log', 'workers ready: 6 of 6')
                 if central else (out / 'launch.log', 'started the run after'))
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and launcher.poll() is None:
        if log.exists() and mark in log.read_text(errors='replace'):
            return
        time.sleep(0.1)
    _log(f'{out.name}: {mark!r} not in {log.name} (the submission goes anyway)')


def _descendants(pid: int) -> list[int]:
    table = proc_table()
    out, todo = [], [pid]
    while todo:
        pid = todo.pop()
        kids = [p for p, parent in table.items() if parent == pid]
        out += kids
        todo += kids
    return out


def _central_figures(logs: Path, jobs: int) -> dict[str, Any]:
    """The dispatcher's own counts (its last JSON line; a --central run has no bag): no
    messages between balancers, one move per job (dispatcher to worker)."""
    found: dict[str, Any] = {}
    for log in sorted(logs.glob('central_dispatcher*.log')):
        for line in log.read_text(errors='replace').splitlines():
            if line.startswith('{') and '"goals"' in line:
                try:
                    found = json.loads(line)
                except json.JSONDecodeError:
                    pass
    per = max(jobs, 1)
    return {'balancing_messages_per_job': 0.0, 'jobs_moved_per_job': 1.0,
            'dispatcher': found, 'dispatcher_messages_per_job':
            (found.get('messages', 0) / per) if found else None}


def _bag_figures(bag: Path, env: dict[str, str], jobs: int) -> dict[str, Any]:
    """Messages between the balancers and jobs moved, per job; jobs run per agent."""
    from lb_consensus.bags import bag_info

    counts: dict[str, int] = {}
    for topic, info in bag_info(bag).topics.items():
        kind = topic.rsplit('/', 1)[-1]
        counts[kind] = counts.get(kind, 0) + info.count
    per = max(jobs, 1)
    out: dict[str, Any] = {
        'messages': {k: counts.get(k, 0) for k in BALANCING_TOPICS},
        'balancing_messages_per_job': sum(counts.get(k, 0) for k in BALANCING_TOPICS) / per}
    an = subprocess.run(_bin('lb-analyze') + [str(bag), '--json', '--out',
                                              str(bag.parent / 'analysis')],
                        capture_output=True, text=True, env=env, cwd=REPO)
    try:
        report = json.loads(an.stdout)
    except json.JSONDecodeError:
        return {**out, 'analysis_error': (an.stderr.strip().splitlines() or ['?'])[-1]}
    ledger = report.get('ledger') or {}
    moved = (ledger.get('transfers') or {}).get('jobs_moved', 0)
    real = report.get('real_jobs') or {}
    out.update({'jobs_moved_per_job': moved / per, 'ledger_balanced': ledger.get('balanced'),
                'real_jobs_balanced': real.get('balanced'),
                'jobs_per_agent': [a.get('jobs_run') for a in real.get('per_agent', [])]})
    return out


def _latency(bag: Path) -> dict[str, Any]:
    """Submit-to-start of every result in the bag: the worker's start stamp minus the
    agent's acceptance stamp."""
    from lb_consensus.bags import iter_messages

    waits = []
    for m in iter_messages(bag, topics=['/lb/results']):
        r = m.msg
        sub = r.submitted.sec + r.submitted.nanosec * 1e-9
        start = r.started.sec + r.started.nanosec * 1e-9
        waits.append(start - sub)
    waits.sort()
    if not waits:
        return {'results': 0}
    return {'results': len(waits), 'submit_to_start_p50_s': statistics.median(waits),
            'submit_to_start_p95_s': waits[min(len(waits) - 1, int(0.95 * len(waits)))]}


def _plot(cases: list[dict[str, Any]], bound: float, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    shown = [c for c in cases if c.get('makespan_s')]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    names = [c['case'] for c in shown]
    a1.barh(names, [c['makespan_s'] for c in shown], color='tab:blue')
    a1.axvline(bound, color='k', ls='--', lw=1, label=f'bound {bound:.1f} s')
    a1.set_xlabel('makespan (s)')
    a1.legend(fontsize=8)
    a2.barh(names, [c.get('sojourn_p95_s') or 0 for c in shown], color='tab:orange')
    a2.set_xlabel('sojourn p95 (s)')
    a2.set_yticklabels([])
    fig.suptitle('six sleep workers (speeds 2, 0.75, 1.2, 1.7, 3.5, 2.1 per tick)')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


POLICIES = {'a': ('consensus', []), 'b': ('none', ['--no-redistribution']),
            'c': ('central', ['--central']), 'e': ('steal', ['--balancing', 'steal'])}
SUBMISSIONS = {'agent_0': ['--agents', '0'],
               'random': ['--spread', 'random', '--seed', '1', '--batch', '5']}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='runs/bench/work.json')
    ap.add_argument('--quick', action='store_true', help='200 jobs, 6 s ideal (a smoke run)')
    ap.add_argument('--jobs', type=int, default=2000)
    ap.add_argument('--ideal', type=float, default=60.0, help='ideal makespan, seconds')
    ap.add_argument('--cases', default='a,b,c,e,latency,throughput')
    args = ap.parse_args(argv)
    if args.quick:
        args.jobs, args.ideal = 200, 6.0
    wanted = args.cases.split(',')
    t_start = time.monotonic()
    out_path = Path(args.out)
    work = Path(tempfile.mkdtemp(prefix='bench_work_'))
    jobs = work / 'jobs.jsonl'
    total = make_jobs(args.jobs, args.ideal, 7, jobs)
    bound = total / CAPACITY
    slow = total / (SPEEDS[0] / TICK_S)  # agent 0 alone
    cases: list[dict[str, Any]] = []
    k = 0
    for key in ('a', 'b', 'c', 'e'):
        if key not in wanted:
            continue
        policy, flags = POLICIES[key]
        for where, sub in SUBMISSIONS.items():
            if key == 'c' and where == 'random':
                continue  # one queue: where the jobs are submitted does not matter
            name = f'{policy}_{where}' if key != 'c' else policy
            _log(f'case {name} ({args.jobs} jobs, bound {bound:.1f} s)')
            duration = (slow if key == 'b' and where == 'agent_0' else 3 * bound) + 120
            res = run_case(name=name, launch=flags, submit=sub, jobs=jobs, work=work,
                           domain=_domain(k), duration=duration)
            res.update(policy=policy, submission=where)
            if res.get('makespan_s'):
                res['makespan_over_bound'] = res['makespan_s'] / bound
            _log(json.dumps({x: res.get(x) for x in ('case', 'makespan_s', 'sojourn_p95_s',
                                                      'succeeded', 'error')}))
            cases.append(res)
            k += 1
    extra: dict[str, Any] = {}
    params = work / 'batch.yaml'
    params.write_text('/**:\n  ros__parameters:\n    worker_batch: 100\n')
    if 'latency' in wanted:
        tiny = work / 'tiny.jsonl'
        make_jobs(300, 0.0, 1, tiny, cost=1e-6)
        _log('case latency (300 tiny jobs, one per call)')
        res = run_case(name='latency', launch=[], submit=['--batch', '1'], jobs=tiny,
                       work=work, domain=_domain(k), duration=120)
        k += 1
        if (work / 'latency' / 'bag').exists():
            res.update(_latency(work / 'latency' / 'bag'))
        extra['latency'] = res
    if 'throughput' in wanted:
        many = work / 'many.jsonl'
        count = 1200 if args.quick else 6000
        make_jobs(count, 0.0, 2, many, cost=1e-6)
        _log(f'case throughput ({count} tiny jobs, calls of 500, worker_batch 100)')
        res = run_case(name='throughput', launch=[], submit=['--batch', '500'], jobs=many,
                       work=work, domain=_domain(k), duration=120, bag=False, params=params)
        if res.get('makespan_s'):
            res['jobs_per_s'] = (res.get('succeeded') or 0) / res['makespan_s']
        extra['throughput'] = res
    by = {c['case']: c for c in cases}

    def ms(name: str) -> float:
        return (by.get(name) or {}).get('makespan_s') or math.nan

    central = ms('central')
    ratios = {'consensus_vs_central_at_agent_0': ms('consensus_agent_0') / central,
              'consensus_vs_central_random': ms('consensus_random') / central,
              'none_vs_consensus_at_agent_0': ms('none_agent_0') / ms('consensus_agent_0'),
              'steal_vs_consensus_at_agent_0': ms('steal_agent_0') / ms('consensus_agent_0'),
              'steal_vs_consensus_random': ms('steal_random') / ms('consensus_random')}
    lat = extra.get('latency', {}).get('submit_to_start_p50_s', math.nan)
    rate = extra.get('throughput', {}).get('jobs_per_s', math.nan)
    r, t = ratios, TARGETS
    targets = {
        'consensus_within_1_15x_central_at_agent_0':
            r['consensus_vs_central_at_agent_0'] <= t['consensus_vs_central_at_agent_0'],
        'consensus_within_1_10x_central_random':
            r['consensus_vs_central_random'] <= t['consensus_vs_central_random'],
        'consensus_3x_better_than_none_at_agent_0':
            r['none_vs_consensus_at_agent_0'] >= t['consensus_vs_none_at_agent_0'],
        'submit_to_start_p50_under_20_ms': lat < t['submit_to_start_p50_s'],
        'zero_cost_jobs_at_least_1000_per_s': rate >= t['zero_cost_jobs_per_s'],
        'every_job_succeeded_once': all(
            c.get('succeeded') == c.get('accepted') and c.get('accepted') and
            not c.get('duplicates') and not c.get('waiting')
            for c in [*cases, *extra.values()]),
    }
    report = {
        'setup': {'config': 'config/six_node_real.yaml', 'speeds_per_tick': SPEEDS,
                  'tick_s': TICK_S, 'capacity_work_per_s': CAPACITY, 'jobs': args.jobs,
                  'cost': 'exponential, scaled to the ideal makespan', 'work': total},
        'bound': {'case': 'bound', 'makespan_s': bound},
        'cases': cases, **extra,
        'ratios': {k: (None if math.isnan(v) else v) for k, v in ratios.items()},
        'targets': targets, 'target_values': TARGETS,
        'bench_wall_s': round(time.monotonic() - t_start, 1),
    }
    emit(report, out_path)
    try:
        _plot(cases, bound, out_path.with_suffix('.png'))
    except Exception as err:  # the JSON is the result; the chart is a view of it
        _log(f'no chart: {err}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

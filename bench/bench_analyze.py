"""Benchmark of lb-analyze's reading: a synthetic bag of 10^6 messages, load_run + metrics.

Writes a bag (1024 agents x ~976 ticks of LoadStamped plus one TopologyUpdate per tick,
scenario config/ring_1024.yaml) with bags.BagWriter, timing the writing separately, then
runs ``analysis.load_run`` + ``analysis.metrics`` in a fresh subprocess (so its peak RSS,
``resource.getrusage``, is the analysis alone). Prints JSON with pass/fail against 30 s and
1 GB; ``--out FILE`` also writes it there.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from lb_consensus import bags  # noqa: E402

PKG = 'lb_consensus_msgs/msg/'
LIMIT_S = 30.0
LIMIT_MB = 1024.0


def write_bag(path: Path, agents: int, ticks: int) -> dict:
    store = bags.typestore()
    text = (REPO / 'config' / 'ring_1024.yaml').read_text()
    T = store.types
    time_ = T['builtin_interfaces/msg/Time']
    header = T['std_msgs/msg/Header']
    load = T[PKG + 'LoadStamped']
    topo = T[PKG + 'TopologyUpdate']
    start = 1_700_000_000 * 10**9
    period = 100_000_000
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 1000, agents)
    p = rng.uniform(0.5, 3.5, agents)
    t0 = time.perf_counter()
    with bags.BagWriter(path, store=store) as w:
        w.add_topic('/lb/control', PKG + 'RunControl')
        ctrl = T[PKG + 'RunControl'](header=header(stamp=time_(sec=start // 10**9, nanosec=0),
                                                   frame_id=''),
                                     start_time=time_(sec=start // 10**9, nanosec=0),
                                     tick_period=0.1, ticks=ticks, scenario_name='ring_1024',
                                     scenario_yaml=text, mode='paper')
        w.write('/lb/control', store.serialize_cdr(ctrl, PKG + 'RunControl'), start - 1)
        topics = [f'/lb/agent_{i}/load' for i in range(agents)]
        for name in topics:
            w.add_topic(name, PKG + 'LoadStamped')
        w.add_topic('/lb/topology', PKG + 'TopologyUpdate')
        ring = np.arange(agents)
        src = np.concatenate([ring, (ring + 1) % agents]).astype(np.uint32)
        dst = np.concatenate([(ring + 1) % agents, ring]).astype(np.uint32)
        count = 1
        for t in range(ticks):
            base = start + t * period
            msg = topo(header=header(stamp=time_(sec=base // 10**9, nanosec=base % 10**9),
                                     frame_id=''), tick=t, source_agents=src,
                       target_agents=dst)
            w.write('/lb/topology', store.serialize_cdr(msg, PKG + 'TopologyUpdate'), base)
            count += 1
            q = np.maximum(q - p + rng.normal(0, 1, agents), 0)
            for i in range(agents):
                ns = base + 1000 + i
                msg = load(header=header(stamp=time_(sec=ns // 10**9, nanosec=ns % 10**9),
                                         frame_id=f'agent_{i}'),
                           agent_id=i, tick=t, queue_length=float(q[i]),
                           productivity=float(p[i]), load=float(q[i] / p[i]), jobs_queued=0,
                           jobs_arrived=0, jobs_completed=0, jobs_sent=0, jobs_received=0,
                           work_completed=0.0, work_sent=0.0, work_received=0.0,
                           transfers_pending=0, work_pending=0.0, step_size=0.1, control=0.0)
                w.write(topics[i], store.serialize_cdr(msg, PKG + 'LoadStamped'), ns + 200_000)
                count += 1
            if t % 50 == 0:
                w.flush()
    return {'messages': count, 'write_s': round(time.perf_counter() - t0, 2),
            'bag_mb': round(sum(f.stat().st_size for f in path.iterdir()) / 2**20, 1)}


CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from lb_consensus import analysis
run = analysis.load_run(sys.argv[1])
t1 = time.perf_counter()
met = analysis.metrics(run)
t2 = time.perf_counter()
print(json.dumps({'load_run_s': t1 - t0, 'metrics_s': t2 - t1, 'wall_s': t2 - t0,
                  'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  'ticks_read': run.ticks, 'scenario_agents': run.n,
                  'messages_read': run.message_count,
                  'final_err': float(met['err'][-1])}))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--agents', type=int, default=1024)
    ap.add_argument('--ticks', type=int, default=976)
    ap.add_argument('--out', type=Path)
    ap.add_argument('--keep', type=Path, help='write the bag here and keep it')
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix='lb_bench_analyze_'))
    bag = args.keep or tmp / 'bag'
    try:
        written = write_bag(bag, args.agents, args.ticks)
        proc = subprocess.run([sys.executable, '-c', CHILD, str(bag)], capture_output=True,
                              text=True, cwd=REPO)
        if proc.returncode != 0:
            print(json.dumps({'error': proc.stderr.strip().splitlines()[-1:]}))
            return 1
        got = json.loads(proc.stdout)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {
        'bench': 'analyze', 'agents': args.agents, 'ticks': args.ticks, **written,
        **{k: round(v, 3) if isinstance(v, float) else v for k, v in got.items()},
        'limits': {'wall_s': LIMIT_S, 'peak_rss_mb': LIMIT_MB},
        'pass': bool(got['wall_s'] < LIMIT_S and got['peak_rss_mb'] < LIMIT_MB),
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + '\n')
    return 0 if result['pass'] else 1


if __name__ == '__main__':
    sys.exit(main())

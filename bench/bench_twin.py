"""The DDS run against its twins: DDS ensembles analysed against the simulator and the
averaged model (issue 14's targets), as JSON with a ``targets`` object of booleans.

    .venv/bin/python bench/bench_twin.py [--out runs/bench/twin.json] [--cases six_node,...]
        [--replicas R] [--keep DIR]

For each case it runs ``lb-launch CONFIG --mode jobs --replicas R --bag DIR/<case>`` (one
replica after another: K = 1, so no replica slows another down), then ``lb-analyze
DIR/<case> --json --eps ...`` on the ensemble, and reports per case:

- ``coverage``: the mean pooled share of the runs' (tick, agent) loads inside the
  simulator's pointwise 1-99 % band, over ticks 0-100 and the whole run (target >= 95 %),
  beside what a run of the simulator itself gets (``faithful``);
- ``distance``: each run's max_t ||x_t - xbar(tau_t)||^2 and whether it lies in the
  0.5-99.5 % range of the same statistic over the simulator's replicas;
- ``floor``: the DDS ensemble's mean-square floor against the simulator's (within +-30 %);
- ``time_to_eps``: per eps, the mean-square T(eps) of the DDS ensemble and of the
  simulator, and the averaged model's, where eps >= 10x the floor (within 10 %);
- ``late_phases``: the agents' late phases (a busy machine makes late flows).

Cases: ``six_node`` (the demo scenario, R = 8), ``six_node_arrivals`` (R = 4) and
``ring_64`` (64 agents on a ring with random links, in agent_hosts of 16, 0.2 s ticks;
R = 4). About 25 minutes for all three.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import emit  # noqa: E402

BIN = Path(sys.executable).parent
EPS = ('0.1', '1', '10', '100', '1000', '10000')
# name: (config, replicas, extra lb-launch options)
CASES: dict[str, tuple[str, int, list[str]]] = {
    'six_node': ('config/six_node.yaml', 8, []),
    'six_node_arrivals': ('config/six_node_arrivals.yaml', 4, []),
    'ring_64': ('config/ring_64.yaml', 4, ['--agents-per-process', '16',
                                          '--tick-period', '0.2']),
}
COVERAGE_TARGET = 0.95
FLOOR_TOLERANCE = 0.30
T_TOLERANCE = 0.10


def _run(cmd: list[str], log: Path, env: dict[str, str]) -> int:
    with log.open('w') as f:
        return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env,
                              cwd=REPO).returncode


def _late_phases(case_dir: Path) -> list[int]:
    """Late phases per replica, from the ensemble.json that lb-launch --replicas wrote."""
    runs = json.loads((case_dir / 'ensemble.json').read_text())['runs']
    return [int(r['late_phases']) for r in runs if r.get('late_phases') is not None]


def _case(name: str, replicas: int, base: Path, env: dict[str, str]) -> dict[str, Any]:
    config, default_r, extra = CASES[name]
    r = replicas or default_r
    case_dir = base / name
    shutil.rmtree(case_dir, ignore_errors=True)
    t0 = time.monotonic()
    rc = _run([str(BIN / 'lb-launch'), config, '--mode', 'jobs', '--replicas', str(r),
               '--parallel', '1', '--bag', str(case_dir), *extra],
              base / f'{name}.launch.log', env)
    launch_s = time.monotonic() - t0
    if rc != 0:
        return {'error': f'lb-launch exited {rc} (see {base / f"{name}.launch.log"})'}
    t0 = time.monotonic()
    proc = subprocess.run([str(BIN / 'lb-analyze'), str(case_dir), '--json',
                           '--out', str(base / f'{name}_analysis'), '--eps', *EPS],
                          capture_output=True, text=True, env=env, cwd=REPO)
    if proc.returncode != 0:
        return {'error': f'lb-analyze exited {proc.returncode}: {proc.stderr[-500:]}'}
    twin = json.loads(proc.stdout)['twin']
    return _summary(twin, r, launch_s, time.monotonic() - t0, _late_phases(case_dir))


def _summary(twin: dict[str, Any], r: int, launch_s: float, analyze_s: float,
             late: list[int]) -> dict[str, Any]:
    band = next(c for c in twin['coverage'] if c['low'] == 'q01')
    runs = twin['runs']
    dist = [run['distance'] for run in runs if run.get('distance')]
    floor = twin['floor']
    rows = []
    for row in twin['time_to_eps']:
        if not row.get('applies'):
            continue
        ms_dds, ms_sim = row.get('mean_square_dds'), row.get('mean_square_sim')
        rows.append({'eps': row['eps'], 'mean_square_dds': ms_dds, 'mean_square_sim': ms_sim,
                     'dds_vs_sim': row.get('dds_vs_sim'),
                     'averaged_model': row.get('averaged_model'),
                     'averaged_trajectory': row.get('averaged_trajectory'),
                     'ok': (ms_dds is not None and ms_sim is not None and ms_sim > 0 and
                            abs(ms_dds - ms_sim) <= T_TOLERANCE * ms_sim)})
    return {
        'replicas': r, 'launch_s': round(launch_s, 1), 'analyze_s': round(analyze_s, 1),
        'sim_replicas': twin['sim']['replicas'],
        'coverage': {'transient': band['transient'], 'whole': band['whole'],
                     'faithful': band['faithful'],
                     'per_run': [[run['coverage'][0]['transient'],
                                  run['coverage'][0]['whole']] for run in runs]},
        'distance': {'runs': [d['run_max'] for d in dist],
                     'inside': [d['inside'] for d in dist],
                     'replicas_q005': dist[0]['replicas_q005'] if dist else None,
                     'replicas_q995': dist[0]['replicas_q995'] if dist else None},
        'floor': {'dds': floor['measured'], 'sim': floor['sim'], 'ratio': floor['ratio']},
        'time_to_eps': rows,
        'late_phases': late,
    }


def _targets(cases: dict[str, dict[str, Any]]) -> dict[str, bool]:
    out = {}
    for name, c in cases.items():
        if 'error' in c:
            out[f'{name}_ran'] = False
            continue
        cov = c['coverage']
        out[f'{name}_coverage_transient_ge_95'] = cov['transient'] >= COVERAGE_TARGET
        out[f'{name}_coverage_whole_ge_95'] = cov['whole'] >= COVERAGE_TARGET
        if c['distance']['inside']:
            out[f'{name}_distance_inside_sim_range'] = all(c['distance']['inside'])
        ratio = c['floor']['ratio']
        out[f'{name}_floor_within_30pct'] = ratio is not None and \
            abs(ratio - 1) <= FLOOR_TOLERANCE
        if name == 'six_node' and c['time_to_eps']:
            out[f'{name}_mean_square_T_within_10pct'] = all(r['ok'] for r in c['time_to_eps'])
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default=str(REPO / 'runs' / 'bench' / 'twin.json'))
    parser.add_argument('--cases', default=','.join(CASES),
                        help=f'comma-separated, of {", ".join(CASES)}')
    parser.add_argument('--replicas', type=int, default=0,
                        help="DDS runs per case (default: the case's)")
    parser.add_argument('--keep', help='keep the bags and analyses in DIR')
    args = parser.parse_args()
    names = [c for c in args.cases.split(',') if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        print(f'bench_twin: --cases: {unknown[0]!r} is not a case; expected {", ".join(CASES)}',
              file=sys.stderr)
        return 2
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='lb_twin_'))
    base.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    cases = {}
    for name in names:
        print(f'bench_twin: {name} ...', file=sys.stderr, flush=True)
        cases[name] = _case(name, args.replicas, base, env)
    report = {'bench': 'twin', 'machine': {'cpus': os.cpu_count()}, 'cases': cases,
              'targets': _targets(cases), 'kept': str(base) if args.keep else None}
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)
    emit(report, args.out)
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Simulator benchmark: fluid agent-ticks per second and the paper's 1024-agent jobs runs.

    .venv/bin/python bench/bench_sim.py [--out runs/bench/sim.json] [--quick]

(a) fluid (paper) mode on ring_1024 (1024 agents, ring + 1024 random links per tick, normal
noise, delays 0/1): agent-ticks per second, median of 3 runs, with one and two worker
processes, beside the one-loop-per-agent pure-Python reference (``sim.reference_fluid``,
``protocol.local_voting`` per agent) timed on a few ticks; (b) jobs mode on ring_1024 and
ring_1024_initial (10^6 jobs) with and without redistribution, each case in a subprocess:
wall seconds, peak RSS (VmHWM) and makespan; (c) the jobs-mode ensemble of six_node (200
replicas, 400 ticks, the ensemble bands included): wall seconds and agent-ticks per second
with two worker processes against one (the baseline, same run), median of 3 repeats;
(d) ``fluid_command``: the ``lb-sim`` command as a user runs it, in a subprocess (ring_1024
with its arrival stream, ``--mode paper --replicas 64 --ticks 600 --workers 2
--record-every 10``: the averaged-model distance, the bands, sim.npz and bands.png):
agent-ticks/s over the command's whole wall time, median of 3, and the ratio of case (a)'s
2-worker kernel rate to it (target: within 1.5x), plus the ratio to kernel runs made just
before each command run (the machine is shared: the pair is less exposed to drift);
``fluid_command_no_plot`` the same with ``--no-plot`` (no bands.png, no matplotlib).
Prints the JSON and writes it to --out.
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # before numpy: no spinning BLAS threads

import argparse  # noqa: E402
from dataclasses import replace  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from lb_consensus.core.scenario import Arrivals, load_scenario  # noqa: E402
from lb_consensus.core.sim import reference_fluid, simulate  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import emit  # noqa: E402

FLUID_TARGET = 20e6  # agent-ticks per second
ENSEMBLE_WALL_TARGET = 30.0  # seconds: six_node jobs, 200 replicas x 400 ticks, 2 workers
ENSEMBLE_BEFORE_S = 179.0  # the same case before the replica blocks (issue 14)
JOBS_WALL_TARGET = 30.0  # seconds per case
JOBS_RSS_TARGET = 2048.0  # MiB per case
COMMAND_RATIO_TARGET = 1.5  # lb-sim's agent-ticks/s within 1.5x of the fluid kernel's
COMMAND_BEFORE = 6.3e6  # agent-ticks/s of the fluid command before (issue 14)


def _peak_rss_mib() -> float:
    """This process's peak resident set (VmHWM), MiB."""
    try:
        for line in Path('/proc/self/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _kernel_scenario():
    """ring_1024's network, noise and delays; initial queues instead of the 10^6-job
    stream (drawing the stream is a fixed set-up cost of ~0.1 s, not a per-tick one)."""
    base = load_scenario(REPO / 'config' / 'ring_1024.yaml')
    q0 = np.random.default_rng(0).uniform(0.0, 2000.0, base.n)
    return base.with_changes(arrivals=Arrivals(), agents=replace(
        base.agents, initial_queue=tuple(float(v) for v in q0)))


def fluid_bench(*, replicas: int, ticks: int, ref_ticks: int, repeats: int) -> dict:
    """Agent-ticks/s of the fluid mode (1 and 2 workers) and of the per-agent reference."""
    s = _kernel_scenario()
    work = s.n * replicas * ticks
    out: dict = {'scenario': 'ring_1024 network, mode paper, initial queues U[0, 2000], '
                 'no arrival stream', 'agents': s.n, 'replicas': replicas,
                 'ticks': ticks, 'links': f'ring + {s.links.extra_links} random pairs/tick',
                 'noise': f'{s.measurement.noise} sigma {s.measurement.sigma_own}',
                 'delay_probabilities': list(s.measurement.delay_probabilities),
                 'repeats': repeats}
    simulate(s, mode='paper', replicas=2, ticks=5, theory=False)  # warm-up
    for workers in (1, 2):
        walls = []
        for _ in range(repeats):
            res = simulate(s, mode='paper', replicas=replicas, ticks=ticks, record_every=10,
                           theory=False, workers=workers)
            walls.append(res.wall_s)
        med = statistics.median(walls)
        out[f'workers_{workers}'] = {'wall_s': [round(w, 4) for w in walls],
                                     'agent_ticks_per_s': work / med}
        out['final_err'] = res.summary()['final_err']
    res = simulate(s, mode='paper', replicas=replicas, ticks=ticks, record_every=10,
                   theory=False, noise_sampling='link')
    out['per_link_noise_workers_1'] = {'wall_s': round(res.wall_s, 4),
                                       'agent_ticks_per_s': work / res.wall_s}
    t0 = time.perf_counter()
    reference_fluid(s, ticks=ref_ticks, replicas=1)
    ref_wall = time.perf_counter() - t0
    ref_rate = s.n * ref_ticks / ref_wall
    best = max(out['workers_1']['agent_ticks_per_s'], out['workers_2']['agent_ticks_per_s'])
    out['reference_python'] = {'ticks': ref_ticks, 'replicas': 1, 'wall_s': round(ref_wall, 4),
                               'agent_ticks_per_s': ref_rate}
    out['speedup_vs_reference'] = {
        'workers_1': out['workers_1']['agent_ticks_per_s'] / ref_rate,
        'workers_2': out['workers_2']['agent_ticks_per_s'] / ref_rate}
    out['target_agent_ticks_per_s'] = FLUID_TARGET
    out['pass'] = best >= FLUID_TARGET
    return out


def _lb_sim() -> list[str]:
    """The lb-sim console script beside this Python (a venv's), else ``python -m``."""
    script = Path(sys.executable).parent / 'lb-sim'
    return [str(script)] if script.exists() else [sys.executable, '-m',
                                                  'lb_consensus.cli.sim']


def command_bench(*, replicas: int, ticks: int, repeats: int, kernel_rate: float,
                  extra: tuple[str, ...] = ()) -> dict:
    """(d) the lb-sim command on ring_1024 (fluid, its stream, the theory distance, bands,
    files, the plot) in a subprocess running this checkout: wall, agent-ticks/s and the
    ratio of the fluid kernel's 2-worker rate (``kernel_rate``, case (a)) to it.

    Before each command run the kernel runs once more (case (a)'s settings, 2 workers, in
    this process), so ``ratio_interleaved`` compares neighbours in time.
    """
    s = load_scenario(REPO / 'config' / 'ring_1024.yaml')
    kernel_s = _kernel_scenario()
    work = s.n * replicas * ticks
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p])}
    walls, sim_walls, kernel_rates = [], [], []
    options = ['--mode', 'paper', '--replicas', str(replicas), '--ticks', str(ticks),
               '--workers', '2', '--record-every', '10', *extra]
    shown = 'lb-sim config/ring_1024.yaml ' + ' '.join(options)
    with tempfile.TemporaryDirectory(prefix='bench_sim_') as tmp:
        args = _lb_sim() + [str(REPO / 'config' / 'ring_1024.yaml'), *options, '--out', tmp,
                            '--json', '--no-progress']
        for _ in range(repeats):
            res = simulate(kernel_s, mode='paper', replicas=64, ticks=300, record_every=10,
                           theory=False, workers=2)
            kernel_rates.append(kernel_s.n * 64 * 300 / res.wall_s)
            t0 = time.perf_counter()
            proc = subprocess.run(args, capture_output=True, text=True, check=False,
                                  cwd=REPO, env=env)
            walls.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                return {'command': shown, 'pass': False,
                        'error': proc.stderr.strip().splitlines()[-1:]}
            summary = json.loads(proc.stdout)
            sim_walls.append(summary['wall_s'])
        files = {p.name: p.stat().st_size for p in sorted(Path(tmp).iterdir())}
    med = statistics.median(walls)
    rate = work / med
    interleaved = statistics.median(kernel_rates)
    return {
        'command': shown,
        'agents': s.n, 'replicas': replicas, 'ticks': ticks, 'repeats': repeats,
        'wall_s': [round(w, 3) for w in walls], 'median_wall_s': round(med, 3),
        'simulate_wall_s': [round(w, 3) for w in sim_walls],
        'outside_simulate_s': round(med - statistics.median(sim_walls), 3),
        'agent_ticks_per_s': rate, 'files_bytes': files,
        'kernel_agent_ticks_per_s': kernel_rate,
        'ratio_kernel_to_command': kernel_rate / rate,
        'kernel_interleaved_agent_ticks_per_s': interleaved,
        'ratio_interleaved': interleaved / rate,
        'before_agent_ticks_per_s': COMMAND_BEFORE,
        'target_ratio': COMMAND_RATIO_TARGET,
        'pass': kernel_rate / rate <= COMMAND_RATIO_TARGET,
    }


def jobs_case(name: str, redistribution: bool) -> dict:
    """One jobs-mode run (called in a child process)."""
    s = load_scenario(REPO / 'config' / f'{name}.yaml')
    t0 = time.perf_counter()
    res = simulate(s, mode='jobs', redistribution=redistribution, record_every=10,
                   theory=False)
    wall = time.perf_counter() - t0
    sm = res.summary()
    return {'scenario': name, 'redistribution': redistribution, 'wall_s': round(wall, 3),
            'peak_rss_mib': round(_peak_rss_mib(), 1), 'makespan': sm['makespan'],
            'jobs': sm['jobs'], 'ticks': sm['ticks'], 'final_err': sm['final_err'],
            'peak_max_dev': sm['peak_max_dev'], 'mean_max_dev': sm['mean_max_dev'],
            'sojourn': sm.get('sojourn'), 'jobs_moved': float(res.metrics['jobs_moved'][-1, 0]),
            'conservation_check': _check(res)}


def _check(res) -> bool:
    led = res.engines[0].check()
    return led.arrived_count == res.jobs and led.in_flight_count == 0


def jobs_bench() -> list[dict]:
    """The four paper cases, each in its own process (wall and peak memory per case)."""
    cases = []
    for name in ('ring_1024', 'ring_1024_initial'):
        for red in (True, False):
            proc = subprocess.run(
                [sys.executable, __file__, '--case', name, '--redistribution', str(int(red))],
                capture_output=True, text=True, check=False, cwd=REPO,
                env={**os.environ, 'OPENBLAS_NUM_THREADS': '1'})
            if proc.returncode != 0:
                cases.append({'scenario': name, 'redistribution': red,
                              'error': proc.stderr.strip().splitlines()[-1:]})
                continue
            case = json.loads(proc.stdout)
            case['pass'] = (case['wall_s'] < JOBS_WALL_TARGET
                            and case['peak_rss_mib'] < JOBS_RSS_TARGET
                            and case['conservation_check'])
            cases.append(case)
    return cases


def ensemble_bench(*, replicas: int, ticks: int, repeats: int) -> dict:
    """six_node in jobs mode: R replicas with their bands, workers 1 (baseline) and 2."""
    from lb_consensus.core.ensemble import simulate_ensemble

    s = load_scenario(REPO / 'config' / 'six_node.yaml')
    work = s.n * replicas * ticks
    out: dict = {'scenario': 'six_node', 'mode': 'jobs', 'agents': s.n,
                 'replicas': replicas, 'ticks': ticks, 'repeats': repeats,
                 'before_s': ENSEMBLE_BEFORE_S}
    simulate_ensemble(s, replicas=2, ticks=5, mode='jobs')  # warm-up (imports, theory)
    bands = {}
    for workers in (1, 2):
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            ens = simulate_ensemble(s, replicas=replicas, ticks=ticks, mode='jobs',
                                    workers=workers)
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        bands[workers] = ens.bands
        out[f'workers_{workers}'] = {'wall_s': [round(w, 3) for w in walls],
                                     'median_wall_s': round(med, 3),
                                     'agent_ticks_per_s': work / med,
                                     'replica_blocks': ens.result.extra['replica_blocks']}
        if workers == 1:
            leds = [e.check() for e in ens.result.engines]
            out['conservation_check'] = all(led.in_flight_count == 0 for led in leds) and \
                sum(led.arrived_count for led in leds) == replicas * ens.result.jobs
    out['same_bands_workers_1_2'] = all(
        np.array_equal(v, bands[2].arrays()[k]) for k, v in bands[1].arrays().items())
    out['floor'] = {'mean': bands[1].floor, 'q05': bands[1].floor_q05,
                    'q95': bands[1].floor_q95}
    w2 = out['workers_2']['median_wall_s']
    out['speedup_workers_2_vs_1'] = out['workers_1']['median_wall_s'] / w2
    out['speedup_vs_before'] = ENSEMBLE_BEFORE_S / w2
    out['target_wall_s'] = ENSEMBLE_WALL_TARGET
    out['pass'] = bool(w2 < ENSEMBLE_WALL_TARGET and out['conservation_check']
                       and out['same_bands_workers_1_2'])
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; JSON on stdout and in --out."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default='runs/bench/sim.json')
    ap.add_argument('--quick', action='store_true', help='fewer ticks (a smoke run)')
    ap.add_argument('--case', help=argparse.SUPPRESS)
    ap.add_argument('--redistribution', type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(jobs_case(args.case, bool(args.redistribution))))
        return 0
    t0 = time.perf_counter()
    fluid = fluid_bench(replicas=64, ticks=60 if args.quick else 300,
                        ref_ticks=1 if args.quick else 3, repeats=1 if args.quick else 3)
    command = command_bench(replicas=64, ticks=60 if args.quick else 600,
                            repeats=1 if args.quick else 3,
                            kernel_rate=fluid['workers_2']['agent_ticks_per_s'])
    no_plot = command_bench(replicas=64, ticks=60 if args.quick else 600,
                            repeats=1 if args.quick else 3,
                            kernel_rate=fluid['workers_2']['agent_ticks_per_s'],
                            extra=('--no-plot',))
    jobs = [] if args.quick else jobs_bench()
    ensemble = ensemble_bench(replicas=20 if args.quick else 200, ticks=400,
                              repeats=1 if args.quick else 3)
    report = {
        'machine': {'cpus': os.cpu_count(), 'python': platform.python_version(),
                    'numpy': np.__version__, 'processor': platform.processor()},
        'fluid': fluid,
        'fluid_command': command,
        'fluid_command_no_plot': no_plot,
        'jobs': jobs,
        'jobs_ensemble': ensemble,
        'targets': {'fluid_agent_ticks_per_s': FLUID_TARGET,
                    'fluid_command_within_1_5x_kernel': COMMAND_RATIO_TARGET,
                    'jobs_wall_s': JOBS_WALL_TARGET, 'jobs_peak_rss_mib': JOBS_RSS_TARGET,
                    'jobs_ensemble_wall_s': ENSEMBLE_WALL_TARGET},
        'pass': bool(fluid['pass'] and command['pass'] and all(c.get('pass') for c in jobs)
                     and ensemble['pass']),
        'bench_wall_s': round(time.perf_counter() - t0, 2),
    }
    emit(report, args.out)
    return 0


if __name__ == '__main__':
    sys.exit(main())

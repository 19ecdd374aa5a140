#!/usr/bin/env python3
"""make demo-work: six agents run real commands (hashing and compressing files), submitted with
lb-submit, and lb-analyze reports their timeline.

``scripts/demo_work.py [--out runs/demo-work] [--files 40] [--jobs 200] [--seed 1]
[--timeout 300]``:

1. writes ``--files`` files of random bytes (256 KiB to 3 MiB, from ``--seed``) under
   OUT/input;
2. starts ``lb-launch config/six_node_real.yaml --executor action --bag OUT/bag`` and a
   ``command_worker`` per agent allowing ``sha256sum`` and ``gzip`` (docs/workers.md);
3. once the run ticks, submits ``--jobs`` jobs (OUT/jobs.jsonl) to agent 0 with ``lb-submit
   --agents 0 --wait``: each file in turn gets ``sha256sum``, ``gzip -1 -c``, ``gzip -c``,
   ``gzip -9 -c`` (the output is discarded), and so on; a job's cost is proportional to its
   file's size (``COST_PER_MIB`` work units per MiB, by command); the protocol spreads them
   from agent 0 over the six agents;
4. when every job has its result, stops the run (SIGINT: the bag is closed) and the workers;
5. ``lb-analyze OUT/bag --out OUT/report`` (the report with the per-agent job timeline
   ``jobs_gantt.png``, utilisation, sojourn); OUT/summary.json has lb-submit's summary and the
   analysis' ``real_jobs``;
6. the same jobs through the central dispatcher (:func:`central_run`, ``lb-launch
   --central``): lb-submit's makespan and sojourn beside the consensus run's.

Prints where the report is and the makespan, sojourn and utilisation per agent. Exit code 0
when every job succeeded and the bag balances, 1 otherwise, 2 on a bad option. Each child's
output is in OUT/logs. ROS_DOMAIN_ID is the caller's (the Makefile picks one).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from lb_consensus.cli.faults_real import stop_workers  # noqa: E402
from lb_consensus.nodes import launch_plan  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config' / 'six_node_real.yaml'
AGENTS = 6  # six_node_real
ALLOWED = ('sha256sum', 'gzip')
# per file, in turn: the command line (the file's path appended) and its work units per MiB
COMMANDS: tuple[tuple[tuple[str, ...], float], ...] = (
    (('sha256sum',), 0.25), (('gzip', '-1', '-c'), 1.0), (('gzip', '-c'), 1.0),
    (('gzip', '-9', '-c'), 1.2), (('sha256sum', '-b'), 0.25))
SIZES = (256 * 1024, 3 * 1024 * 1024)  # a file's size, bytes: lowest, highest
MIB = 1024 * 1024


def executable(name: str) -> str:
    """A console script of this venv (next to the interpreter), else one on PATH."""
    try:
        return launch_plan.executable(name)
    except launch_plan.LaunchError as err:
        raise SystemExit(f'demo_work: {err}') from None


# -- the inputs -----------------------------------------------------------------------------

def write_files(folder: Path, count: int, seed: int) -> list[Path]:
    """``count`` files of random bytes, sizes uniform in SIZES (the same for a seed)."""
    rng = random.Random(seed)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    paths = []
    for k in range(count):
        path = folder / f'file_{k:03d}.bin'
        path.write_bytes(rng.randbytes(rng.randint(*SIZES)))
        paths.append(path)
    return paths


def job_lines(files: list[Path], count: int) -> list[str]:
    """``count`` JSON lines for lb-submit: job k runs COMMANDS[k // len(files) % ...] on
    files[k % len(files)]; its cost the file's MiB times the command's work units per MiB."""
    lines = []
    for k in range(count):
        path = files[k % len(files)]
        argv, per_mib = COMMANDS[(k // len(files)) % len(COMMANDS)]
        cost = max(0.01, round(per_mib * path.stat().st_size / MIB, 4))
        payload = json.dumps({'command': argv[0], 'args': [*argv[1:], str(path)]})
        lines.append(json.dumps({'key': f'{argv[0]}{"".join(argv[1:2])}-{path.stem}-{k:03d}',
                                 'cost': cost, 'payload': payload}))
    return lines


# -- the run --------------------------------------------------------------------------------

class Launch:
    """lb-launch as a child, its output in a log; ``tick0``: it printed tick 0."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.tick0 = threading.Event()
        self.log = log
        self.proc = subprocess.Popen([executable('lb-launch'), *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None  # stdout=PIPE
        with open(self.log, 'w') as out:
            for line in self.proc.stdout:
                out.write(line)
                out.flush()
                if re.search(r'tick 0 at [+-]?[0-9.]+ s', line):
                    self.tick0.set()

    def stop(self, timeout: float = 90.0) -> int:
        """SIGINT (it stops its children and closes the bag), then SIGKILL; its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=5)
        return self.proc.returncode


def start_workers(logs: Path) -> list[subprocess.Popen]:
    """A command_worker per agent, allow-list ALLOWED."""
    procs = []
    for i in range(AGENTS):
        with open(logs / f'command_worker_{i}.log', 'w') as log:
            procs.append(subprocess.Popen(
                [executable('command_worker'), '--ros-args', '-r', f'__node:=command_worker_{i}',
                 '-p', f'agent_id:={i}', '-p', f'allowed:=[{", ".join(ALLOWED)}]', '-p',
                 'timeout_s:=60.0'], stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True))
    return procs


def run_jobs(out: Path, jobs: Path, timeout: float,
             launch_extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """One run of six_node_real with command workers (``launch_extra``: more lb-launch
    options) serving ``jobs``; its bag in out/bag, lb-submit's summary returned."""
    logs = out / 'logs'
    logs.mkdir(parents=True, exist_ok=True)
    if (out / 'bag').exists():
        shutil.rmtree(out / 'bag')
    launch = Launch([str(CONFIG), '--executor', 'action', '--duration', f'{timeout + 60:g}',
                     '--bag', str(out / 'bag'), *launch_extra], logs / 'launch.log')
    workers = start_workers(logs)
    try:
        if '--central' in launch_extra:
            _wait_central(out / 'bag.logs' / 'central_dispatcher.log', launch)
        elif not launch.tick0.wait(120.0):
            raise SystemExit(f'demo_work: the run did not start; see {logs / "launch.log"}')
        with open(out / 'submit.json', 'w') as sout, open(logs / 'submit.log', 'w') as serr:
            sub = subprocess.run([executable('lb-submit'), str(jobs), '--agents', '0',
                                  '--wait', '--json', '--progress', '--timeout', f'{timeout:g}'],
                                 stdout=sout, stderr=serr, timeout=timeout + 120)
        time.sleep(2.0)  # the recorder takes the last results and completions
    finally:
        code = launch.stop()
        worker_codes = stop_workers(workers)
    summary = json.loads((out / 'submit.json').read_text() or 'null')
    if not isinstance(summary, dict):
        raise SystemExit(f'demo_work: lb-submit exited with {sub.returncode} and no summary; '
                         f'see {logs / "submit.log"}')
    return {'submit': summary, 'submit_exit': sub.returncode, 'launch_exit': code,
            'worker_exits': worker_codes}


def _wait_central(log: Path, launch: Launch, timeout: float = 120.0) -> None:
    """Until the central dispatcher has seen every worker (its log says so)."""
    mark = f'workers ready: {AGENTS} of {AGENTS}'
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and launch.proc.poll() is None:
        if log.exists() and mark in log.read_text(errors='replace'):
            return
        time.sleep(0.1)
    raise SystemExit(f'demo_work: the central dispatcher did not see its {AGENTS} workers; '
                     f'see {log}')


def analyze(out: Path) -> dict[str, Any]:
    """lb-analyze of out/bag into out/report (no simulator ensemble); its numbers."""
    proc = subprocess.run([executable('lb-analyze'), str(out / 'bag'), '--out',
                           str(out / 'report'), '--sim-replicas', '0', '--json'],
                          capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, OPENBLAS_NUM_THREADS='1'))
    (out / 'logs' / 'analyze.log').write_text(proc.stderr)
    if proc.returncode != 0:
        raise SystemExit(f'demo_work: lb-analyze exited with {proc.returncode}; see '
                         f'{out / "logs" / "analyze.log"}')
    numbers = json.loads(proc.stdout)
    if 'real_jobs' not in numbers:
        raise SystemExit(f'demo_work: {out / "bag"} has no real jobs')
    return numbers


# -- the central dispatcher (another engineer's lb-launch --central) ---------------------------

def central_available() -> bool:
    """lb-launch has the ``--central`` option (one queue, each worker takes the next job)."""
    proc = subprocess.run([executable('lb-launch'), '--help'], capture_output=True, text=True,
                          timeout=60)
    return '--central' in proc.stdout


def central_run(out: Path, jobs: Path, timeout: float) -> dict[str, Any] | None:
    """The same jobs through the central dispatcher (``lb-launch ... --central``: one
    queue, each worker takes the next job when free), into out/central; its lb-submit
    summary (a central run records no bag). None (skipped) if lb-launch lacks the option."""
    if not central_available():
        print('demo_work: central dispatcher: skipped (lb-launch has no --central option)')
        return None
    return run_jobs(out / 'central', jobs, timeout, ('--central',))


# -- output -----------------------------------------------------------------------------------

def _f(v: float | None, unit: str = ' s') -> str:
    return '-' if v is None else f'{v:.2f}{unit}'


def print_summary(out: Path, rj: dict[str, Any], central: dict[str, Any] | None) -> None:
    so = rj['sojourn']
    print(f'demo_work: {rj["succeeded"]} of {rj["keys"]} jobs succeeded, {rj["failed"]} '
          f'failed; ledger {"balanced" if rj["balanced"] else "NOT balanced"}')
    print(f'demo_work: makespan {_f(rj["makespan_s"])}, sojourn p50 {_f(so["p50_s"])}, p95 '
          f'{_f(so["p95_s"])}, max {_f(so["max_s"])}; utilisation '
          f'{_f(None if rj["utilisation"] is None else 100 * rj["utilisation"], " %")}')
    for a in rj['per_agent']:
        u = a['utilisation']
        print(f'  agent {a["agent"]}: {a["jobs_run"]:4d} jobs, busy {a["busy_s"]:7.2f} s, '
              f'utilisation {_f(None if u is None else 100 * u, " %")}')
    if central is not None:
        c = central['submit']
        print(f'demo_work: central dispatcher: {c["succeeded"]} of {c["accepted"]} succeeded, '
              f'makespan {_f(c["makespan_s"])}, sojourn p50 {_f(c["sojourn_p50_s"])}, p95 '
              f'{_f(c["sojourn_p95_s"])} (lb-submit\'s figures; logs in {out / "central"})')
    print(f'demo_work: report {out / "report" / "report.html"} (jobs_gantt.png, '
          f'productivity.png and report.md beside it; summary {out / "summary.json"})')


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='demo_work', description=__doc__.splitlines()[0])
    p.add_argument('--out', type=Path, default=REPO / 'runs' / 'demo-work')
    p.add_argument('--files', type=int, default=40)
    p.add_argument('--jobs', type=int, default=200)
    p.add_argument('--seed', type=int, default=1)
    p.add_argument('--timeout', type=float, default=300.0,
                   help='seconds lb-submit waits for the results')
    args = p.parse_args(argv)
    for name in ('files', 'jobs'):
        if getattr(args, name) < 1:
            p.error(f'--{name}: {getattr(args, name)} is not allowed; expected an integer >= 1')
    out = args.out.resolve()
    t0 = time.monotonic()
    files = write_files(out / 'input', args.files, args.seed)
    jobs = out / 'jobs.jsonl'
    jobs.write_text('\n'.join(job_lines(files, args.jobs)) + '\n')
    print(f'demo_work: {len(files)} files in {out / "input"}, {args.jobs} jobs in {jobs}')
    run = run_jobs(out, jobs, args.timeout)
    numbers = analyze(out)
    rj = numbers['real_jobs']
    central = central_run(out, jobs, args.timeout)
    (out / 'summary.json').write_text(json.dumps(
        {'consensus': {**run, 'real_jobs': rj}, 'central': central,
         'wall_s': round(time.monotonic() - t0, 1)}, indent=1) + '\n')
    print_summary(out, rj, central)
    ok = rj['balanced'] and rj['succeeded'] == args.jobs and run['submit_exit'] == 0
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())

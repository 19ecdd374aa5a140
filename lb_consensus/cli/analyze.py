"""lb-analyze: analyse a recorded lb_consensus run (a rosbag2 bag) against the paper's theory.

    lb-analyze BAG [--out DIR] [--eps 0.1 1 ...] [--sim-replicas R] [--json] [--compare BAG_B]
    lb-analyze BAG BAG [BAG ...] [--out DIR] ...      (an ensemble of runs)
    lb-analyze DIR [--out DIR] ...                    (DIR/ensemble.json lists the bags)
    lb-analyze --compare BAG_A --compare-with BAG_B [--out DIR]

Writes plots, report.md, report.html (self-contained) and numbers.json into ``--out``
(default: ``<bag>/../<bagname>_analysis``, or ``runs/analysis/<bagname>`` when that is not
writable). Without ``--json`` it prints a short table of predicted against measured figures
and the report's path; with ``--json`` the numbers go to stdout. A run whose parameters were
changed during the run (RunTuning on ``lb/tuning``) is split at each change into segments,
each against the averaged model of its own parameters (``segments`` in the JSON, a table in
the report, a line per change on the trajectory plot; the table's ``segment k`` rows). A bag
with real jobs (submitted with lb-submit) also prints their section after the table: every
accepted copy ended, waiting, running or in transfer, each key's result counted once, the
duplicates, sojourn, makespan and utilisation, and a table per agent with its busy time and
utilisation (``real_jobs`` in the JSON; the report adds the job timeline, jobs_gantt.png,
and the agents' published productivity, productivity.png). Bad
input (a missing, empty, foreign bag, a bag without scenario) is one line ``lb-analyze: ...``
on stderr and exit status 2; a bag whose recorder was killed is reindexed with a warning.

Every run is also compared with the simulator's ensemble of its scenario
(``lb_consensus.analysis.twin``): ``--sim-replicas R`` replicas (default 200, fewer for large
runs, at least 20; 0: off) in the run's mode for its ticks, 2 workers (the six-node demo: 200
replicas, a few seconds). The report gains twin_agents.png, twin_err.png and the section
"Averaged model vs simulator ensemble vs DDS"; the JSON a ``twin`` object.

Several bags (or a directory whose ``ensemble.json`` has ``{"bags": [paths relative to it],
...}``, as ``lb-launch --replicas`` writes) are one ensemble: the same scenario (agents, links,
protocol and mode, measurement, arrivals) with different seeds, else one line naming the bag
and exit 2. Each bag gets its own report under ``OUT/runs/NN_<bag name>/``, and ``OUT`` (default
``<dir>_analysis`` beside the ensemble directory, or ``<first bag>_ensemble``) the ensemble's
report.md/html, numbers.json and the twin plots over all of them; ``--json`` prints the
ensemble's numbers (``report.EnsembleNumbers``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import sys
from typing import Sequence, TYPE_CHECKING

from lb_consensus.cli.errors import command, Parser, UsageError

if TYPE_CHECKING:
    from lb_consensus.analysis import AnalysisResult, Run
    from lb_consensus.analysis.realjobs import RealJobs

__all__ = ['main', 'default_out']

PROG = 'lb-analyze'


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description='Analyse a recorded lb_consensus run (a rosbag2 bag).')
    p.add_argument('bag', nargs='*', type=Path,
                   help='the bag directory; several, or a directory with ensemble.json: an '
                        'ensemble of runs of one scenario')
    p.add_argument('--out', type=Path, help='output directory (default: next to the bag)')
    p.add_argument('--eps', type=float, nargs='+', default=[0.1, 1.0],
                   help='eps of the eps-consensus times (default 0.1 1)')
    p.add_argument('--sim-replicas', type=int, metavar='R',
                   help='replicas of the simulator ensemble the runs are compared with '
                        '(default: 200, fewer for large runs; 0: off)')
    p.add_argument('--json', action='store_true', help='print the numbers as JSON on stdout')
    p.add_argument('--compare', type=Path, metavar='BAG',
                   help='with BAG: compare BAG against this bag; alone: bag A (--compare-with B)')
    p.add_argument('--compare-with', type=Path, metavar='BAG_B', help='bag B of --compare')
    return p


def default_out(bag: Path, suffix: str = 'analysis') -> Path:
    """``<bag>/../<name>_<suffix>`` when the bag's parent is writable, else runs/analysis/."""
    bag = Path(bag)
    parent = bag.resolve().parent
    if os.access(parent, os.W_OK):
        return parent / f'{bag.resolve().name}_{suffix}'
    # (the name and its suffix joined first: `/` binds tighter than `+`)
    name = bag.resolve().name + ('' if suffix == 'analysis' else f'_{suffix}')
    return Path('runs') / 'analysis' / name


def _load(bag: Path) -> Run:
    from lb_consensus import analysis
    run = analysis.load_run(bag)
    for w in run.warnings:
        print(f'{PROG}: warning: {bag}: {w}', file=sys.stderr)
    return run


def _analyse(bag: Path, eps: tuple[float, ...], sim_replicas: int | None) -> AnalysisResult:
    from lb_consensus import analysis
    return analysis.analyse_run(_load(bag), eps, sim_replicas=sim_replicas)


def _manifest(path: Path) -> list[Path]:
    """The bags an ensemble.json lists (paths relative to its directory)."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UsageError(f'{path}: not JSON ({err.msg} at line {err.lineno}); expected '
                         '{"bags": [bag paths relative to it], ...}') from None
    bags = data.get('bags') if isinstance(data, dict) else None
    if not isinstance(bags, list) or not bags or not all(isinstance(b, str) for b in bags):
        raise UsageError(f'{path}: "bags" is {bags!r}; expected a non-empty list of bag paths '
                         f'relative to {path.parent}')
    return [Path(os.path.normpath(path.parent / b)) for b in bags]


def _bags(paths: Sequence[Path]) -> tuple[list[Path], Path | None]:
    """The bags named (an ensemble directory expanded) and that directory (None: none)."""
    out: list[Path] = []
    folder = None
    for p in paths:
        if (p / 'ensemble.json').is_file():
            out += _manifest(p / 'ensemble.json')
            folder = folder or p
        else:
            out.append(p)
    seen: set[Path] = set()
    for b in out:
        if b.resolve() in seen:
            raise UsageError(f'{b}: this bag is given twice; an ensemble takes each run once')
        seen.add(b.resolve())
    return out, folder


def _print_table(rows: Sequence[tuple[str, ...]], head: tuple[str, ...]) -> None:
    widths = [max(len(str(r[k])) for r in [head, *rows]) for k in range(len(head))]
    widths = [min(w, 60) for w in widths]
    for k, r in enumerate([head, *rows]):
        print('  '.join(str(c)[:60].ljust(w) for c, w in zip(r, widths)).rstrip())
        if k == 0:
            print('  '.join('-' * w for w in widths))


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    eps = tuple(args.eps)
    for e in eps:
        if not (math.isfinite(e) and e > 0):
            raise UsageError(f'--eps: {e!r} is not allowed; expected numbers > 0')
    if args.sim_replicas is not None and args.sim_replicas < 0:
        raise UsageError(f'--sim-replicas: {args.sim_replicas!r} is not allowed; expected an '
                         'integer >= 0 (0: no comparison with the simulator)')
    bags, folder = _bags(args.bag)
    if not bags and args.compare is None:
        raise UsageError('a bag is required (lb-analyze BAG [BAG ...], or --compare BAG_A '
                         '--compare-with BAG_B)')
    if (len(bags) > 1 or folder is not None) and (args.compare or args.compare_with):
        raise UsageError(f'--compare: compares two single runs; {len(bags)} bags given '
                         '(an ensemble is analysed without --compare)')
    if not bags and args.compare_with is None:
        raise UsageError(f'--compare {args.compare} alone: give the second bag with '
                         '--compare-with BAG_B, or lb-analyze BAG_A --compare BAG_B')
    if bags and args.compare_with is not None:
        raise UsageError(f'--compare-with {args.compare_with}: use either BAG --compare BAG_B '
                         'or --compare BAG_A --compare-with BAG_B')
    if len(bags) > 1 or folder is not None:
        return _ensemble(bags, folder, args, eps)
    if args.compare is None:
        return _single(bags[0], args, eps)
    return _pair(bags[0] if bags else args.compare, args.compare if bags else args.compare_with,
                 args, eps)


def _single(bag: Path, args: argparse.Namespace, eps: tuple[float, ...]) -> int:
    from lb_consensus.analysis import report, summary_rows
    result = _analyse(bag, eps, args.sim_replicas)
    out = args.out or default_out(bag)
    path = report.write_report(result, out)
    if args.json:
        print(json.dumps({**report.numbers(result), 'report': str(path)}, indent=1))
    else:
        run = result['run']
        print(f'{run.path}: {run.scenario.name}, {run.mode} mode, {run.n} agents, '
              f'{run.ticks} ticks')
        _print_table(summary_rows(result), ('figure', 'predicted', 'measured'))
        if 'real_jobs' in result:
            _print_real_jobs(result['real_jobs'])
        print(f'report: {path}')
    return 0


def _print_real_jobs(rj: RealJobs) -> None:
    """The real jobs' section (a bag with real jobs) after the table."""
    from lb_consensus.analysis.realjobs import AGENT_HEAD, agent_rows, real_jobs_lines
    print('\nreal jobs:')
    for line in real_jobs_lines(rj):
        print('  ' + line.replace('**', ''))
    _print_table(agent_rows(rj), AGENT_HEAD)


def _pair(bag_a: Path, bag_b: Path, args: argparse.Namespace, eps: tuple[float, ...]) -> int:
    from lb_consensus.analysis import report, summary_rows
    a = _analyse(bag_a, eps, args.sim_replicas)
    b = _analyse(bag_b, eps, args.sim_replicas)
    out = args.out or default_out(bag_a, f'vs_{Path(bag_b).resolve().name}')
    report.write_report(a, out / 'A')
    report.write_report(b, out / 'B')
    path = report.write_comparison(a, b, out)
    if args.json:
        print(json.dumps({'A': report.numbers(a), 'B': report.numbers(b),
                          'report': str(path)}, indent=1))
    else:
        rb = {r[0]: r[2] for r in summary_rows(b)}
        rows = [(r[0], r[1], r[2], rb.get(r[0], '-')) for r in summary_rows(a)]
        print(f'A: {bag_a}\nB: {bag_b}')
        _print_table(rows, ('figure', 'predicted (A)', 'A', 'B'))
        print(f'report: {path}')
    return 0


def _ensemble(bags: list[Path], folder: Path | None, args: argparse.Namespace,
              eps: tuple[float, ...]) -> int:
    from lb_consensus.analysis import analyse_ensemble, report
    from lb_consensus.analysis.summary import twin_rows
    from lb_consensus.analysis.twin import check_ensemble
    runs: list[Run] = []
    for b in bags:
        runs.append(_load(b))
        check_ensemble([runs[0], runs[-1]])  # a stranger fails before the next bag is read
    ens = analyse_ensemble(runs, eps, sim_replicas=args.sim_replicas)
    out = args.out or (default_out(folder) if folder is not None
                       else default_out(bags[0], 'ensemble'))
    reports = [report.write_report(r, out / 'runs' / f'{k:02d}_{r["run"].path.resolve().name}')
               for k, r in enumerate(ens['results'])]
    path = report.write_ensemble_report(ens, out, reports)
    if args.json:
        print(json.dumps({**report.ensemble_numbers(ens, reports), 'report': str(path)},
                         indent=1))
        return 0
    first = runs[0]
    print(f'an ensemble of {len(runs)} runs: {first.scenario.name}, {first.mode} mode, '
          f'{first.n} agents')
    for r, p in zip(ens['results'], reports):
        print(f'  {r["run"].path}: seed {r["run"].scenario.seed}, {r["run"].ticks} ticks, '
              f'report {p}')
    _print_table(twin_rows(ens['twin']), ('figure', 'predicted', 'measured'))
    print(f'report: {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""lb-analyze: analyse a recorded lb_consensus run (a rosbag2 bag) against the paper's theory.

    lb-analyze BAG [--out DIR] [--eps 0.1 1 ...] [--json] [--compare BAG_B]
    lb-analyze --compare BAG_A --compare-with BAG_B [--out DIR]

Writes plots, report.md, report.html (self-contained) and numbers.json into ``--out``
(default: ``<bag>/../<bagname>_analysis``, or ``runs/analysis/<bagname>`` when that is not
writable). Without ``--json`` it prints a short table of predicted against measured figures
and the report's path; with ``--json`` the numbers go to stdout. A run whose parameters were
changed during the run (RunTuning on ``lb/tuning``) is split at each change into segments,
each against the averaged model of its own parameters (``segments`` in the JSON, a table in
the report, a line per change on the trajectory plot; the table's ``segment k`` rows). Bad
input (a missing, empty, foreign bag, a bag without scenario) is one line ``lb-analyze: ...``
on stderr and exit status 2; a bag whose recorder was killed is reindexed with a warning.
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
    from lb_consensus.analysis import AnalysisResult

__all__ = ['main', 'default_out']

PROG = 'lb-analyze'


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description='Analyse a recorded lb_consensus run (a rosbag2 bag).')
    p.add_argument('bag', nargs='?', type=Path, help='the bag directory')
    p.add_argument('--out', type=Path, help='output directory (default: next to the bag)')
    p.add_argument('--eps', type=float, nargs='+', default=[0.1, 1.0],
                   help='eps of the eps-consensus times (default 0.1 1)')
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


def _analyse(bag: Path, eps: tuple[float, ...]) -> AnalysisResult:
    from lb_consensus import analysis
    run = analysis.load_run(bag)
    for w in run.warnings:
        print(f'{PROG}: warning: {bag}: {w}', file=sys.stderr)
    return analysis.analyse_run(run, eps)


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
    if args.bag is None and args.compare is None:
        raise UsageError('a bag is required (lb-analyze BAG, or --compare BAG_A --compare-with '
                         'BAG_B)')
    if args.bag is None and args.compare_with is None:
        raise UsageError(f'--compare {args.compare} alone: give the second bag with '
                         '--compare-with BAG_B, or lb-analyze BAG_A --compare BAG_B')
    if args.bag is not None and args.compare_with is not None:
        raise UsageError(f'--compare-with {args.compare_with}: use either BAG --compare BAG_B '
                         'or --compare BAG_A --compare-with BAG_B')
    from lb_consensus.analysis import report
    if args.bag is not None and args.compare is None:
        result = _analyse(args.bag, eps)
        out = args.out or default_out(args.bag)
        path = report.write_report(result, out)
        if args.json:
            print(json.dumps({**report.numbers(result), 'report': str(path)}, indent=1))
        else:
            from lb_consensus.analysis import summary_rows
            run = result['run']
            print(f'{run.path}: {run.scenario.name}, {run.mode} mode, {run.n} agents, '
                  f'{run.ticks} ticks')
            _print_table(summary_rows(result), ('figure', 'predicted', 'measured'))
            print(f'report: {path}')
        return 0
    bag_a, bag_b = (args.bag, args.compare) if args.bag is not None else \
        (args.compare, args.compare_with)
    a = _analyse(bag_a, eps)
    b = _analyse(bag_b, eps)
    out = args.out or default_out(bag_a, f'vs_{Path(bag_b).resolve().name}')
    report.write_report(a, out / 'A')
    report.write_report(b, out / 'B')
    path = report.write_comparison(a, b, out)
    if args.json:
        print(json.dumps({'A': report.numbers(a), 'B': report.numbers(b),
                          'report': str(path)}, indent=1))
    else:
        from lb_consensus.analysis import summary_rows
        rb = {r[0]: r[2] for r in summary_rows(b)}
        rows = [(r[0], r[1], r[2], rb.get(r[0], '-')) for r in summary_rows(a)]
        print(f'A: {bag_a}\nB: {bag_b}')
        _print_table(rows, ('figure', 'predicted (A)', 'A', 'B'))
        print(f'report: {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

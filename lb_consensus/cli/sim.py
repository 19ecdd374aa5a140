"""lb-sim: run the simulator on a scenario file and write sim.npz + summary.json.

    lb-sim CONFIG [--mode paper|jobs] [--replicas R] [--ticks T] [--no-redistribution]
           [--out DIR] [--json] [--seed S] [--record-every K] [--workers W]
           [--progress | --no-progress]

Prints a short summary (the summary JSON with ``--json``) on stdout and a progress bar on
stderr for long runs. Bad input is one line ``lb-sim: <message>`` on stderr, exit 2.
"""

from __future__ import annotations

import os

# The simulator gains nothing from BLAS threads, and idle OpenBLAS threads left spinning
# after the theory's matrix products slow the simulation down (set before numpy loads).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402
import sys  # noqa: E402
from typing import Any, Mapping  # noqa: E402

from lb_consensus.cli.errors import command, Parser  # noqa: E402
from lb_consensus.core.scenario import MODES, load_scenario  # noqa: E402

__all__ = ['main']

LONG_RUN = 5e7  # agent-ticks above which the progress bar is on by default (on a terminal)


def _int_at_least(low: int):
    """An argparse type: an integer >= ``low``, refused with the value and the bound."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
        if value < low:
            raise argparse.ArgumentTypeError(
                f'{text!r} is not allowed; expected an integer >= {low}')
        return value
    return parse


_positive = _int_at_least(1)
_seed = _int_at_least(0)


def _parser() -> Parser:
    p = Parser(prog='lb-sim', description='Simulate the local voting protocol on a '
                'scenario (fluid paper mode or whole jobs).')
    p.add_argument('config', help='scenario YAML file')
    p.add_argument('--mode', choices=MODES, help="'paper' (fluid, Nat_12) or 'jobs' "
                   '(default: the scenario\'s protocol.mode)')
    p.add_argument('--replicas', type=_positive, default=1, help='Monte Carlo replicas')
    p.add_argument('--ticks', type=_positive, help='ticks (default: the scenario\'s)')
    p.add_argument('--no-redistribution', action='store_true',
                   help='the baseline: no transfers between agents')
    p.add_argument('--out', help='output directory (default runs/sim/<scenario name>)')
    p.add_argument('--json', action='store_true', help='print the summary as JSON')
    p.add_argument('--seed', type=_seed, help='override the scenario\'s seed')
    p.add_argument('--record-every', type=_positive, default=1,
                   help='record loads and queues every K ticks (metrics: every tick)')
    p.add_argument('--workers', type=_positive, default=1,
                   help='processes for the fluid mode\'s replica blocks (16 replicas each)')
    bar = p.add_mutually_exclusive_group()
    bar.add_argument('--progress', dest='progress', action='store_true', default=None,
                     help='always show the progress bar on stderr')
    bar.add_argument('--no-progress', dest='progress', action='store_false',
                     help='never show it')
    return p


def _text(summary: Mapping[str, Any], out: Path) -> str:
    ms = summary['makespan']
    lines = [
        f"{summary['scenario']}: mode {summary['mode']}, redistribution "
        f"{'on' if summary['redistribution'] else 'off'}, {summary['agents']} agents, "
        f"{summary['ticks']} ticks, {summary['replicas']} replica(s), seed {summary['seed']}",
        f"jobs {summary['jobs']}, makespan {ms if ms is not None else 'not reached'}, "
        f"wall {summary['wall_s']:.2f} s",
        f"final Err {summary['final_err']:.4g}, final |D| {summary['final_max_dev']:.4g}, "
        f"peak |D| {summary['peak_max_dev']:.4g}",
    ]
    if 'theory' in summary:
        lines.append(f"E||x - xbar(tau)||^2 vs the averaged model: max "
                     f"{summary['theory']['mse_max']:.4g}, final "
                     f"{summary['theory']['mse_final']:.4g}")
    lines.append(f'wrote {out}/sim.npz and {out}/summary.json')
    return '\n'.join(lines)


@command('lb-sim')
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``lb-sim``; returns the exit status (2 for bad input)."""
    args = _parser().parse_args(argv)
    scenario = load_scenario(args.config)
    if args.seed is not None:
        scenario = scenario.with_changes(seed=args.seed)
    from lb_consensus.core.sim import simulate

    ticks = args.ticks or scenario.ticks
    progress = args.progress
    if progress is None:
        progress = sys.stderr.isatty() and (
            scenario.n * ticks * args.replicas > LONG_RUN
            or scenario.arrivals.count > 10**5)
    result = simulate(scenario, mode=args.mode, replicas=args.replicas, ticks=ticks,
                      redistribution=not args.no_redistribution,
                      record_every=args.record_every, progress=progress,
                      workers=args.workers)
    out = Path(args.out) if args.out else Path('runs') / 'sim' / scenario.name
    result.save(out)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_text(summary, out))
    return 0


if __name__ == '__main__':
    sys.exit(main())

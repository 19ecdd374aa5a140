"""lb-sim: run the simulator on a scenario file and write sim.npz + summary.json.

    lb-sim CONFIG [--mode paper|jobs] [--replicas R] [--ticks T] [--no-redistribution]
           [--out DIR] [--json] [--seed S] [--record-every K] [--workers W]
           [--progress | --no-progress] [--no-plot] [--compress]

Prints a short summary (the summary JSON with ``--json``) on stdout and a progress bar on
stderr for long runs. Bad input is one line ``lb-sim: <message>`` on stderr, exit 2.

With R > 1 replicas the run always gets its ensemble bands (``core.ensemble``): per tick
the mean and the 1, 5, 95, 99 % quantiles over the replicas of every load x_i, of Err(t),
|D(t)| and (redistribution on) ||x_t - xbar(tau_t)||^2 in sim.npz (``band_loads`` (K, 5,
n), ``band_err``, ``band_max_dev``, ``band_distance`` (T+1, 5); ``band_stats`` names axis
1), the pooled Err^2 floor in the summary's ``bands``, and ``bands.png`` (per agent its
mean and the 1-99 % and 5-95 % bands, and Err(t)). ``loads`` stays (K, R, n).
``--workers W``: processes over the replica blocks, in both modes (the numbers do not
depend on W).

With bands, ``bands.png`` is drawn by a helper process forked at the start (``_Plotter``:
it imports matplotlib and builds the figure while the run goes on, and draws while sim.npz
is written; the bands are computed while the records are written); where fork is
missing, in this process after the run. ``--no-plot`` skips bands.png (the bands stay in
sim.npz and summary.json): matplotlib is about a third of the command's CPU time on a large
fluid run. sim.npz is written uncompressed (as np.savez); ``--compress`` deflates it (about
40 % of the size on a fluid run, 0.5 s more on ring_1024 with 64 replicas).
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

import numpy as np  # noqa: E402
from typing import Any, Mapping, TYPE_CHECKING  # noqa: E402

from lb_consensus.cli.errors import command, Parser  # noqa: E402
from lb_consensus.core.scenario import MODES, load_scenario, Scenario  # noqa: E402

if TYPE_CHECKING:
    from lb_consensus.core.ensemble import SimBands

__all__ = ['main']

LONG_RUN = 5e7  # agent-ticks above which the progress bar is on by default (on a terminal)
PLOT_AGENTS = 7  # bands.png shows at most this many agents (the first ones)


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
                   help='processes over the replica blocks (both modes; the numbers do not '
                   'depend on it)')
    p.add_argument('--no-plot', action='store_true',
                   help='do not draw bands.png (the bands stay in sim.npz and summary.json)')
    p.add_argument('--compress', action='store_true',
                   help='deflate sim.npz (as np.savez_compressed; smaller, slower to write)')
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
    if 'bands' in summary:
        b = summary['bands']
        where = f'{out}/sim.npz' + (f" and {out}/{b['plot']}" if 'plot' in b else '')
        lines.append(f"ensemble bands over {summary['replicas']} replicas in {where}; "
                     f"Err^2 floor (last {b['floor_ticks']} ticks) "
                     f"{b['floor']:.4g} (5-95 %: {b['floor_q05']:.4g} .. "
                     f"{b['floor_q95']:.4g})")
    if 'theory' in summary:
        lines.append(f"E||x - xbar(tau)||^2 vs the averaged model: max "
                     f"{summary['theory']['mse_max']:.4g}, final "
                     f"{summary['theory']['mse_final']:.4g}")
    lines.append(f'wrote {out}/sim.npz and {out}/summary.json')
    return '\n'.join(lines)


def plot_bands(bands: SimBands, path: Path) -> None:
    """bands.png: per agent (the first PLOT_AGENTS) its mean load and the 1-99 % and 5-95 %
    bands over the replicas, and Err(t) the same way."""
    _draw_bands(_bands_figure(bands.loads.shape[2]), bands, path)


# bands.png's margins and gaps (inches): a fixed layout, not matplotlib's constrained one
# (which measured every tick label and took half the plot's time); room for 7 pt tick
# labels of up to ~12 characters on the left and ~6 between the panels
_MARGINS = {'left': 1.0, 'right': 0.06, 'bottom': 0.42, 'top': 0.62}
_SUPTITLE_Y = 0.1  # the figure title's top, inches below the figure's top
_GAPS = (0.5, 0.62)  # between columns, between rows
_PRE_TICKS = 10  # tick objects made per axis with the figure (the draw reuses them)
# the x label's top below the panel, points, where matplotlib puts it under 7 pt tick
# labels (tick 3.5 + pad 3.5 + 7 + labelpad 4); given, it need not measure the labels
_XLABEL_DROP = 18.0


def _bands_figure(n: int) -> tuple[Any, list[Any], int]:
    """bands.png's figure for n agents before the data: (figure, panels, agents shown).

    Everything that does not depend on the numbers (panels, titles, labels, tick objects),
    so that ``_Plotter``'s helper builds it while the run goes on.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.transforms import offset_copy

    shown = min(n, PLOT_AGENTS)
    cols = min(4, shown + 1)
    rows = -(-(shown + 1) // cols)
    width, height = 3.6 * cols, 2.8 * rows
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    m = _MARGINS
    ax_w = (width - m['left'] - m['right'] - (cols - 1) * _GAPS[0]) / cols
    ax_h = (height - m['bottom'] - m['top'] - (rows - 1) * _GAPS[1]) / rows
    fig.subplots_adjust(left=m['left'] / width, right=1 - m['right'] / width,
                        bottom=m['bottom'] / height, top=1 - m['top'] / height,
                        wspace=_GAPS[0] / ax_w, hspace=_GAPS[1] / ax_h)
    flat = list(axes.ravel())
    titles = [f'agent {i}: load x_{i}' for i in range(shown)] + ['Err(t) (log scale)']
    for ax, title in zip(flat, titles):
        ax.set_title(title, fontsize=9, y=1.0)  # y given: no search for clashing labels
        ax.set_xlabel('tick', fontsize=8)
        ax.xaxis.set_label_coords(0.5, 0.0, transform=offset_copy(
            ax.transAxes, fig, y=-_XLABEL_DROP, units='points'))
        ax.yaxis.set_label_coords(0.0, 0.5)  # no y label: nothing to place
        ax.tick_params(labelsize=7)
        ax.xaxis.get_major_ticks(_PRE_TICKS)
        ax.yaxis.get_major_ticks(_PRE_TICKS)
    for extra in flat[shown + 1:]:
        extra.set_visible(False)
    return fig, flat, shown


def _draw_bands(figure: tuple[Any, list[Any], int], bands: SimBands, path: Path) -> None:
    """Draw the bands into ``_bands_figure``'s figure and write it to ``path``."""
    import matplotlib.pyplot as plt

    fig, flat, shown = figure
    n = bands.loads.shape[2]
    i01, i05, i95, i99 = (bands.stat(k) for k in ('q01', 'q05', 'q95', 'q99'))

    def panel(ax: Any, ticks: Any, band: Any) -> None:
        ax.fill_between(ticks, band[:, i01], band[:, i99], color='tab:blue', alpha=0.18,
                        lw=0, label='1-99 %')
        ax.fill_between(ticks, band[:, i05], band[:, i95], color='tab:blue', alpha=0.35,
                        lw=0, label='5-95 %')
        ax.plot(ticks, band[:, 0], color='tab:blue', lw=1.2, label='mean')

    for i in range(shown):
        panel(flat[i], bands.record_ticks, bands.loads[:, :, i])
    ax = flat[shown]
    panel(ax, np.arange(bands.err.shape[0]), bands.err)
    ax.set_yscale('log' if bands.err.min() > 0 else 'symlog')
    ax.legend(fontsize=7)
    more = f' (agents 0-{shown - 1} of {n})' if shown < n else ''
    fig.suptitle(f'{bands.scenario}, mode {bands.mode}: {bands.replicas} replicas, '
                 f'seed {bands.seed}{more}', fontsize=10,
                 y=1 - _SUPTITLE_Y / fig.get_size_inches()[1], va='top')
    fig.savefig(path, dpi=110, pil_kwargs={'compress_level': 1})  # half zlib 6's time
    plt.close(fig)


class _Plotter:
    """bands.png by a forked helper: started before the run, it imports matplotlib and
    builds the figure (``_bands_figure``) while the run goes on, and draws it while
    sim.npz is written.

    ``plot`` hands the bands over and returns (from any thread); ``wait`` returns when
    bands.png is written and raises the helper's exception if it failed. Without fork (or
    for ``n=None``: no helper) ``wait`` draws in this process.
    """

    def __init__(self, n: int | None) -> None:
        import multiprocessing as mp

        self.proc: Any = None
        self.conn: Any = None
        self.job: tuple[SimBands, Path] | None = None  # to draw here, without a helper
        if n is not None and 'fork' in mp.get_all_start_methods():
            ctx = mp.get_context('fork')
            self.conn, child = ctx.Pipe()
            self.proc = ctx.Process(target=_plot_helper, args=(child, n), daemon=True,
                                    name='lb-sim-plot')
            self.proc.start()
            child.close()

    def plot(self, bands: SimBands, path: Path) -> None:
        if self.proc is None:
            self.job = (bands, path)
        else:
            self.conn.send((bands, path))

    def wait(self) -> None:
        if self.proc is None:
            if self.job is not None:
                plot_bands(*self.job)
                self.job = None
            return
        try:
            error = self.conn.recv()
        except EOFError:
            self.proc.join(5.0)
            raise RuntimeError('the plot helper died (exit code '
                               f'{self.proc.exitcode})') from None
        self.proc.join()
        self.proc = None
        if error is not None:
            raise error

    def close(self) -> None:
        """Stop the helper if it is still there (an error before ``wait``)."""
        if self.proc is not None:
            self.proc.terminate()
            self.proc.join()
            self.proc = None


def _plot_helper(conn: Any, n: int) -> None:
    """The helper: build bands.png's figure, then draw the one job it is sent (or none)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        figure: tuple[Any, list[Any], int] | None = _bands_figure(n)
    except Exception:  # e.g. no matplotlib: the same error again with the data
        figure = None
    try:
        bands, path = conn.recv()
    except EOFError:
        return
    try:
        _draw_bands(figure or _bands_figure(n), bands, path)
    except Exception as err:  # handed to the parent, which raises it
        conn.send(err)
    else:
        conn.send(None)


@command('lb-sim')
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``lb-sim``; returns the exit status (2 for bad input)."""
    args = _parser().parse_args(argv)
    scenario = load_scenario(args.config)
    if args.seed is not None:
        scenario = scenario.with_changes(seed=args.seed)
    plotter = _Plotter(scenario.n if args.replicas > 1 and not args.no_plot else None)
    try:
        return _run(args, scenario, plotter)
    finally:
        plotter.close()


def _run(args: argparse.Namespace, scenario: Scenario, plotter: _Plotter) -> int:
    """Simulate, write sim.npz, summary.json (and bands.png), print the summary."""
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
    if args.replicas > 1:
        from lb_consensus.core.ensemble import ensemble_bands

        def bands() -> SimBands:  # in save()'s thread, while it writes the records
            found = ensemble_bands(result)
            if not args.no_plot:
                plotter.plot(found, out / 'bands.png')
            return found

        result.save(out, bands=bands, compress=args.compress)
    else:
        result.save(out, compress=args.compress)
    plotter.wait()
    summary = result.summary()
    if result.bands is not None and not args.no_plot:
        summary['bands']['plot'] = 'bands.png'
        (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_text(summary, out))
    return 0


if __name__ == '__main__':
    sys.exit(main())

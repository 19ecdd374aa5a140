"""lb-paper: the paper's results (Sec. IV-D) as figures, numbers and a short report.

Runs the theory and the simulator on the shipped scenarios and writes, under ``--out``
(default ``runs/paper``):

- ``six_special.png``: the six-node special case, x_t^i with T(eps) marked (paper Fig. 2);
- ``six_compare.png``: stochastic against averaged trajectories (Fig. 3);
- ``six_general.png``: the general case with new jobs, x_t^i and Err(t) (Fig. 4);
- ``step_sizes.png``: Err(t) for constant alpha values and alpha_t = 1/t (Fig. 5);
- ``ring_1024.png``: the 1024-agent case, jobs in queue (both arrival patterns) and |D(t)|,
  with against without redistribution (Figs. 7-9);
- ``numbers.json`` (every figure's numbers) and ``report.md``.

``--quick`` runs shorter / smaller versions (for tests); ``--skip-ring`` leaves out the
1024-agent runs.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
from pathlib import Path
import sys
import time
from typing import Any, Mapping

import numpy as np

from lb_consensus.cli.errors import command, Parser
from lb_consensus.core.scenario import load_scenario, Scenario, StepSize
from lb_consensus.core import measures, sim, theory

__all__ = ['main']

CONFIG = Path(__file__).resolve().parents[2] / 'config'
EPS = (0.1, 1.0)


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _theory_T(report: Mapping[str, Any], variant: str, eps: float) -> Mapping[str, Any]:
    # as lb-theory: the printed R with the paper's x* = mean(x0), the protocol with the
    # Lemma's x* (left eigenvector)
    star = 'mean_x0' if variant == 'printed' else 'lemma'
    for entry in report['variants'][variant]['T']:
        if entry['eps'] == eps and entry['x_star'] == star:
            return entry
    raise KeyError(eps)


@dataclass(frozen=True)
class _SixSpecial:
    """The six-node special case as run: the stochastic replicas and the averaged model."""

    scen: Scenario
    run: sim.SimResult
    replicas: int
    x: np.ndarray    # (T+1, n) the loads of the first replica
    avg: np.ndarray  # (T+1, n) the discrete averaged model
    ode: np.ndarray  # (T+1, n) the averaged model's ODE (e2)


def six_special(out: Path, quick: bool) -> dict[str, Any]:
    """Fig. 2: trajectories with T(eps) marked; Fig. 3: stochastic against averaged."""
    plt = _plt()
    scen = load_scenario(CONFIG / 'six_node.yaml')
    report = theory.analyse(scen, eps=EPS)
    replicas = 20 if quick else 200
    run = sim.simulate(scen, mode='paper', replicas=replicas)
    six = _SixSpecial(scen, run, replicas, x=run.loads[:, 0, :].astype(float),
                      avg=theory.averaged_trajectory(scen, run.ticks, kind='discrete'),
                      ode=theory.averaged_trajectory(scen, run.ticks, kind='ode'))
    numbers = _six_special_numbers(six, report)
    _plot_six_special(plt, out / 'six_special.png', six, numbers)
    _plot_six_compare(plt, out / 'six_compare.png', six)
    return numbers


def _six_special_numbers(six: _SixSpecial, report: Mapping[str, Any]) -> dict[str, Any]:
    """Fig. 2's numbers: T(eps) by the theory and measured, |Re lambda2|, the floor."""
    run, avg = six.run, six.avg
    dist2 = ((run.loads.astype(float) - avg[:, None, :]) ** 2).sum(axis=2)  # (T+1, R)
    numbers: dict[str, Any] = {'replicas': six.replicas, 'ticks': run.ticks, 'eps': {}}
    for eps in EPS:
        printed = _theory_T(report, 'printed', eps)
        proto = _theory_T(report, 'protocol', eps)
        numbers['eps'][str(eps)] = {
            'paper_T_tau': {0.1: 12.8883, 1.0: 11.4003}[eps],
            'printed_T_tau': printed['T_tau'], 'printed_T_ticks': printed['T_ticks'],
            'protocol_T_tau': proto['T_tau'], 'protocol_T_ticks': proto['T_ticks'],
            'measured_ticks': measures.measured_time_to_consensus(run.loads.astype(float), eps),
            'averaged_model_ticks': measures.measured_time_to_consensus(avg, eps),
        }
    numbers['abs_re_lambda2'] = {
        'paper': 0.7737,
        'printed': report['variants']['printed']['abs_re_lambda2'],
        'protocol': report['variants']['protocol']['abs_re_lambda2']}
    numbers['mean_square_floor'] = {
        'stochastic': measures.mean_square_floor(run.loads.astype(float)),
        'averaged_model': measures.mean_square_floor(avg)}
    numbers['step_condition'] = report['variants']['protocol']['step_condition']
    numbers['distance_to_averaged'] = {
        'E_max_t_sq': float(dist2.max(axis=0).mean()),
        'max_t_E_sq': float(dist2.mean(axis=1).max()),
        'E_sq_final': float(dist2[-1].mean()),
        'ode_vs_discrete_max_abs': float(np.abs(six.ode - avg).max()),
    }
    return numbers


def _plot_six_special(plt: Any, path: Path, six: _SixSpecial, numbers: Mapping[str, Any]) -> None:
    """Fig. 2: one run's loads, and the squared deviation from the mean, with T(eps) marked."""
    run, ticks, avg = six.run, six.run.record_ticks, six.avg
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.4))
    for i in range(six.scen.n):
        ax.plot(ticks, six.x[:, i], lw=1.2, label=f'agent {i + 1}')
    styles = {0.1: '--', 1.0: ':'}
    for eps in EPS:
        e = numbers['eps'][str(eps)]
        for a in (ax, ax2):
            if e['protocol_T_ticks'] is not None:
                a.axvline(e['protocol_T_ticks'], color='k', ls=styles[eps],
                          label=f'T({eps:g}) protocol = {e["protocol_T_ticks"]:.0f} ticks')
            if e['printed_T_ticks'] is not None:
                a.axvline(e['printed_T_ticks'], color='tab:red', ls=styles[eps],
                          label=f'T({eps:g}) paper R = {e["printed_T_ticks"]:.0f} ticks')
        ax2.axhline(eps, color='tab:green', ls=styles[eps], lw=0.8, label=f'ε = {eps:g}')
    ax.set(xlabel='tick t', ylabel='load $x_t^i = q_t^i / p^i$',
           title='Six-node special case: loads (one run)')
    ax.set_xlim(0, min(run.ticks, 250))
    ax.legend(fontsize=7, ncol=2)
    ms = ((run.loads - run.loads.mean(axis=2, keepdims=True)) ** 2).mean(axis=1).max(axis=1)
    avg_ms = ((avg - avg.mean(axis=1, keepdims=True)) ** 2).max(axis=1)
    ax2.semilogy(ticks, ms, label=f'stochastic: max_i E(x_i - x̄)², {six.replicas} runs')
    ax2.semilogy(ticks, np.maximum(avg_ms, 1e-12), '--', label='averaged model')
    ax2.set(xlabel='tick t', ylabel='squared deviation from the mean load',
            title='Distance to consensus and T(ε)')
    ax2.set_ylim(1e-3, None)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_six_compare(plt: Any, path: Path, six: _SixSpecial) -> None:
    """Fig. 3: stochastic runs (one, and the 5-95 % band) against the averaged model."""
    run, ticks, x, avg = six.run, six.run.record_ticks, six.x, six.avg
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for i in range(six.scen.n):
        axes[0].plot(ticks, x[:, i], ':', lw=1.2, color=f'C{i}')
        axes[0].plot(ticks, avg[:, i], '--', lw=1.0, color=f'C{i}')
    axes[0].set(title='all agents (dotted: stochastic, dashed: averaged)', xlabel='tick t',
                ylabel='load')
    for k, i in enumerate((0, 1)):
        ax = axes[k + 1]
        lo, hi = np.percentile(run.loads[:, :, i], [5, 95], axis=1)
        ax.fill_between(ticks, lo, hi, color=f'C{i}', alpha=0.25,
                        label=f'5-95 % of {six.replicas} runs')
        ax.plot(ticks, x[:, i], ':', color=f'C{i}', label='one stochastic run')
        ax.plot(ticks, avg[:, i], '--', color='k', lw=1, label='averaged (discrete)')
        ax.plot(ticks, six.ode[:, i], '-', color='tab:gray', lw=0.8, label='averaged (ODE e2)')
        ax.set(title=f'agent {i + 1}', xlabel='tick t')
        ax.set_xlim(0, min(run.ticks, 200))
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def six_general(out: Path, quick: bool) -> dict[str, Any]:
    """Fig. 4: the general case with new jobs: loads and the average residual Err(t)."""
    plt = _plt()
    scen = load_scenario(CONFIG / 'six_node_arrivals.yaml')
    run = sim.simulate(scen, mode='paper', replicas=1)
    x = run.loads[:, 0, :].astype(float)
    err = run.metrics['err'][:, 0]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for i in range(scen.n):
        axes[0].plot(run.record_ticks, x[:, i], lw=1, label=f'agent {i + 1}')
    axes[0].set(title='Six-node general case: loads', xlabel='tick t', ylabel='load')
    axes[0].legend(fontsize=7)
    axes[1].semilogy(np.arange(len(err)), np.maximum(err, 1e-6))
    lo, hi = scen.arrivals.window
    axes[1].axvspan(lo, hi, color='tab:orange', alpha=0.15, label='arrival window')
    axes[1].set(title='Average residual Err(t)', xlabel='tick t', ylabel='Err')
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'six_general.png', dpi=120)
    plt.close(fig)
    w = np.arange(len(err))
    during = (w >= lo) & (w <= hi)
    return {'jobs': run.jobs, 'err_initial': float(err[0]),
            'err_max_during_arrivals': float(err[during].max()),
            'err_median_during_arrivals': float(np.median(err[during])),
            'err_final': float(err[-1]), 'makespan': run.summary()['makespan']}


def step_sizes(out: Path, quick: bool) -> dict[str, Any]:
    """Fig. 5: Err(t) for constant step sizes and the decreasing alpha_t = 1/t."""
    plt = _plt()
    base = load_scenario(CONFIG / 'six_node.yaml')
    steps = [StepSize('constant', alpha=a) for a in (0.02, 0.05, 0.1, 0.2, 0.3)]
    steps.append(StepSize('decreasing', a=1.0, b=1.0))
    replicas = 10 if quick else 50
    numbers: dict[str, Any] = {}
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for step in steps:
        scen = base.with_changes(protocol=_replace_step(base, step))
        run = sim.simulate(scen, mode='paper', replicas=replicas)
        err = run.metrics['err'].mean(axis=1)
        label = (f'α = {step.alpha:g}' if step.kind == 'constant' else 'α_t = 1/t')
        ax.semilogy(np.arange(len(err)), np.maximum(err, 1e-6), label=label)
        below = np.nonzero(err <= 1.0)[0]
        numbers[label] = {'err_final': float(err[-1]),
                          'first_tick_err_below_1': int(below[0]) if below.size else None,
                          'err_at_100': float(err[min(100, len(err) - 1)])}
    dmax = theory.step_condition(base)['d_max']
    ax.set(title=f'Six-node case: Err(t) for step sizes (1/d_max = {1 / dmax:.3f})',
           xlabel='tick t', ylabel='Err (mean over runs)')
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / 'step_sizes.png', dpi=120)
    plt.close(fig)
    numbers['one_over_d_max'] = 1 / dmax
    return numbers


def _replace_step(scen: Scenario, step: StepSize):
    from dataclasses import replace
    return replace(scen.protocol, step=step)


def ring_1024(out: Path, quick: bool) -> dict[str, Any]:
    """Figs. 7-9: 1024 agents, 10^6 jobs, with against without redistribution."""
    plt = _plt()
    numbers: dict[str, Any] = {}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for k, name in enumerate(('ring_1024_initial', 'ring_1024')):
        scen = load_scenario(CONFIG / f'{name}.yaml')
        if quick:
            scen = _shrink(scen)
        runs = {}
        for redis in (True, False):
            t0 = time.monotonic()
            runs[redis] = sim.simulate(scen, mode='jobs', redistribution=redis)
            print(f'lb-paper: {name} redistribution={redis}: '
                  f'{time.monotonic() - t0:.1f} s', file=sys.stderr)
        with_, without = runs[True], runs[False]
        for redis, run, ls in ((True, with_, '-'), (False, without, '--')):
            label = 'with redistribution' if redis else 'without'
            axes[k].plot(np.arange(len(run.metrics['jobs_in_queue'])),
                         run.metrics['jobs_in_queue'][:, 0], ls, label=label)
            if name == 'ring_1024':
                axes[2].plot(np.arange(len(run.metrics['max_dev'])),
                             run.metrics['max_dev'][:, 0], ls, label=label)
        title = 'all jobs at t = 0' if name.endswith('initial') else 'jobs over ticks 1..2000'
        axes[k].set(title=f'Jobs in queue, {title}', xlabel='tick t', ylabel='jobs')
        axes[k].legend(fontsize=8)
        sw, so = with_.summary(), without.summary()
        dev_w = float(with_.metrics['max_dev'][:, 0].mean())
        dev_o = float(without.metrics['max_dev'][:, 0].mean())
        numbers[name] = {
            'jobs': sw['jobs'], 'agents': sw['agents'],
            'makespan_with': sw['makespan'], 'makespan_without': so['makespan'],
            'makespan_ratio_without_over_with': (so['makespan'] / sw['makespan']
                                                 if sw['makespan'] and so['makespan']
                                                 else None),
            'mean_abs_D_with': dev_w, 'mean_abs_D_without': dev_o,
            'mean_abs_D_ratio_without_over_with': dev_o / dev_w if dev_w else None,
            'sojourn_with': sw.get('sojourn'), 'sojourn_without': so.get('sojourn'),
            'wall_s_with': sw['wall_s'], 'wall_s_without': so['wall_s'],
        }
    axes[2].set(title='|D(t)|: maximum deviation from the balanced load', xlabel='tick t',
                ylabel='|D(t)| (ticks of work)')
    axes[2].set_yscale('log')
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / 'ring_1024.png', dpi=120)
    plt.close(fig)
    return numbers


def _shrink(scen: Scenario) -> Scenario:
    """A small stand-in for the 1024-agent runs (tests): 64 agents, 20000 jobs."""
    from dataclasses import replace
    n = 64
    agents = replace(scen.agents, productivity=scen.agents.productivity[:n],
                     initial_queue=scen.agents.initial_queue[:n])
    # the same utilisation as the full case: 20000 jobs over 640 ticks on 64 agents
    arrivals = replace(scen.arrivals, count=20_000,
                       window=(1, 640) if scen.arrivals.kind == 'stream' else (0, 0),
                       mean_interarrival=640 / 20_000)
    links = replace(scen.links, extra_links=n)
    return replace(scen, agents=agents, arrivals=arrivals, links=links, ticks=1500)


def _never(value) -> str:
    return 'never' if value is None else str(value)


def _fmt(value, spec: str) -> str:
    return '-' if value is None else format(value, spec)


def write_report(out: Path, numbers: Mapping[str, Any]) -> Path:
    """report.md: the headline numbers beside the paper's, and the figures."""
    lines = ['# lb_consensus: the paper\'s results', '',
             'Produced by `make paper` (`python -m lb_consensus.cli.paper`). Numbers in '
             '`numbers.json`.', '']
    ring = {k: v for k, v in numbers.items() if k.startswith('ring_1024')}
    for part, section in ((numbers.get('six_special'), _six_special_section),
                          (numbers.get('six_general'), _six_general_section),
                          (numbers.get('step_sizes'), _step_sizes_section),
                          (ring, _ring_section)):
        if part:  # a part left out (--skip-ring) has no section
            lines += section(part)
    path = out / 'report.md'
    path.write_text('\n'.join(lines) + '\n')
    return path


def _six_special_section(six: Mapping[str, Any]) -> list[str]:
    """|Re lambda2|, the T(eps) table, the noise floor and the distance to the averaged model."""
    lam = six['abs_re_lambda2']
    lines = ['## Six-node special case', '',
             f'|Re λ2|: paper 0.7737, printed R {lam["printed"]:.4f}, '
             f'protocol (Nat_12 as run) {lam["protocol"]:.4f}.', '',
             '| ε | paper T(ε) (τ) | ours, printed R (τ / ticks) | '
             'ours, protocol (τ / ticks) | averaged model (ticks) | '
             f'measured, mean square over {six["replicas"]} runs (ticks) |',
             '|---|---|---|---|---|---|']
    for eps, e in six['eps'].items():
        lines.append(
            f'| {eps} | {e["paper_T_tau"]} | {e["printed_T_tau"]:.4f} / '
            f'{e["printed_T_ticks"]:.0f} | {e["protocol_T_tau"]:.4f} / '
            f'{e["protocol_T_ticks"]:.0f} | {_never(e["averaged_model_ticks"])} | '
            f'{_never(e["measured_ticks"])} |')
    fl = six['mean_square_floor']
    lines += ['', 'The theory\'s T(ε) is for the pure consensus dynamics (f(x, u) = u). The '
              'runs also serve p_i per tick (the -1 of Nat_12): with delayed '
              'measurements a common drift of -1 per tick makes every delayed neighbour '
              'look more loaded than it is, which leaves a steady offset; noise adds a '
              f'floor. max_i E(x_i - x̄)² settles at {fl["stochastic"]:.3g} in the runs '
              f'and {fl["averaged_model"]:.3g} in the averaged model, so an ε below '
              'that is never reached ("never").']
    d = six['distance_to_averaged']
    lines += ['', f'Distance to the averaged model over {six["replicas"]} runs: '
              f'E max_t ||x_t - x̄(τ_t)||² = {d["E_max_t_sq"]:.3g}, '
              f'max_t E||·||² = {d["max_t_E_sq"]:.3g}; ODE against discrete averaged '
              f'model: max |Δ| = {d["ode_vs_discrete_max_abs"]:.3g}.', '',
              '![six_special](six_special.png)', '', '![six_compare](six_compare.png)',
              '']
    return lines


def _six_general_section(gen: Mapping[str, Any]) -> list[str]:
    """Err(t) at the start, while jobs arrive, and at the end."""
    return ['## Six-node general case (new jobs)', '',
            f'Err: {gen["err_initial"]:.1f} at t = 0, median '
            f'{gen["err_median_during_arrivals"]:.2f} and max '
            f'{gen["err_max_during_arrivals"]:.2f} while jobs arrive, '
            f'{gen["err_final"]:.3g} at the end.', '', '![six_general](six_general.png)',
            '']


def _step_sizes_section(st: Mapping[str, Any]) -> list[str]:
    """One table row per step size."""
    lines = ['## Step sizes', '', f'1/d_max = {st["one_over_d_max"]:.3f}.', '',
             '| step | first tick with Err <= 1 | Err at t = 100 | final Err |',
             '|---|---|---|---|']
    for k, v in st.items():
        if isinstance(v, dict):
            lines.append(f'| {k} | {v["first_tick_err_below_1"]} | '
                         f'{v["err_at_100"]:.3g} | {v["err_final"]:.3g} |')
    lines += ['', '![step_sizes](step_sizes.png)', '']
    return lines


def _ring_section(ring: Mapping[str, Any]) -> list[str]:
    """Makespan and mean |D| with against without redistribution, per 1024-agent case."""
    lines = ['## 1024 agents, 10^6 jobs', '',
             '| case | makespan with | without | ratio | mean |D| with | without | ratio |',
             '|---|---|---|---|---|---|---|']
    for k, v in ring.items():
        r1 = v['makespan_ratio_without_over_with']
        r2 = v['mean_abs_D_ratio_without_over_with']
        lines.append(f'| {k} | {_never(v["makespan_with"])} | '
                     f'{_never(v["makespan_without"])} | {_fmt(r1, ".2f")} | '
                     f'{v["mean_abs_D_with"]:.3g} | {v["mean_abs_D_without"]:.3g} | '
                     f'{_fmt(r2, ".1f")} |')
    lines += ['', '"never": not all jobs done within the run.']
    lines += ['', '![ring_1024](ring_1024.png)', '']
    return lines


@command('lb-paper')
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog='lb-paper', description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, default=Path('runs/paper'))
    parser.add_argument('--quick', action='store_true', help='short runs (for tests)')
    parser.add_argument('--skip-ring', action='store_true', help='leave out 1024 agents')
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    parts = [('six_special', six_special), ('six_general', six_general),
             ('step_sizes', step_sizes)]
    if not args.skip_ring:
        parts.append(('ring_1024', ring_1024))
    numbers: dict[str, Any] = {}
    for name, fn in parts:
        t0 = time.monotonic()
        print(f'lb-paper: {name} ...', file=sys.stderr, flush=True)
        result = fn(args.out, args.quick)
        if name == 'ring_1024':
            numbers.update(result)
        else:
            numbers[name] = result
        print(f'lb-paper: {name} done in {time.monotonic() - t0:.1f} s', file=sys.stderr)
    (args.out / 'numbers.json').write_text(json.dumps(numbers, indent=2, default=float) + '\n')
    report = write_report(args.out, numbers)
    print(report.read_text())
    print(f'lb-paper: figures, numbers.json and report.md in {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

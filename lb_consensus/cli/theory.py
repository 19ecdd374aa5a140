"""lb-theory: the averaged-model analysis of a scenario, as a table or as JSON.

``lb-theory CONFIG [--json] [--eps 0.1 1 ...] [--variant printed|protocol|both]``

Without ``--json`` it prints the paper's printed six-node numbers beside the computed
``printed`` variant (the paper's matrix R) and the ``protocol`` variant (what the code
runs): eigenvalues, lambda2, x*, T(eps) by NL_Teps and T33-1, the step condition and A3.
Bad input (missing file, bad YAML, a bad field) prints one line ``lb-theory: <message>`` on
stderr and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Callable, Mapping, Sequence

from lb_consensus.cli.errors import command, Parser
from lb_consensus.core.scenario import load_scenario
from lb_consensus.core.theory import PAPER_SIX_NODE, VARIANTS, analyse

__all__ = ['main', 'format_table']

PROG = 'lb-theory'
EIGEN_ROWS = 12  # eigenvalues shown in the table (closest to the imaginary axis first)
# the x* each variant's T(eps) uses in the table: the paper's choice for its printed R, the
# Lemma's left-eigenvector value for the protocol (the JSON has all three)
STAR = {'printed': 'mean_x0', 'protocol': 'lemma'}


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f'{text!r} is not a number > 0')
    return value


def _parser() -> Parser:
    parser = Parser(prog=PROG, description='Averaged-model analysis of a scenario '
                     '(eigenvalues, lambda2, x*, T(eps), step condition, A3).')
    parser.add_argument('config', help='scenario YAML file')
    parser.add_argument('--json', action='store_true', help='print the analysis as JSON')
    parser.add_argument('--eps', type=_positive, nargs='+', default=[0.1, 1.0],
                        help='the eps of T(eps) (default: 0.1 1)')
    parser.add_argument('--variant', choices=[*VARIANTS, 'both'], default='both',
                        help='which averaged generator (default: both)')
    return parser


def _num(value: Any, digits: int = 4) -> str:
    if value is None:
        return '-'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, (int, float)):
        return f'{value:.{digits}f}'
    return str(value)


def _complex(pair: list[float] | None) -> str:
    if pair is None:
        return '-'
    re, im = (0.0 if abs(v) < 5e-5 else v for v in pair)
    if im == 0.0:
        return f'{re:.4f}'
    return f'{re:.4f}{"+" if im > 0 else "-"}{abs(im):.4f}i'


def _times(report: Mapping[str, Any], eps: float, star: str) -> Mapping[str, Any]:
    for entry in report['T']:
        if entry['eps'] == eps and entry['x_star'] == star:
            return entry
    return {}


# a row of the table: its label, the paper's value, and the cell of each variant
Cell = Callable[[Mapping[str, Any], str], str]  # (the variant's report, its name) -> text
Row = tuple[str, str, Cell]


def format_table(result: Mapping[str, Any]) -> str:
    """The readable table: paper | printed variant | protocol variant."""
    variants = result['variants']
    names = [v for v in VARIANTS if v in variants]
    six = result['scenario'].startswith('six_node')
    cols = ['paper (six-node)' if six else 'paper (six-node, ref.)'] + \
        [f'computed {v}' for v in names]
    rows = [(label, [paper] + [cell(variants[v], v) for v in names])
            for label, paper, cell in _rows(result)]
    lines = [_head(result), ''] + _aligned(cols, rows) + ['']
    lines += _eigen_table(result, names)
    for v in names:
        if variants[v]['note']:
            lines.append(f'note ({v}): {variants[v]["note"]}')
    lines.append('T: printed uses x* = mean(x0) (as the paper), protocol the Lemma x*; T in '
                 'tau units, ticks = tau / alpha (first tick with tau_t >= T).')
    if six:
        lines.append('The paper evaluated NL_Teps with the rounded |Re lambda2| = 0.7737; with '
                     'the unrounded value T is 0.0005 smaller.')
    return '\n'.join(line.rstrip() for line in lines)


def _head(result: Mapping[str, Any]) -> str:
    """The first line: the scenario, its delays, weights, mode and step size."""
    return (f'{PROG}: {result["scenario"]}: n = {result["n"]}, max delay '
            f'{result["max_delay"]} (p_k = {result["delay_probabilities"]}), weights '
            f'{result["weights"]}, mode {result["mode"]}, step {result["step"]["kind"]} '
            f'alpha_0 = {result["step"]["max_alpha"]:g}')


def _rows(result: Mapping[str, Any]) -> list[Row]:
    """Every row of the table, in order: spectrum and x*, T(eps) per eps, step, A3."""
    rows: list[Row] = [
        ('generator', 'R (Nat_14)', lambda r, v: r['generator'].split(':')[0].split(' (')[0]),
        ('|Re lambda2| (extended K)', _num(PAPER_SIX_NODE['abs_re_lambda2']),
         lambda r, v: _num(r['abs_re_lambda2'])),
        ('lambda2', '-0.7737+0.9522i', lambda r, v: _complex(r['lambda2'])),
        ('lambda2, delays averaged out', '-',
         lambda r, v: _complex(r['collapsed']['lambda2'])),
        ('discrete radius (non-consensus)', '-',
         lambda r, v: _num(r['discrete']['spectral_radius'])),
        ('x* mean(x0)', '-', lambda r, v: _num(r['x_star']['mean_x0'], 2)),
        ('x* Lemma (left eigenvector)', '-', lambda r, v: _num(r['x_star']['lemma'], 2)),
        ('x* sum q0 / sum p', '-', lambda r, v: _num(r['x_star']['work_conserving'], 2)),
        ('limit is a consensus', '-', lambda r, v: _num(r['x_star']['limit_is_consensus'])),
        ('limit (discrete, no service)', '-', lambda r, v: _limit(r['x_star']['limit'])),
    ]
    for eps in result['eps']:
        rows += _eps_rows(eps)
    rows += [
        ('step: alpha < 1/d_max(A_max)', '-', lambda r, v: _step(r['step_condition'], '')),
        ('step: alpha < 1/max|G_ii|', '-',
         lambda r, v: _step(r['step_condition'], 'generator_')),
    ]
    a3 = result['a3']
    a3_text = (f'yes (root {a3["root"]})' if a3['holds'] else
               f'no ({a3["source_components"]} source components, '
               f'{a3["links_without_entry"]} links without entry)')
    rows.append(('A3 (spanning tree, entries)', '-', lambda r, v: a3_text))
    return rows


def _eps_rows(eps: float) -> list[Row]:
    """The T(eps) rows of one eps: NL_Teps and T33-1, in tau and in ticks."""
    def times(r: Mapping[str, Any], v: str) -> Mapping[str, Any]:
        return _times(r, eps, STAR[v])
    paper_t = PAPER_SIX_NODE['T'].get(eps)
    return [
        (f'T({eps:g}) tau [x* used]', _num(paper_t) + (' [mean_x0]' if paper_t else ''),
         lambda r, v: _t(times(r, v), 'T', STAR[v])),
        (f'T({eps:g}) ticks (first tick)', '-', lambda r, v: _ticks(times(r, v), 'T')),
        (f'T33-1: T({eps:g}/4) tau', '-', lambda r, v: _t(times(r, v), 'T33', STAR[v])),
        (f'T33-1: T({eps:g}/4) ticks', '-', lambda r, v: _ticks(times(r, v), 'T33')),
    ]


def _aligned(cols: list[str], rows: list[tuple[str, list[str]]]) -> list[str]:
    """The column heads and the rows, each column padded to its widest cell."""
    width0 = max(len(label) for label, _ in rows) + 2
    widths = [max(len(c), *(len(vals[k]) for _, vals in rows)) + 2 for k, c in enumerate(cols)]
    lines = [' ' * width0 + ''.join(c.ljust(w) for c, w in zip(cols, widths))]
    for label, vals in rows:
        lines.append(label.ljust(width0) + ''.join(v.ljust(w) for v, w in zip(vals, widths)))
    return lines


def _limit(values: list[float] | None) -> str:
    if values is None:
        return '-'
    if len(values) > 6:
        return f'{min(values):.2f} .. {max(values):.2f}'
    return ' '.join(f'{v:.1f}' for v in values)


def _t(entry: Mapping[str, Any], key: str, star: str) -> str:
    return f'{_num(entry.get(f"{key}_tau"))} [{star}]' if entry else '-'


def _ticks(entry: Mapping[str, Any], key: str) -> str:
    if not entry or entry.get(f'{key}_tau') is None:
        return '-'
    exact, first = entry[f'{key}_ticks'], entry[f'{key}_first_tick']
    return (f'{_num(exact, 2)} ({first})' if exact is not None else
            f'- ({first if first is not None else "> 1e15"})')


def _step(cond: Mapping[str, Any], prefix: str) -> str:
    bound = cond[f'{prefix}bound']
    return (f'{cond["alpha"]:g} < {_num(bound)}: {_num(cond[f"{prefix}holds"])}'
            if bound is not None else f'{cond["alpha"]:g} < inf: yes')


def _eigen_table(result: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    variants = result['variants']
    dims = {v: variants[v]['dimension'] for v in names}
    shown = min(EIGEN_ROWS, max(dims.values()))
    paper = PAPER_SIX_NODE['eigenvalues'] if result['scenario'].startswith('six_node') else []
    paper = sorted(paper, key=lambda e: (-round(e[0], 8), -round(e[1], 8)))
    sizes = ', '.join(f'{v}: {d}' for v, d in dims.items())
    title = (f'eigenvalues of the continuous-time matrix K ({sizes}; first {shown} by '
             'decreasing real part)')
    cols = (['paper'] if paper else []) + list(names)
    lines = [title, '    ' + ''.join(c.ljust(22) for c in cols)]
    for k in range(shown):
        vals = ([_complex(paper[k]) if k < len(paper) else ''] if paper else []) + \
            [_complex(variants[v]['eigenvalues'][k]) if k < dims[v] else '' for v in names]
        lines.append(f'{k + 1:>3} ' + ''.join(s.ljust(22) for s in vals))
    return lines


@command(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (0 ok, 2 bad input)."""
    args = _parser().parse_args(argv)
    scenario = load_scenario(args.config)
    variants = VARIANTS if args.variant == 'both' else (args.variant,)
    result = analyse(scenario, eps=tuple(args.eps), variants=variants)
    text = json.dumps(result, indent=1, allow_nan=False) if args.json else format_table(result)
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        sys.stdout = None
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""lb-demo-exchange: agent processes on a ring exchange LoadStamped over DDS; print who heard what.

Starts one OS process per agent (the ``load_agent`` executable, with the command line that
``ros2 run lb_consensus load_agent --ros-args ...`` would use), lets them run a fixed number
of ticks, collects each agent's summary and prints a table: per link, messages received,
the last load heard and the stamp-to-receipt latency. Writes the summaries as JSON.
Exits 1 if any link carried nothing, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import time

from lb_consensus.cli.errors import command, Parser
from lb_consensus.nodes.launch_plan import executable

__all__ = ['main', 'agent_command']


# The paper's six-node case (Sec. IV-D): initial queues and productivities.
PAPER_Q0 = [5000.0, 3500.0, 2300.0, 3150.0, 7400.0, 1100.0]
PAPER_P = [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]


DISCOVERY_TIMEOUT_S = 60.0  # agents start once their neighbours are discovered, at the latest


def agent_command(agent_id: int, neighbors: list[int], *, productivity: float,
                  initial_queue: float, ticks: int, period: float) -> list[str]:
    """The load_agent command line for one agent, as ``ros2 run`` would pass it."""
    return [
        executable('load_agent'), '--ros-args',
        '-r', f'__node:=load_agent_{agent_id}',
        '-p', f'agent_id:={agent_id}',
        '-p', f'neighbors:=[{",".join(str(j) for j in neighbors)}]',
        '-p', f'productivity:={productivity!r}',
        '-p', f'initial_queue:={initial_queue!r}',
        '-p', f'ticks:={ticks}',
        '-p', f'tick_period:={period!r}',
        # on a busy machine discovery can take longer than the agent's default (5 s): an
        # agent that started before its neighbours heard it would miss their first ticks
        '-p', f'discovery_timeout:={DISCOVERY_TIMEOUT_S!r}',
        '-p', 'summary:=true',
    ]


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'{value} is not >= 1')
    return value


@command('lb-demo-exchange')
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog='lb-demo-exchange', description=__doc__.splitlines()[0])
    parser.add_argument('--agents', type=positive_int, default=6,
                        help='agents on the ring (default 6, the paper\'s six-node values)')
    parser.add_argument('--ticks', type=positive_int, default=30, help='ticks per agent')
    parser.add_argument('--period', type=float, default=0.1, help='seconds per tick')
    parser.add_argument('--out', type=Path, default=Path('runs/demo'),
                        help='where exchange.json goes (default runs/demo)')
    return _run(parser.parse_args(argv), parser)


def _run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.agents < 2:
        parser.error('--agents: need at least 2 agents to exchange anything')

    n = args.agents
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'lb-demo-exchange: {n} agent processes on a ring, {args.ticks} ticks at '
          f'{1 / args.period:g} Hz, ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}')
    procs = []
    t0 = time.monotonic()
    for i in range(n):
        neighbors = sorted({(i - 1) % n, (i + 1) % n} - {i})
        cmd = agent_command(i, neighbors, productivity=PAPER_P[i % 6],
                            initial_queue=PAPER_Q0[i % 6], ticks=args.ticks, period=args.period)
        print('  $ ' + ' '.join(['ros2 run lb_consensus load_agent'] + cmd[1:]))
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    deadline = args.ticks * args.period + DISCOVERY_TIMEOUT_S + 30.0
    summaries, failed = [], []
    for i, proc in enumerate(procs):
        try:
            out, err = proc.communicate(timeout=max(deadline - (time.monotonic() - t0), 1.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            failed.append(f'agent {i}: timed out')
            continue
        lines = [ln for ln in out.splitlines() if ln.startswith('{')]
        if proc.returncode != 0 or not lines:
            failed.append(f'agent {i}: exit {proc.returncode}: {err.strip()[-300:]}')
            continue
        summaries.append(json.loads(lines[-1]))
    wall = time.monotonic() - t0

    print(f'\n{"link":>8} {"msgs":>5} {"last tick":>9} {"last load":>10} {"p50 ms":>7} '
          f'{"max ms":>7}')
    silent = []
    for s in sorted(summaries, key=lambda s: s['agent']):
        for j, h in sorted(s['heard'].items(), key=lambda kv: int(kv[0])):
            link = f'{j}->{s["agent"]}'
            if not h['messages']:
                silent.append(link)
                print(f'{link:>8} {0:>5}')
                continue
            print(f'{link:>8} {h["messages"]:>5} {h["last_tick"]:>9} {h["last_load"]:>10.2f} '
                  f'{h["latency_ms_p50"]:>7.2f} {h["latency_ms_max"]:>7.2f}')
    args.out.mkdir(parents=True, exist_ok=True)
    report = {'agents': n, 'ticks': args.ticks, 'period_s': args.period, 'wall_s': wall,
              'summaries': summaries, 'failed': failed, 'silent_links': silent}
    path = args.out / 'exchange.json'
    path.write_text(json.dumps(report, indent=2))
    expected = n * args.ticks * 2 if n > 2 else n * args.ticks
    got = sum(h['messages'] for s in summaries for h in s['heard'].values())
    print(f'\n{len(summaries)}/{n} agents reported; {got}/{expected} load messages received '
          f'({100 * got / expected:.1f} %) in {wall:.1f} s; written to {path}')
    for line in failed:
        print(f'FAILED {line}', file=sys.stderr)
    if silent:
        print(f'FAILED links that carried nothing: {", ".join(silent)}', file=sys.stderr)
    return 1 if failed or silent else 0


if __name__ == '__main__':
    sys.exit(main())

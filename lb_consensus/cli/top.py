"""lb-top: a terminal view of a live lb_consensus run, from the agents' /diagnostics.

    lb-top [--namespace NS] [--once] [--interval S] [--timeout S]

Listens on ``/diagnostics`` (in ROS_DOMAIN_ID, like every node) and shows, for the run under
the namespace NS (default: the root namespace; validated like lb-launch's ``--namespace``), a
header (agents heard, tick t/T, the spread of the loads, jobs or work done) and one row per
agent: tick, queue, load, work received and sent per second, late phases in the window (and
in total), level and message; an agent not heard for 3 s shows STALE (see cli/live.py).

On a terminal the screen is redrawn every ``--interval`` seconds (default 1) in place; ``q``
or Ctrl-C quits and gives the terminal back as it was (cursor, echo). Not on a terminal it
prints a screen every interval, without escape codes. ``--once``: wait until an agent is
heard (at most ``--timeout`` seconds, default 10; none: one line on stderr and exit code 1),
listen one more diagnostics period, print one screen and exit 0. A bad option is one line
and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import select
import shutil
import signal
import sys
import time
from typing import Any, Sequence

from lb_consensus.cli.ros_session import RosSession
from lb_consensus.cli.errors import command, Parser, UsageError
from lb_consensus.cli.live import LiveView, render

__all__ = ['main']

PROG = 'lb-top'
# --once prints when nothing new was heard for this long: every /diagnostics writer in the
# graph matched and no new agent (each process publishes once a second; on a busy machine
# discovery of the writers takes longer than that)
SETTLE_S = 1.5
STREAM_WIDTH = 120  # the width of a screen not on a terminal (unless COLUMNS says)
HIDE_CURSOR, SHOW_CURSOR = '\x1b[?25l', '\x1b[?25h'
HOME, CLEAR_SCREEN, CLEAR_EOL, CLEAR_DOWN = '\x1b[H', '\x1b[2J', '\x1b[K', '\x1b[J'


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument('--namespace', default='', metavar='NS',
                   help="the run's ROS namespace (lb-launch --namespace; default: the root)")
    p.add_argument('--once', action='store_true',
                   help='print one screen once an agent is heard, and exit')
    p.add_argument('--interval', type=float, default=1.0, metavar='S',
                   help='seconds between screens (default 1)')
    p.add_argument('--timeout', type=float, default=10.0, metavar='S',
                   help='--once: seconds to wait for an agent (default 10)')
    return p


@command(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    from lb_consensus.nodes.launch_plan import namespace

    args = _parser().parse_args(argv)
    args.namespace = namespace(args.namespace)
    for flag, value in (('--interval', args.interval), ('--timeout', args.timeout)):
        if not 0 < value < float('inf'):
            raise UsageError(f'{flag}: {value:g} is not a number of seconds > 0')
    restore = {s: signal.signal(s, _leave) for s in (signal.SIGTERM, signal.SIGHUP)}
    ros = _Ros(args.namespace)
    try:
        if args.once:
            return _once(ros, args)
        if sys.stdout.isatty():
            return _screen(ros, args.interval)
        return _stream(ros, args.interval)
    finally:
        ros.close()
        for s, handler in restore.items():
            signal.signal(s, handler)


def _leave(signum: int, frame: Any) -> None:
    """SIGTERM, SIGHUP: leave through the finally blocks (the terminal is restored)."""
    raise SystemExit(128 + signum)


class _Ros(RosSession):
    """lb-top's own rclpy Context, node, executor and LiveView."""

    def __init__(self, ns: str) -> None:
        super().__init__('lb_top', ns)
        self.view = LiveView(self.node, ns)

    def close(self) -> None:
        self.view.destroy()
        super().close()


def _once(ros: _Ros, args: argparse.Namespace) -> int:
    heard = ros.spin_until(time.monotonic() + args.timeout, lambda: bool(ros.view.agents()))
    if not heard:
        where = f' in namespace {args.namespace}' if args.namespace else ''
        print(f'{PROG}: no lb_consensus agent{where} on /diagnostics in domain {ros.domain} '
              f'within {args.timeout:g} s', file=sys.stderr)
        return 1
    _settle(ros, time.monotonic() + args.timeout)
    width = shutil.get_terminal_size((STREAM_WIDTH, 24)).columns
    print('\n'.join(render(ros.view, width=width, domain=ros.domain)), flush=True)
    return 0


def _settle(ros: _Ros, deadline: float) -> None:
    """Listen until every /diagnostics writer is matched and nothing new came for SETTLE_S
    (or the deadline): what the screen shows is then every agent there is."""
    seen = None
    quiet_from = time.monotonic()

    def settled() -> bool:
        nonlocal seen, quiet_from
        graph, matched = ros.view.writers()
        now_seen = (graph, matched, len(ros.view.agents()))
        if now_seen != seen:
            seen, quiet_from = now_seen, time.monotonic()
        return matched >= graph and time.monotonic() - quiet_from >= SETTLE_S
    ros.spin_until(deadline, settled)


def _stream(ros: _Ros, interval: float) -> int:
    """A screen every interval on a pipe or a file, until Ctrl-C (or a closed pipe)."""
    try:
        while True:
            next_at = time.monotonic() + interval
            width = shutil.get_terminal_size((STREAM_WIDTH, 24)).columns
            print('\n'.join(render(ros.view, width=width, domain=ros.domain)) + '\n',
                  flush=True)
            ros.spin_until(next_at, lambda: False)
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:  # lb-top | head: the reader is gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


class _Keys:
    """The keys typed on stdin when it is a terminal (cbreak mode: one key at a time, no
    echo; Ctrl-C still a signal); ``restore()`` gives the terminal its settings back."""

    def __init__(self, stream: Any) -> None:
        self.fd: int | None = None
        self.saved: Any = None
        self.reading = False
        try:
            fd = stream.fileno()
        except (AttributeError, ValueError, OSError):
            return
        if not os.isatty(fd):
            return
        import termios
        import tty

        self.saved = termios.tcgetattr(fd)
        self.fd, self.reading = fd, True
        tty.setcbreak(fd)

    def quit(self) -> bool:
        """``q`` was typed."""
        if not self.reading or self.fd is None or not select.select([self.fd], [], [], 0)[0]:
            return False
        data = os.read(self.fd, 64)
        if not data:  # end of input: nothing more to read
            self.reading = False
        return b'q' in data.lower()

    def restore(self) -> None:
        if self.fd is not None and self.saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
            self.saved = None


def _screen(ros: _Ros, interval: float) -> int:
    """The screen redrawn in place every interval until q or Ctrl-C; the terminal restored."""
    out = sys.stdout
    keys = _Keys(sys.stdin)
    out.write(HIDE_CURSOR + CLEAR_SCREEN)
    try:
        while True:
            next_at = time.monotonic() + interval
            size = shutil.get_terminal_size()
            lines = render(ros.view, width=size.columns, domain=ros.domain,
                           height=max(1, size.lines - 1))
            out.write(HOME + '\n'.join(ln + CLEAR_EOL for ln in lines) + CLEAR_DOWN)
            out.flush()
            if ros.spin_until(next_at, keys.quit):
                return 0
    except KeyboardInterrupt:
        return 0
    finally:
        keys.restore()
        out.write(SHOW_CURSOR + '\n')
        out.flush()

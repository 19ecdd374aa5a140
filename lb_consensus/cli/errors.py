"""One error path for every console script.

A user's mistake (a bad argument, a scenario field, a bag or file that cannot be used) is one
line on stderr, ``<prog>: <what, the value, what is allowed>``, and exit code 2. Anything
else is a bug: Python's traceback and exit code 1. With ``LB_DEBUG=1`` in the environment a
one-line error shows its traceback as well (for a bug report). Ctrl-C is one line and 130.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import traceback
from typing import Callable, Sequence

__all__ = ['DEBUG_ENV', 'Parser', 'UsageError', 'user_errors', 'command']

DEBUG_ENV = 'LB_DEBUG'


class UsageError(Exception):
    """A command-line argument the command cannot take."""


def user_errors() -> tuple[type[Exception], ...]:
    """The exceptions that mean a user's mistake (imported here, not at start-up: a command
    loads only what it uses)."""
    from lb_consensus.analysis.run import AnalysisError
    from lb_consensus.bags import BagError
    from lb_consensus.core.journal import JournalError
    from lb_consensus.core.scenario import ScenarioError
    from lb_consensus.nodes.launch_plan import LaunchError

    # OSError: a file the user named cannot be read or written (the message names it)
    return (UsageError, ScenarioError, AnalysisError, BagError, JournalError, LaunchError,
            OSError)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors go the one error path (one line, exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def command(prog: str, *errors: type[Exception]) -> Callable:
    """Wrap ``main(argv) -> int``: ``user_errors()`` and ``errors`` become one line and 2."""
    def wrap(main: Callable[[Sequence[str] | None], int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: Sequence[str] | None = None) -> int:
            try:
                return main(argv)
            except KeyboardInterrupt:
                print(f'{prog}: interrupted', file=sys.stderr)
                return 130
            except Exception as err:
                if not isinstance(err, user_errors() + errors):
                    raise  # a bug: the traceback, exit code 1
                if os.environ.get(DEBUG_ENV, '') not in ('', '0'):
                    traceback.print_exc()
                text = str(err).strip().splitlines()
                print(f'{prog}: {text[0] if text else type(err).__name__}', file=sys.stderr)
                return 2
        return run
    return wrap

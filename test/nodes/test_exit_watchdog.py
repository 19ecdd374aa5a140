"""The exit watchdog of a node process and its faulthandler backstop (no DDS traffic).

Each case is a child process that arms ``exit_watchdog`` with tiny deadlines and then blocks:
with the GIL free the Python watchdog leaves (exit 0); with the GIL held by a call in C (a
catastrophically backtracking regular expression stands in for a Fast DDS shutdown hang) only
the faulthandler backstop can act: the stacks on stderr and exit code 1.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import pytest

pytest.importorskip('rclpy')
from lb_consensus.nodes.common import BACKSTOP_EXIT_CODE  # noqa: E402

DEADLINE_S = 60.0  # generous: the deadlines below are fractions of a second


def _child(body: str) -> tuple[subprocess.CompletedProcess, float]:
    code = textwrap.dedent('''
        import re, threading, time
        from lb_consensus.nodes.common import exit_watchdog
        ''') + textwrap.dedent(body)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=DEADLINE_S)
    return proc, time.monotonic() - t0


def test_the_watchdog_leaves_with_0_when_the_gil_is_free():
    proc, _ = _child('''
        exit_watchdog('node_x', 0.3, backstop_after=20.0)
        threading.Event().wait()
        ''')
    assert proc.returncode == 0, proc.stderr
    assert 'node_x: shutting down took more than' in proc.stderr
    assert 'Timeout' not in proc.stderr


def test_the_backstop_dumps_the_stacks_and_exits_when_a_c_call_holds_the_gil():
    proc, took = _child('''
        exit_watchdog('node_x', 0.3, backstop_after=0.5)
        def hang_in_c():
            re.match(r'(a+)+$', 'a' * 60 + 'b')  # holds the GIL for ages
        hang_in_c()
        ''')
    assert proc.returncode == BACKSTOP_EXIT_CODE == 1, proc.stderr
    assert 'Timeout (0:00:00.800000)!' in proc.stderr
    assert 'in hang_in_c' in proc.stderr  # the main thread's stack, where it hung
    assert 'shutting down took more than' not in proc.stderr  # the watchdog never ran
    assert took < DEADLINE_S / 2


def test_cancelled_neither_fires():
    proc, _ = _child('''
        exit_watchdog('node_x', 0.2, backstop_after=0.2).cancel()
        time.sleep(1.0)
        print('past shutdown')
        ''')
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == 'past shutdown'
    assert proc.stderr == ''

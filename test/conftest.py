"""Shared fixtures: an isolated DDS domain per test, explicit rclpy Contexts, bounded spins."""

from __future__ import annotations

import contextlib
import itertools
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent

# Run as a background job of a script (`make test &`), pytest and every process it starts
# would ignore SIGINT, and the tests that stop a command with SIGINT (Ctrl-C) would fail for
# how the suite was started: SIGINT handled here, so the children start with the default.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Domains 10..99, starting from the run's ROS_DOMAIN_ID (make test picks one per run), so two
# tests never share a domain within a run and two runs rarely do.
_BASE = int(os.environ.get('ROS_DOMAIN_ID', '42'))
_COUNTER = itertools.count()


def next_domain_id() -> int:
    return 10 + (_BASE - 10 + next(_COUNTER)) % 90


@pytest.fixture
def domain_id() -> int:
    """A DDS domain of this test's own (also exported to child processes it starts)."""
    return next_domain_id()


@pytest.fixture
def ros_env(domain_id: int) -> dict[str, str]:
    """Environment for ROS child processes: this test's domain, local discovery only."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_STATIC_PEERS', None)
    return env


@pytest.fixture
def ros_context(domain_id: int):
    """An initialised rclpy Context on this test's domain, shut down after the test."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def spin_until(executor, predicate, timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` holds or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return predicate()


@contextlib.contextmanager
def reaped(proc: subprocess.Popen):
    """``with reaped(Popen(...)) as proc``: a process still running when the block ends
    (a failed assertion, a timeout) is killed and its pipes drained."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def find_node_pid(name: str, under) -> int | None:
    """The pid of the node process started as ``__node:=name`` for this test's run (a
    command line that mentions ``under``, e.g. the test's tmp_path)."""
    for pid in os.listdir('/proc'):
        try:
            cmd = open(f'/proc/{pid}/cmdline', 'rb').read().split(b'\0')
        except OSError:
            continue
        if f'__node:={name}'.encode() in cmd and any(str(under).encode() in c for c in cmd):
            return int(pid)
    return None

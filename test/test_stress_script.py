"""scripts/test_stress.sh: repetitions beside busy loops, a verdict each, no loop left behind."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import REPO

SCRIPT = REPO / 'scripts' / 'test_stress.sh'
QUICK = 'test/core/test_protocol.py::test_weight_rules'


def stress(tmp_path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PY=sys.executable)
    return subprocess.run(['bash', str(SCRIPT), '-o', str(tmp_path / 'logs'), *args],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_repetitions_pass_and_the_busy_loops_are_gone(tmp_path):
    proc = stress(tmp_path, '-n', '2', '-b', '2', '--', '-p', 'no:cacheprovider', QUICK)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    pids = [int(p) for p in re.search(r'\(pids ([\d ]+)\)', proc.stdout).group(1).split()]
    assert len(pids) == 2 and not any(alive(p) for p in pids)
    assert len(re.findall(r'^test_stress: +\d/2 passed .* 1 passed', proc.stdout, re.M)) == 2
    assert '2 of 2 repetition(s) passed, 0 failed' in proc.stdout
    assert len(list((tmp_path / 'logs').glob('run_*.log'))) == 2


def test_a_failing_repetition_is_named_and_fails_the_run(tmp_path):
    proc = stress(tmp_path, '-n', '1', '-b', '1', QUICK, '-k', 'no_such_test_here')
    assert proc.returncode == 1
    assert re.search(r'1/1 FAILED', proc.stdout) and '0 of 1 repetition(s) passed' in proc.stdout
    pids = [int(p) for p in re.search(r'\(pids ([\d ]+)\)', proc.stdout).group(1).split()]
    assert not any(alive(p) for p in pids)


def test_bad_count_is_one_line(tmp_path):
    proc = stress(tmp_path, '-n', 'many')
    assert proc.returncode == 2
    assert proc.stderr.strip() == "test_stress: -n and -b take a whole number, got 'many'"

"""lb-launch and lb-faults reject bad arguments with one line and exit code 2, before any
process starts (no ROS needed)."""

from __future__ import annotations

import contextlib
import io

import pytest

from conftest import REPO
from lb_consensus.cli import faults, launch

SIX = str(REPO / 'config' / 'six_node.yaml')


def _run(main, argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


@pytest.mark.parametrize('argv, needle', [
    (['--kill', 'agent_9@3'], "--kill: 'agent_9@3' is not NAME@SECONDS"),
    (['--kill', 'agent_1@soon'], "--kill: 'agent_1@soon'"),
    (['--kill', 'agent_1@-2'], "--kill: 'agent_1@-2'"),
    (['--agents', '4-9'], "--agents: '4-9' must name distinct agents of 0..5"),
    (['--agents', 'x'], "--agents: 'x' is not a list of agent ids"),
    (['--hosts', '2'], '--secondary and --hosts need --agents'),
    (['--secondary'], '--secondary and --hosts need --agents'),
    (['--agents', '0-2', '--hosts', '0'], '--hosts: 0 must be >= 1'),
    (['--fault-drop', '1.5'], '--fault-drop: 1.5 is not in [0, 1)'),
    (['--duration', '-1'], '--duration: -1.0 is not > 0'),
])
def test_lb_launch_bad_argument_is_one_line(tmp_path, argv, needle):
    code, err = _run(launch.main, [SIX, '--bag', str(tmp_path / 'bag'), *argv])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith('lb-launch: ') and needle in lines[0], err
    assert not (tmp_path / 'bag').exists()  # nothing was started


def test_lb_launch_bad_scenario_is_one_line(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text((REPO / 'config' / 'six_node.yaml').read_text().replace(
        'alpha: 0.1', 'alpha: -0.1'))
    code, err = _run(launch.main, [str(bad)])
    assert code == 2 and err.count('\n') == 1 and 'alpha' in err, err


@pytest.mark.parametrize('argv, needle', [
    (['nope'], "case 'nope' is not one of baseline"),
    (['baseline', '--fault-at', '500'], '--fault-at 500 is after the run'),
    (['baseline', '--config', '/nonexistent.yaml'], '/nonexistent.yaml'),
])
def test_lb_faults_bad_argument_is_one_line(tmp_path, argv, needle):
    code, err = _run(faults.main, [*argv, '--out', str(tmp_path / 'out')])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err


def test_recovery_ticks_counts_from_the_end_of_the_fault():
    import numpy as np
    err = np.array([1, 1, 9, 9, 9, 2, 2, 2, 9, 2, 2, 2, 2], float)
    assert faults.recovery_ticks(err, 0, eps=5, hold=2) == 0
    assert faults.recovery_ticks(err, 2, eps=5, hold=3) == 3   # ticks 5-7
    assert faults.recovery_ticks(err, 2, eps=5, hold=4) == 7   # ticks 9-12
    assert faults.recovery_ticks(err, 2, eps=5, hold=5) is None
    q = np.array([[2.0, 4.0], [3.0, 3.0]])
    p = np.ones_like(q)
    assert faults.rms_deviation(q, p).tolist() == [1.0, 0.0]
    assert faults.rms_deviation(q, p, [0]).tolist() == [0.0, 0.0]

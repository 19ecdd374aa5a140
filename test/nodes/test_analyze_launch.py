"""lb-launch a short six-node jobs-mode run with a bag, then lb-analyze it."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sqlite3
import subprocess
import time

import pytest

from conftest import find_node_pid, reaped, REPO, VENV_BIN

pytestmark = pytest.mark.ros


def test_launch_then_analyze(ros_env, tmp_path):
    bag = tmp_path / 'bag'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node.yaml'),
                           '--duration', '6', '--mode', 'jobs', '--bag', str(bag)],
                          env=ros_env, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = tmp_path / 'analysis'
    ana = subprocess.run([str(VENV_BIN / 'python'), '-m', 'lb_consensus.cli.analyze', str(bag),
                          '--out', str(out), '--json'], capture_output=True, text=True,
                         timeout=120)
    assert ana.returncode == 0, ana.stderr[-2000:]
    data = json.loads(ana.stdout)
    for name in ('report.md', 'report.html', 'numbers.json', 'trajectories.png',
                 'averaged.png', 'err.png', 'max_dev.png', 'queues.png', 'delays.png'):
        assert (out / name).is_file(), name
    assert data['run']['mode'] == 'jobs' and data['run']['ticks'] >= 50
    dist = data['compare']['models']['nominal']['distance']['max']
    assert dist is not None and math.isfinite(dist)
    led = data['ledger']
    # every publisher exists before tick 0 and the launcher waits for the recorder
    assert led['bag_complete'], led['missing']['text'][:300]
    assert led['balanced'], led['problems'][:5] + led['listed']['lost'][:5]


def journal_tick(path) -> int | None:
    """The last tick an agent committed to its journal (None before its first commit)."""
    if not path.exists():
        return None
    try:
        with contextlib.closing(sqlite3.connect(f'file:{path}?mode=ro', uri=True)) as db:
            row = db.execute('SELECT tick FROM state WHERE id = 1').fetchone()
    except sqlite3.Error:  # the agent is creating it
        return None
    return None if row is None else int(row[0])


def test_agent_killed_mid_run_restarts_from_its_journal(ros_env, tmp_path):
    bag = tmp_path / 'bag'
    ticks, kill_at = 120, 30
    journal = tmp_path / 'bag.logs' / 'journal' / 'agent_2.sqlite'
    with reaped(subprocess.Popen(
            [str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node_arrivals.yaml'),
             '--mode', 'jobs', '--duration', str(ticks / 10), '--tick-period', '0.1',
             '--restart', '--bag', str(bag)], env=ros_env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)) as launch:
        # kill it mid-run: once its journal holds tick kill_at (discovery takes what it takes)
        deadline, tick = time.monotonic() + 120, None
        while time.monotonic() < deadline and launch.poll() is None:
            tick = journal_tick(journal)
            if tick is not None and tick >= kill_at:
                break
            time.sleep(0.05)
        victim = find_node_pid('load_agent_2', tmp_path)
        assert tick is not None and tick >= kill_at and victim is not None, \
            f'agent 2 did not reach tick {kill_at} (journal: tick {tick}, pid {victim})'
        assert tick < ticks - 40, f'agent 2 was at tick {tick} already: not mid-run'
        os.kill(victim, signal.SIGKILL)
        out, _ = launch.communicate(timeout=120)
    assert launch.returncode == 0, out[-3000:]
    assert 'agent_2 exited with code -9; restarting it from its journal' in out
    ana = subprocess.run([str(VENV_BIN / 'python'), '-m', 'lb_consensus.cli.analyze', str(bag),
                          '--out', str(tmp_path / 'analysis'), '--json'],
                         capture_output=True, text=True, timeout=120)
    assert ana.returncode == 0, ana.stderr[-2000:]
    data = json.loads(ana.stdout)
    led = data['ledger']
    assert led['bag_complete'] and led['balanced'], led['problems'][:5]
    assert 'agent 2' in ana.stderr  # the gap while it was down shows as missing ticks


def test_lost_and_duplicated_transfers_and_acks_still_exactly_once(ros_env, tmp_path):
    bag = tmp_path / 'bag'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'),
                           str(REPO / 'config' / 'six_node_arrivals.yaml'), '--mode', 'jobs',
                           '--duration', '8', '--fault-drop', '0.3', '--fault-duplicate',
                           '0.3', '--bag', str(bag)],
                          env=ros_env, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summaries = json.loads((tmp_path / 'bag.logs' / 'summaries.json').read_text())
    agents = [s for s in summaries if 'agent' in s]
    assert sum(s['faults']['dropped'] for s in agents) > 20
    assert sum(s['faults']['duplicated'] for s in agents) > 20
    assert sum(s['counters']['duplicates'] for s in agents) > 0  # the dedupe did work
    ana = subprocess.run([str(VENV_BIN / 'python'), '-m', 'lb_consensus.cli.analyze', str(bag),
                          '--out', str(tmp_path / 'analysis'), '--json'],
                         capture_output=True, text=True, timeout=120)
    assert ana.returncode == 0, ana.stderr[-2000:]
    led = json.loads(ana.stdout)['ledger']
    assert led['bag_complete'] and led['balanced'], led['problems'][:5]

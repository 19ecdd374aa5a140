"""lb-demo-exchange: agent processes on a ring hear each other on every link."""

from __future__ import annotations

import json
import subprocess

import pytest

from conftest import VENV_BIN

pytestmark = pytest.mark.ros


def test_every_ring_link_carries_every_tick(ros_env, tmp_path):
    ticks = 12
    proc = subprocess.run([str(VENV_BIN / 'lb-demo-exchange'), '--agents', '3', '--ticks',
                           str(ticks), '--period', '0.05', '--out', str(tmp_path)],
                          env=ros_env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / 'exchange.json').read_text())
    assert not report['failed'] and not report['silent_links']
    links = [(s['agent'], j, h) for s in report['summaries'] for j, h in s['heard'].items()]
    assert len(links) == 6  # a 3-ring, both directions
    for agent, j, heard in links:
        # agents start together once discovered, so each hears all ticks of each neighbour
        assert heard['messages'] == ticks, f'{j}->{agent}: {heard["messages"]} of {ticks}'
        assert heard['last_tick'] == ticks - 1


def test_bad_argument_is_refused(ros_env, tmp_path):
    proc = subprocess.run([str(VENV_BIN / 'lb-demo-exchange'), '--agents', '1',
                           '--out', str(tmp_path)],
                          env=ros_env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert '--agents: need at least 2 agents' in proc.stderr
    assert 'Traceback' not in proc.stderr

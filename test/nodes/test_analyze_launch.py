"""lb-launch a short six-node jobs-mode run with a bag, then lb-analyze it."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from conftest import REPO, VENV_BIN

pytestmark = pytest.mark.ros


def test_launch_then_analyze(ros_env, tmp_path):
    bag = tmp_path / 'bag'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node.yaml'),
                           '--duration', '6', '--mode', 'jobs', '--bag', str(bag)],
                          env=ros_env, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = tmp_path / 'analysis'
    ana = subprocess.run([str(VENV_BIN / 'python'), '-m', 'lb_consensus.analysis_cli', str(bag),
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
    if not led['bag_complete']:
        pytest.xfail(f'recorder missed messages: {led["missing"]["text"][:300]}')
    assert led['balanced'], led['problems'][:5] + led['listed']['lost'][:5]

"""make demo-work's script, small: scripts/demo_work.py with 4 files and 12 jobs runs six
agents with command workers (sha256sum, gzip) over DDS, submits with lb-submit, analyses the
bag: every job succeeded, the report has the job timeline, and the central hook is skipped
(or run) by whether lb-launch has --central."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

pytest.importorskip('rclpy')
pytestmark = [pytest.mark.ros, pytest.mark.timeout(420)]

sys.path.insert(0, str(REPO / 'scripts'))
import demo_work  # noqa: E402


def test_job_lines_cost_is_proportional_to_the_file_size(tmp_path):
    files = demo_work.write_files(tmp_path / 'in', 3, seed=5)
    sizes = [f.stat().st_size for f in files]
    assert all(demo_work.SIZES[0] <= s <= demo_work.SIZES[1] for s in sizes)
    assert sizes == [f.stat().st_size for f in demo_work.write_files(tmp_path / 'in', 3, 5)]
    lines = [json.loads(x) for x in demo_work.job_lines(files, 6)]
    assert len({x['key'] for x in lines}) == 6
    for k, x in enumerate(lines):
        argv, per_mib = demo_work.COMMANDS[k // 3]
        payload = json.loads(x['payload'])
        assert payload == {'command': argv[0], 'args': [*argv[1:], str(files[k % 3])]}
        assert payload['command'] in demo_work.ALLOWED
        assert x['cost'] == pytest.approx(per_mib * sizes[k % 3] / demo_work.MIB, abs=1e-4)


def test_demo_work_runs_real_commands_and_reports_their_timeline(ros_env, tmp_path):
    out = tmp_path / 'demo'
    proc = subprocess.run([sys.executable, str(REPO / 'scripts' / 'demo_work.py'), '--out',
                           str(out), '--files', '4', '--jobs', '12', '--timeout', '120'],
                          env=ros_env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f'demo_work: report {out / "report" / "report.html"}' in proc.stdout
    assert 'demo_work: 12 of 12 jobs succeeded, 0 failed; ledger balanced' in proc.stdout
    for name in ('report.html', 'report.md', 'jobs_gantt.png', 'productivity.png'):
        assert (out / 'report' / name).stat().st_size > 0, name
    summary = json.loads((out / 'summary.json').read_text())
    rj = summary['consensus']['real_jobs']
    assert rj['succeeded'] == 12 and rj['balanced']
    assert sum(a['jobs_run'] for a in rj['per_agent']) == 12
    assert 0 < rj['utilisation'] <= 1 and rj['sojourn']['p95_s'] >= rj['sojourn']['p50_s'] > 0
    assert summary['consensus']['worker_exits'] == [0] * demo_work.AGENTS
    if demo_work.central_available():
        assert summary['central'] is not None
    else:
        assert summary['central'] is None and 'central dispatcher: skipped' in proc.stdout

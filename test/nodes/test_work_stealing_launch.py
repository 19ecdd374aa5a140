"""Work stealing end to end: ``lb-launch --executor sleep --balancing steal`` (six agents, a
sleep_worker each), ``lb-submit --wait`` of 100 jobs to agent 0 alone; the others steal
them over the links (they pull, agent 0 and the agents that stole answer) and
``lb-analyze`` of the bag finds every job run once and the ledger balanced."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import time

import pytest

from conftest import reaped, REPO, VENV_BIN
from lb_consensus.cli import launch as launch_cli

pytest.importorskip('rclpy')

pytestmark = [pytest.mark.ros, pytest.mark.timeout(400)]

JOBS = 100


def test_jobs_submitted_to_one_agent_are_stolen_by_the_others(ros_env, tmp_path):
    bag = tmp_path / 'bag'
    jobs = tmp_path / 'jobs.jsonl'
    jobs.write_text(''.join(json.dumps({'key': f's{k:03d}', 'cost': 2.0 + k % 5}) + '\n'
                            for k in range(JOBS)))
    log = tmp_path / 'launch.log'
    with open(log, 'w') as sink, reaped(subprocess.Popen(
            [str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node_real.yaml'),
             '--executor', 'sleep', '--balancing', 'steal', '--duration', '30', '--bag',
             str(bag)], env=ros_env, stdout=sink, stderr=subprocess.STDOUT,
            text=True)) as launch:
        deadline = time.monotonic() + 120
        while 'started the run' not in log.read_text():
            assert launch.poll() is None and time.monotonic() < deadline, 'the run started'
            time.sleep(0.2)
        # 400 work units: agent 0's worker alone (20 a second) would need 20 s
        submit = subprocess.run(
            [str(VENV_BIN / 'lb-submit'), str(jobs), '--agents', '0', '--wait', '--timeout',
             '120', '--json'], env=ros_env, capture_output=True, text=True, timeout=180)
        assert submit.returncode == 0, submit.stderr[-2000:] + submit.stdout[-2000:]
        summary = json.loads(submit.stdout)
        assert summary['accepted'] == JOBS and summary['succeeded'] == JOBS, summary
        launch.wait(timeout=200)
        text = log.read_text()
    assert launch.returncode == 0, text[-3000:]
    params = (tmp_path / 'bag.logs' / 'params.yaml').read_text()
    assert 'balancing: steal' in params, params
    ana = subprocess.run([str(VENV_BIN / 'lb-analyze'), str(bag), '--json', '--out',
                          str(tmp_path / 'analysis')], capture_output=True, text=True,
                         timeout=200, env=ros_env)
    assert ana.returncode == 0, ana.stderr[-2000:]
    result = json.loads(ana.stdout)
    real, ledger = result['real_jobs'], result['ledger']
    assert ledger['balanced'] and ledger['counts']['lost'] == 0, ledger['problems']
    assert real['balanced'] and real['keys'] == JOBS and real['succeeded'] == JOBS, real
    assert real['duplicates']['results'] == 0 and real['status']['lost'] == 0
    ran = {row['agent']: row['jobs_run'] for row in real['per_agent']}
    assert sum(ran.values()) == JOBS
    # agent 5 hears agent 0 only: it steals first; the steals go on round the ring
    assert sum(v for a, v in ran.items() if a != 0) > 0 and ran.get(5, 0) > 0, ran


@pytest.mark.parametrize('params, expect', [
    (['-p', 'balancing:=central'], "parameter balancing: 'central' is not allowed; expected "
     "'consensus' or 'steal'"),
    (['-p', 'balancing:=steal', '-p', 'mode:=paper'],
     "parameter balancing: 'steal' is not allowed in the 'paper' mode; expected the jobs"),
])
def test_a_bad_balancing_parameter_is_one_line(ros_env, params, expect):
    proc = subprocess.Popen(
        [str(VENV_BIN / 'load_agent'), '--ros-args', '-p', 'agent_id:=2', '-p',
         f'scenario:={REPO / "config" / "six_node_real.yaml"}', '-p', 'wait_for_start:=true',
         *params], env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 2, (out, err)
    assert expect in err and err.strip().count('\n') == 0 and 'Traceback' not in err, err


@pytest.mark.parametrize('argv, needle', [
    (['six_node.yaml', '--balancing', 'steal'], "--balancing: 'steal' is not allowed in the "
     'paper mode'),
    (['six_node_real.yaml', '--balancing', 'central'], "--balancing: invalid choice: "
     "'central'"),
])
def test_lb_launch_bad_balancing_is_one_line(tmp_path, argv, needle):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = launch_cli.main([str(REPO / 'config' / argv[0]), '--bag', str(tmp_path / 'bag'),
                                *argv[1:]])
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err.getvalue()
    assert not (tmp_path / 'bag').exists()  # nothing was started

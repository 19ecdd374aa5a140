"""The benchmark's baseline as a user runs it: ``lb-launch --executor sleep --central`` (six
sleep workers at the paper's productivities and the central dispatcher), ``lb-submit --wait
--json`` of 60 jobs: every job succeeds once, every worker runs some, the fastest worker's
share of the work is near its share of the speed, and the dispatcher's summary counts one
goal per job (as the benchmark runs it: its --bag only places the logs)."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from conftest import reaped, REPO, spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.msg import JobResult  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.qos import CONTROL_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]

SPEEDS = [2.0, 0.75, 1.2, 1.7, 3.5, 2.1]  # six_node_real's productivities (/ 0.1 s a tick)
JOBS, COST = 60, 10.0


def test_central_dispatcher_runs_every_job_once_in_speed_shares(ros_env, ros_context,
                                                                tmp_path):
    node = Node('observer', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    results: list[JobResult] = []
    node.create_subscription(JobResult, topics.RESULTS_TOPIC, results.append, CONTROL_QOS)
    jobs = tmp_path / 'jobs.jsonl'
    jobs.write_text(''.join(json.dumps({'key': f'c{k:02d}', 'cost': COST}) + '\n'
                            for k in range(JOBS)))
    log = tmp_path / 'launch.log'
    logs = tmp_path / 'bag.logs'  # --bag: no bag (the dispatcher records none), its logs
    with open(log, 'w') as sink, reaped(subprocess.Popen(
            [str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node_real.yaml'),
             '--executor', 'sleep', '--central', '--duration', '40', '--bag',
             str(tmp_path / 'bag')], env=ros_env,
            cwd=tmp_path, stdout=sink, stderr=subprocess.STDOUT, text=True)) as launch:
        # every worker discovered first, so that the shares are the speeds' (not who came up
        # first)
        deadline = time.monotonic() + 60
        dispatcher = logs / 'central_dispatcher.log'
        while not (dispatcher.exists() and 'ready: 6 of 6' in dispatcher.read_text()):
            assert launch.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        submit = subprocess.run(
            [str(VENV_BIN / 'lb-submit'), str(jobs), '--wait', '--timeout', '60', '--json'],
            env=ros_env, capture_output=True, text=True, timeout=120)
        assert submit.returncode == 0, submit.stderr[-2000:] + submit.stdout[-2000:]
        summary = json.loads(submit.stdout)
        assert summary['accepted'] == JOBS and summary['succeeded'] == JOBS, summary
        assert summary['duplicates'] == 0 and summary['makespan_s'] > 0
        assert spin_until(ex, lambda: len(results) >= JOBS, 30.0), len(results)
        launch.wait(timeout=120)
    ex.shutdown()
    node.destroy_node()
    text = log.read_text()
    assert launch.returncode == 0, text[-3000:]
    assert len({r.key for r in results}) == JOBS == len(results)
    assert all(r.status == JobResult.SUCCEEDED and r.attempts == 1 for r in results)
    work = [sum(r.cost for r in results if r.agent_id == i) for i in range(len(SPEEDS))]
    assert all(w > 0 for w in work), work
    busiest = max(range(len(SPEEDS)), key=lambda i: work[i])
    share, speed_share = work[busiest] / sum(work), SPEEDS[busiest] / sum(SPEEDS)
    # whole jobs of one size: a worker's share is its speed share within a job or two
    assert abs(share - speed_share) <= 2.5 * COST / sum(work) + 0.02, (work, busiest)
    line = next(s for s in dispatcher.read_text().splitlines() if s.startswith('{'))
    counts = json.loads(line)
    assert counts['jobs'] == counts['succeeded'] == counts['goals'] == JOBS, counts
    assert counts['waiting'] == counts['in_flight'] == counts['requeued'] == 0, counts
    assert counts['messages'] >= 5 * JOBS, counts
    assert 'central_dispatcher: jobs=60' in text and 'no bag is recorded' in text
    assert not (tmp_path / 'bag').exists()


@pytest.mark.parametrize('argv, needle', [
    ([], '--central: --executor simulated is not allowed'),
    (['--executor', 'sleep', '--journal'], '--central: --journal is not allowed'),
    (['--executor', 'sleep', '--agents', '0-2'], '--central: --agents is not allowed'),
    (['--executor', 'sleep', '--replicas', '2', '--bag', 'BAG'],
     '--central: --replicas is not allowed'),
])
def test_central_bad_options_are_one_line(tmp_path, argv, needle, capsys):
    from lb_consensus.cli import launch

    argv = [str(a).replace('BAG', str(tmp_path / 'bag')) for a in argv]
    code = launch.main([str(REPO / 'config' / 'six_node_real.yaml'), '--central', *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / 'bag').exists()


def test_central_plan_has_the_dispatcher_and_workers_only(tmp_path):
    from lb_consensus.core.scenario import load_scenario
    from lb_consensus.nodes.launch_plan import plan, Start

    config = REPO / 'config' / 'six_node_real.yaml'
    p = plan(load_scenario(config), config, per_process=1, mode=None, bag=None,
             tick_period=0.1, start=Start(ticks=250), executor='sleep', central=True,
             params_file=tmp_path / 'params.yaml')
    assert sorted(p.commands) == ['central_dispatcher'] + [f'worker_{i}' for i in range(6)]
    cmd = p.commands['central_dispatcher']
    assert cmd[-2:] == ['-p', 'duration:=25.0'] and '--params-file' in cmd
    assert p.parameters['/**']['worker_concurrency'] == 1

"""Real jobs end to end, as a user runs them: ``lb-launch --executor sleep`` (six agents, a
sleep_worker each), ``lb-submit --wait`` of 150 jobs to agent 4 alone, a planned shutdown
(SIGTERM) of agent 4 while it holds most of them, and ``lb-analyze`` of the bag: every job
ran once, on the others, and every result is accounted for."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from conftest import find_node_pid, reaped, REPO, spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.msg import JobArrivals  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.qos import CONTROL_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(400)]


def test_submitted_jobs_survive_a_planned_shutdown_and_are_all_accounted(ros_env, ros_context,
                                                                        tmp_path):
    node = Node('observer', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    accepted: list[JobArrivals] = []
    node.create_subscription(JobArrivals, topics.submitted_topic(4), accepted.append,
                             CONTROL_QOS)
    bag = tmp_path / 'bag'
    jobs = tmp_path / 'jobs.jsonl'
    jobs.write_text(''.join(json.dumps({'key': f'j{k:03d}', 'cost': 2.0 + k % 5,
                                        'payload': f'task {k}'}) + '\n' for k in range(150)))
    log = tmp_path / 'launch.log'
    with open(log, 'w') as sink, reaped(subprocess.Popen(
            [str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node_real.yaml'),
             '--executor', 'sleep', '--duration', '25', '--bag', str(bag)], env=ros_env,
            stdout=sink, stderr=subprocess.STDOUT, text=True)) as launch:
        deadline = time.monotonic() + 120
        while 'started the run' not in log.read_text():
            assert launch.poll() is None and time.monotonic() < deadline, 'the run started'
            time.sleep(0.2)
        with reaped(subprocess.Popen(
                [str(VENV_BIN / 'lb-submit'), str(jobs), '--agents', '4', '--wait',
                 '--timeout', '120', '--json'], env=ros_env, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True)) as submit:
            # agent 4 accepts them all (its worker runs 35 work units a second: most wait);
            # once the agent has recorded them, it is told to stop
            assert spin_until(ex, lambda: sum(len(m.jobs) for m in accepted) >= 150, 120.0), \
                f'agent 4 accepted {sum(len(m.jobs) for m in accepted)} of 150'
            victim = find_node_pid('load_agent_4', tmp_path)
            assert victim is not None
            os.kill(victim, signal.SIGTERM)
            out, err = submit.communicate(timeout=180)
        assert submit.returncode == 0, err[-2000:] + out[-2000:]
        summary = json.loads(out)
        assert summary['accepted'] == 150 and summary['succeeded'] == 150, summary
        launch.wait(timeout=200)
        text = log.read_text()
    ex.shutdown()
    node.destroy_node()
    assert launch.returncode == 0, text[-3000:]
    said = (tmp_path / 'bag.logs' / 'agent_4.log').read_text()
    assert 'SIGTERM: handing' in said and 'every job handed off' in said, said[-2000:]
    ana = subprocess.run([str(VENV_BIN / 'lb-analyze'), str(bag), '--json', '--out',
                          str(tmp_path / 'analysis')], capture_output=True, text=True,
                         timeout=200, env=ros_env)
    assert ana.returncode == 0, ana.stderr[-2000:]
    result = json.loads(ana.stdout)
    real, ledger = result['real_jobs'], result['ledger']
    assert ledger['balanced'] and ledger['counts']['lost'] == 0, ledger['problems']
    assert real['balanced'] and real['keys'] == 150 and real['succeeded'] == 150, real
    assert real['duplicates']['results'] == 0 and real['status']['lost'] == 0
    ran = {row['agent']: row['jobs_run'] for row in real['per_agent']}
    assert sum(ran.values()) == 150 and sum(v for a, v in ran.items() if a != 4) > 0


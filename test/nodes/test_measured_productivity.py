"""Measured productivity end to end: ``lb-launch --executor sleep --productivity measured``
(three agents, a sleep_worker each, two jobs at once on each), jobs from ``lb-submit``, and
agent 1's worker slowed to half its speed mid-run with ``lb-param set worker_1 speed``: the
productivity agent 1 publishes (LoadStamped on lb/agent_1/load) is its worker's speed before,
and half of it within the ticks core.productivity states after (``tracking_ticks``)."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

from conftest import reaped, REPO, spin_until, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from lb_consensus_msgs.msg import LoadStamped, NodeParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.core.productivity import tracking_ticks  # noqa: E402
from lb_consensus.nodes import topics  # noqa: E402
from lb_consensus.nodes.common import stamp_to_ns  # noqa: E402
from lb_consensus.nodes.qos import LOAD_QOS, PARAMETERS_QOS  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.timeout(400)]

PRODUCTIVITY = [2.0, 1.0, 1.5]
TICK = 0.1
WINDOW = 20  # the default productivity_window
COST = (3.0, 6.0)  # the jobs' costs, uniform
SCENARIO = {
    'name': 'three_measured', 'seed': 3, 'ticks': 3000,
    'agents': {'productivity': PRODUCTIVITY, 'initial_queue': 0.0},
    'links': {'kind': 'list', 'edges': [[j, i, 1.0] for i in range(3) for j in range(3)
                                        if i != j]},
    'protocol': {'weights': 'harmonic', 'step': {'kind': 'constant', 'alpha': 0.1},
                 'mode': 'jobs'},
    'measurement': {'noise': 'none', 'delay': [1.0]},
    'arrivals': {'kind': 'none'},
}


def test_the_published_productivity_follows_a_slowed_worker(ros_env, ros_context, tmp_path):
    node = Node('observer', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    loads: list[tuple[int, float, int, int]] = []  # (tick, productivity, completed, stamp)
    node.create_subscription(
        LoadStamped, topics.load_topic(1), lambda m: loads.append(
            (int(m.tick), float(m.productivity), int(m.jobs_completed),
             stamp_to_ns(m.header.stamp))), LOAD_QOS)
    changes: list[int] = []  # stamps of worker_1's parameter records with the new speed
    node.create_subscription(NodeParameters, topics.PARAMETERS_TOPIC, lambda m: changes.append(
        stamp_to_ns(m.header.stamp)) if m.node.endswith('/worker_1') and
        yaml.safe_load(m.parameters_yaml)['/worker_1']['ros__parameters']['speed'] == 5.0
        else None, PARAMETERS_QOS)
    config = tmp_path / 'three.yaml'
    config.write_text(yaml.safe_dump(SCENARIO))
    rng = np.random.default_rng(5)
    jobs = tmp_path / 'jobs.jsonl'
    jobs.write_text(''.join(json.dumps({'key': f'j{k}', 'cost': float(rng.uniform(*COST))}) +
                            '\n' for k in range(900)))  # ~4000 work units: 90 s at 45/s
    log = tmp_path / 'launch.log'
    with open(log, 'w') as sink, reaped(subprocess.Popen(
            [str(VENV_BIN / 'lb-launch'), str(config), '--executor', 'sleep',
             '--productivity', 'measured', '--worker-concurrency', '2', '--duration', '240',
             '--tick-period', str(TICK)], env=ros_env,
            stdout=sink, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)) as launch:
        deadline = time.monotonic() + 120
        while 'started the run' not in log.read_text():
            assert launch.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        submit = subprocess.run([str(VENV_BIN / 'lb-submit'), str(jobs), '--json'],
                                env=ros_env, capture_output=True, text=True, timeout=120)
        assert submit.returncode == 0, submit.stderr[-2000:] + submit.stdout[-2000:]
        # steady: agent 1 publishes its worker's speed, measured (jobs completed)
        assert spin_until(ex, lambda: loads and loads[-1][2] >= 20 and
                          abs(loads[-1][1] - 1.0) <= 0.1, 120.0), loads[-5:]
        with reaped(subprocess.Popen(
                [str(VENV_BIN / 'lb-param'), 'set', 'worker_1', 'speed', '5.0'], env=ros_env,
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as ps:
            # (spinning meanwhile: every load of agent 1 is heard)
            assert spin_until(ex, lambda: ps.poll() is not None, 60.0)
            assert ps.returncode == 0, ps.communicate()[1]
        assert spin_until(ex, lambda: bool(changes), 30.0), 'worker_1 reported its new speed'
        # the tick agent 1 was in when the speed changed: its last load stamped before
        assert spin_until(ex, lambda: loads[-1][3] > changes[0], 30.0)
        t_change = max(t for t, _, _, stamp in loads if stamp <= changes[0])
        n = tracking_ticks(WINDOW, COST[1], 1.0, 0.5)
        assert spin_until(ex, lambda: abs(loads[-1][1] - 0.5) <= 0.05 and
                          loads[-1][0] >= t_change, 120.0), loads[-5:]
        t_within = loads[-1][0]
        # stays there (the worker is still busy: a queue of jobs left)
        last = loads[-1][0]
        assert spin_until(ex, lambda: loads[-1][0] >= last + 10, 60.0)
        later = [p for t, p, _, _ in loads if t > last]
        launch.send_signal(signal.SIGINT)
        launch.wait(timeout=120)
    ex.shutdown()
    node.destroy_node()
    # one tick more than stated: a finish's estimate is published with the next tick
    trace = [(t, round(p, 3), c) for t, p, c, _ in loads if t_change - 2 <= t <= t_within]
    assert t_within - t_change <= n + 1, (t_change, t_within, n, trace)
    assert all(abs(p - 0.5) <= 0.05 for p in later), later
    text = log.read_text()
    assert launch.returncode == 130, text[-3000:]  # (interrupted: SIGINT)
    logs = tmp_path / 'runs' / 'launch' / 'three_measured'
    said = ''.join((logs / f'agent_{i}.log').read_text() for i in range(3))
    assert 'measurement dropped' not in said, said[-2000:]
    summaries = json.loads((logs / 'summaries.json').read_text())
    refused = {s['agent']: s['counters']['measurements_refused'] for s in summaries
               if 'agent' in s}
    assert len(refused) == 3 and not any(refused.values()), summaries


SIX = REPO / 'config' / 'six_node_real.yaml'


@pytest.mark.timeout(120)
@pytest.mark.parametrize('params, expect', [
    (['productivity_source:=guessed'], "parameter productivity_source: 'guessed' is not "
     "allowed; expected 'configured' or 'measured'"),
    (['productivity_source:=measured'], "parameter productivity_source: 'measured' is not "
     "allowed with executor 'simulated'"),
    (['executor:=action', 'productivity_window:=0'], 'parameter productivity_window: 0 is '
     'not an integer >= 1'),
    (['executor:=action', 'productivity_tolerance:=0.5'], 'parameter productivity_tolerance: '
     '0.5 is not'),
])
def test_a_bad_productivity_parameter_is_one_line(ros_env, params, expect):
    proc = subprocess.run([str(VENV_BIN / 'load_agent'), '--ros-args', '-p', f'scenario:={SIX}',
                           *[a for p in params for a in ('-p', p)]], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert expect in proc.stderr and proc.stderr.strip().count('\n') == 0, proc.stderr


@pytest.mark.timeout(120)
def test_a_bad_speed_is_refused_while_running(ros_env):
    with reaped(subprocess.Popen([str(VENV_BIN / 'sleep_worker'), '--ros-args', '-r',
                                  '__node:=worker_9', '-p', 'agent_id:=9'], env=ros_env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)) as worker:
        got = subprocess.run([str(VENV_BIN / 'lb-param'), 'set', 'worker_9', 'speed', '0.0',
                              '--timeout', '30'], env=ros_env, capture_output=True, text=True,
                             timeout=90)
        assert got.returncode == 1 and 'speed: 0.0 is not a finite number > 0' in got.stderr, \
            got.stderr
        ok = subprocess.run([str(VENV_BIN / 'lb-param'), 'get', 'worker_9', 'speed',
                             '--timeout', '30'], env=ros_env, capture_output=True, text=True,
                            timeout=90)
        assert ok.returncode == 0 and float(ok.stdout) == 1.0, ok.stderr
        worker.send_signal(signal.SIGINT)
        worker.communicate(timeout=30)


def test_lb_launch_passes_measured_productivity_and_refuses_it_without_workers(tmp_path):
    from lb_consensus.core.scenario import load_scenario
    from lb_consensus.nodes.launch_plan import ALL_NODES, plan

    p = plan(load_scenario(SIX), SIX, per_process=1, mode=None, bag=None, tick_period=0.1,
             executor='sleep', productivity='measured')
    assert p.parameters[ALL_NODES]['productivity_source'] == 'measured'
    assert 'productivity_source' not in plan(
        load_scenario(SIX), SIX, per_process=1, mode=None, bag=None, tick_period=0.1,
        executor='sleep').parameters[ALL_NODES]
    err = subprocess.run([str(VENV_BIN / 'lb-launch'), str(SIX), '--productivity', 'measured',
                          '--bag', str(tmp_path / 'bag')], capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert err.returncode == 2 and err.stderr.strip() == (
        "lb-launch: --productivity: 'measured' is not allowed with --executor simulated; "
        'expected --executor action or sleep (workers to measure)'), err.stderr
    assert not (tmp_path / 'bag').exists()

"""lb-launch runs a scenario over DDS in separate processes and leaves a readable bag."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from conftest import REPO, VENV_BIN

pytestmark = pytest.mark.ros
READER = REPO / 'test' / 'interop' / 'cyclone_reader.py'


def test_launch_records_a_bag_and_an_independent_client_listens(ros_env, domain_id,
                                                                 tmp_path):
    pytest.importorskip('cyclonedds')
    from lb_consensus import bags

    bag = tmp_path / 'bag'
    reader = subprocess.Popen([sys.executable, str(READER), str(domain_id), 'lb/agent_2/load',
                               '60'], env=ros_env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        proc = subprocess.run([str(VENV_BIN / 'lb-launch'), str(REPO / 'config' /
                                                                 'six_node.yaml'),
                               '--duration', '3', '--tick-period', '0.1', '--bag', str(bag)],
                              env=ros_env, capture_output=True, text=True, timeout=120)
        out, err = reader.communicate(timeout=30)
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.communicate()
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert 'ros2 run lb_consensus load_agent --ros-args' in proc.stdout
    assert f'bag written to {bag}' in proc.stdout
    # the Cyclone DDS client decoded a LoadStamped of agent 2 while the run went on
    assert reader.returncode == 0, err
    assert '"agent_id": 2' in out
    assert bags.is_complete(bag)
    data = bags.read_bag(bag)
    loads = {i: sorted(m.msg.tick for m in data.get(f'/lb/agent_{i}/load', []))
             for i in range(6)}
    for i, ticks in loads.items():
        assert ticks == list(range(30)), f'agent {i}: ticks {ticks[:5]}...'
    control = data['/lb/control']
    assert len(control) == 1 and 'six_node' in control[0].msg.scenario_yaml
    assert len(data['/lb/topology']) == 30
    assert bags.scenario_yaml(bag) == (REPO / 'config' / 'six_node.yaml').read_text()


def test_launch_refuses_bad_input_in_one_line(ros_env, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('agents: {productivity: [1, 0]}\nlinks: {kind: list, edges: [[0, 1]]}\n')
    for args, expect in (([str(bad)], 'agents.productivity[1]'),
                         ([str(tmp_path / 'none.yaml')], 'no such scenario file'),
                         ([str(REPO / 'config' / 'six_node.yaml'), '--duration', '-1'],
                          '--duration')):
        proc = subprocess.run([str(VENV_BIN / 'lb-launch'), *args], env=ros_env,
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and expect in lines[0] and 'Traceback' not in proc.stderr


def test_two_namespaced_runs_side_by_side_do_not_hear_each_other(ros_env, tmp_path):
    """One domain, two runs (/run_a with redistribution, /run_b without): each bag holds only
    its own namespace's topics, and each analyses with a balanced job ledger."""
    from lb_consensus import analysis, bags

    config = str(REPO / 'config' / 'six_node.yaml')
    runs = {'run_a': [], 'run_b': ['--no-redistribution']}
    procs = {ns: subprocess.Popen([str(VENV_BIN / 'lb-launch'), config, '--mode', 'jobs',
                                   '--duration', '3', '--namespace', ns,
                                   '--bag', str(tmp_path / ns), *extra],
                                  env=ros_env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
             for ns, extra in runs.items()}
    outs = {ns: p.communicate(timeout=170)[0] for ns, p in procs.items()}
    for ns, p in procs.items():
        assert p.returncode == 0, outs[ns][-3000:]
        assert f'namespace /{ns}' in outs[ns]
    moved = {}
    for ns in runs:
        topics = bags.bag_info(tmp_path / ns).topics
        assert topics and all(t.startswith(f'/{ns}/lb/') for t in topics), sorted(topics)[:5]
        moved[ns] = sum(i.count for t, i in topics.items() if t.endswith('/transfer'))
        led = analysis.ledger(analysis.load_run(tmp_path / ns))
        assert led['kind'] == 'jobs' and led['balanced'], (ns, led['problems'][:3])
    # had the runs heard each other, run_b's agents would have answered run_a's pulls
    assert moved['run_a'] > 0 and moved['run_b'] == 0, moved


def test_a_bad_namespace_is_one_line(ros_env):
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node.yaml'),
                           '--namespace', 'bad ns'], env=ros_env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "--namespace: 'bad ns'" in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr


def test_the_nodes_alone_are_a_complete_run(ros_env, tmp_path):
    """What `ros2 run` of each node does, without lb-launch: the plan's command lines as
    plain processes; the run coordinator starts the run, the recorder closes its bag."""
    from lb_consensus import analysis, bags
    from lb_consensus.core.scenario import load_scenario
    from lb_consensus.nodes.launch_plan import plan, Start

    config = REPO / 'config' / 'six_node.yaml'
    bag = tmp_path / 'bag'
    commands = plan(load_scenario(config), config, per_process=1, mode='jobs', bag=bag,
                    tick_period=0.1, start=Start(ticks=30)).commands
    procs = {name: subprocess.Popen(cmd, env=ros_env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
             for name, cmd in commands.items()}
    try:
        outs = {name: p.communicate(timeout=150)[0] for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()
    for name, p in procs.items():
        assert p.returncode == 0, f'{name}: {p.returncode}\n{outs[name][-2000:]}'
    assert '"started": true' in outs['run_coordinator'], outs['run_coordinator'][-1000:]
    data = bags.read_bag(bag)
    assert len(data['/lb/control']) == 1
    for i in range(6):
        assert sorted(m.msg.tick for m in data[f'/lb/agent_{i}/load']) == list(range(30))
    led = analysis.ledger(analysis.load_run(bag))
    assert led['kind'] == 'jobs' and led['balanced'], led['problems'][:3]


def test_a_coordinator_that_discovers_no_one_says_what_is_missing(ros_env):
    from lb_consensus.nodes.launch_plan import executable

    proc = subprocess.run([executable('run_coordinator'), '--ros-args', '-p',
                           f'scenario:={REPO / "config" / "six_node.yaml"}', '-p',
                           'discovery_timeout:=2.0'], env=ros_env, capture_output=True,
                          text=True, timeout=90)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'run_coordinator: discovery did not complete within 2 s (0 of 8 nodes read ' \
        'lb/control)' in proc.stderr, proc.stderr


@pytest.mark.timeout(240)
def test_random_links_in_agent_hosts_hear_every_open_link(ros_env, tmp_path):
    """ring_random with two agent_hosts: the hosts' load routers hand each agent the loads
    of the random links open in its ticks (no subscription made per link and tick), every
    job is accounted for, and the agents used far more measurements than the ring gives."""
    import json
    from lb_consensus import analysis

    raw = yaml.safe_load((REPO / 'config' / 'ring_64.yaml').read_text())
    raw['agents']['count'] = 12
    raw['links']['extra_links'] = 12
    raw['arrivals'].update(count=1200, window=[1, 60], mean_interarrival=0.05,
                           targets=[0, 6])
    raw['ticks'] = 60
    config = tmp_path / 'ring_12.yaml'
    config.write_text(yaml.safe_dump(raw))
    bag = tmp_path / 'bag'
    proc = subprocess.run([str(VENV_BIN / 'lb-launch'), str(config), '--agents-per-process',
                           '6', '--tick-period', '0.2', '--bag', str(bag)], env=ros_env,
                          capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    summaries = [s for s in json.loads((tmp_path / 'bag.logs' / 'summaries.json').read_text())
                 if 'agent' in s]
    assert len(summaries) == 12
    used = sum(s['counters']['measurements_used'] for s in summaries)
    stale = sum(s['counters']['measurements_stale'] for s in summaries)
    # the ring alone gives 2 per agent and tick; 12 random links per tick add about 2 more
    assert used > 1.5 * 2 * 12 * 60, (used, stale)
    # a load of a newly opened link comes from the host at once (subscribing per link and
    # tick instead: about 1 % stale here, 37 % of the phases late at 64 agents and 10 Hz)
    assert stale < 0.005 * used, (used, stale)
    led = analysis.ledger(analysis.load_run(bag))
    assert led['kind'] == 'jobs' and led['balanced'], led['problems'][:3]


@pytest.mark.timeout(240)
def test_sigint_during_the_run_stops_it_and_closes_the_bag(ros_env, tmp_path):
    """SIGINT in the middle of a run stops it, its children, and the bag is complete: also
    for a launcher started with SIGINT ignored (``lb-launch ... &`` in a shell script), as
    the benchmarks and demos start it."""
    import signal
    import threading
    import time

    from lb_consensus import bags

    proc = subprocess.Popen([str(VENV_BIN / 'lb-launch'), str(REPO / 'config' / 'six_node.yaml'),
                             '--mode', 'jobs', '--duration', '300', '--bag', str(tmp_path / 'b')],
                            env={**ros_env, 'PYTHONUNBUFFERED': '1'}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 150
        while not any(line.startswith('tick ') and not line.startswith('tick 0/')
                      for line in list(lines)):  # in the run, past tick 0
            assert proc.poll() is None and time.monotonic() < deadline, ''.join(lines)[-3000:]
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)  # not the 300 s of the run
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(10)
    assert proc.returncode == 130, ''.join(lines)[-3000:]
    assert bags.is_complete(tmp_path / 'b')

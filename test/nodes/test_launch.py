"""lb-launch runs a scenario over DDS in separate processes and leaves a readable bag."""

from __future__ import annotations

import subprocess
import sys

import pytest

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

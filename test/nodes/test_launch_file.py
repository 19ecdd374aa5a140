"""launch/lb.launch.py without ROS 2's launch (not installable here): its structure, and that
its processes are lb-launch's plan."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from conftest import REPO
from lb_consensus.core.scenario import load_scenario
from lb_consensus.nodes.launch_plan import plan, Start

LAUNCH_FILE = REPO / 'launch' / 'lb.launch.py'


def _module():
    spec = importlib.util.spec_from_file_location('lb_launch_file', LAUNCH_FILE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_launch_file_defines_what_ros2_launch_calls():
    tree = ast.parse(LAUNCH_FILE.read_text())
    names = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in names
    top = {a.name for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
           for a in n.names}
    assert not top & {'launch', 'launch_ros'}, 'launch is imported only when ros2 launch runs'
    module = _module()
    assert set(module.ARGUMENTS) == {'scenario', 'namespace', 'mode', 'bag', 'tick_period'}
    assert set(module.DEFAULTS) == set(module.ARGUMENTS)


@pytest.mark.parametrize('namespace, bag', [('', ''), ('run_a', 'b')])
def test_its_processes_are_lb_launchs_plan(tmp_path, namespace, bag):
    config = REPO / 'config' / 'six_node.yaml'
    bag_dir = str(tmp_path / bag) if bag else ''
    got = _module().commands(str(config), namespace=namespace, mode='jobs', bag=bag_dir)
    want = plan(load_scenario(config), config, per_process=1, mode='jobs',
                bag=Path(bag_dir) if bag else None, tick_period=0.1, start=Start(),
                run_namespace=namespace).commands
    assert got == want
    assert set(got) == {f'agent_{i}' for i in range(6)} | {
        'topology_manager', 'job_source', 'run_coordinator'} | ({'bag_recorder'} if bag else set())
    if namespace:
        assert all(f'__ns:=/{namespace}' in cmd for cmd in got.values())


def test_a_missing_scenario_is_named():
    with pytest.raises(ValueError, match='scenario'):
        _module().commands('')


def test_setup_installs_the_launch_file():
    assert "glob('launch/*.launch.py')" in (REPO / 'setup.py').read_text()

"""The package is laid out as ament_python / ament_cmake expect (no ROS needed to check)."""

from __future__ import annotations

import configparser
from importlib import metadata, util
import os
from pathlib import Path
import re
import subprocess
import sys

import pytest

from conftest import REPO

NODE_EXECUTABLES = ['load_agent', 'topology_manager', 'job_source', 'bag_recorder',
                    'agent_host']
# runners that start ROS processes themselves (the launcher is a ROS node too)
ROS_RUNNERS = {'launch.py'}


def test_package_xml_is_format3_ament_python():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / 'package.xml'))
    assert pkg.package_format == 3 and pkg.name == 'lb_consensus'
    assert pkg.get_build_type() == 'ament_python'
    deps = {d.name for d in pkg.exec_depends + pkg.build_depends}
    assert {'rclpy', 'lb_consensus_msgs', 'std_msgs'} <= deps
    assert (REPO / 'resource' / 'lb_consensus').is_file()


def test_interface_package_is_a_rosidl_interface_package():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / 'msg_defs' / 'package.xml'))
    assert pkg.name == 'lb_consensus_msgs' and pkg.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in {g.name for g in pkg.member_of_groups}
    cmake = (REPO / 'msg_defs' / 'CMakeLists.txt').read_text()
    listed = set(re.findall(r'"msg/(\w+)\.msg"', cmake))
    on_disk = {p.stem for p in (REPO / 'msg_defs' / 'msg').glob('*.msg')}
    assert listed == on_disk, 'CMakeLists.txt and msg/ disagree'
    assert {'LoadStamped', 'JobTransfer', 'TransferAck', 'TopologyUpdate', 'JobArrivals'} <= listed


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / 'setup.cfg')
    assert cfg['install']['install_scripts'] == '$base/lib/lb_consensus'
    assert cfg['develop']['script_dir'] == '$base/lib/lb_consensus'


def test_console_scripts_resolve_to_functions():
    eps = {ep.name: ep for ep in metadata.entry_points(group='console_scripts')
           if ep.dist is not None and ep.dist.metadata['Name'] == 'lb_consensus'}
    assert set(NODE_EXECUTABLES) <= set(eps), f'missing node executables: {sorted(eps)}'
    for name, ep in eps.items():
        module, _, func = ep.value.partition(':')
        spec = util.find_spec(module)
        assert spec is not None, f'{name}: module {module} not found'
        assert re.search(rf'^def {func}\(', Path(spec.origin).read_text(), re.M), \
            f'{name}: {module} has no function {func}'
        assert (Path(sys.executable).parent / name).exists(), f'{name} not installed in venv'


def test_requirements_lock_pins_every_package():
    lines = [ln.strip() for ln in (REPO / 'requirements.lock').read_text().splitlines()
             if ln.strip() and not ln.startswith('#')]
    assert len(lines) > 50
    bad = [ln for ln in lines if not re.fullmatch(r'[A-Za-z0-9_.\-\[\]]+==[\w.+\-]+', ln)]
    assert not bad, f'not pinned with ==: {bad}'


def _only(tools: dict[str, str], tmp_path: Path) -> dict[str, str]:
    """An environment whose PATH holds exactly ``tools`` (name -> real path)."""
    bindir = tmp_path / 'bin'
    bindir.mkdir()
    for name, real in tools.items():
        (bindir / name).symlink_to(real)
    return {'PATH': str(bindir), 'HOME': os.environ.get('HOME', '/tmp')}


def _which(name: str) -> str:
    out = subprocess.run(['bash', '-c', f'command -v {name}'], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f'{name} not on this machine')
    return os.path.realpath(out.stdout.strip())


@pytest.mark.parametrize('drop, names', [
    ('cmake', ['cmake', 'apt-get install cmake']),
    ('cc', ['C compiler', 'apt-get install gcc']),
    ('python3.11', ['python3.11', 'apt-get install python3.11']),
])
def test_missing_prerequisite_is_named_in_one_line(tmp_path, drop, names):
    base_python = getattr(sys, '_base_executable', sys.executable)
    tools = {'bash': _which('bash'), 'python3.11': os.path.realpath(base_python),
             'cmake': _which('cmake'), 'cc': _which('cc'), 'c++': _which('c++'),
             'make': _which('make')}
    tools.pop(drop)
    if drop == 'cc':
        tools.pop('c++')
    env = _only(tools, tmp_path)
    proc = subprocess.run([tools['bash'], str(REPO / 'scripts' / 'check_prereqs.sh')],
                          env=env, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for text in names:
        assert text in lines[0]


def test_prerequisites_present_pass(tmp_path):
    proc = subprocess.run(['bash', str(REPO / 'scripts' / 'check_prereqs.sh'),
                           os.path.realpath(getattr(sys, '_base_executable', sys.executable))],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and proc.stderr == ''


def test_build_msgs_rewrites_foreign_interpreter_paths(tmp_path):
    sys.path.insert(0, str(REPO / 'scripts'))
    try:
        import build_msgs
    finally:
        sys.path.pop(0)
    cmake = tmp_path / 'share' / 'std_msgs' / 'cmake' / 'export.cmake'
    cmake.parent.mkdir(parents=True)
    cmake.write_text(f'set(_IMPORT "{build_msgs.BUILT_ON_INCLUDE};'
                     f'{build_msgs.BUILT_ON_NUMPY}")\n')
    untouched = tmp_path / 'share' / 'other.cmake'
    untouched.write_text('set(X 1)\n')
    assert build_msgs.fix_exported_cmake(tmp_path) == 1
    text = cmake.read_text()
    assert '/opt/python/cp311-cp311' not in text
    import numpy
    import sysconfig
    assert sysconfig.get_paths()['include'] in text and numpy.get_include() in text
    assert build_msgs.fix_exported_cmake(tmp_path) == 0, 'second pass must change nothing'
    assert untouched.read_text() == 'set(X 1)\n'


def test_pure_modules_do_not_import_rclpy():
    # Only lb_consensus.nodes may import rclpy: the core must run (and be tested) without ROS.
    offenders = []
    for path in (REPO / 'lb_consensus').rglob('*.py'):
        rel = path.relative_to(REPO / 'lb_consensus')
        if 'nodes' in rel.parts or rel.name in ROS_RUNNERS:
            continue
        if re.search(r'^\s*(import rclpy|from rclpy)', path.read_text(), re.M):
            offenders.append(str(path.relative_to(REPO)))
    assert not offenders, offenders

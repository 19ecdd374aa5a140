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
                    'agent_host', 'sleep_worker', 'command_worker']
# the console scripts that talk to DDS themselves (the launcher and the fault runner start runs)
DDS_COMMANDS = {'launch', 'faults', 'param', 'top', 'live', 'submit', 'ros_session'}
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'lb_consensus_msgs', 'builtin_interfaces', 'std_msgs',
               'diagnostic_msgs', 'action_msgs')


def test_package_xml_is_format3_ament_python():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / 'package.xml'))
    assert pkg.package_format == 3 and pkg.name == 'lb_consensus'
    assert pkg.get_build_type() == 'ament_python'
    deps = {d.name for d in pkg.exec_depends + pkg.build_depends}
    assert {'rclpy', 'lb_consensus_msgs', 'std_msgs'} <= deps
    assert (REPO / 'resource' / 'lb_consensus').is_file()


# import name -> its rosdep key (package.xml); None: optional, imported only when present
ROSDEP_KEYS = {
    'rclpy': 'rclpy', 'std_msgs': 'std_msgs', 'builtin_interfaces': 'builtin_interfaces',
    'rcl_interfaces': 'rcl_interfaces', 'lb_consensus_msgs': 'lb_consensus_msgs',
    'diagnostic_msgs': 'diagnostic_msgs', 'action_msgs': 'action_msgs',
    'ament_index_python': 'ament_index_python', 'launch': 'launch',
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
    'ruamel': 'python3-ruamel.yaml', 'matplotlib': 'python3-matplotlib',
    'rosbags': 'python3-rosbags-pip',
    'lz4': None, 'backports': None, 'compression': None,  # zstd / lz4 chunks, if installed
}


def test_package_xml_declares_every_import():
    """Each third-party module the package (and its launch file) imports has its rosdep key
    in package.xml, so rosdep install brings everything a run needs."""
    import ast

    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / 'package.xml'))
    declared = {d.name for d in pkg.exec_depends + pkg.build_depends}
    imported: set[str] = set()
    for path in [*(REPO / 'lb_consensus').rglob('*.py'), REPO / 'launch' / 'lb.launch.py']:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split('.')[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                imported.add(node.module.split('.')[0])
    third_party = imported - set(sys.stdlib_module_names) - {'lb_consensus'}
    assert third_party <= set(ROSDEP_KEYS), f'add a rosdep key: {third_party - set(ROSDEP_KEYS)}'
    missing = {m: k for m, k in ROSDEP_KEYS.items() if k and m in third_party and
               k not in declared}
    assert not missing, f'package.xml lacks {missing}'
    tests = {d.name for d in pkg.test_depends}
    assert {'python3-pytest', 'python3-hypothesis', 'python3-pytest-timeout'} <= tests


def test_interface_package_is_a_rosidl_interface_package():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / 'msg_defs' / 'package.xml'))
    assert pkg.name == 'lb_consensus_msgs' and pkg.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in {g.name for g in pkg.member_of_groups}
    cmake = (REPO / 'msg_defs' / 'CMakeLists.txt').read_text()
    listed = set(re.findall(r'"msg/(\w+)\.msg"', cmake))
    on_disk = {p.stem for p in (REPO / 'msg_defs' / 'msg').glob('*.msg')}
    assert listed == on_disk, 'CMakeLists.txt and msg/ disagree'
    assert {'LoadStamped', 'JobTransfer', 'TransferAck', 'TopologyUpdate', 'JobArrivals',
            'JobResult'} <= listed
    for kind in ('srv', 'action'):
        listed = set(re.findall(rf'"{kind}/(\w+)\.{kind}"', cmake))
        on_disk = {p.stem for p in (REPO / 'msg_defs' / kind).glob(f'*.{kind}')}
        assert listed == on_disk, f'CMakeLists.txt and {kind}/ disagree'
    assert 'action_msgs' in {d.name for d in pkg.build_depends + pkg.exec_depends}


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


def _imports() -> dict[tuple[str, ...], set[str]]:
    """Per module of lb_consensus (its path parts), every module it imports, anywhere in it."""
    import ast

    out = {}
    for path in (REPO / 'lb_consensus').rglob('*.py'):
        parts = path.relative_to(REPO / 'lb_consensus').with_suffix('').parts
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
                if node.module == 'lb_consensus':  # from lb_consensus import bags
                    names.update(f'lb_consensus.{a.name}' for a in node.names)
        out[parts] = names
    return out


def _ros(name: str) -> bool:
    return name.split('.')[0] in ROS_MODULES


def test_the_layers_import_only_downwards():
    """core/ <- nodes/, analysis/ <- cli/: the rules, with no exception list."""
    imports = _imports()
    assert {parts[0] for parts in imports if len(parts) > 1} == {'core', 'nodes', 'analysis',
                                                                   'cli'}
    broken = []
    for parts, names in imports.items():
        where = '/'.join(parts)
        ours = {n for n in names if n.startswith('lb_consensus.')}
        if parts[0] == 'core':  # the pure core: numpy and scipy, nothing of ours outside it
            broken += [f'{where} imports {n}' for n in ours if not n.startswith(
                'lb_consensus.core')]
            broken += [f'{where} imports {n}' for n in names if _ros(n)]
        if parts[0] in ('analysis', 'bags'):  # a recorded run: the core and the bag files
            broken += [f'{where} imports {n}' for n in ours if n.split('.')[1] not in (
                'core', 'analysis', 'bags')]
            broken += [f'{where} imports {n}' for n in names if _ros(n)]
        if parts[0] == 'cli' and parts[-1] not in DDS_COMMANDS:
            broken += [f'{where} imports {n} (only nodes/ and the DDS commands may)'
                       for n in names if _ros(n)]
        if parts[0] != 'cli':  # nothing imports a console script
            broken += [f'{where} imports {n}' for n in ours if n.startswith('lb_consensus.cli')]
    assert not broken, broken


def test_every_subpackage_says_what_it_exports():
    for sub in ('core', 'nodes', 'analysis', 'cli'):
        init = REPO / 'lb_consensus' / sub / '__init__.py'
        assert init.is_file() and init.read_text().startswith('"""'), init
    analysis = (REPO / 'lb_consensus' / 'analysis' / '__init__.py').read_text()
    assert '__all__' in analysis


def test_the_tests_mirror_the_tree():
    """test/<layer>/ per subpackage; the core's and the analysis' tests never import rclpy."""
    layers = {p.name for p in (REPO / 'lb_consensus').iterdir() if (p / '__init__.py').is_file()}
    assert layers <= {p.name for p in (REPO / 'test').iterdir() if p.is_dir()}, layers
    import ast

    for layer in ('core', 'analysis'):
        for path in (REPO / 'test' / layer).glob('test_*.py'):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ''] if isinstance(node, ast.ImportFrom) else [])
                assert not any(_ros(n) for n in names), f'{path.name} imports {names}'
    names = [p.name for p in (REPO / 'test').rglob('test_*.py')]
    assert len(names) == len(set(names)), 'test file names must be unique (rootdir imports)'


def test_the_results_page_is_what_the_types_say():
    """docs/results.md is generated from the result TypedDicts (scripts/result_schema.py)."""
    proc = subprocess.run([sys.executable, 'scripts/result_schema.py', '--check'], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    page = (REPO / 'docs' / 'results.md').read_text()
    for name in ('TheoryReport', 'SimSummary', 'AnalysisResult', 'JobLedger', 'Sojourn'):
        assert f'## {name}\n' in page, name

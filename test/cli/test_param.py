"""lb-param against real nodes: a plain rclpy node in its own process (list, get, set,
describe, dump and the dump given back with --params-file), a stand-in run coordinator in
this process (tune: one atomic set, the tick from its RunTuning), and the one-line errors."""

from __future__ import annotations

import math
from pathlib import Path
import signal
import subprocess
import sys
import threading

import pytest
import yaml

from conftest import VENV_BIN
from lb_consensus.cli import param
from lb_consensus.cli.errors import UsageError

LB_PARAM = str(VENV_BIN / 'lb-param')
WAIT = '30'  # --timeout for a node that is there: generous, it returns as soon as it is seen

# the node under test: a read-only integer with an integer range, a dynamic double with a
# floating-point range, a bool, a string array and a nested name
TARGET = r'''
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
rclpy.init(args=sys.argv)
node = rclpy.create_node('param_target')
node.declare_parameter('agents', 8, ParameterDescriptor(
    read_only=True, description='agents in the run',
    integer_range=[IntegerRange(from_value=1, to_value=64, step=1)]))
node.declare_parameter('gain', 0.25, ParameterDescriptor(
    description='a dynamic gain',
    floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0)]))
node.declare_parameter('enabled', True)
node.declare_parameter('names', ['a', 'b'])
node.declare_parameter('limits.low', 3)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''


def lb_param(env: dict[str, str], *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([LB_PARAM, *argv], env=env, capture_output=True, text=True,
                          timeout=120)


def one_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('lb-param: '), proc.stderr
    return lines[0]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=20)


@pytest.fixture
def target(ros_env, tmp_path):
    """start(*ros_args) -> the node under test, in a process of its own; stopped after."""
    procs: list[subprocess.Popen] = []

    def start(*extra: str) -> subprocess.Popen:
        log = open(tmp_path / f'target_{len(procs)}.log', 'w')
        procs.append(subprocess.Popen([sys.executable, '-c', TARGET, *extra], env=ros_env,
                                      stdout=log, stderr=subprocess.STDOUT))
        log.close()
        return procs[-1]

    yield start
    for proc in procs:
        _stop(proc)


@pytest.mark.timeout(180)
def test_list_shows_types_values_ranges_and_read_only(target, ros_env):
    target()
    proc = lb_param(ros_env, 'list', 'param_target', '--timeout', WAIT)
    assert proc.returncode == 0, proc.stderr
    rows = {ln.split()[0]: ln.split() for ln in proc.stdout.splitlines()}
    assert rows['name'] == ['name', 'type', 'value', 'access', 'range']
    assert rows['agents'] == ['agents', 'integer', '8', 'read-only', '[1,', '64]']
    assert rows['gain'] == ['gain', 'double', '0.25', 'writable', '[0.0,', '1.0]']
    assert rows['enabled'] == ['enabled', 'bool', 'true', 'writable']
    assert rows['names'] == ['names', 'string_array', '[a,', 'b]', 'writable']
    assert rows['limits.low'] == ['limits.low', 'integer', '3', 'writable']

    proc = lb_param(ros_env, 'describe', '/param_target', 'agents', '--timeout', WAIT)
    assert proc.returncode == 0, proc.stderr
    described = yaml.safe_load(proc.stdout)
    assert described['description'] == 'agents in the run' and described['read-only'] is True
    assert described['range'] == [1, 64] and described['value'] == 8


@pytest.mark.timeout(240)
def test_get_set_and_the_refusals(target, ros_env):
    target()
    got = lb_param(ros_env, 'get', '/param_target', 'gain', '--timeout', WAIT)
    assert (got.returncode, got.stdout) == (0, '0.25\n'), got.stderr

    done = lb_param(ros_env, 'set', 'param_target', 'gain', '0.75', '--timeout', WAIT)
    assert done.returncode == 0 and done.stdout == '/param_target: gain = 0.75\n', done.stderr
    # an integer for a double parameter is a double; YAML for the rest, as ros2 param set
    for name, value, shown in (('gain', '1', '1.0'), ('enabled', 'false', 'false'),
                               ('names', '[x, y, z]', '[x, y, z]')):
        done = lb_param(ros_env, 'set', 'param_target', name, value, '--timeout', WAIT)
        assert done.returncode == 0, done.stderr
        got = lb_param(ros_env, 'get', 'param_target', name, '--timeout', WAIT)
        assert (got.returncode, got.stdout) == (0, shown + '\n'), (name, got.stderr)

    refused = lb_param(ros_env, 'set', 'param_target', 'agents', '9', '--timeout', WAIT)
    line = one_line(refused)
    assert refused.returncode == 1 and line.startswith(
        'lb-param: set agents on /param_target refused: ') and 'read-only' in line, line

    refused = lb_param(ros_env, 'set', 'param_target', 'gain', '2.5', '--timeout', WAIT)
    line = one_line(refused)
    assert refused.returncode == 1 and 'set gain on /param_target refused' in line, line
    assert '[0.0, 1.0]' in line, line  # the range it is outside of

    missing = lb_param(ros_env, 'get', 'param_target', 'nope', '--timeout', WAIT)
    assert missing.returncode == 1 and 'no parameter nope' in one_line(missing)
    got = lb_param(ros_env, 'get', 'param_target', 'gain', '--timeout', WAIT)
    assert got.stdout == '1.0\n'  # the refusals changed nothing


@pytest.mark.timeout(240)
def test_dump_is_a_params_file_a_new_node_takes_back(target, ros_env, tmp_path):
    first = target()
    for name, value in (('gain', '0.5'), ('enabled', 'false'), ('names', '[p, q, r]')):
        done = lb_param(ros_env, 'set', 'param_target', name, value, '--timeout', WAIT)
        assert done.returncode == 0, done.stderr
    dumped = lb_param(ros_env, 'dump', 'param_target', '--timeout', WAIT)
    assert dumped.returncode == 0, dumped.stderr
    doc = yaml.safe_load(dumped.stdout)
    assert list(doc) == ['/param_target'] and list(doc['/param_target']) == ['ros__parameters']
    params = doc['/param_target']['ros__parameters']
    assert params['agents'] == 8 and params['gain'] == 0.5 and params['enabled'] is False
    assert params['names'] == ['p', 'q', 'r'] and params['limits'] == {'low': 3}
    assert isinstance(params['gain'], float)

    _stop(first)
    path = tmp_path / 'params.yaml'
    path.write_text(dumped.stdout)
    target('--ros-args', '--params-file', str(path))  # its defaults differ from the file
    again = lb_param(ros_env, 'dump', '/param_target', '--timeout', WAIT)
    assert again.returncode == 0, again.stderr
    assert yaml.safe_load(again.stdout) == doc


@pytest.mark.timeout(60)
def test_a_node_that_is_not_running_is_one_line_and_1(ros_env, domain_id):
    proc = lb_param(ros_env, 'get', 'nobody', 'gain', '--namespace', 'run_x', '--timeout', '1')
    assert proc.returncode == 1 and proc.stdout == ''
    assert one_line(proc) == ('lb-param: node /run_x/nobody: no parameter services within 1 s '
                              f'(is it running, in ROS_DOMAIN_ID={domain_id}?)')


@pytest.mark.parametrize('argv, needle', [
    ([], 'the following arguments are required: COMMAND'),
    (['get', 'x'], 'the following arguments are required: NAME'),
    (['list', 'bad name'], "NODE: 'bad name' is not a ROS node name"),
    (['list', 'x', '--timeout', '0'], '--timeout: 0 is not > 0'),
    (['list', 'x', '--timeout', 'soon'], "argument --timeout: invalid float value: 'soon'"),
    (['dump', 'x', '--namespace', 'a b'], "--namespace: 'a b' is not a ROS namespace"),
    (['tune'], 'the following arguments are required: NAME=VALUE'),
    (['tune', 'alpha=0.1'], "tune: 'alpha=0.1' is not NAME=VALUE with NAME one of step_size"),
    (['tune', 'step_size'], "tune: 'step_size' is not NAME=VALUE"),
    (['tune', 'step_size=0'], "tune: 'step_size=0': step_size must be a float > 0"),
    (['tune', 'step_size=nan'], 'step_size must be a float > 0'),
    (['tune', 'fault_drop=1'], "tune: 'fault_drop=1': fault_drop must be a float in [0, 1)"),
    (['tune', 'fault_duplicate=-0.1'], 'fault_duplicate must be a float in [0, 1)'),
    (['tune', 'redistribution=maybe'], 'redistribution must be true or false'),
    (['tune', 'step_size=0.1', 'step_size=0.2'], 'tune: step_size is given twice'),
    (['tune', '--at-tick', '-1', 'step_size=0.1'], '--at-tick: -1 is not a tick'),
    (['tune', '--at-tick', 'next', 'step_size=0.1'], "argument --at-tick: invalid int value"),
])
def test_a_bad_command_line_is_one_line_and_2(capsys, argv, needle):
    assert param.main(argv) == 2
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('lb-param: ') and needle in lines[0], \
        captured.err


def test_values_are_read_as_yaml_and_fitted_to_the_declared_type():
    from rcl_interfaces.msg import ParameterType as T

    def parsed(text, declared=0):
        value = param.parse_value(text, declared)
        return value.type, param.python_value(value)

    assert parsed('0.05') == (T.PARAMETER_DOUBLE, 0.05)
    assert parsed('7') == (T.PARAMETER_INTEGER, 7)
    assert parsed('7', T.PARAMETER_DOUBLE) == (T.PARAMETER_DOUBLE, 7.0)
    assert parsed('1e-3', T.PARAMETER_DOUBLE) == (T.PARAMETER_DOUBLE, 0.001)
    assert parsed('true') == (T.PARAMETER_BOOL, True)
    assert parsed('hello') == (T.PARAMETER_STRING, 'hello')
    assert parsed('7', T.PARAMETER_STRING) == (T.PARAMETER_STRING, '7')
    assert parsed('a: b') == (T.PARAMETER_STRING, 'a: b')
    assert parsed('[1, 2]') == (T.PARAMETER_INTEGER_ARRAY, [1, 2])
    assert parsed('[1, 2.5]') == (T.PARAMETER_DOUBLE_ARRAY, [1.0, 2.5])
    assert parsed('[1, 2]', T.PARAMETER_DOUBLE_ARRAY) == (T.PARAMETER_DOUBLE_ARRAY, [1.0, 2.0])
    assert parsed('[a, b]') == (T.PARAMETER_STRING_ARRAY, ['a', 'b'])
    assert parsed('[]', T.PARAMETER_STRING_ARRAY) == (T.PARAMETER_STRING_ARRAY, [])
    with pytest.raises(UsageError, match='VALUE'):
        param.parse_value(str(2 ** 63))
    assert param.nest({'a.b': 1, 'a.c': 2, 'd': 3, 'e': 4, 'e.f': 5}) == {
        'a': {'b': 1, 'c': 2}, 'd': 3, 'e': 4, 'e.f': 5}
    assert param.show('1') == "'1'" and param.show(0.05) == '0.05' and param.show([]) == '[]'


class StandIn:
    """The run coordinator's tuning interface: tune_at_tick (an integer >= 0), step_size,
    redistribution, fault_drop and fault_duplicate; a tick before NOW is refused with a
    reason, an accepted change is published as a RunTuning (from the tick it names, else
    NEXT_SAFE). ``calls``: what each on-set-parameters callback saw."""

    NOW = 10
    NEXT_SAFE = 12

    def __init__(self, context, namespace: str) -> None:
        from rclpy.node import Node
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
        from lb_consensus_msgs.msg import RunTuning
        from lb_consensus.nodes import topics
        from lb_consensus.nodes.qos import TUNING_QOS

        def floats(lo: float, hi: float) -> ParameterDescriptor:
            return ParameterDescriptor(floating_point_range=[
                FloatingPointRange(from_value=lo, to_value=hi)])

        self.node = Node('run_coordinator', namespace=namespace, context=context)
        self.node.declare_parameter('tune_at_tick', 0, ParameterDescriptor(integer_range=[
            IntegerRange(from_value=0, to_value=2 ** 40, step=1)]))
        self.node.declare_parameter('step_size', 0.1, floats(0.0, 10.0))
        self.node.declare_parameter('redistribution', True)
        self.node.declare_parameter('fault_drop', 0.0, floats(0.0, 1.0))
        self.node.declare_parameter('fault_duplicate', 0.0, floats(0.0, 1.0))
        self.calls: list[dict] = []
        self.published: list = []
        self._accepted: tuple[int, dict] = (0, {})
        self._kind = RunTuning
        self._pub = self.node.create_publisher(RunTuning, topics.TUNING_TOPIC, TUNING_QOS)
        self.node.add_on_set_parameters_callback(self._check)
        self.node.add_post_set_parameters_callback(self._publish)

    def _check(self, params):
        from rcl_interfaces.msg import SetParametersResult

        values = {p.name: p.value for p in params}
        self.calls.append(values)
        tick = values.get('tune_at_tick', self.NEXT_SAFE)
        if tick < self.NOW:
            return SetParametersResult(successful=False, reason=(
                f'tune_at_tick={tick} is in the past: the run is at tick {self.NOW}'))
        self._accepted = (tick, values)
        # rclpy's parameter service does not pass this on (a success has no reason)
        return SetParametersResult(successful=True, reason=f'accepted from tick {tick}')

    def _publish(self, params) -> None:
        tick, values = self._accepted
        msg = self._kind(sequence=len(self.published) + 1, from_tick=tick,
                         step_size=values.get('step_size', math.nan),
                         redistribution=int(values.get('redistribution', -1)),
                         fault_drop=values.get('fault_drop', math.nan),
                         fault_duplicate=values.get('fault_duplicate', math.nan),
                         requested_by='stand-in')
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.published.append(msg)
        self._pub.publish(msg)


@pytest.fixture
def coordinator(ros_context):
    """A StandIn at /run_t/run_coordinator, spun on its own executor thread."""
    from rclpy.executors import SingleThreadedExecutor

    stand_in = StandIn(ros_context, '/run_t')
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(stand_in.node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield stand_in
    finally:
        executor.shutdown(timeout_sec=10)
        thread.join(timeout=10)
        stand_in.node.destroy_node()


@pytest.mark.timeout(180)
def test_tune_is_one_atomic_call_and_says_from_which_tick(coordinator, ros_env):
    proc = lb_param(ros_env, 'tune', '--namespace', '/run_t', '--at-tick', '300',
                    'step_size=0.05', 'redistribution=false', 'fault_drop=0.1',
                    'fault_duplicate=0.02', '--timeout', WAIT)
    assert proc.returncode == 0, proc.stderr
    # one on-set-parameters call saw all of them together
    assert coordinator.calls == [{'tune_at_tick': 300, 'step_size': 0.05,
                                  'redistribution': False, 'fault_drop': 0.1,
                                  'fault_duplicate': 0.02}]
    assert proc.stdout == ('step_size=0.05, redistribution=false, fault_drop=0.1, '
                           'fault_duplicate=0.02 from tick 300 (RunTuning 1)\n'), proc.stderr

    # no --at-tick: the coordinator picks the tick; the older RunTuning (history) is not it
    proc = lb_param(ros_env, 'tune', '--namespace', 'run_t', 'step_size=1', '--timeout', WAIT)
    assert proc.returncode == 0, proc.stderr
    assert coordinator.calls[1:] == [{'step_size': 1.0}]
    assert proc.stdout == f'step_size=1.0 from tick {StandIn.NEXT_SAFE} (RunTuning 2)\n'


@pytest.mark.timeout(180)
def test_a_refused_tune_is_one_line_and_1(coordinator, ros_env):
    proc = lb_param(ros_env, 'tune', '--namespace', '/run_t', '--at-tick', '5',
                    'step_size=0.05', '--timeout', WAIT)
    assert proc.returncode == 1 and proc.stdout == ''
    assert one_line(proc) == ('lb-param: set tune_at_tick=5, step_size=0.05 on '
                              '/run_t/run_coordinator refused: tune_at_tick=5 is in the '
                              f'past: the run is at tick {StandIn.NOW}')
    assert len(coordinator.calls) == 1 and coordinator.published == []
    assert coordinator.node.get_parameter('step_size').value == 0.1


@pytest.mark.timeout(60)
def test_tune_without_a_coordinator_is_one_line_and_1(ros_env, domain_id):
    proc = lb_param(ros_env, 'tune', 'step_size=0.05', '--timeout', '1')
    assert proc.returncode == 1 and one_line(proc) == (
        'lb-param: node /run_coordinator: no parameter services within 1 s (is it running, '
        f'in ROS_DOMAIN_ID={domain_id}?)')


def test_the_module_says_how_to_use_it():
    doc = param.__doc__ or ''
    for example in ('lb-param set /load_agent_0 diag_late_fraction 0.05',
                    'lb-param tune --at-tick 300 step_size=0.05'):
        assert example in doc
    assert Path(LB_PARAM).exists()

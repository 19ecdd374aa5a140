"""lb-param: read, set and tune the parameters of running lb_consensus nodes.

ros2cli (``ros2 param``) is not on PyPI: this is the part of it a run needs, over the
standard parameter services every node offers (rclpy's AsyncParameterClient), and ``tune``,
a run-wide change of the protocol from a named tick through the run coordinator.

``lb-param list NODE``
    every parameter of NODE: name, type, value, ``read-only`` or ``writable``, range
``lb-param get NODE NAME``
    the value, as YAML (what ``set`` takes back)
``lb-param describe NODE NAME``
    the descriptor as YAML: type, value, description, read-only, dynamic typing, range,
    step, constraints
``lb-param set NODE NAME VALUE``
    VALUE is read as YAML like ``ros2 param set`` does (``0.05``, ``true``, ``7``,
    ``[a, b]``, ``hello``); an integer for a double parameter counts as a double, anything
    for a string parameter as its text
``lb-param dump NODE``
    a ROS 2 parameters file (``NODE: ros__parameters: ...``) on stdout, which
    ``--ros-args --params-file FILE`` takes back
``lb-param tune [--at-tick T] NAME=VALUE...``
    one ``set_parameters_atomically`` on ``<NS>/run_coordinator``: ``tune_at_tick=T``
    (omitted: the coordinator picks the next safe tick) and the pairs, NAME one of
    ``step_size`` (a float > 0), ``redistribution`` (true or false), ``fault_drop``,
    ``fault_duplicate`` (floats in [0, 1)). Every agent applies them from that tick.
    rclpy's parameter service drops the reason of an accepted set, so it prints the line
    from the RunTuning the coordinator publishes on ``<NS>/lb/tuning``, e.g.
    ``step_size=0.05 from tick 240 (RunTuning 1)``.

NODE is a node name, ``load_agent_3`` or ``/run_a/load_agent_3``; a relative one is resolved
in ``--namespace NS`` (default the root; for ``tune`` the run's namespace). ``--timeout S``
(default 5) is how long to wait for the node's parameter services, and for each answer.

Exit codes: 0 done; 1 the node is not there (``lb-param: node /x: no parameter services
within 5 s (is it running, in ROS_DOMAIN_ID=D?)``), has no such parameter, or refuses the set
(``lb-param: set NAME on NODE refused: <reason>``: read-only, out of range, a tick in the
past); 2 a bad command line (one line naming the argument).

Examples::

    lb-param list /run_a/load_agent_3
    lb-param get load_agent_0 step_size --namespace /run_a
    lb-param set /load_agent_0 diag_late_fraction 0.05
    lb-param dump /load_agent_0 > agent_0.yaml
    lb-param tune --at-tick 300 step_size=0.05
    lb-param tune --namespace /run_a redistribution=false fault_drop=0.1
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, Callable

import yaml

from lb_consensus.cli.errors import command, Parser, UsageError

__all__ = ['main', 'TUNABLE', 'parse_value', 'parse_pairs', 'node_name', 'python_value', 'show',
           'nest', 'range_text', 'type_name']

# what `tune` may change, and what each takes
TUNABLE = {'step_size': 'a float > 0', 'redistribution': 'true or false',
           'fault_drop': 'a float in [0, 1)', 'fault_duplicate': 'a float in [0, 1)'}
COORDINATOR = 'run_coordinator'
# a RunTuning stamped this much before the request still counts as its answer (clocks)
STAMP_SLACK_NS = 500_000_000
INT64 = (-2 ** 63, 2 ** 63 - 1)


class ParamError(RuntimeError):
    """The node is not there, has no such parameter or refuses (one line, exit code 1)."""


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except ParamError as err:
        print(f'lb-param: {err}', file=sys.stderr)
        return 1


def _parser() -> Parser:
    common = Parser(add_help=False)
    common.add_argument('--namespace', default='', metavar='NS',
                        help='resolve a relative NODE in NS (tune: the run\'s namespace)')
    common.add_argument('--timeout', type=float, default=5.0, metavar='S',
                        help='seconds to wait for the parameter services and each answer')
    parser = Parser(prog='lb-param', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, text, extra in (
            ('list', 'every parameter: type, value, read-only, range', ()),
            ('get', 'the value of NAME', ('name',)),
            ('describe', 'the descriptor of NAME', ('name',)),
            ('set', 'set NAME to VALUE (YAML)', ('name', 'value')),
            ('dump', 'a parameters file on stdout', ())):
        p = sub.add_parser(name, parents=[common], help=text, description=text)
        p.add_argument('node', metavar='NODE', help='node name (relative: in --namespace)')
        for arg in extra:
            p.add_argument(arg, metavar=arg.upper())
    tune = sub.add_parser('tune', parents=[common], help='a run-wide change from a tick',
                          description='one atomic set on <NS>/run_coordinator')
    tune.add_argument('--at-tick', type=int, metavar='T',
                      help='the first tick that uses the new values (default: the next '
                      'safe tick, chosen by the coordinator)')
    tune.add_argument('pairs', nargs='+', metavar='NAME=VALUE',
                      help=', '.join(f'{k} ({v})' for k, v in TUNABLE.items()))
    return parser


@command('lb-param')
def _main(argv: list[str] | None = None) -> int:
    from lb_consensus.nodes.launch_plan import namespace

    args = _parser().parse_args(argv)
    if not args.timeout > 0:
        raise UsageError(f'--timeout: {args.timeout:g} is not > 0 (seconds)')
    ns = namespace(args.namespace)
    if args.command == 'tune':
        tick = args.at_tick
        if tick is not None and tick < 0:
            raise UsageError(f'--at-tick: {tick} is not a tick (an integer >= 0)')
        return _tune(ns, args.timeout, tick, parse_pairs(args.pairs))
    node = node_name(args.node, ns)
    with _Session(ns, args.timeout) as session:
        if args.command == 'list':
            return _list(session, node)
        if args.command == 'dump':
            return _dump(session, node)
        if args.command == 'set':
            return _set(session, node, args.name, args.value)
        return _get(session, node, args.name, args.command == 'describe')


def node_name(text: str, ns: str) -> str:
    """The fully qualified name of NODE (relative: in ``ns``); UsageError if it is none."""
    from rclpy.exceptions import InvalidNamespaceException, InvalidNodeNameException
    from rclpy.validate_namespace import validate_namespace
    from rclpy.validate_node_name import validate_node_name

    full = text if text.startswith('/') else f'{ns}/{text}'
    space, _, name = full.rpartition('/')
    try:
        validate_node_name(name)
        validate_namespace(space or '/')
    except (InvalidNamespaceException, InvalidNodeNameException) as err:
        why = str(err).splitlines()[0].rstrip(':')
        raise UsageError(f'NODE: {text!r} is not a ROS node name: {why}') from None
    return full


def parse_pairs(pairs: list[str]) -> dict[str, Any]:
    """``tune``'s NAME=VALUE pairs, checked: name -> bool or float."""
    out: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition('=')
        if not sep or name not in TUNABLE:
            raise UsageError(f'tune: {pair!r} is not NAME=VALUE with NAME one of '
                             f'{", ".join(TUNABLE)}')
        if name in out:
            raise UsageError(f'tune: {name} is given twice')
        value: Any = None
        if name == 'redistribution':
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                pass
            ok = isinstance(value, bool)
        else:
            try:
                value = float(text)
            except ValueError:
                pass
            ok = value is not None and math.isfinite(value) and (
                value > 0 if name == 'step_size' else 0 <= value < 1)
        if not ok:
            raise UsageError(f'tune: {pair!r}: {name} must be {TUNABLE[name]}')
        out[name] = value
    return out


def parse_value(text: str, declared: int = 0):
    """VALUE as a ParameterValue: YAML like ``ros2 param set``, fitted to the declared type
    (an integer for a double, the text for a string); UsageError if it fits no type."""
    from rcl_interfaces.msg import ParameterType as T, ParameterValue

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = text
    number = (int, float)
    if declared == T.PARAMETER_DOUBLE and not isinstance(value, (bool, list, dict)):
        try:
            value = float(value) if isinstance(value, number) else float(text)
        except ValueError:
            pass
    elif declared == T.PARAMETER_DOUBLE_ARRAY and isinstance(value, list) and all(
            isinstance(v, number) and not isinstance(v, bool) for v in value):
        value = [float(v) for v in value]
    elif declared == T.PARAMETER_STRING and not isinstance(value, str):
        value = text
    elif declared == T.PARAMETER_STRING_ARRAY and isinstance(value, list) and all(
            not isinstance(v, (list, dict)) for v in value):
        value = [v if isinstance(v, str) else show(v) for v in value]
    if value is None or isinstance(value, dict):
        value = text
    if value == [] and declared in _ARRAY_FIELDS:
        return ParameterValue(type=declared)
    out = ParameterValue()
    try:
        _fill(out, value, text)
    except (AssertionError, ValueError, TypeError, OverflowError):
        raise UsageError(f'VALUE: {text!r} is no parameter value (a number, true/false, a '
                         'string or a list of one of them)') from None
    return out


_ARRAY_FIELDS = {5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
                 8: 'double_array_value', 9: 'string_array_value'}


def _fill(out, value, text: str) -> None:
    from rcl_interfaces.msg import ParameterType as T

    def ints(values: list) -> bool:
        return all(isinstance(v, int) and not isinstance(v, bool) for v in values) and all(
            INT64[0] <= v <= INT64[1] for v in values)

    if isinstance(value, bool):
        out.type, out.bool_value = T.PARAMETER_BOOL, value
    elif isinstance(value, int):
        if not ints([value]):
            raise ValueError(value)
        out.type, out.integer_value = T.PARAMETER_INTEGER, value
    elif isinstance(value, float):
        out.type, out.double_value = T.PARAMETER_DOUBLE, value
    elif isinstance(value, list) and all(isinstance(v, bool) for v in value):
        out.type, out.bool_array_value = T.PARAMETER_BOOL_ARRAY, value
    elif isinstance(value, list) and ints(value):
        out.type, out.integer_array_value = T.PARAMETER_INTEGER_ARRAY, value
    elif isinstance(value, list) and all(isinstance(v, (int, float)) and
                                         not isinstance(v, bool) for v in value):
        out.type, out.double_array_value = T.PARAMETER_DOUBLE_ARRAY, [float(v) for v in value]
    elif isinstance(value, list) and all(isinstance(v, str) for v in value):
        out.type, out.string_array_value = T.PARAMETER_STRING_ARRAY, value
    else:
        out.type, out.string_value = T.PARAMETER_STRING, value if isinstance(value, str) \
            else text


def python_value(value) -> Any:
    """A ParameterValue as plain Python (a byte array as a list of ints)."""
    from rclpy.parameter import parameter_value_to_python

    out = parameter_value_to_python(value)
    if isinstance(out, list):
        out = [v[0] if isinstance(v, bytes) and len(v) == 1 else v for v in out]
    return out


def show(value: Any) -> str:
    """A value as one line of YAML (``0.05``, ``true``, ``[a, b]``, ``'1'`` for the text 1)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=2 ** 30).strip()
    return text[:-3].rstrip() if text.endswith('\n...') else text


def type_name(kind: int) -> str:
    from rclpy.parameter import Parameter

    try:
        return Parameter.Type(kind).name.lower()
    except ValueError:
        return f'type {kind}'


def range_text(desc) -> str:
    """The descriptor's range, ``[1, 64]``, ``[0.0, 1.0] step 0.25``, or ''."""
    for ranges in (desc.integer_range, desc.floating_point_range):
        if ranges:
            r = ranges[0]
            step = f' step {show(r.step)}' if r.step and not (
                r.step == 1 and isinstance(r.step, int)) else ''
            return f'[{show(r.from_value)}, {show(r.to_value)}]{step}'
    return ''


def _outside(desc, value) -> bool:
    """Whether a numeric ``value`` lies outside the descriptor's range."""
    from rcl_interfaces.msg import ParameterType as T

    ranges = (desc.integer_range if value.type == T.PARAMETER_INTEGER else
              desc.floating_point_range if value.type == T.PARAMETER_DOUBLE else [])
    if not ranges:
        return False
    x = value.integer_value if value.type == T.PARAMETER_INTEGER else value.double_value
    lo, hi = sorted((ranges[0].from_value, ranges[0].to_value))
    return not lo <= x <= hi


class _Session:
    """lb-param's own rclpy Context, node and executor; every wait has a deadline."""

    def __init__(self, namespace: str, timeout: float) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.timeout = timeout
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        # a hidden name (leading underscore), one per process
        self.node = Node(f'_lb_param_{os.getpid()}', namespace=namespace or None,
                         context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def __enter__(self) -> _Session:
        return self

    def __exit__(self, *exc: object) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def spin_until(self, done: Callable[[], bool], timeout: float | None = None) -> bool:
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not done():
            if not self.context.ok():
                raise KeyboardInterrupt  # rclpy's SIGINT handler shut the context down
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def client(self, node: str):
        """A parameter client of ``node`` once its services are there (else ParamError)."""
        from rclpy.parameter_client import AsyncParameterClient

        client = AsyncParameterClient(self.node, node)
        if not self.spin_until(client.services_are_ready):
            domain = os.environ.get('ROS_DOMAIN_ID') or '0'
            raise ParamError(f'node {node}: no parameter services within {self.timeout:g} s '
                             f'(is it running, in ROS_DOMAIN_ID={domain}?)')
        return client

    def wait(self, node: str, what: str, *futures) -> list:
        """The responses of ``futures`` (ParamError when one does not come in time)."""
        if not self.spin_until(lambda: all(f.done() for f in futures)):
            raise ParamError(f'node {node}: no answer to {what} within {self.timeout:g} s')
        return [f.result() for f in futures]


def _all(session: _Session, node: str) -> tuple[Any, list[str], list, list]:
    """The client, the names, the descriptors and the values of every parameter of node."""
    client = session.client(node)
    names = sorted(session.wait(node, 'list_parameters', client.list_parameters())[0]
                   .result.names)
    got = session.wait(node, 'describe_parameters and get_parameters',
                       client.describe_parameters(names), client.get_parameters(names))
    descs, values = list(got[0].descriptors), list(got[1].values)
    if len(descs) != len(names) or len(values) != len(names):
        raise ParamError(f'node {node}: its parameters changed while they were read; try '
                         'again')
    return client, names, descs, values


def _list(session: _Session, node: str) -> int:
    _, names, descs, values = _all(session, node)
    rows = [('name', 'type', 'value', 'access', 'range')]
    for name, desc, value in zip(names, descs, values):
        rows.append((name, type_name(value.type), show(python_value(value)),
                     'read-only' if desc.read_only else 'writable', range_text(desc)))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for row in rows:
        print('  '.join(c.ljust(w) for c, w in zip(row, widths)) + '  ' + row[4])
    return 0


def _get(session: _Session, node: str, name: str, describe: bool) -> int:
    from rcl_interfaces.msg import ParameterType as T

    client = session.client(node)
    descs, values = session.wait(node, 'describe_parameters and get_parameters',
                                 client.describe_parameters([name]),
                                 client.get_parameters([name]))
    if not values.values or values.values[0].type == T.PARAMETER_NOT_SET:
        raise ParamError(f'node {node}: no parameter {name} (not declared, or not set)')
    value = values.values[0]
    if not describe:
        print(show(python_value(value)))
        return 0
    desc = descs.descriptors[0] if descs.descriptors else None
    out: dict[str, Any] = {'node': node, 'name': name, 'type': type_name(value.type),
                           'value': python_value(value)}
    if desc is not None:
        out.update({'description': desc.description, 'read-only': desc.read_only,
                    'dynamic typing': desc.dynamic_typing})
        for r in (desc.integer_range or desc.floating_point_range)[:1]:
            out['range'] = [r.from_value, r.to_value]
            if r.step:
                out['step'] = r.step
        if desc.additional_constraints:
            out['constraints'] = desc.additional_constraints
    sys.stdout.write(yaml.safe_dump(out, sort_keys=False, width=2 ** 30))
    return 0


def _set(session: _Session, node: str, name: str, text: str) -> int:
    from rcl_interfaces.msg import Parameter as ParameterMsg

    client = session.client(node)
    descs = session.wait(node, 'describe_parameters', client.describe_parameters([name]))[0]
    desc = descs.descriptors[0] if descs.descriptors else None
    value = parse_value(text, desc.type if desc is not None else 0)
    response = session.wait(node, 'set_parameters', client.set_parameters(
        [ParameterMsg(name=name, value=value)]))[0]
    result = response.results[0] if response.results else None
    if result is None or not result.successful:
        reason = result.reason if result is not None and result.reason else 'no reason given'
        if desc is None:
            reason = f'{name} is not declared ({reason})'
        elif _outside(desc, value):
            reason += f' (allowed: {range_text(desc)})'
        raise ParamError(f'set {name} on {node} refused: {reason}')
    print(f'{node}: {name} = {show(python_value(value))}')
    return 0


def _dump(session: _Session, node: str) -> int:
    from rcl_interfaces.msg import ParameterType as T

    _, names, _, values = _all(session, node)
    flat = {n: python_value(v) for n, v in zip(names, values) if v.type != T.PARAMETER_NOT_SET}
    doc = {node: {'ros__parameters': nest(flat)}}
    sys.stdout.write(yaml.safe_dump(doc, default_flow_style=False, sort_keys=False))
    return 0


def nest(flat: dict[str, Any]) -> dict[str, Any]:
    """``a.b: 1`` -> ``a: {b: 1}``, as ``ros2 param dump`` writes it (a name that is also a
    prefix of another stays flat: ``a: 1`` beside ``a.b: 2``)."""
    prefixes = {n.rsplit('.', 1)[0] for n in flat if '.' in n}
    out: dict[str, Any] = {}
    for name, value in flat.items():
        parts = name.split('.')
        if any('.'.join(parts[:i]) in flat for i in range(1, len(parts))) or name in prefixes:
            out[name] = value
            continue
        level = out
        for part in parts[:-1]:
            level = level.setdefault(part, {})
        level[parts[-1]] = value
    return out


def _tune(ns: str, timeout: float, tick: int | None, pairs: dict[str, Any]) -> int:
    from rclpy.parameter import Parameter
    from lb_consensus_msgs.msg import RunTuning
    from lb_consensus.nodes import topics
    from lb_consensus.nodes.qos import TUNING_QOS

    coordinator = f'{ns}/{COORDINATOR}'
    wanted = ({'tune_at_tick': tick} if tick is not None else {}) | pairs
    said = ', '.join(f'{k}={show(v)}' for k, v in pairs.items())
    with _Session(ns, timeout) as session:
        heard: list = []  # RunTuning, the history first (transient local)
        session.node.create_subscription(RunTuning, topics.TUNING_TOPIC, heard.append,
                                         TUNING_QOS)
        client = session.client(coordinator)
        before = max((m.sequence for m in heard), default=0)
        sent_ns = session.node.get_clock().now().nanoseconds
        params = [Parameter(k, value=v) for k, v in wanted.items()]
        result = session.wait(coordinator, 'set_parameters_atomically',
                              client.set_parameters_atomically(params))[0].result
        if not result.successful:
            sent = ', '.join(f'{k}={show(v)}' for k, v in wanted.items())
            raise ParamError(f'set {sent} on {coordinator} refused: '
                             f'{result.reason or "no reason given"}')
        found: list = []

        def answered() -> bool:
            found[:] = [m for m in heard if m.sequence > before and _answers(m, tick, pairs,
                                                                            sent_ns)]
            return bool(found)

        if session.spin_until(answered):
            m = max(found, key=lambda m: m.sequence)
            print(f'{said} from tick {m.from_tick} (RunTuning {m.sequence})')
            return 0
    when = f'from tick {tick}' if tick is not None else 'from the next safe tick'
    print(f'{said} {when} (accepted by {coordinator})')
    topic = f'{ns}/{topics.TUNING_TOPIC}'
    print(f'lb-param: but no RunTuning for it on {topic} within {timeout:g} s: check that '
          'the agents were told', file=sys.stderr)
    return 0


def _answers(m, tick: int | None, pairs: dict[str, Any], sent_ns: int) -> bool:
    """Whether RunTuning ``m`` is the coordinator's answer to this request."""
    from lb_consensus.nodes.common import stamp_to_ns

    stamp = stamp_to_ns(m.header.stamp)
    if stamp and stamp < sent_ns - STAMP_SLACK_NS:
        return False
    if tick is not None and m.from_tick != tick:
        return False
    for name, value in pairs.items():
        got = getattr(m, name)
        if name == 'redistribution':
            if got != int(value):
                return False
        elif not math.isclose(got, value, rel_tol=1e-12, abs_tol=1e-15):
            return False
    return True


if __name__ == '__main__':
    sys.exit(main())

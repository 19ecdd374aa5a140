"""lb-top, the console script, against a real publisher of /diagnostics in this process: on a
pseudo-terminal (the screen, q, the terminal given back), on a pipe, --once, the errors."""

from __future__ import annotations

import fcntl
import os
import re
import select
import signal
import struct
import subprocess
import termios
import threading
import time
from typing import Callable

import pytest

from conftest import REPO, VENV_BIN

rclpy = pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from lb_consensus.nodes.qos import DIAGNOSTICS_QOS  # noqa: E402
from lb_consensus.nodes.topics import DIAGNOSTICS_TOPIC  # noqa: E402

pytestmark = pytest.mark.ros
LB_TOP = str(VENV_BIN / 'lb-top')
CAPTURE = REPO / 'runs' / 'top' / 'capture.txt'
QUEUES = {i: 10.5 * (i + 1) for i in range(6)}  # 10.5, 21.0, ... 63.0
WARN_AGENT = 4
ANSI = re.compile(r'\x1b\[[0-9;?]*[A-Za-z]')


def _status(agent: int, n: int, elapsed: float, ns: str = '') -> DiagnosticStatus:
    """Agent ``agent``'s status at its n-th publication, ``elapsed`` seconds after the first
    (values as the agents write them): it receives 1.5 * (agent % 3) work units a second and
    sends 0.5 * agent."""
    warn = agent == WARN_AGENT
    values = {'agent': agent, 'state': 'running', 'tick': 10 * n + agent, 'ticks': 400,
              'queue': repr(QUEUES.get(agent, 1.0)), 'load': repr(QUEUES.get(agent, 1.0) / 2),
              'productivity': '2.0', 'jobs_queued': 3, 'jobs_completed': 100 * n,
              'work_completed': repr(50.0 * n), 'work_received': repr(1.5 * (agent % 3) * elapsed),
              'work_sent': repr(0.5 * agent * elapsed), 'late_phases': 3 if warn else 0,
              'phases': 10, 'late_phases_total': 7 if warn else 0, 'latency_p99_ms': '',
              'journal': 'none', 'redistribution': 'true', 'window_s': '10.0'}
    return DiagnosticStatus(
        level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK,
        name=f'{ns}/load_agent_{agent}', hardware_id=f'agent_{agent}',
        message='late phases 3/10' if warn else 'ok',
        values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


@pytest.fixture
def agents(ros_context):
    """Six agents of the root namespace (and agent 9 of /run_b, and a status not an agent's)
    on /diagnostics at 2 Hz, from a timer spun in a thread; yields the publications made."""
    node = Node('fake_agents', context=ros_context)
    pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
    made = [0]
    start = node.get_clock().now()

    def publish() -> None:
        made[0] += 1
        now = node.get_clock().now()
        elapsed = (now - start).nanoseconds / 1e9
        msg = DiagnosticArray(status=[_status(i, made[0], elapsed) for i in range(6)]
                              + [_status(9, made[0], elapsed, ns='/run_b'),
                                 DiagnosticStatus(name='/cpu', hardware_id='cpu0')])
        msg.header.stamp = now.to_msg()
        pub.publish(msg)

    node.create_timer(0.5, publish)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield made
    finally:
        executor.shutdown()
        thread.join(timeout=10)
        node.destroy_node()


class Reader:
    """Everything a file descriptor (a pty's master side, a pipe) gave, read as it comes."""

    def __init__(self, fd: int) -> None:
        self.fd, self.data, self.closed = fd, b'', False

    def pump(self, step: float = 0.05) -> None:
        if self.closed or not select.select([self.fd], [], [], step)[0]:
            return
        try:
            chunk = os.read(self.fd, 65536)
        except OSError:  # EIO: the pty's other side is closed
            chunk = b''
        self.closed = not chunk
        self.data += chunk

    def until(self, predicate: Callable[[str], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate(self.text):
            self.pump()
        return predicate(self.text)

    @property
    def text(self) -> str:
        return self.data.decode(errors='replace')


def last_screen(text: str) -> list[str]:
    """The newest complete screen drawn (home ... clear-to-end), as plain lines."""
    end = text.rfind('\x1b[J')
    start = text.rfind('\x1b[H', 0, end)
    if end < 0 or start < 0:
        return []
    return ANSI.sub('', text[start:end]).replace('\r', '').split('\n')


def rows(lines: list[str]) -> dict[int, list[str]]:
    """Agent id -> the fields of its row."""
    out = {}
    for ln in lines:
        fields = ln.split()
        if len(fields) > 8 and fields[0].isdigit():
            out[int(fields[0])] = fields
    return out


def shows_the_six(lines: list[str]) -> bool:
    """All six agents, each with its queue, agent 4 WARN and nobody else."""
    r = rows(lines)
    return (sorted(r) == list(range(6))
            and all(r[i][2] == f'{QUEUES[i]:.1f}' for i in r)
            and r[WARN_AGENT][8] == 'WARN' and 'late phases 3/10' in ' '.join(r[WARN_AGENT])
            and all(r[i][8] == 'OK' for i in r if i != WARN_AGENT))


def start_on_a_pty(env: dict[str, str], *args: str):
    """lb-top on a new pseudo-terminal of 30 x 110: the process, the master side's reader,
    the terminal (its slave side) and its settings before."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack('HHHH', 30, 110, 0, 0))
    before = termios.tcgetattr(slave)
    env = {k: v for k, v in env.items() if k not in ('COLUMNS', 'LINES')}
    env['TERM'] = 'xterm'
    proc = subprocess.Popen([LB_TOP, *args], stdin=slave, stdout=slave, stderr=slave, env=env,
                            start_new_session=True)
    return proc, Reader(master), slave, before


def wait_exit(proc: subprocess.Popen, reader: Reader, timeout: float) -> int | None:
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        reader.pump()
    reader.pump(0.2)
    return proc.poll()


@pytest.mark.timeout(150)
@pytest.mark.parametrize('how', ['q', 'sigint'])
def test_lb_top_on_a_terminal_shows_every_agent_and_gives_the_terminal_back(agents, ros_env,
                                                                            how):
    proc, reader, slave, before = start_on_a_pty(ros_env)
    try:
        assert reader.until(lambda t: shows_the_six(last_screen(t)), timeout=90), reader.text
        screen = last_screen(reader.text)
        assert screen[0].startswith(f'lb-top  domain {ros_env["ROS_DOMAIN_ID"]}  namespace /  '
                                    '6 agents heard')
        assert re.match(r'tick \d+/400  spread 26\.25  jobs done \d+  \(6 agents; 1 WARN\)$',
                        screen[1]), screen
        assert all(len(ln) <= 110 for ln in screen)
        attrs = termios.tcgetattr(slave)
        assert not attrs[3] & (termios.ECHO | termios.ICANON)  # cbreak while it runs
        # flows between the two newest samples: agent 5 receives 3 and sends 2.5 a second
        assert reader.until(lambda t: rows(last_screen(t)).get(5, ['-'] * 6)[4:6]
                            == ['3.0', '2.5'], timeout=30), last_screen(reader.text)
        CAPTURE.parent.mkdir(parents=True, exist_ok=True)
        CAPTURE.write_text('\n'.join(last_screen(reader.text)).rstrip() + '\n')
        if how == 'q':
            os.write(reader.fd, b'q')
        else:
            proc.send_signal(signal.SIGINT)
        assert wait_exit(proc, reader, timeout=30) == 0, reader.text[-2000:]
        tail = reader.text[reader.text.rfind('\x1b[?25l'):]
        assert '\x1b[?25h' in tail  # the cursor shown again
        assert termios.tcgetattr(slave) == before  # echo, line mode: as they were
        assert 'Traceback' not in reader.text and 'interrupted' not in reader.text
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(slave)
        os.close(reader.fd)


@pytest.mark.timeout(150)
def test_lb_top_once_and_on_a_pipe(agents, ros_env):
    once = subprocess.run([LB_TOP, '--once'], env=ros_env, capture_output=True, text=True,
                          timeout=60)
    assert once.returncode == 0, once.stderr
    assert '\x1b' not in once.stdout and once.stderr == ''
    lines = once.stdout.splitlines()
    assert shows_the_six(lines), once.stdout
    other = subprocess.run([LB_TOP, '--once', '--namespace', 'run_b'], env=ros_env,
                           capture_output=True, text=True, timeout=60)
    assert other.returncode == 0, other.stderr
    assert 'namespace /run_b  1 agent heard' in other.stdout
    assert sorted(rows(other.stdout.splitlines())) == [9]
    # not on a terminal: a screen every interval, no escape codes, until Ctrl-C
    proc = subprocess.Popen([LB_TOP, '--interval', '0.3'], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    reader = Reader(proc.stdout.fileno())
    try:
        assert reader.until(lambda t: t.count('6 agents heard') >= 2, timeout=60), reader.text
        proc.send_signal(signal.SIGINT)
        assert wait_exit(proc, reader, timeout=30) == 0
        assert '\x1b' not in reader.text and '\r' not in reader.text
        screens = re.split(r'(?m)^(?=lb-top  )', reader.text)
        assert shows_the_six(screens[-1].splitlines()), screens[-1]
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.mark.timeout(60)
def test_lb_top_once_with_nobody_publishing_is_one_line_and_1(ros_env):
    proc = subprocess.run([LB_TOP, '--once', '--timeout', '1.5'], env=ros_env,
                          capture_output=True, text=True, timeout=45)
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout == ''
    assert proc.stderr == (f'lb-top: no lb_consensus agent on /diagnostics in domain '
                           f'{ros_env["ROS_DOMAIN_ID"]} within 1.5 s\n')


@pytest.mark.timeout(60)
@pytest.mark.parametrize('args, needle', [
    (['--namespace', 'bad ns'], "lb-top: --namespace: 'bad ns' is not a ROS namespace"),
    (['--namespace', '/run_a/9x'], "lb-top: --namespace: '/run_a/9x' is not a ROS namespace"),
    (['--interval', '0'], 'lb-top: --interval: 0 is not a number of seconds > 0'),
    (['--timeout', 'nan'], 'lb-top: --timeout: nan is not a number of seconds > 0'),
    (['--bogus'], 'lb-top: unrecognized arguments: --bogus'),
])
def test_lb_top_bad_option_is_one_line_and_2(ros_env, args, needle):
    proc = subprocess.run([LB_TOP, *args], env=ros_env, capture_output=True, text=True,
                          timeout=45)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith(needle), \
        proc.stderr


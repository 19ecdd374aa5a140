"""scripts/netns_hosts.sh: two simulated hosts talk over DDS; cut partitions them, heal rejoins."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from conftest import REPO

pytestmark = [pytest.mark.ros, pytest.mark.timeout(110)]
SCRIPT = REPO / 'scripts' / 'netns_hosts.sh'
RATE = 20  # messages per second from the publisher

# One rclpy node: 'pub SECONDS' publishes 1, 2, 3, ... on lb/netns_test at RATE Hz and prints
# each number it sent; 'sub SECONDS' prints each number it receives with the sample's source
# and receive timestamps (ns, the one clock of this machine); both stop after SECONDS.
PEER = textwrap.dedent(f'''
    import sys, time
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    role, seconds = sys.argv[1], float(sys.argv[2])
    context = Context()
    rclpy.init(context=context)
    node = Node('netns_' + role, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    if role == 'pub':
        pub = node.create_publisher(String, 'lb/netns_test', 10)
        sent = [0]
        def tick():
            sent[0] += 1
            pub.publish(String(data=str(sent[0])))
            print(sent[0], flush=True)
        node.create_timer(1 / {RATE}, tick)
    else:
        def heard(msg, info):
            print(msg.data, info['source_timestamp'], info['received_timestamp'], flush=True)
        node.create_subscription(String, 'lb/netns_test', heard, 10)
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
''')


def hosts_cmd(prefix: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(['bash', str(SCRIPT), args[0], '--prefix', prefix, *args[1:]],
                          capture_output=True, text=True, timeout=30)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture
def prefix(domain_id: int):
    """Two hosts <prefix>0 and <prefix>1 of this test's own, removed afterwards."""
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root')
    name = f'lbt{domain_id}h'
    try:
        probe = subprocess.run(['ip', 'netns', 'add', name + 'probe'], capture_output=True,
                               text=True, timeout=10)
    except FileNotFoundError:
        pytest.skip('the ip command is missing (iproute2)')
    if probe.returncode != 0:
        pytest.skip(f'ip netns add fails here: {probe.stderr.strip()}')
    subprocess.run(['ip', 'netns', 'delete', name + 'probe'], timeout=10)
    hosts_cmd(name, 'down')  # left over from a killed run with the same domain
    try:
        hosts_cmd(name, 'up', '2')
        yield name
    finally:
        hosts_cmd(name, 'down', check=False)


class Lines:
    """The lines of numbers a process prints (each line a tuple of ints), read as they come."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.items: list[tuple[int, ...]] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            fields = line.split()
            if fields and all(f.isdigit() for f in fields):
                self.items.append(tuple(int(f) for f in fields))

    def last(self) -> int:
        return max((item[0] for item in list(self.items)), default=0)

    def wait(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            time.sleep(0.05)
        return predicate()


def test_hosts_hear_each_other_until_cut_and_again_after_heal(prefix, ros_env, domain_id):
    env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET', ROS_DOMAIN_ID=str(domain_id))
    procs = []
    try:
        for host, role in ((1, 'sub'), (0, 'pub')):
            procs.append(subprocess.Popen(
                ['bash', str(SCRIPT), 'exec', str(host), '--prefix', prefix, sys.executable,
                 '-c', PEER, role, '80'],
                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        sub, pub = procs
        heard, sent = Lines(sub), Lines(pub)
        assert heard.wait(lambda: len(heard.items) >= 10, 40), \
            'host 1 heard nothing from host 0 in 40 s'

        hosts_cmd(prefix, 'cut', '1')
        cut_ns = time.time_ns()  # the link is down: nothing published from now on crosses
        at_cut = sent.last()
        # watch while the publisher sends two seconds' worth of samples, however slowly
        assert sent.wait(lambda: sent.last() >= at_cut + 2 * RATE, 30), 'publisher stalled'
        assert 'link down' in hosts_cmd(prefix, 'status').stdout
        hosts_cmd(prefix, 'heal', '1')
        healed_ns = time.time_ns()
        crossed = [n for n, src, rcv in list(heard.items) if src > cut_ns and rcv < healed_ns]
        assert crossed == [], f'samples {crossed[:10]} crossed a cut link'

        # a sample published after the heal arrives (not only the history the reliable writer
        # kept for the reader while cut)
        assert heard.wait(lambda: any(src > healed_ns for _, src, _ in list(heard.items)), 40), \
            f'nothing new after heal: {heard.items[-5:]}'
        assert sub.poll() is None and pub.poll() is None, 'a peer process stopped'
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate(timeout=10)


def test_errors_are_one_line(prefix, tmp_path):
    for args, text in ((['up', '0'], "bad K '0'"), (['up', 'x'], "bad K 'x'"),
                       (['up', '2'], 'exist already'), (['cut', '7'], 'no host 7'),
                       (['exec', '9', 'true'], 'no host 9'), (['nope'], 'usage')):
        proc = hosts_cmd(prefix, *args, check=False)
        assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert text in proc.stderr, proc.stderr
    bad = hosts_cmd('9x', 'status', check=False)
    assert bad.returncode == 1 and "bad prefix '9x'" in bad.stderr
    # a PATH with bash and id but no ip
    (tmp_path / 'bin').mkdir()
    for tool in ('bash', 'id'):
        (tmp_path / 'bin' / tool).symlink_to(subprocess.run(
            ['bash', '-c', f'command -v {tool}'], capture_output=True, text=True).stdout.strip())
    no_ip = subprocess.run([str(tmp_path / 'bin' / 'bash'), str(SCRIPT), 'status'],
                           env={'PATH': str(tmp_path / 'bin')}, capture_output=True, text=True,
                           timeout=30)
    assert no_ip.returncode == 1 and 'ip command is missing' in no_ip.stderr, no_ip.stderr

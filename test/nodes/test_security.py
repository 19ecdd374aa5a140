"""SROS2 / DDS Security: the keystore of scripts/make_keystore.py, and what the middleware does.

What runs where (see docs/security.md):
- the keystore's layout, chain and S/MIME signatures: anywhere with ``openssl``;
- the venv's Fast DDS (PyPI wheels) is built without security: a node asked for security
  must then fail to start, never fall back to plain DDS (checked here); the secured rclpy
  pair and the unsecured eavesdropper run only where rmw_fastrtps has security and skip
  otherwise;
- the same keystore against a Fast DDS 2.x that has security (Debian's libfastrtps-dev, or
  the prefix in LB_SECURE_FASTDDS): a secured pair talks, an unsecured or foreign-CA
  participant hears nothing, an agent's enclave cannot write another agent's load topic.
"""

from __future__ import annotations

import fnmatch
import functools
import hashlib
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import pytest

from conftest import next_domain_id, REPO, spin_until, VENV_BIN

MAKE_KEYSTORE = REPO / 'scripts' / 'make_keystore.py'
LOAD_AGENT = str(VENV_BIN / 'load_agent')
NO_SECURITY = "doesn't have the security libraries"

needs_openssl = pytest.mark.skipif(shutil.which('openssl') is None, reason='no openssl CLI')


def make_keystore(ks: Path, *args: str) -> None:
    proc = subprocess.run([sys.executable, str(MAKE_KEYSTORE), str(ks), *args],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope='module')
def keystores(tmp_path_factory) -> dict[str, Path]:
    """'lb': CA with /lb/agent (all lb topics) and /lb/agent_0 (agent 0 of six_node only);
    'other': a second CA with its own /lb/agent."""
    if shutil.which('openssl') is None:
        pytest.skip('no openssl CLI')
    base = tmp_path_factory.mktemp('keystores')
    make_keystore(base / 'lb', '--enclave', '/lb/agent')
    # agent 0 of config/six_node.yaml hears 1 and 2, and is heard by 5
    make_keystore(base / 'lb', '--enclave', '/lb/agent_0', '--agent', '0', '--neighbors',
                  '1,2,5')
    make_keystore(base / 'other', '--enclave', '/lb/agent')
    return {'lb': base / 'lb', 'other': base / 'other'}


def plain_env(ros_env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in ros_env.items() if not k.startswith('ROS_SECURITY_')}


def secure_env(ros_env: dict[str, str], ks: Path, strategy: str = 'Enforce') -> dict[str, str]:
    return dict(plain_env(ros_env), ROS_SECURITY_ENABLE='true', ROS_SECURITY_STRATEGY=strategy,
                ROS_SECURITY_KEYSTORE=str(ks))


def permissions(enclave_dir: Path) -> tuple[list[str], list[str]]:
    root = ET.parse(enclave_dir / 'permissions.xml').getroot()
    rule = root.find('./permissions/grant/allow_rule')
    return ([t.text for t in rule.findall('./publish/topics/topic')],
            [t.text for t in rule.findall('./subscribe/topics/topic')])


def allowed(topic: str, patterns: list[str]) -> bool:
    # Fast DDS matches topic expressions with fnmatch(3) without FNM_PATHNAME: '*' spans '/'
    return any(fnmatch.fnmatchcase(topic, p) for p in patterns)


# -- the keystore -----------------------------------------------------------------------------

@needs_openssl
def test_keystore_has_the_sros2_layout_and_verifies(keystores):
    ks = keystores['lb']
    for rel in ('public/ca.cert.pem', 'public/identity_ca.cert.pem',
                'public/permissions_ca.cert.pem', 'private/ca.key.pem',
                'enclaves/governance.xml', 'enclaves/governance.p7s'):
        assert (ks / rel).is_file(), rel
    assert (ks / 'private' / 'ca.key.pem').stat().st_mode & 0o077 == 0
    ca = str(ks / 'public' / 'ca.cert.pem')
    for enclave in ('lb/agent', 'lb/agent_0'):
        d = ks / 'enclaves' / enclave
        for name in ('cert.pem', 'key.pem', 'governance.p7s', 'identity_ca.cert.pem',
                     'permissions_ca.cert.pem', 'permissions.xml', 'permissions.p7s'):
            assert (d / name).is_file(), f'{enclave}/{name}'
        assert (d / 'key.pem').stat().st_mode & 0o077 == 0
        run = functools.partial(subprocess.run, capture_output=True, text=True, timeout=30)
        assert run(['openssl', 'verify', '-CAfile', ca, str(d / 'cert.pem')]).returncode == 0
        subject = run(['openssl', 'x509', '-in', str(d / 'cert.pem'), '-noout', '-subject',
                       '-nameopt', 'RFC2253']).stdout.strip()
        assert subject == f'subject=CN=/{enclave}'
        grant = ET.parse(d / 'permissions.xml').getroot().find('./permissions/grant')
        assert grant.findtext('subject_name') == f'CN=/{enclave}'
        assert grant.findtext('default') == 'DENY'
        for p7s, xml in ((d / 'permissions.p7s', d / 'permissions.xml'),
                         (d / 'governance.p7s', ks / 'enclaves' / 'governance.xml')):
            proc = run(['openssl', 'smime', '-verify', '-text', '-in', str(p7s),
                        '-CAfile', str(d / 'permissions_ca.cert.pem')])
            assert proc.returncode == 0, proc.stderr
            assert proc.stdout.replace('\r\n', '\n') == xml.read_text()
    gov = (ks / 'enclaves' / 'governance.xml').read_text()
    assert '<allow_unauthenticated_participants>false<' in gov
    assert '<data_protection_kind>ENCRYPT<' in gov and '<rtps_protection_kind>ENCRYPT<' in gov
    # the other keystore's CA does not vouch for this one's enclaves
    other_ca = str(keystores['other'] / 'public' / 'ca.cert.pem')
    assert subprocess.run(['openssl', 'verify', '-CAfile', other_ca,
                           str(ks / 'enclaves/lb/agent/cert.pem')],
                          capture_output=True, timeout=30).returncode != 0


@pytest.mark.parametrize('name', ['lb/agent', '/lb//agent', '/lb/agent-1', '/'])
def test_bad_enclave_name_is_one_line_and_makes_nothing(tmp_path, name):
    proc = subprocess.run([sys.executable, str(MAKE_KEYSTORE), str(tmp_path / 'ks'),
                           '--enclave', name], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f'make_keystore: enclave {name!r}: expected an absolute name like /lb/agent '
        '(letters, digits, _)']
    assert not (tmp_path / 'ks').exists()


@pytest.mark.ros
def test_agent_permissions_allow_exactly_what_the_agent_uses(keystores, ros_context, ros_env):
    """Every DDS topic a jobs-mode load_agent 0 uses is allowed by the /lb/agent_0 enclave
    (--agent 0 --neighbors 1,2,5), and that enclave may not speak as another agent nor
    write the inbox of an agent that is not its neighbour."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    publish, subscribe = permissions(keystores['lb'] / 'enclaves' / 'lb' / 'agent_0')
    node = Node('permission_observer', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    proc = subprocess.Popen(
        [LOAD_AGENT, '--ros-args', '-r', '__node:=agent_0', '-p',
         f'scenario:={REPO / "config" / "six_node.yaml"}', '-p', 'agent_id:=0',
         '-p', 'mode:=jobs', '-p', 'ticks:=0', '-p', 'discovery_timeout:=60.0'],
        env=plain_env(ros_env), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    graph: dict[str, list] = {}

    def discovered() -> bool:
        try:
            graph['pub'] = node.get_publisher_names_and_types_by_node('agent_0', '/')
            graph['sub'] = node.get_subscriber_names_and_types_by_node('agent_0', '/')
            graph['srv'] = node.get_service_names_and_types_by_node('agent_0', '/')
        except Exception:  # the node is not in the graph yet
            return False
        names = {t for t, _ in graph['pub']} | {t for t, _ in graph['sub']}
        return {'/lb/agent_0/load', '/lb/agent_0/transfer', '/lb/topology'} <= names and \
            len(graph['srv']) >= 6
    try:
        def endpoints() -> tuple[list[str], list[str]]:
            pubs = ['rt' + t for t, _ in graph['pub']]
            subs = ['rt' + t for t, _ in graph['sub']]
            # a service server reads requests (rq/<name>Request), writes replies (rr/...Reply)
            subs += [f'rq{s}Request' for s, _ in graph['srv']]
            pubs += [f'rr{s}Reply' for s, _ in graph['srv']]
            pubs.append('ros_discovery_info')  # the rmw's graph topic, both directions
            subs.append('ros_discovery_info')
            return pubs, subs

        # the graph fills in endpoint by endpoint: until it holds what the permissions cover
        assert spin_until(executor, lambda: discovered() and len(set().union(*endpoints()))
                          >= 30, timeout=60.0), f'agent_0 not (fully) discovered: {graph}'
        pubs, subs = endpoints()
        assert [t for t in pubs if not allowed(t, publish)] == []
        assert [t for t in subs if not allowed(t, subscribe)] == []
        assert len(set(pubs) | set(subs)) >= 30  # what the permissions must cover
        for foreign in ('rt/lb/agent_1/load', 'rt/lb/agent_1/completed', 'rt/lb/topology',
                        'rt/lb/control', 'rt/lb/agent_1/arrivals', 'rt/lb/agent_3/transfer',
                        'rt/lb/agent_3/request'):
            assert not allowed(foreign, publish), foreign
        for foreign in ('rt/lb/agent_1/transfer', 'rt/lb/agent_1/request'):
            assert not allowed(foreign, subscribe), foreign
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()


# -- rclpy under SROS2 ------------------------------------------------------------------------

TALKER = r'''
import sys, time
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String
from rclpy.duration import Duration
seconds, match_s = float(sys.argv[1]), float(sys.argv[2])
ctx = Context()
rclpy.init(args=sys.argv, context=ctx)
node = rclpy.create_node('talker', context=ctx)
pub = node.create_publisher(String, 'lb/demo/chatter', 10)
ex = SingleThreadedExecutor(context=ctx)
ex.add_node(node)
end = time.monotonic() + match_s  # wait for the listener (an outsider never matches)
while pub.get_subscription_count() == 0 and time.monotonic() < end:
    ex.spin_once(timeout_sec=0.05)
matched = pub.get_subscription_count()
sent, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    pub.publish(String(data=f'hello {sent}'))
    sent += 1
    ex.spin_once(timeout_sec=0.05)
if matched:
    pub.wait_for_all_acked(Duration(seconds=30))  # the listener holds what it was sent
print(f'SENT {sent} MATCHED {max(matched, pub.get_subscription_count())}', flush=True)
node.destroy_node()
rclpy.shutdown(context=ctx)
'''

LISTENER = r'''
import sys, threading, time
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String
seconds = float(sys.argv[1])
ctx = Context()
rclpy.init(args=sys.argv, context=ctx)
node = rclpy.create_node('listener', context=ctx)
heard = []
node.create_subscription(String, 'lb/demo/chatter', lambda m: heard.append(m.data), 10)
ex = SingleThreadedExecutor(context=ctx)
ex.add_node(node)
print('READY', flush=True)
expect = []  # the test writes how many samples to wait for once the talker is done
reader = threading.Thread(target=lambda: expect.append(int(sys.stdin.readline() or 0)),
                          daemon=True)
reader.start()
end = time.monotonic() + seconds
while time.monotonic() < end and not (expect and len(heard) >= expect[0]):
    ex.spin_once(timeout_sec=0.05)
print(f'HEARD {len(heard)}', flush=True)
node.destroy_node()
rclpy.shutdown(context=ctx)
'''


def ros_args(enclave: str | None) -> list[str]:
    return ['--ros-args', '--enclave', enclave] if enclave else []


def talk(talker_env, listener_env, *, talker_enclave=None, listener_enclave=None,
         seconds: float = 2.0, match_s: float = 60.0) -> tuple[int, int, int]:
    """(sent, matched, heard): a talker and a listener in their own processes.

    The talker waits up to ``match_s`` for the listener (an outsider never matches: keep it
    short there), talks for ``seconds``, and waits for the listener's acknowledgements; the
    listener then spins until it has taken every sample it was sent."""
    listener = subprocess.Popen([sys.executable, '-c', LISTENER, str(match_s + seconds + 60),
                                 *ros_args(listener_enclave)], env=listener_env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == 'READY', listener.stderr.read()[-800:]
        talker = subprocess.run([sys.executable, '-c', TALKER, str(seconds), str(match_s),
                                 *ros_args(talker_enclave)], env=talker_env,
                                capture_output=True, text=True, timeout=match_s + seconds + 60)
        assert talker.returncode == 0, talker.stderr[-800:]
        sent, matched = map(int, re.search(r'SENT (\d+) MATCHED (\d+)',
                                           talker.stdout).groups())
        out, err = listener.communicate(input=f'{sent if matched else 0}\n',
                                        timeout=match_s + seconds + 90)
        assert listener.returncode == 0, err[-800:]
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.communicate()
    heard = int(re.search(r'HEARD (\d+)', out).group(1))
    return sent, matched, heard


@functools.lru_cache(maxsize=None)
def venv_security(ks: Path) -> tuple[bool, str]:
    """Whether this venv's rmw can make a secured node: (ok, stderr of the attempt)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(next_domain_id()),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_SECURITY_ENABLE='true',
               ROS_SECURITY_STRATEGY='Enforce', ROS_SECURITY_KEYSTORE=str(ks))
    proc = subprocess.run([sys.executable, '-c', TALKER, '0', '0', *ros_args('/lb/agent')],
                          env=env,
                          capture_output=True, text=True, timeout=60)
    return proc.returncode == 0, proc.stderr


def needs_venv_security(keystores) -> None:
    ok, err = venv_security(keystores['lb'])
    if not ok:
        assert NO_SECURITY in err, err[-800:]
        pytest.skip("this venv's Fast DDS is built without security (-DSECURITY=OFF)")


@pytest.mark.ros
def test_plain_pair_communicates(ros_env):
    """The control for the tests below: the same talker and listener, no security."""
    sent, matched, heard = talk(plain_env(ros_env), plain_env(ros_env))
    assert matched == 1 and heard > 0.8 * sent


@pytest.mark.ros
def test_enforce_without_the_agents_enclave_refuses_to_start(keystores, ros_env):
    proc = subprocess.run([LOAD_AGENT, '--ros-args', '--enclave', '/lb/agent_7',
                           '-p', 'agent_id:=7', '-p', 'neighbors:=[1]', '-p', 'ticks:=1'],
                          env=secure_env(ros_env, keystores['lb']), capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode != 0
    assert "SECURITY ERROR: directory '" in proc.stderr and "lb/agent_7' does not exist" in \
        proc.stderr


@pytest.mark.ros
@pytest.mark.parametrize('strategy', ['Enforce', 'Permissive'])
def test_without_dds_security_a_secured_node_fails_closed(keystores, ros_env, strategy):
    """With an enclave present, security is asked for; a Fast DDS without it refuses the
    node (under either strategy) instead of running it unprotected."""
    if venv_security(keystores['lb'])[0]:
        pytest.skip("this venv's Fast DDS has security: the tests below cover it")
    proc = subprocess.run([LOAD_AGENT, '--ros-args', '--enclave', '/lb/agent_0',
                           '-p', 'agent_id:=0', '-p', 'neighbors:=[1]', '-p', 'ticks:=1'],
                          env=secure_env(ros_env, keystores['lb'], strategy),
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    assert NO_SECURITY in proc.stderr


@pytest.mark.ros
def test_secured_pair_communicates(keystores, ros_env):
    needs_venv_security(keystores)
    env = secure_env(ros_env, keystores['lb'])
    sent, matched, heard = talk(env, env, talker_enclave='/lb/agent',
                                listener_enclave='/lb/agent')
    assert matched == 1 and heard > 0.8 * sent


@pytest.mark.ros
@pytest.mark.parametrize('eavesdropper', ['unsecured', 'other_ca'])
def test_outsider_hears_nothing_from_a_secured_talker(keystores, ros_env, eavesdropper):
    needs_venv_security(keystores)
    listener_env, enclave = plain_env(ros_env), None
    if eavesdropper == 'other_ca':
        listener_env, enclave = secure_env(ros_env, keystores['other']), '/lb/agent'
    sent, matched, heard = talk(secure_env(ros_env, keystores['lb']), listener_env,
                                talker_enclave='/lb/agent', listener_enclave=enclave,
                                match_s=4.0)
    assert sent > 0 and matched == 0 and heard == 0


# -- the keystore against a Fast DDS 2.x that has security ------------------------------------

# A std_msgs/String talker or listener on a ROS topic name, with the participant properties
# rmw_fastrtps_shared_cpp sets for an enclave (participant.cpp), over UDP on 127.0.0.1.
SECDEMO = r'''
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>
#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>
using namespace eprosima::fastdds::dds;
using eprosima::fastrtps::rtps::SerializedPayload_t;
using eprosima::fastrtps::rtps::InstanceHandle_t;
namespace cdr = eprosima::fastcdr;
struct Str { std::string data; };
class StringType : public TopicDataType {
public:
  StringType() {setName("std_msgs::msg::dds_::String_"); m_typeSize = 4104;
                m_isGetKeyDefined = false;}
  bool serialize(void * d, SerializedPayload_t * p) override {
    cdr::FastBuffer fb(reinterpret_cast<char *>(p->data), p->max_size);
    cdr::Cdr ser(fb, cdr::Cdr::DEFAULT_ENDIAN, cdr::Cdr::DDS_CDR);
    p->encapsulation = ser.endianness() == cdr::Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
    ser.serialize_encapsulation();
    ser << static_cast<Str *>(d)->data;
    p->length = static_cast<uint32_t>(ser.getSerializedDataLength());
    return true;
  }
  bool deserialize(SerializedPayload_t * p, void * d) override {
    cdr::FastBuffer fb(reinterpret_cast<char *>(p->data), p->length);
    cdr::Cdr de(fb, cdr::Cdr::DEFAULT_ENDIAN, cdr::Cdr::DDS_CDR);
    de.read_encapsulation();
    de >> static_cast<Str *>(d)->data;
    return true;
  }
  std::function<uint32_t()> getSerializedSizeProvider(void * d) override {
    auto * s = static_cast<Str *>(d);
    return [s]() {return static_cast<uint32_t>(12 + s->data.size());};
  }
  void * createData() override {return new Str();}
  void deleteData(void * d) override {delete static_cast<Str *>(d);}
  bool getKey(void *, InstanceHandle_t *, bool) override {return false;}
};
struct Counter : public DataReaderListener {
  std::atomic<int> n{0};
  void on_data_available(DataReader * r) override {
    Str s; SampleInfo i;
    while (r->take_next_sample(&s, &i) == ReturnCode_t::RETCODE_OK) {if (i.valid_data) {++n;}}
  }
};
int main(int argc, char ** argv) {
  if (argc != 6) {return 2;}  // pub|sub DOMAIN ENCLAVE_DIR|- TOPIC SECONDS
  std::string role = argv[1], enclave = argv[3], topic_name = argv[4];
  double seconds = std::atof(argv[5]);
  DomainParticipantQos q;
  q.transport().use_builtin_transports = false;  // no shared memory: other Fast DDS versions
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.emplace_back("127.0.0.1");
  q.transport().user_transports.push_back(udp);
  eprosima::fastrtps::rtps::Locator_t peer;
  eprosima::fastrtps::rtps::IPLocator::setIPv4(peer, 127, 0, 0, 1);
  q.wire_protocol().builtin.initialPeersList.push_back(peer);
  if (enclave != "-") {
    const std::string f = "file://" + enclave + "/";
    const char * kv[][2] = {
      {"dds.sec.auth.plugin", "builtin.PKI-DH"},
      {"dds.sec.auth.builtin.PKI-DH.identity_ca", "identity_ca.cert.pem"},
      {"dds.sec.auth.builtin.PKI-DH.identity_certificate", "cert.pem"},
      {"dds.sec.auth.builtin.PKI-DH.private_key", "key.pem"},
      {"dds.sec.crypto.plugin", "builtin.AES-GCM-GMAC"},
      {"dds.sec.access.plugin", "builtin.Access-Permissions"},
      {"dds.sec.access.builtin.Access-Permissions.permissions_ca", "permissions_ca.cert.pem"},
      {"dds.sec.access.builtin.Access-Permissions.governance", "governance.p7s"},
      {"dds.sec.access.builtin.Access-Permissions.permissions", "permissions.p7s"}};
    for (auto & p : kv) {
      std::string v = p[1];
      q.properties().properties().emplace_back(p[0], v.rfind("builtin.", 0) == 0 ? v : f + v);
    }
  }
  auto * factory = DomainParticipantFactory::get_instance();
  DomainParticipant * part = factory->create_participant(std::atoi(argv[2]), q);
  if (!part) {std::printf("\nRESULT participant_refused\n"); return 3;}
  TypeSupport type(new StringType());
  type.register_type(part);
  Topic * topic = part->create_topic(topic_name, type.get_type_name(), TOPIC_QOS_DEFAULT);
  if (!topic) {std::printf("\nRESULT topic_refused\n"); return 4;}
  auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  Counter counter;
  if (role == "pub") {
    DataWriterQos wq = DATAWRITER_QOS_DEFAULT;
    wq.reliability().kind = RELIABLE_RELIABILITY_QOS;
    DataWriter * w = part->create_publisher(PUBLISHER_QOS_DEFAULT)->create_datawriter(topic, wq);
    if (!w) {std::printf("\nRESULT writer_refused\n"); return 5;}
    int sent = 0, matched = 0;
    Str msg;
    while (std::chrono::steady_clock::now() < end) {
      msg.data = "hello " + std::to_string(sent++);
      w->write(&msg);
      PublicationMatchedStatus st;
      w->get_publication_matched_status(st);
      matched = std::max(matched, st.current_count);
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    std::printf("\nRESULT sent %d matched %d\n", sent, matched);
  } else {
    DataReaderQos rq = DATAREADER_QOS_DEFAULT;
    rq.reliability().kind = RELIABLE_RELIABILITY_QOS;
    DataReader * r = part->create_subscriber(SUBSCRIBER_QOS_DEFAULT)->create_datareader(
      topic, rq, &counter);
    if (!r) {std::printf("\nRESULT reader_refused\n"); return 6;}
    std::printf("\nREADY\n");
    std::fflush(stdout);
    while (std::chrono::steady_clock::now() < end) {
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    std::printf("\nRESULT heard %d\n", counter.n.load());
  }
  std::fflush(stdout);
  part->delete_contained_entities();
  factory->delete_participant(part);
  return 0;
}
'''


def secure_fastdds_prefix() -> Path | None:
    """A Fast DDS 2.x install prefix with HAVE_SECURITY 1 (LB_SECURE_FASTDDS, else /usr)."""
    for prefix in filter(None, [os.environ.get('LB_SECURE_FASTDDS'), '/usr']):
        for config in Path(prefix, 'include').glob('**/fastrtps/config.h'):
            if re.search(r'#define HAVE_SECURITY 1', config.read_text()):
                return Path(prefix)
    return None


@pytest.fixture(scope='module')
def secdemo(tmp_path_factory) -> tuple[Path, Path]:
    """(binary, library dir) of SECDEMO built against a security-enabled Fast DDS 2.x."""
    prefix = secure_fastdds_prefix()
    if prefix is None:
        pytest.skip('no Fast DDS 2.x with security (apt-get install libfastrtps-dev, or set '
                    'LB_SECURE_FASTDDS to a prefix: see docs/security.md)')
    if shutil.which('g++') is None:
        pytest.skip('no g++')
    libdir = next((d for d in (prefix / 'lib' / 'x86_64-linux-gnu', prefix / 'lib')
                   if (d / 'libfastrtps.so').exists()), None)
    if libdir is None:
        pytest.skip(f'{prefix}: no libfastrtps.so')
    tag = hashlib.sha256((SECDEMO + str(prefix)).encode()).hexdigest()[:12]
    out = tmp_path_factory.getbasetemp() / f'secdemo_{tag}'
    src = out.with_suffix('.cpp')
    src.write_text(SECDEMO)
    includes = sorted({str(c.parent.parent) for c in
                       (prefix / 'include').glob('**/fastrtps/config.h')} |
                      {str(prefix / 'include')})
    cmd = ['g++', '-std=c++17', '-O1', '-o', str(out), str(src),
           *[f'-I{i}' for i in includes], f'-L{libdir}', f'-Wl,-rpath-link,{libdir}',
           '-lfastrtps', '-lfastcdr', '-lpthread']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=80)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, libdir


def last_result(out: str) -> str:
    found = re.findall(r'^RESULT .*$', out, re.M)
    return found[-1] if found else f'RESULT none: {out[-500:]!r}'


def run_fastdds(secdemo, ros_env, *, pub: str | None, sub: str | None,
                topic: str = 'rt/lb/demo/chatter', seconds: float = 3.0) -> dict[str, str]:
    """Run the talker and/or listener (enclave directories or '-'); their RESULT lines."""
    binary, libdir = secdemo
    env = dict(plain_env(ros_env), LD_LIBRARY_PATH=str(libdir))
    domain = ros_env['ROS_DOMAIN_ID']
    results: dict[str, str] = {}
    listener = None
    try:
        if sub is not None:
            listener = subprocess.Popen([str(binary), 'sub', domain, sub, topic,
                                         str(seconds + 1.5)], env=env, text=True,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            for line in listener.stdout:  # Fast DDS logs to stdout as well
                if line.strip() == 'READY' or line.startswith('RESULT'):
                    results['sub'] = line.strip()
                    break
            if results.get('sub') != 'READY':
                listener.communicate(timeout=30)
                results.setdefault('sub', f'RESULT none: exit {listener.returncode}')
                return results
        if pub is not None:
            talker = subprocess.run([str(binary), 'pub', domain, pub, topic, str(seconds)],
                                    env=env, capture_output=True, text=True,
                                    timeout=seconds + 30)
            results['pub'] = last_result(talker.stdout)
        if listener is not None:
            out, _ = listener.communicate(timeout=seconds + 30)
            results['sub'] = last_result(out)
    finally:
        if listener is not None and listener.poll() is None:
            listener.kill()
            listener.communicate()
    return results


def counts(result: str) -> list[int]:
    return [int(x) for x in re.findall(r'\d+', result)]


@pytest.mark.ros
def test_fastdds_secured_pair_communicates(secdemo, keystores, ros_env):
    agent = str(keystores['lb'] / 'enclaves' / 'lb' / 'agent')
    got = run_fastdds(secdemo, ros_env, pub=agent, sub=agent)
    sent, matched = counts(got['pub'])
    (heard,) = counts(got['sub'])
    assert matched == 1 and heard > 0.5 * sent, got


@pytest.mark.ros
@pytest.mark.parametrize('eavesdropper', ['unsecured', 'other_ca'])
def test_fastdds_outsider_hears_nothing(secdemo, keystores, ros_env, eavesdropper):
    agent = str(keystores['lb'] / 'enclaves' / 'lb' / 'agent')
    sub = '-' if eavesdropper == 'unsecured' else str(
        keystores['other'] / 'enclaves' / 'lb' / 'agent')
    got = run_fastdds(secdemo, ros_env, pub=agent, sub=sub)
    sent, matched = counts(got['pub'])
    assert sent > 0 and matched == 0 and got['sub'] == 'RESULT heard 0', got


@pytest.mark.ros
def test_fastdds_agent_enclave_cannot_speak_as_another_agent(secdemo, keystores, ros_env):
    agent_0 = str(keystores['lb'] / 'enclaves' / 'lb' / 'agent_0')
    listener = str(keystores['lb'] / 'enclaves' / 'lb' / 'agent')
    own = run_fastdds(secdemo, ros_env, pub=agent_0, sub=listener, topic='rt/lb/agent_0/load',
                      seconds=2.0)
    assert counts(own['pub'])[1] == 1 and counts(own['sub'])[0] > 0, own
    t0 = time.monotonic()
    forged = run_fastdds(secdemo, ros_env, pub=agent_0, sub=None, topic='rt/lb/agent_1/load')
    assert forged['pub'] == 'RESULT writer_refused' and time.monotonic() - t0 < 20
    inbox = run_fastdds(secdemo, ros_env, pub=None, sub=agent_0, topic='rt/lb/agent_1/transfer')
    assert inbox['sub'] == 'RESULT reader_refused'

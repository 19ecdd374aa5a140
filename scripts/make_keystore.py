#!/usr/bin/env python3
"""Make an SROS2-layout DDS Security keystore for lb_consensus, with the openssl CLI only.

On a full ROS 2 install ``ros2 security create_keystore`` / ``create_enclave`` do the same;
sros2 is not on PyPI, so this script makes the same files from the standard library and
``openssl`` (1.1 or 3.x):

    keystore/public/{ca.cert.pem, identity_ca.cert.pem, permissions_ca.cert.pem}
    keystore/private/ca.key.pem
    keystore/enclaves/{governance.xml, governance.p7s}
    keystore/enclaves/<enclave>/{cert.pem, key.pem, governance.p7s, identity_ca.cert.pem,
                                 permissions_ca.cert.pem, permissions.xml, permissions.p7s}

One self-signed CA (prime256v1 / ECDSA-SHA256, like sros2) is both the identity CA and the
permissions CA; the governance and each permissions document are S/MIME-signed by it.
Files are copies, not symlinks, so an enclave directory can be copied to another host as is.

Usage:
    make_keystore.py KEYSTORE [--enclave /lb/agent ...] [--agent ID [--neighbors 1,2]]
                     [--protection encrypt|sros2|sign] [--domains MIN-MAX] [--days N]

The keystore (CA and governance) is made if it does not exist; each ``--enclave`` is added
(an existing enclave is made again). Permissions: by default an enclave may publish and
subscribe ``rt/lb/*``, ``rq/*``, ``rr/*``, ``rt/rosout``, ``rt/parameter_events``,
``rt/diagnostics`` and
``ros_discovery_info`` (the rmw's graph topic). With ``--agent ID`` the enclave is one
agent's: it may publish only its own ``lb/agent_ID/{load,delay,completed}`` (and, for
real jobs, ``{submitted,started,requeued}`` and ``lb/results``) and the
transfer/ack/request topics of other agents, and subscribe its own inboxes (and its
worker's ExecuteJob feedback and status) and every load topic, so DDS access control
itself stops it from speaking as another agent. With
``--neighbors`` as well (its E_max neighbours, in and out), it may write only their inboxes
and read only their loads.
Then run a node with:
    ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE=KEYSTORE \\
    <node> --ros-args --enclave /lb/agent
"""

from __future__ import annotations

import argparse
from datetime import datetime, timedelta, timezone
from pathlib import Path
import secrets
import shutil
import subprocess
import sys
import tempfile
from xml.sax.saxutils import escape

CA_NAME = 'lb_consensus keystore CA'
CURVE = 'prime256v1'

# topics every ROS node of the system uses besides its own (rclpy creates them per node)
ROS_COMMON = ['rt/rosout', 'rt/parameter_events', 'rt/diagnostics', 'rq/*', 'rr/*',
              'ros_discovery_info']


class KeystoreError(Exception):
    pass


def _openssl(*args: str, stdin: bytes | None = None) -> bytes:
    exe = shutil.which('openssl')
    if exe is None:
        raise KeystoreError('openssl not found on PATH (apt-get install openssl)')
    proc = subprocess.run([exe, *args], input=stdin, capture_output=True, timeout=60)
    if proc.returncode != 0:
        raise KeystoreError(f'openssl {args[0]} failed: {proc.stderr.decode().strip()}')
    return proc.stdout


def _new_key(path: Path) -> None:
    _openssl('genpkey', '-algorithm', 'EC', '-pkeyopt', f'ec_paramgen_curve:{CURVE}',
             '-out', str(path))
    path.chmod(0o600)


def _subject_config(common_name: str, extensions: str) -> str:
    # a config file, not -subj: an enclave name like /lb/agent holds the separator of -subj
    return ('[req]\nprompt = no\ndistinguished_name = dn\n'
            f'[dn]\nCN = {common_name}\n[ext]\n{extensions}\n')


def _make_ca(ks: Path, days: int) -> None:
    key = ks / 'private' / 'ca.key.pem'
    cert = ks / 'public' / 'ca.cert.pem'
    _new_key(key)
    with tempfile.NamedTemporaryFile('w', suffix='.cnf') as cnf:
        cnf.write(_subject_config(CA_NAME, 'basicConstraints = critical, CA:true\n'
                                  'keyUsage = critical, keyCertSign, cRLSign, digitalSignature\n'
                                  'subjectKeyIdentifier = hash'))
        cnf.flush()
        _openssl('req', '-new', '-x509', '-config', cnf.name, '-extensions', 'ext',
                 '-key', str(key), '-sha256', '-days', str(days),
                 '-set_serial', str(secrets.randbits(63)), '-out', str(cert))
    for name in ('identity_ca.cert.pem', 'permissions_ca.cert.pem'):
        shutil.copyfile(cert, ks / 'public' / name)


def _sign(ks: Path, src: Path, dst: Path) -> None:
    """S/MIME (cleartext, text/plain) signature by the permissions CA, as sros2 makes it."""
    _openssl('smime', '-sign', '-text', '-md', 'sha256', '-in', str(src), '-out', str(dst),
             '-signer', str(ks / 'public' / 'permissions_ca.cert.pem'),
             '-inkey', str(ks / 'private' / 'ca.key.pem'))


def _schema(kind: str) -> str:
    return ('xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"\n     '
            'xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/'
            f'omg_shared_ca_{kind}.xsd"')


# governance choices: (rtps, discovery + liveliness, metadata, data) protection kinds
PROTECTION = {
    # everything encrypted: whole RTPS messages, discovery, submessages and payloads
    'encrypt': ('ENCRYPT', 'ENCRYPT', 'ENCRYPT', 'ENCRYPT'),
    # sros2's default governance: RTPS messages signed, the rest encrypted
    'sros2': ('SIGN', 'ENCRYPT', 'ENCRYPT', 'ENCRYPT'),
    # authenticated and tamper-evident, readable on the wire: every submessage (with its
    # payload) is signed; data_protection_kind stays NONE because Fast DDS 2.9.1 fails to
    # decode SIGN-protected payloads ("Error decoding encoded payload"), tried here
    'sign': ('SIGN', 'SIGN', 'SIGN', 'NONE'),
}


def governance_xml(protection: str, domains: tuple[int, int]) -> str:
    rtps, disc, meta, data = PROTECTION[protection]
    lo, hi = domains
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<dds {_schema('governance')}>
  <domain_access_rules>
    <domain_rule>
      <domains><id_range><min>{lo}</min><max>{hi}</max></id_range></domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>{disc}</discovery_protection_kind>
      <liveliness_protection_kind>{disc}</liveliness_protection_kind>
      <rtps_protection_kind>{rtps}</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>{meta}</metadata_protection_kind>
          <data_protection_kind>{data}</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"""


def topic_rules(agent: int | None, neighbors: list[int] | None = None
                ) -> tuple[list[str], list[str]]:
    """(publish, subscribe) DDS topic expressions of an enclave (``rt/`` = a ROS topic)."""
    if agent is None:
        both = ['rt/lb/*', *ROS_COMMON]
        return both, both
    own = f'rt/lb/agent_{agent}'
    others = ['rt/lb/agent_*'] if neighbors is None else [f'rt/lb/agent_{j}'
                                                          for j in sorted(set(neighbors))]
    publish = [f'{own}/load', f'{own}/delay', f'{own}/completed', f'{own}/submitted',
               f'{own}/started', f'{own}/requeued', 'rt/lb/results',
               *[f'{o}/{box}' for o in others for box in ('transfer', 'transfer_ack',
                                                           'request')],
               'rt/lb/arrival_ack', 'rt/lb/parameters', *ROS_COMMON]
    subscribe = [*[f'{o}/load' for o in others], f'{own}/transfer', f'{own}/transfer_ack',
                 f'{own}/request', f'{own}/arrivals', f'{own}/execute/_action/*',
                 'rt/lb/topology', 'rt/lb/control',
                 'rt/lb/tuning', *ROS_COMMON]
    return publish, subscribe


def permissions_xml(enclave: str, agent: int | None, domains: tuple[int, int],
                    days: int, neighbors: list[int] | None = None) -> str:
    now = datetime.now(timezone.utc).replace(microsecond=0, tzinfo=None)
    publish, subscribe = topic_rules(agent, neighbors)

    def block(tag: str, topics: list[str]) -> str:
        inner = ''.join(f'\n            <topic>{escape(t)}</topic>' for t in topics)
        return f'        <{tag}>\n          <topics>{inner}\n          </topics>\n        </{tag}>'

    lo, hi = domains
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<dds {_schema('permissions')}>
  <permissions>
    <grant name="{escape(enclave)}">
      <subject_name>CN={escape(enclave)}</subject_name>
      <validity>
        <not_before>{(now - timedelta(days=1)).isoformat()}</not_before>
        <not_after>{(now + timedelta(days=days)).isoformat()}</not_after>
      </validity>
      <allow_rule>
        <domains><id_range><min>{lo}</min><max>{hi}</max></id_range></domains>
{block('publish', publish)}
{block('subscribe', subscribe)}
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"""


def _check_enclave_name(name: str) -> None:
    parts = name.split('/')
    if not name.startswith('/') or name == '/' or any(
            not p or not (p[0].isalpha() or p[0] == '_') or
            not all(c.isalnum() or c == '_' for c in p) for p in parts[1:]):
        raise KeystoreError(f'enclave {name!r}: expected an absolute name like /lb/agent '
                            '(letters, digits, _)')


def create_keystore(ks: Path, *, protection: str = 'encrypt',
                    domains: tuple[int, int] = (0, 230), days: int = 3650) -> bool:
    """Make the CA and the signed governance in ``ks`` unless there; True if made now."""
    if (ks / 'public' / 'ca.cert.pem').exists():
        return False
    for sub in ('public', 'private', 'enclaves'):
        (ks / sub).mkdir(parents=True, exist_ok=True)
    (ks / 'private').chmod(0o700)
    _make_ca(ks, days)
    gov = ks / 'enclaves' / 'governance.xml'
    gov.write_text(governance_xml(protection, domains))
    _sign(ks, gov, ks / 'enclaves' / 'governance.p7s')
    return True


def create_enclave(ks: Path, enclave: str, *, agent: int | None = None,
                   neighbors: list[int] | None = None, domains: tuple[int, int] = (0, 230),
                   days: int = 3650) -> Path:
    """An identity (key, CA-signed certificate CN=<enclave>) and signed permissions."""
    _check_enclave_name(enclave)
    if not (ks / 'private' / 'ca.key.pem').exists():
        raise KeystoreError(f'{ks}: no keystore (private/ca.key.pem missing)')
    d = ks / 'enclaves' / enclave.lstrip('/')
    d.mkdir(parents=True, exist_ok=True)
    key, cert = d / 'key.pem', d / 'cert.pem'
    _new_key(key)
    with tempfile.TemporaryDirectory() as tmp:
        cnf, csr = Path(tmp) / 'req.cnf', Path(tmp) / 'req.csr'
        cnf.write_text(_subject_config(enclave, 'basicConstraints = critical, CA:false\n'
                                       'keyUsage = critical, digitalSignature, keyAgreement'))
        _openssl('req', '-new', '-config', str(cnf), '-key', str(key), '-out', str(csr))
        _openssl('x509', '-req', '-in', str(csr), '-CA', str(ks / 'public' / 'ca.cert.pem'),
                 '-CAkey', str(ks / 'private' / 'ca.key.pem'), '-sha256', '-days', str(days),
                 '-set_serial', str(secrets.randbits(63)), '-extfile', str(cnf),
                 '-extensions', 'ext', '-out', str(cert))
    for name in ('identity_ca.cert.pem', 'permissions_ca.cert.pem'):
        shutil.copyfile(ks / 'public' / name, d / name)
    shutil.copyfile(ks / 'enclaves' / 'governance.p7s', d / 'governance.p7s')
    perm = d / 'permissions.xml'
    perm.write_text(permissions_xml(enclave, agent, domains, days, neighbors))
    _sign(ks, perm, d / 'permissions.p7s')
    return d


def _domains(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(x) for x in text.split('-'))
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: expected MIN-MAX, e.g. 0-230') from None
    if not 0 <= lo <= hi <= 232:
        raise argparse.ArgumentTypeError(f'{text!r}: expected 0 <= MIN <= MAX <= 232')
    return lo, hi


def _ids(text: str) -> list[int]:
    try:
        ids = [int(x) for x in text.split(',') if x.strip()]
    except ValueError:
        ids = [-1]
    if not ids or min(ids) < 0:
        raise argparse.ArgumentTypeError(f'{text!r}: expected agent ids >= 0, e.g. 1,2,5')
    return ids


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('keystore', type=Path)
    ap.add_argument('--enclave', action='append', default=[],
                    help='enclave to add, e.g. /lb/agent (repeatable)')
    ap.add_argument('--agent', type=int, default=None,
                    help='restrict the enclaves\' permissions to this agent id\'s topics')
    ap.add_argument('--neighbors', type=_ids, default=None,
                    help='with --agent: its E_max neighbours (in and out), e.g. 1,2,5')
    ap.add_argument('--protection', choices=tuple(PROTECTION), default='encrypt',
                    help='governance of a new keystore: encrypt (default, all encrypted), '
                    'sros2 (its default: RTPS signed, the rest encrypted), sign (signed only)')
    ap.add_argument('--domains', type=_domains, default=(0, 230),
                    help='ROS_DOMAIN_ID range allowed, MIN-MAX (default 0-230)')
    ap.add_argument('--days', type=int, default=3650, help='validity of certificates')
    args = ap.parse_args(argv)
    if args.agent is not None and args.agent < 0:
        ap.error('--agent: expected an agent id >= 0')
    if args.neighbors is not None and (args.agent is None or args.agent in args.neighbors):
        ap.error('--neighbors: needs --agent, and the agent is not its own neighbour')
    try:
        for enclave in args.enclave:
            _check_enclave_name(enclave)
        if create_keystore(args.keystore, protection=args.protection, domains=args.domains,
                           days=args.days):
            print(f'keystore {args.keystore} ({args.protection})')
        for enclave in args.enclave:
            d = create_enclave(args.keystore, enclave, agent=args.agent,
                               neighbors=args.neighbors,
                               domains=args.domains, days=args.days)
            print(f'enclave {enclave}: {d}')
    except KeystoreError as err:
        print(f'make_keystore: {err}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())

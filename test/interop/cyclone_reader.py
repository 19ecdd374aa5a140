"""An independent DDS client (Eclipse Cyclone DDS, not Fast DDS, not rclpy, not our code).

Reads the first LoadStamped on a ROS 2 topic by its DDS names only: topic ``rt/<name>``,
type ``lb_consensus_msgs::msg::dds_::LoadStamped_``, and prints it as one JSON line.
Usage: python cyclone_reader.py DOMAIN_ID TOPIC TIMEOUT_S
"""

# no `from __future__ import annotations`: cyclonedds resolves the field types at run time

from dataclasses import asdict, dataclass
import json
import os
import sys
import time

# Loopback only, unicast discovery to the local participants (matches ROS' LOCALHOST range).
os.environ.setdefault('CYCLONEDDS_URI', (
    '<CycloneDDS><Domain><General><Interfaces>'
    '<NetworkInterface address="127.0.0.1" multicast="false"/></Interfaces>'
    '<AllowMulticast>false</AllowMulticast></General>'
    '<Discovery><Peers><Peer address="localhost"/></Peers><ParticipantIndex>auto'
    '</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex></Discovery>'
    '</Domain></CycloneDDS>'))

from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import float64, int32, uint32, uint64  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402


@dataclass
class Time_(IdlStruct, typename='builtin_interfaces::msg::dds_::Time_'):
    sec: int32
    nanosec: uint32


@dataclass
class Header_(IdlStruct, typename='std_msgs::msg::dds_::Header_'):
    stamp: Time_
    frame_id: str


@dataclass
class LoadStamped_(IdlStruct, typename='lb_consensus_msgs::msg::dds_::LoadStamped_'):
    header: Header_
    agent_id: uint32
    tick: uint64
    queue_length: float64
    productivity: float64
    load: float64
    jobs_queued: uint32
    jobs_arrived: uint64
    jobs_completed: uint64
    jobs_sent: uint64
    jobs_received: uint64
    work_completed: float64
    work_sent: float64
    work_received: float64
    transfers_pending: uint32
    work_pending: float64
    step_size: float64
    control: float64


def main() -> int:
    domain, topic, timeout = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    participant = DomainParticipant(domain)
    reader = DataReader(participant, Topic(participant, 'rt/' + topic.lstrip('/'),
                                           LoadStamped_))
    print('READY', flush=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for sample in reader.take(1):
            print(json.dumps(asdict(sample)), flush=True)
            return 0
        time.sleep(0.02)
    print('no sample', file=sys.stderr)
    return 1


if __name__ == '__main__':
    sys.exit(main())

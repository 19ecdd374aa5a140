"""BagRecorder: records every lb_consensus topic into a rosbag2 (MCAP) bag, as raw CDR bytes.

What ``ros2 bag record`` does for this project, which has no ros2cli: it polls the graph every
``discovery_period`` and subscribes to each new topic under ``topics_prefix`` whose type is in
lb_consensus_msgs or std_msgs, writes each message as received (CDR bytes untouched, the
middleware's receive timestamp) and closes the bag on shutdown. Every ``flush_period`` the
pending chunk goes to the file and metadata.yaml is refreshed, so a SIGKILL loses only what
arrived since the last flush; ``lb_consensus.bags.reindex`` makes such a bag readable.

Parameters (read once, at start-up): bag (output directory, must not exist), topics_prefix
(default 'lb/': <namespace>/lb/), discovery_period (s, > 0, default 0.5), flush_period
(s, > 0, default 1.0),
stop_after_run (bool, default true: once the run that lb/control announced is over, it keeps
recording until nothing has arrived for ``quiet_period`` s (default 1.0), at most
``DRAIN_MAX_S`` more, then closes the bag and exits by itself; so a recorder that fell behind
under load still takes everything the writers keep for it).

QoS: the history of LOAD_QOS for the periodic load and delay topics and of CONTROL_QOS
for the others (nodes/qos.py), with a depth of at least MIN_DEPTH; reliable and
transient-local are requested where every publisher offers them (so lb/control, published once
by the launcher, and the latest loads reach a recorder started later), volatile / best effort
otherwise: a request stricter than one publisher's offer would not match it at all. A topic
is subscribed once it has a publisher (whose offered QoS then goes into the bag's metadata).
Executor: SingleThreadedExecutor (measured: 10,000 msg/s over 20 topics, all recorded); each
callback also takes what else is queued on its topic (up to DRAIN_BATCH), so the busiest topic
does not fall behind the others.
"""

from __future__ import annotations

import importlib
import sys
import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from lb_consensus.bags import BagError, BagWriter, INTERFACE_PACKAGE, make_qos
from lb_consensus.nodes import topics
from lb_consensus.nodes.common import declare, ParameterError, ParameterRecord, run_node, \
    stamp_to_ns
from lb_consensus.nodes.qos import CONTROL_QOS, LOAD_QOS, RESULTS_QOS, RUN_CONTROL_QOS

__all__ = ['BagRecorder', 'ParameterError', 'RECORDED_PACKAGES', 'main']

RECORDED_PACKAGES = (INTERFACE_PACKAGE, 'std_msgs')
# The reader queue of each subscription holds a burst while the executor serves the other
# topics (LOAD_QOS keeps 4, which a recorder at 1000s msg/s overruns); depth does not take
# part in QoS matching, so a deeper queue changes nothing for the publishers.
MIN_DEPTH = 1000
_PERIODIC_SUFFIXES = ('/load', '/delay')  # lb/agent_<i>/{load,delay}
DRAIN_MAX_S = 30.0  # after the run, at most this long waiting for the stream to go quiet
DRAIN_BATCH = 200  # messages of one topic taken per callback, beyond the one it was given


def _qos_to_bag(profile: QoSProfile):
    def ns(duration) -> int | None:
        value = duration.nanoseconds
        return None if value >= 2**63 - 1 else value

    return make_qos(history=profile.history.name, depth=profile.depth,
                    reliability=profile.reliability.name, durability=profile.durability.name,
                    deadline_ns=ns(profile.deadline), lifespan_ns=ns(profile.lifespan),
                    liveliness=profile.liveliness.name,
                    lease_ns=ns(profile.liveliness_lease_duration))


def _take_queued(sub, topic: str, write, limit: int | None) -> int:
    """Write what is queued on a raw subscription of ``topic`` (at most ``limit`` messages;
    None: all). ``topic`` is passed in: ``sub.topic_name`` asks rcl each time (hot path)."""
    taken = 0
    while limit is None or taken < limit:
        with sub.handle:
            got = sub.handle.take_message(sub.msg_type, True)
        if got is None:
            break
        write(topic, got[0], got[1].get('received_timestamp') or time.time_ns())
        taken += 1
    return taken


class BagRecorder(Node):
    """Subscribes to every lb topic it discovers and writes the raw messages into one bag."""

    def __init__(self, **kwargs) -> None:
        kwargs.setdefault('node_name', 'bag_recorder')
        super().__init__(**kwargs)
        bag = declare(self, 'bag', '', 'output bag directory (must not exist yet)', str)
        prefix = declare(self, 'topics_prefix', topics.PREFIX, 'record the topics whose name '
                         "starts with this (a relative name is in the node's namespace: lb/ "
                         'records <namespace>/lb/)', str)
        self.discovery_period = declare(self, 'discovery_period', 0.5, 'seconds between two '
                                        'looks at the ROS graph', float, positive=True)
        self.flush_period = declare(self, 'flush_period', 1.0, 'seconds between two flushes '
                                    'of the bag to its file', float, positive=True)
        self.quiet_period = declare(self, 'quiet_period', 1.0, 'after the run: seconds '
                                    'without a message before closing', float, positive=True)
        stop_after_run = declare(self, 'stop_after_run', True, 'close the bag and exit once '
                                 'the announced run is over', bool)
        if not bag:
            raise ParameterError('parameter bag: no output directory given (-p bag:=PATH)')
        if not prefix.strip('/'):
            raise ParameterError(f'parameter topics_prefix: {prefix!r} is not a topic prefix '
                                 'such as /lb/')
        self.topics_prefix = self.resolve_topic_name(prefix.rstrip('/')) + '/'
        try:
            self.writer = BagWriter(bag).open()
        except BagError as err:
            raise ParameterError(f'parameter bag: {err}') from None
        self.bag_path = self.writer.path

        self.ignored: dict[str, str] = {}  # topic -> why it is not recorded
        self._closed = False
        self.get_logger().info(f'recording {self.topics_prefix}* to {self.bag_path}')
        self.parameter_record = ParameterRecord(self)
        self._discover()
        self._discovery_timer = self.create_timer(self.discovery_period, self._discover)
        self._flush_timer = self.create_timer(self.flush_period, self.flush)
        self.run_end_ns: int | None = None  # the last tick's end, from lb/control
        self._last_message_ns = time.monotonic_ns()
        if stop_after_run:
            from lb_consensus_msgs.msg import RunControl
            self.create_subscription(RunControl, topics.CONTROL_TOPIC, self._on_control,
                                     RUN_CONTROL_QOS)

    def _on_control(self, msg) -> None:
        if self.run_end_ns is None and msg.ticks:
            # the agents' grace period (3 ticks + 0.5 s) after the last tick
            self.run_end_ns = stamp_to_ns(msg.start_time) + int(
                (msg.ticks + 3) * msg.tick_period * 1e9 + 0.5e9)

    @property
    def done(self) -> bool:
        """The announced run is over and the stream has been quiet (or drained too long)."""
        if self.run_end_ns is None:
            return False
        over = self.get_clock().now().nanoseconds - self.run_end_ns
        quiet = time.monotonic_ns() - self._last_message_ns
        return over > 0 and (quiet > self.quiet_period * 1e9 or over > DRAIN_MAX_S * 1e9)

    # -- discovery --------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per topic."""
        return self.writer.counts

    @property
    def recorded_topics(self) -> dict[str, str]:
        """Topic -> type of every topic subscribed so far."""
        return self.writer.topics

    def _discover(self) -> None:
        if self._closed:
            return
        for topic, types in self.get_topic_names_and_types():
            if (not topic.startswith(self.topics_prefix) or self.writer.has_topic(topic)
                    or topic in self.ignored or '/_action/' in topic):
                continue  # (an action's hidden topics: the workers' ExecuteJob, not recorded)
            why = self._subscribe(topic, types)
            if why:  # a permanent reason: say it once
                self.ignored[topic] = why
                self.get_logger().warning(f'not recording {topic}: {why}')

    def _subscribe(self, topic: str, types: list[str]) -> str | None:
        """Subscribe to ``topic``; return '' if done, why not, or None to try again later."""
        if len(types) != 1:
            return f'several types {types}'
        msgtype = types[0]
        package, _, name = msgtype.partition('/msg/')
        if package not in RECORDED_PACKAGES or not name:
            return f'type {msgtype} is not in {", ".join(RECORDED_PACKAGES)}'
        try:
            msg_class = getattr(importlib.import_module(f'{package}.msg'), name)
        except (ImportError, AttributeError) as err:
            return f'type {msgtype} cannot be imported: {err}'
        offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
        if not offered:
            return None  # only subscribers so far: look again once a publisher says its QoS
        qos = self._qos_for(topic, offered)
        try:
            self.writer.add_topic(topic, msgtype, qos=[_qos_to_bag(p) for p in offered])
        except BagError as err:
            return str(err)
        write = self.writer.write
        sub: list = []

        def on_message(data: bytes, info: dict, topic: str = topic) -> None:
            # Hot path: no deserialization; the middleware's receive stamp, else now.
            if self._closed:
                return
            write(topic, data, info.get('received_timestamp') or time.time_ns())
            # The executor takes one message per ready subscription per wait: a topic busier
            # than the wait rate (lb/arrival_ack under load) would fall behind until its
            # reader queue overflows. Take what else is queued on this topic now.
            _take_queued(sub[0], topic, write, DRAIN_BATCH)
            self._last_message_ns = time.monotonic_ns()

        # rclpy passes the MessageInfo to a callback that takes two arguments (Subscription
        # inspects its signature); its annotation only names the one-argument form
        sub.append(self.create_subscription(msg_class, topic, on_message,  # type: ignore[arg-type]
                                            qos, raw=True))
        self.get_logger().info(f'recording {topic} [{msgtype}]')
        return ''

    @staticmethod
    def _qos_for(topic: str, offered: list[QoSProfile]) -> QoSProfile:
        """The project's profile for ``topic``, adapted so that it matches every publisher."""
        base = (LOAD_QOS if topic.endswith(_PERIODIC_SUFFIXES) else
                RESULTS_QOS if topic.endswith(topics.RESULTS_TOPIC) else CONTROL_QOS)
        durability = (DurabilityPolicy.TRANSIENT_LOCAL
                      if offered and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                         for p in offered)
                      else DurabilityPolicy.VOLATILE)
        reliability = (ReliabilityPolicy.BEST_EFFORT
                       if any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
                       else ReliabilityPolicy.RELIABLE)
        return QoSProfile(history=base.history, depth=max(base.depth, MIN_DEPTH),
                          reliability=reliability, durability=durability)

    # -- bag --------------------------------------------------------------------------------

    def flush(self) -> None:
        """Write what was recorded so far to the file (bounds what a kill can lose)."""
        if not self._closed:
            self.writer.flush()

    def _drain(self) -> None:
        """Record what the subscriptions hold but no callback has taken yet (at close)."""
        for sub in list(self.subscriptions):
            if not sub.raw or not self.writer.has_topic(sub.topic_name):
                continue
            try:
                _take_queued(sub, sub.topic_name, self.writer.write, None)
            except Exception:  # noqa: BLE001 - the context is gone (Ctrl-C): nothing to take
                continue

    def close(self) -> dict[str, int]:
        """Close the bag (summary, footer, metadata.yaml) and print where it is; idempotent.

        What reached the subscriptions but not yet a callback (the recorder is stopped with
        SIGINT while it is behind) is recorded first."""
        if self._closed:
            return self.counts
        self._drain()
        self._closed = True
        self.writer.close()
        counts = self.counts
        self.get_logger().info(
            f'wrote {sum(counts.values())} messages on {len(counts)} topics to {self.bag_path}'
            + ''.join(f'\n  {topic}: {n}' for topic, n in sorted(counts.items())))
        return counts

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    # run_node spins a SingleThreadedExecutor: rclpy 7.1.6's EventsExecutor ignores SIGINT
    # and SIGTERM (measured: the process had to be killed), and the bag must be closed
    # the bag is closed first: the exit watchdog of run_node must not cut its summary short
    return run_node('bag_recorder', BagRecorder, done=lambda node: node.done,
                    at_exit=lambda node: node.close(), args=args)


if __name__ == '__main__':
    sys.exit(main())

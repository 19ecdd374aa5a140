"""QoS profiles of lb_consensus, named once and passed to every publisher and subscription."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['LOAD_QOS', 'CONTROL_QOS']

# Loads are periodic state: the newest few matter. Reliable so that a recorder and an
# analysis see every tick on a healthy link; a best-effort reader still matches.
LOAD_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# Jobs, acknowledgements, arrivals and topology: nothing may be dropped by the middleware
# queue under bursts; exactly-once is still enforced by the application (ids and acks).
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

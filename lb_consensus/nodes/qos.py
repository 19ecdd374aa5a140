"""QoS profiles of lb_consensus, named once and passed to every publisher and subscription."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['LOAD_QOS', 'CONTROL_QOS', 'RESULTS_QOS', 'RUN_CONTROL_QOS', 'TUNING_QOS',
           'PARAMETERS_QOS', 'DIAGNOSTICS_QOS', 'RESULTS_DEPTH']

# Loads are periodic state: the newest few matter. Reliable so that a recorder and an
# analysis see every tick on a healthy link; a best-effort reader still matches. Transient
# local so that a subscription made when a random link opens gets the latest load at once.
LOAD_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=4,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# Jobs, acknowledgements, arrivals and topology: nothing may be dropped by the middleware
# queue under bursts; exactly-once is still enforced by the application (ids and acks).
# Transient local: a reader that matches a writer late (the recorder, when an agent was
# restarted and its writers are new) still gets what was sent; receivers drop duplicates.
CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# Job results (lb/results): as CONTROL_QOS, with room for a burst. An agent publishes a
# tick's results at once after its commit (hundreds in one tick with many short jobs, or
# after a stall); a keep-last writer of depth 200 then overwrites results a slow reader (a
# Python lb-submit) has not acknowledged yet, and the client never hears of those jobs.
# 10000 results (~3 MB) per writer; a late joiner gets that many old ones (and skips them).
RESULTS_DEPTH = 10_000
RESULTS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=RESULTS_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# The launcher's RunControl: one message per run that late joiners (agents, recorder) get.
RUN_CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# Run-wide changes (RunTuning): every one of a run kept for late joiners (a restarted agent
# applies them in order; it ignores the sequence numbers it has applied already).
TUNING_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# The parameters in effect (NodeParameters): the newest of each process, for the recorder.
PARAMETERS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# /diagnostics as diagnostic_updater publishes it (the default profile: reliable, volatile),
# so rqt_robot_monitor, the diagnostic_aggregator and a plain subscriber all match.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

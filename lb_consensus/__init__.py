"""lb_consensus: networked load balancing by approximate consensus over ROS 2.

The layers, each a subpackage: ``core`` (scenario, protocol, topology, workload, jobs,
simulator, theory, the agent's logic and its journal: numpy and scipy, no rclpy),
``nodes`` (the ROS 2 nodes, their topics, QoS and the launch plan), ``analysis`` (a
recorded run against the theory, the job ledger, the report) and ``cli`` (the console
scripts). ``bags`` (rosbag2 files) is shared by the recorder and the analysis.
"""

from __future__ import annotations

__version__ = '0.1.0'

__all__ = ['__version__']

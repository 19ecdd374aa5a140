"""lb_consensus: networked load balancing by approximate consensus over ROS 2.

The pure core (protocol, theory, simulator) imports numpy only; the ROS 2 nodes live in
``lb_consensus.nodes`` and are the only modules that import rclpy.
"""

from __future__ import annotations

__version__ = '0.1.0'

__all__ = ['__version__']

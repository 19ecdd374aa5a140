"""A plain rclpy subscriber of /diagnostics that is not part of lb_consensus (imports
nothing of it): what any ROS 2 diagnostics tool sees of a run.

Listens for SECONDS after the first status and prints one JSON line: per hardware_id the
number of statuses, their rate (Hz, from the arrays' header stamps) and the levels seen.
Usage: python diagnostics_listener.py SECONDS [TIMEOUT_S]
"""

from __future__ import annotations

import json
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node


def main() -> int:
    seconds = float(sys.argv[1])
    timeout = float(sys.argv[2]) if len(sys.argv) > 2 else 120.0
    rclpy.init()
    node = Node('plain_diagnostics_listener')
    got: dict[str, list[tuple[float, int, str]]] = {}

    def on_array(msg: DiagnosticArray) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        for s in msg.status:
            got.setdefault(s.hardware_id, []).append((stamp, s.level[0], s.message))

    node.create_subscription(DiagnosticArray, '/diagnostics', on_array, 10)
    end = time.monotonic() + timeout
    first = None
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        if got and first is None:
            first = time.monotonic()
            end = first + seconds
    out = {}
    for hw, items in sorted(got.items()):
        stamps = sorted({t for t, _, _ in items})
        span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
        out[hw] = {'statuses': len(items),
                   'rate_hz': round((len(stamps) - 1) / span, 3) if span else None,
                   'levels': sorted({lvl for _, lvl, _ in items}),
                   'last_message': items[-1][2]}
    print(json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0 if got else 1


if __name__ == '__main__':
    sys.exit(main())

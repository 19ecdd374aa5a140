"""The rclpy session of a command-line tool that talks to DDS itself (lb-top, lb-submit):
its own Context, one node in the run's namespace, an executor, and a spin that turns Ctrl-C
into a KeyboardInterrupt wherever the signal lands."""

from __future__ import annotations

import os
import time
from typing import Callable

__all__ = ['RosSession']


class RosSession:
    """``context``, ``node`` (``<prefix>_<pid>`` in ``ns``), ``executor``, ``domain``."""

    def __init__(self, prefix: str, ns: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.context = Context()
        rclpy.init(context=self.context)
        try:
            self.node = Node(f'{prefix}_{os.getpid()}', namespace=ns or None,
                             context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            rclpy.try_shutdown(context=self.context)
            raise
        self.domain = self.context.get_domain_id()

    def spin_until(self, deadline: float, stop: Callable[[], bool]) -> bool:
        """Take what arrives until ``stop()`` (True) or the monotonic ``deadline`` (False).
        Ctrl-C is a KeyboardInterrupt also when rclpy's signal handler took the SIGINT and
        shut the context down instead (which one runs depends on where the signal lands)."""
        from rclpy.executors import ExternalShutdownException

        while not stop():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if not self.context.ok():
                raise KeyboardInterrupt
            try:
                self.executor.spin_once(timeout_sec=min(0.05, left))
            except ExternalShutdownException:
                raise KeyboardInterrupt from None
        return True

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

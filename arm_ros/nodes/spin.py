"""main() of the long-running nodes: DDS profile -> init -> construct -> spin -> destroy -> shutdown.

A node that cannot start (a model that does not load, a bad parameter) says so in one line on
stderr and exits with status 1, instead of a traceback.
"""
from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from arm_ros.errors import ArmError
from arm_ros.ros_env import configure_dds


def spin_node(make: Callable[[], Node], name: str, args: list[str] | None = None) -> None:
    configure_dds()
    rclpy.init(args=args)
    try:
        node = make()
    except (ArmError, OSError, ValueError) as exc:
        print(f"{name}: cannot start: {exc}", file=sys.stderr)
        rclpy.shutdown()
        sys.exit(1)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()

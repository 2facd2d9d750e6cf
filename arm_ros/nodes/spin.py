"""main() of the long-running nodes: DDS profile -> init -> construct -> spin -> destroy -> shutdown.

A node that cannot start (a model that does not load, a bad parameter) says so in one line on
stderr and exits with status 1, instead of a traceback; `-h` or `--help` prints the node's usage.
SIGINT and SIGTERM stop the spin loop cleanly: the loop waits at most 0.1 s at a time so Python's
signal handlers always get to run, and the DDS participant is torn down properly (a killed
participant can leave shared-memory segments behind that disturb the next ones on the host).
"""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from arm_ros.core.errors import ArmError
from arm_ros.nodes.ros_env import configure_dds


def spin_node(make: Callable[[], Node], name: str, args: list[str] | None = None, usage: str | None = None) -> None:
    if usage and {"-h", "--help"} & set(remove_ros_args(sys.argv if args is None else args)[1:]):
        print(usage)
        return
    configure_dds()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = make()
    except (ArmError, OSError, ValueError, ParameterException) as exc:
        print(f"{name}: cannot start: {exc}", file=sys.stderr)
        rclpy.shutdown()
        sys.exit(1)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()

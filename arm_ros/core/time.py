"""Time in nanoseconds, as ROS stamps and bag log times carry it, and the sampling defaults in seconds."""
from __future__ import annotations

import math

NS = 1_000_000_000
DEFAULT_LATENCY_S = 0.05  # a live node evaluates tick t at t + this (see core.sampling)


def seconds(t_ns: int) -> str:
    """A time for messages: `12.345 s`."""
    return f"{t_ns / NS:.3f} s"


def max_age_ns(max_age_s: float) -> int:
    if not math.isfinite(max_age_s) or max_age_s <= 0:
        raise ValueError(f"max_age_s must be a positive number of seconds, got {max_age_s}")
    return round(max_age_s * NS)


def stamp_ns(stamp: object) -> int:
    """A builtin_interfaces/Time (rclpy or rosbags object: same fields) in nanoseconds."""
    return int(stamp.sec) * NS + int(stamp.nanosec)

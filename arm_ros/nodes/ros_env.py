"""DDS environment for arm_ros processes: the Fast DDS profile with a large shared-memory segment.

Called by every node's main() before rclpy.init(); a profile the user set already is kept.
"""
from __future__ import annotations

import os

from arm_ros.core.resources import fastdds_profile


def configure_dds() -> None:
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds_profile()))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

"""The shipped Fast DDS profile: best-effort 640x480 images must not be dropped.

With Fast DDS's default 512 KB shared-memory segment this loses most frames (measured here:
23 of 90 delivered); with config/fastdds_shm.xml all arrive.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image

from arm_ros.core.resources import fastdds_profile

pytestmark = pytest.mark.ros


def test_profile_is_used_by_default():
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(fastdds_profile())


def test_best_effort_images_arrive(rclpy_context):
    node = rclpy_context.create_node("test_image_sub")
    got: set[int] = set()
    node.create_subscription(Image, "/test/image", lambda m: got.add(m.header.stamp.sec), qos_profile_sensor_data)
    helper = Path(__file__).parents[1] / "helpers" / "pub_images.py"
    proc = subprocess.Popen([sys.executable, str(helper), "90", "/test/image"])
    deadline = time.monotonic() + 60
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            rclpy_context.spin_once(node, timeout_sec=0.05)
        for _ in range(20):  # drain what is still queued
            rclpy_context.spin_once(node, timeout_sec=0.05)
    finally:
        proc.kill() if proc.poll() is None else None
        node.destroy_node()
    assert proc.returncode == 0
    assert len(got) >= 85, f"only {len(got)} of 90 frames arrived"

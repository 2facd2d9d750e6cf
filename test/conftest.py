"""Shared fixtures. DDS isolation: one ROS domain per test session, discovery on localhost only."""
from __future__ import annotations

import os

# Set before any rclpy import so every node and subprocess of this session shares one private domain.
os.environ["ROS_DOMAIN_ID"] = str(10 + os.getpid() % 90)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import pytest  # noqa: E402

from arm_ros.presets import load_preset  # noqa: E402
from arm_ros.ros_env import configure_dds  # noqa: E402

configure_dds()


@pytest.fixture(scope="session")
def trossen():
    return load_preset("trossen_aloha")


@pytest.fixture(scope="session")
def agilex():
    return load_preset("agilex")

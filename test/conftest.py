"""Shared fixtures. DDS isolation: one ROS domain per test session, discovery on localhost only."""
from __future__ import annotations

import fcntl
import os
import tempfile


def _claim_domain() -> int:
    """A ROS domain no other test session on this machine holds: an flock per domain id, kept for the
    session's life (released by the OS when it ends), so concurrent sessions never hear each other."""
    lock_dir = os.path.join(tempfile.gettempdir(), "arm_ros_test_domains")
    os.makedirs(lock_dir, exist_ok=True)
    for offset in range(90):
        domain = 10 + (os.getpid() + offset) % 90
        handle = open(os.path.join(lock_dir, f"{domain}.lock"), "w")  # noqa: SIM115 - held until exit
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        _claim_domain.handle = handle
        return domain
    raise RuntimeError(f"all ROS domains 10-99 are held by other test sessions ({lock_dir})")


# Set before any rclpy import so every node and subprocess of this session shares one private domain.
os.environ["ROS_DOMAIN_ID"] = str(_claim_domain())
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import pytest  # noqa: E402

from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.nodes.ros_env import configure_dds  # noqa: E402

configure_dds()


@pytest.fixture(scope="session")
def trossen():
    return load_preset("trossen_aloha")


@pytest.fixture(scope="session")
def agilex():
    return load_preset("agilex")


@pytest.fixture(scope="session")
def rclpy_context():
    """rclpy initialised once for the session, in the session's private DDS domain."""
    import rclpy

    rclpy.init()
    yield rclpy
    rclpy.shutdown()


def spin_until(node, predicate, timeout_s: float = 15.0) -> bool:
    """Spin `node` until predicate() holds or the timeout passes; discovery takes 0.5-3 s here."""
    import time

    import rclpy

    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
    return True

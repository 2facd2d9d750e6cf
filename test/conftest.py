"""Shared fixtures. DDS isolation: one ROS domain per test session, discovery on localhost only."""
from __future__ import annotations

import os

from arm_ros.testing.dds import claim_domain

# Set before any rclpy import so every node and subprocess of this session shares one private domain,
# held (by lock file) for the session's life: concurrent sessions never hear each other.
os.environ["ROS_DOMAIN_ID"] = str(claim_domain())
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# `make test` runs two pytest-xdist workers, one per core: each keeps to one torch thread (and the processes it
# starts inherit that), since two workers of two threads on two cores run torch 4-20x slower.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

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


def pytest_report_header(config) -> str:  # noqa: ANN001 - pytest's Config
    """The CPU class the CPU-dependent expectations follow (core.cpu; ONEDNN_MAX_CPU_ISA caps it)."""
    from arm_ros.core.cpu import cpu_class, cpu_info

    name, flags = cpu_info()
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA")
    return f"cpu: {name}, class {cpu_class(flags)}" + (f" (ONEDNN_MAX_CPU_ISA={cap})" if cap else "")


def pytest_collection_modifyitems(config, items) -> None:  # noqa: ANN001 - pytest's hook arguments
    """A test that starts rclpy must carry the `ros` marker, so the fast subset (-m "not ros ...") never
    waits on DDS discovery; a test that forgets it fails collection instead of slowing the subset."""
    unmarked = [item.nodeid for item in items if "rclpy_context" in getattr(item, "fixturenames", ())
                and item.get_closest_marker("ros") is None]
    if unmarked:
        raise pytest.UsageError("tests using rclpy_context without @pytest.mark.ros: " + ", ".join(unmarked))

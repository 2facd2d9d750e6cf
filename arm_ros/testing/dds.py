"""A private ROS domain for a test session or a benchmark run, so concurrent runs on one machine never
hear each other's topics."""
from __future__ import annotations

import fcntl
import os
import tempfile

_held = []  # lock files kept open for the process's life


def claim_domain() -> int:
    """A ROS domain id (10-99) no other process on this machine holds: an flock per domain id, kept
    until this process ends (the OS releases it then, however the process ends)."""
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
        _held.append(handle)
        return domain
    raise RuntimeError(f"all ROS domains 10-99 are held by other processes ({lock_dir})")

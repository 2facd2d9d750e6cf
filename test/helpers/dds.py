"""DDS helpers for the tests that run rclpy nodes (imported as `helpers.dds`; conftest.py is not a module
to import from: a second conftest.py in a test folder takes its name)."""
from __future__ import annotations

import time


def spin_until(node, predicate, timeout_s: float = 15.0) -> bool:
    """Spin `node` until predicate() holds or the timeout passes; discovery takes 0.5-3 s here."""
    import rclpy

    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
    return True

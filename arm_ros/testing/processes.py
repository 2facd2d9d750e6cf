"""Stopping a node or worker process the way a launch system does: SIGTERM first, so the process
finishes the callback it is in (a monitor's log is written there) and exits on its own, SIGKILL only
if it has not within `timeout` s."""
from __future__ import annotations

import subprocess


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGTERM, then SIGKILL after `timeout` s; the exit code (negative: the signal that ended it)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode

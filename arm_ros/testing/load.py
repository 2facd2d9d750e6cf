"""A CPU hog for tests and benchmarks: another process keeping one core busy, as camera drivers, the
teleop stack and a recorder do on a robot PC; and a process's resident memory, which they report."""
from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_BUSY_LOOP = """
import os, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pass
"""


@contextmanager
def cpu_hog(bound_s: float = 600.0) -> Iterator[subprocess.Popen]:
    """One core (the lowest this process may run on) kept busy by a busy loop in another process until
    the block ends. The loop also stops by itself after `bound_s`, so a killed test leaves nothing behind."""
    proc = subprocess.Popen([sys.executable, "-c", _BUSY_LOOP, str(bound_s)])
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


def rss_mb(pid: int) -> float:
    """The resident memory of process `pid` in MB (/proc), NaN once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")

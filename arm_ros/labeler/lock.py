"""One `arm label` per bag folder: `<folder>/.arm-label.lock`, held with flock for the life of the process.

Two servers over the same bags would each save their own page's labels over the other's. The lock
is an advisory flock on the file, not the file's existence: a killed process's lock is released
by the kernel, so a file left by a crashed run is simply taken again. The file says who holds it
({pid, host, started, url} without the token) for the error the second run prints. It is written
in place, not atomically by rename: the lock belongs to the open file, so it must stay the same file.
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from arm_ros.core.errors import ArmError

LOCK_NAME = ".arm-label.lock"


@dataclass
class FolderLock:
    path: Path
    fd: int

    def release(self) -> None:
        """Remove the file while still holding it (a waiting run then locks a fresh one), then unlock."""
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)


def lock_folders(folders: Iterable[Path], url: str) -> list[FolderLock]:
    """Lock every folder (in a fixed order) or none; ArmError naming the holder if one is taken."""
    held: list[FolderLock] = []
    try:
        for folder in sorted({Path(f).resolve() for f in folders}):
            held.append(lock_folder(folder, url))
    except BaseException:
        for lock in held:
            lock.release()
        raise
    return held


def lock_folder(folder: Path, url: str) -> FolderLock:
    path = folder / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ArmError(f"{path}: cannot create the lock file ({exc.strerror}); is the folder writable?") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise ArmError(f"{folder} is being labelled by {holder}; stop it or label other bags") from None
        if _same_file(fd, path):  # not a file its holder removed between our open and our lock
            break
        os.close(fd)
    info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "url": url}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    return FolderLock(path, fd)


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


def _holder(fd: int) -> str:
    """Who holds the lock, from what it wrote ('another arm label' while it has not written yet)."""
    try:
        info = json.loads(os.pread(fd, 4096, 0))
        return f"pid {info['pid']} on {info['host']} since {info['started']} ({info['url']})"
    except (ValueError, KeyError, TypeError, OSError):
        return "another arm label (starting)"

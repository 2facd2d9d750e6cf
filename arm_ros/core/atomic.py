"""Crash-safe outputs: every file or directory the package writes appears whole or not at all.

`atomic_path(dest)` yields a path inside a temporary folder beside `dest` (same filesystem, same
name, so writers that go by the extension or name their inner files after the directory work
unchanged). On success the output is fsynced (a directory: every file and folder in it), renamed
onto `dest` with one `os.replace` (a directory output swaps with the old one where the kernel can,
`renameat2(RENAME_EXCHANGE)`), and the parent directory is fsynced, so after a power loss `dest` is
the old output or the new one, never an empty or half-written file. On an exception the temporary
folder is removed.

A SIGKILL (or a power loss) cannot run that cleanup, so the temporary folder's name says whose it is:
`.{name}.arm-tmp-{host}-{pid}-{random}`. `clean_stale_temps(directory)`, called on start where
outputs go, removes exactly the temporaries whose writer is dead on this host (`os.kill(pid, 0)` raises
ProcessLookupError), never a live process's and never another host's (a shared folder on NFS).
"""
from __future__ import annotations

import ctypes
import errno
import functools
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_MARK = ".arm-tmp-"
# .{name}.arm-tmp-{host}-{pid}-{random}: host is 8 hex digits of the host name's sha256
_TEMP_RE = re.compile(r"^\..+\.arm-tmp-(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]+$")
_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def host_tag() -> str:
    """8 hex digits naming this host in temporary names, so a cleanup never judges another host's pids."""
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def temp_root(dest: Path) -> Path:
    """A fresh temporary folder's path beside `dest`, named after `dest`, this host and this process."""
    return dest.parent / f".{dest.name}{TEMP_MARK}{host_tag()}-{os.getpid()}-{secrets.token_hex(4)}"


def fsync_path(path: Path) -> None:
    """fsync a file, or a directory and everything in it (files first, then each folder's entries)."""
    if path.is_dir() and not path.is_symlink():
        for root, dirs, files in os.walk(path, topdown=False):
            for name in files:
                file = os.path.join(root, name)
                if os.path.isfile(file) and not os.path.islink(file):  # not a link, a FIFO or a socket
                    _fsync_fd(file, os.O_RDONLY)
            _fsync_fd(root, os.O_RDONLY | os.O_DIRECTORY)
    else:
        _fsync_fd(str(path), os.O_RDONLY)


def _fsync_fd(path: str, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(directory: Path) -> None:
    """fsync a directory's entries, so a rename into it survives a power loss."""
    _fsync_fd(str(directory), os.O_RDONLY | os.O_DIRECTORY)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where the kernel, the
    filesystem or the C library cannot, so the caller falls back to two renames."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


@functools.cache
def _renameat2():
    """The C library's renameat2 (glibc 2.28 on), None without it."""
    return getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)


def _replace_dir(tmp: Path, dest: Path, root: Path) -> None:
    """Put the directory `tmp` at `dest`, swapping with an existing `dest` directory in one step where
    possible; the old one ends up inside `root` (the temporary folder, removed afterwards)."""
    if not dest.is_dir() or dest.is_symlink():
        os.replace(tmp, dest)
    elif not _exchange(tmp, dest):
        os.replace(dest, root / ".old")  # a crash between these two renames leaves no dest, the old
        os.replace(tmp, dest)  # one in a temporary folder that clean_stale_temps removes


@contextmanager
def atomic_path(dest: str | Path, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path with `dest`'s name in a folder beside it; on success fsync it, move it
    onto `dest` and fsync the parent; on an exception remove it and leave `dest` untouched.

    With `directory=True` the temporary path does not exist yet (for writers that create their
    own directory, like rosbag2) and an existing `dest` directory is replaced.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    root = temp_root(dest)
    root.mkdir()
    tmp = root / dest.name
    try:
        yield tmp
        fsync_path(tmp)
        if directory:
            _replace_dir(tmp, dest, root)
        else:
            os.replace(tmp, dest)
        fsync_dir(dest.parent)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def write_json(dest: str | Path, obj: object) -> Path:
    """Write `obj` as indented JSON at `dest`, atomically (small sidecars and metadata files)."""
    with atomic_path(dest) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
    return Path(dest)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def stale_temps(directory: str | Path) -> list[Path]:
    """The temporaries directly in `directory` whose writer, a process of this host, is dead."""
    directory, host = Path(directory), host_tag()
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return []
    out = []
    for entry in entries:
        m = _TEMP_RE.match(entry.name)
        if m and m["host"] == host and not _alive(int(m["pid"])):
            out.append(directory / entry.name)
    return sorted(out)


def clean_stale_temps(*directories: str | Path) -> list[Path]:
    """Remove the temporaries that killed writers left directly in each of `directories` (a missing
    one is skipped); returns what was removed. Called on start where outputs go."""
    removed = []
    for directory in directories:
        for path in stale_temps(directory):
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed

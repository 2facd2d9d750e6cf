"""core.atomic: outputs appear whole or not at all, are fsynced, and the temporaries a killed writer
leaves are removed on the next start, while a live writer's are kept."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from arm_ros.core import atomic
from arm_ros.core.atomic import TEMP_MARK, atomic_path, clean_stale_temps, stale_temps, write_json

# a child that starts an atomic write of DEST, writes half of it, then does what MODE says: "kill" SIGKILLs
# itself mid-write, "wait" says so and holds the temporary until its stdin closes, then finishes the write
CHILD = textwrap.dedent("""
    import os, signal, sys
    from arm_ros.core.atomic import atomic_path
    dest, mode = sys.argv[1], sys.argv[2]
    with atomic_path(dest) as tmp, open(tmp, "w") as f:
        f.write("half")
        f.flush()
        if mode == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        print("writing", flush=True)
        sys.stdin.read()
        f.write(" and the rest")
""")


def _child(dest: Path, mode: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CHILD, str(dest), mode], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def _temps(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if TEMP_MARK in p.name)


def test_file_in_place_after_success_and_no_temp(tmp_path):
    dest = tmp_path / "sub" / "table.parquet"
    with atomic_path(dest) as tmp:
        assert tmp.name == dest.name and tmp.parent.parent == dest.parent  # same name, same filesystem
        assert f".table.parquet{TEMP_MARK}" in tmp.parent.name and f"-{os.getpid()}-" in tmp.parent.name
        tmp.write_bytes(b"new")
    assert dest.read_bytes() == b"new"
    assert [p.name for p in dest.parent.iterdir()] == ["table.parquet"]
    write_json(tmp_path / "meta.json", {"a": 1})
    assert (tmp_path / "meta.json").read_text() == '{\n  "a": 1\n}\n'


@pytest.mark.parametrize("directory", [False, True])
def test_exception_leaves_dest_untouched_and_no_temp(tmp_path, directory):
    dest = tmp_path / "out"
    if directory:
        dest.mkdir()
        (dest / "old").write_text("old")
    else:
        dest.write_text("old")
    with pytest.raises(RuntimeError, match="writer failed"), atomic_path(dest, directory=directory) as tmp:
        if directory:
            tmp.mkdir()
            (tmp / "new").write_text("partial")
        else:
            tmp.write_text("partial")
        raise RuntimeError("writer failed")
    assert ((dest / "old") if directory else dest).read_text() == "old"
    assert not directory or [p.name for p in dest.iterdir()] == ["old"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_writer_that_writes_nothing_fails_and_leaves_nothing(tmp_path):
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "never"):
        pass
    assert list(tmp_path.iterdir()) == []


def test_directory_output_replaces_the_old_one_whole(tmp_path):
    dest = tmp_path / "ckpt"
    for files in ({"a": "1", "b": "2"}, {"c": "3"}):
        with atomic_path(dest, directory=True) as tmp:
            tmp.mkdir()
            for name, text in files.items():
                (tmp / name).write_text(text)
        assert {p.name: p.read_text() for p in dest.iterdir()} == files
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]


def test_directory_output_without_the_exchange_call(tmp_path, monkeypatch):
    """Where renameat2 is missing (or the filesystem refuses the exchange) two renames do the swap."""
    monkeypatch.setattr(atomic, "_renameat2", lambda: None)
    dest = tmp_path / "ckpt"
    for text in ("old", "new"):
        with atomic_path(dest, directory=True) as tmp:
            tmp.mkdir()
            (tmp / "f").write_text(text)
    assert (dest / "f").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["ckpt"]


def test_dead_writers_temp_is_cleaned_a_live_ones_kept(tmp_path):
    killed = _child(tmp_path / "killed.json", "kill")
    assert killed.wait(timeout=60) == -signal.SIGKILL
    dead = _temps(tmp_path)
    assert len(dead) == 1 and f"-{killed.pid}-" in dead[0]
    assert (tmp_path / dead[0] / "killed.json").read_text() == "half"  # what a SIGKILL leaves behind
    live = _child(tmp_path / "live.json", "wait")
    try:
        assert live.stdout.readline() == "writing\n"
        other_host = tmp_path / f".x.json{TEMP_MARK}00000000-{killed.pid}-ab"  # same dead pid, another host
        other_host.mkdir()
        (tmp_path / ".hidden-but-mine").write_text("kept")
        before = set(_temps(tmp_path))
        assert [p.name for p in clean_stale_temps(tmp_path, tmp_path / "missing")] == dead
        assert set(_temps(tmp_path)) == before - set(dead)  # the live writer's and the other host's stay
        assert (tmp_path / ".hidden-but-mine").exists() and not (tmp_path / "killed.json").exists()
    finally:
        live.stdin.close()
    assert live.wait(timeout=60) == 0
    assert (tmp_path / "live.json").read_text() == "half and the rest"
    assert stale_temps(tmp_path) == [] and _temps(tmp_path) == [other_host.name]


def test_fsyncs_the_output_and_its_parent(tmp_path, monkeypatch):
    """A spy on os.fsync (it still syncs): the file, every file and folder of a directory output, and
    the parent directory after the rename are synced."""
    synced: list[int] = []
    real = os.fsync

    def spy(fd: int) -> None:
        synced.append(os.fstat(fd).st_ino)
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    with atomic_path(tmp_path / "f.bin") as tmp:
        tmp.write_bytes(b"x")
    assert synced == [(tmp_path / "f.bin").stat().st_ino, tmp_path.stat().st_ino]
    synced.clear()
    with atomic_path(tmp_path / "d", directory=True) as tmp:
        (tmp / "sub").mkdir(parents=True)
        (tmp / "sub" / "w").write_bytes(b"w")
        (tmp / "c.json").write_text("{}")
    inodes = {p.stat().st_ino for p in [tmp_path / "d", tmp_path / "d" / "sub", tmp_path / "d" / "sub" / "w",
                                        tmp_path / "d" / "c.json"]}
    assert set(synced[:-1]) == inodes and len(synced) == 5
    assert synced[-1] == tmp_path.stat().st_ino  # the parent, last, after the rename

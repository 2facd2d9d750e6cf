"""One `arm label` per folder of bags: two real `arm label` processes over the same bag, the second one
stops before decoding with the first one's pid; a killed run's lock file is taken again."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

from labelkit import LabelServer

from arm_ros.core.atomic import temp_root
from arm_ros.labeler.episodes import labels_dest
from arm_ros.labeler.lock import LOCK_NAME, lock_folders


def _label(bag, tmp_path) -> list[str]:
    return [str(bag), "--preset", "trossen_aloha", "--cache", str(tmp_path / "cache")]


def test_a_second_arm_label_on_the_same_bags_stops_with_the_first_ones_pid(bag, tmp_path):
    lock = bag.parent / LOCK_NAME
    first = LabelServer(_label(bag, tmp_path), tmp_path)
    try:
        info = json.loads(lock.read_text())
        assert info["pid"] == first.proc.pid and "token" not in info["url"] and info["url"] in first.url
        second = subprocess.run([sys.executable, "-m", "arm_ros.cli", "label", *_label(bag, tmp_path), "--port", "0"],
                                cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second
        assert second.stderr.strip().splitlines() == [
            f"arm: error: {bag.parent.resolve()} is being labelled by pid {first.proc.pid} on {socket.gethostname()} "
            f"since {info['started']} ({info['url']}); stop it or label other bags"]  # one line, before decoding
    finally:
        first.stop()
    assert not lock.exists()  # a clean stop removes it


def test_a_killed_runs_lock_is_taken_again(bag, tmp_path):
    lock = bag.parent / LOCK_NAME
    first = LabelServer(_label(bag, tmp_path), tmp_path)
    first.proc.kill()
    first.proc.wait(timeout=20)
    assert json.loads(lock.read_text())["pid"] == first.proc.pid  # left behind, but no longer locked
    (held,) = lock_folders([bag.parent, bag.parent / "."], "http://127.0.0.1:1/")
    try:
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    finally:
        held.release()
    assert not lock.exists()


def test_a_killed_runs_half_written_labels_are_removed_on_start(bag, tmp_path):
    """A labels file being written when `arm label` was killed stays a temporary beside the bag; the next
    run, holding the folder's lock, removes it (a live writer's temporary would be kept: test_atomic)."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = temp_root(labels_dest(bag)).with_name(
        temp_root(labels_dest(bag)).name.replace(f"-{os.getpid()}-", f"-{int(dead.stdout)}-"))
    stale.mkdir()
    (stale / labels_dest(bag).name).write_text('{"half": ')
    server = LabelServer(_label(bag, tmp_path), tmp_path)
    try:
        assert not stale.exists()
        assert sorted(p.name for p in bag.parent.iterdir()) == sorted([bag.name, LOCK_NAME])
    finally:
        server.stop()

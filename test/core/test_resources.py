"""core/resources.user_cache_dir: the one place the user cache folder is computed, XDG rules included."""
from __future__ import annotations

from pathlib import Path

import pytest

from arm_ros.core.resources import user_cache_dir


def test_user_cache_dir_follows_an_absolute_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache_dir() == tmp_path / "xdg" / "arm_ros"


@pytest.mark.parametrize("value", ["", "relative/dir", "./cache"])
def test_user_cache_dir_ignores_an_empty_or_relative_xdg_cache_home(tmp_path, monkeypatch, value):
    """The XDG spec: a relative path in XDG_CACHE_HOME is invalid and must be ignored."""
    monkeypatch.setenv("XDG_CACHE_HOME", value)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "arm_ros"


def test_openvino_cache_of_a_read_only_checkpoint_is_under_the_user_cache_dir(tmp_path, monkeypatch):
    """A read-only checkpoint's OpenVINO cache goes to the same user cache folder, with the same XDG rules."""
    openvino = pytest.importorskip("arm_ros.model.openvino")
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/dir")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setattr(openvino.os, "access", lambda path, mode: False)  # as if the folder were read-only
    root = openvino.cache_root(checkpoint)
    assert root.parent == tmp_path / "home" / ".cache" / "arm_ros" / "openvino"
    assert root.name.startswith("ckpt-")
    monkeypatch.setattr(openvino.os, "access", lambda path, mode: True)
    assert openvino.cache_root(checkpoint) == Path(checkpoint).resolve() / "openvino"

"""The patched gym-aloha assets live in a temporary directory per process and rig: every sim worker
makes one, so each must be gone when its process exits."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gym_aloha")


def test_patched_assets_are_removed_when_the_process_exits() -> None:
    code = ("from arm_ros.sim.scene import model_path; import mujoco; p = model_path('moved'); "
            "mujoco.MjModel.from_xml_path(str(p)); print(p.parent)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    folder = Path(done.stdout.strip().splitlines()[-1])
    assert folder.name.startswith("arm_ros_aloha_moved_")
    assert not folder.exists()

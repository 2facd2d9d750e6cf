"""arm_ros builds as a ROS package: `colcon build` in a throwaway workspace puts the nodes where
`ros2 run arm_ros NODE` and launch files look (install/arm_ros/lib/arm_ros/), and the installed
node starts from there, with its data files (presets, bundled model) from its own prefix."""
from __future__ import annotations

import pytest

import os
import shutil
import subprocess
import sys
from pathlib import Path

from helpers.dds import spin_until
from test_reward_node import stopped

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("setup.py", "setup.cfg", "package.xml", "resource", "arm_ros", "config", "launch", "msg_schemas", "models")
NODES = ("reward_node", "reward_lifecycle_node", "intervention_monitor", "bag_annotator", "arm")


def workspace(tmp: Path) -> Path:
    """A colcon workspace with a copy of this checkout as src/arm_ros (arm_ros_msgs is in the venv already)."""
    src = tmp / "src" / "arm_ros"
    src.mkdir(parents=True)
    for name in SOURCES:
        copy = shutil.copytree if (ROOT / name).is_dir() else shutil.copy2
        copy(ROOT / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")} if copy is shutil.copytree
                                        else {}))
    (src / "msg_schemas" / "COLCON_IGNORE").touch()
    return tmp


def sourced_env(ws: Path) -> dict[str, str]:
    """The environment after `. install/setup.sh`, as a ROS user's shell has it."""
    out = subprocess.run(["bash", "-c", f". {ws}/install/setup.sh && env -0"], capture_output=True, timeout=60,
                         check=True).stdout.decode()
    return dict(line.split("=", 1) for line in out.split("\0") if "=" in line)


def test_colcon_build_installs_the_nodes_where_ros2_run_looks(rclpy_context, tmp_path):
    ws = workspace(tmp_path)
    build = subprocess.run([str(Path(sys.executable).parent / "colcon"), "build"], cwd=ws, capture_output=True,
                           text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    lib = ws / "install" / "arm_ros" / "lib" / "arm_ros"
    assert all(os.access(lib / n, os.X_OK) for n in NODES), sorted(p.name for p in lib.iterdir())
    assert not (ws / "install" / "arm_ros" / "bin").exists()
    env = sourced_env(ws)
    shown = subprocess.run([str(lib / "reward_node"), "--help"], env=env, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0 and "Parameters" in shown.stdout, shown.stderr
    listener = rclpy_context.create_node("test_colcon_listener")
    node = subprocess.Popen([str(lib / "reward_node"), "--ros-args", "-p", "preset:=trossen_aloha"], env=env,
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:  # up means: imported from the install, preset and bundled model found in install/arm_ros/share
        assert spin_until(listener, lambda: listener.count_publishers("/reward_node/reward") > 0, 60), stopped(node)
    finally:
        log = stopped(node)
        listener.destroy_node()
    assert "model arm_sim_cnn@" in log, log
    where = subprocess.run([sys.executable, "-c", "import arm_ros.core.resources as r; print(r.__file__); "
                            "print(r.resolve_model(None))"], env=env, cwd=tmp_path, capture_output=True, text=True,
                           timeout=60)
    site = ws / "install/arm_ros/lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    assert where.stdout.split() == [str(site / "arm_ros/core/resources.py"),
                                    str(ws / "install/arm_ros/share/arm_ros/models/arm_sim_cnn")], where.stderr

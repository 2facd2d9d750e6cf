"""The bag_annotator node: a real rclpy process that annotates, publishes ArmReward and exits."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.dds import spin_until

pytestmark = pytest.mark.ros

BAGS = Path(__file__).resolve().parents[2] / "bags"


def test_node_annotates_publishes_and_exits(rclpy_context, tmp_path):
    from arm_ros_msgs.msg import ArmReward

    shutil.copytree(BAGS / "episode_0901_drop", tmp_path / "in" / "episode_0901_drop")
    node = rclpy_context.create_node("test_bag_annotator_listener")
    got: list[ArmReward] = []
    node.create_subscription(ArmReward, "/bag_annotator/reward", got.append, 100)
    out = tmp_path / "out"
    proc = subprocess.Popen([
        sys.executable, "-m", "arm_ros.nodes.bag_annotator", "--ros-args",
        "-p", f"paths:=['{tmp_path / 'in'}']", "-p", f"out:={out}", "-p", "preset:=trossen_aloha",
        "-p", "publish:=true", "-p", f"cache_dir:={tmp_path / 'cache'}",
    ])
    try:
        # publishing starts once the episode is annotated; wait for the stream, then the exit
        assert spin_until(node, lambda: len(got) >= 14 or proc.poll() is not None, timeout_s=120)
        assert spin_until(node, lambda: proc.poll() is not None, timeout_s=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
    assert proc.returncode == 0
    assert (out / "progress.parquet").is_file() and (out / "episode_0901_drop.mcap").is_file()
    assert len(got) == 14  # one per valid 1 Hz tick of the 13.9 s episode
    assert got[0].model_id.startswith("arm_sim_cnn@")


def test_node_rejects_empty_paths(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "arm_ros.nodes.bag_annotator", "--ros-args",
                           "-p", "paths:=['']", "-p", f"out:={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0


def test_node_refuses_a_bad_parameter_in_one_line(tmp_path):
    """An out-of-range parameter (horizon >= 1) stops the node with one line naming it, no traceback."""
    proc = subprocess.run([sys.executable, "-m", "arm_ros.nodes.bag_annotator", "--ros-args",
                           "-p", f"paths:=['{tmp_path}']", "-p", f"out:={tmp_path / 'out'}", "-p", "horizon:=0"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "horizon" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "out").exists()

"""reward_node over real DDS: offline equals online on the sample bag, and bad or missing inputs."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import spin_until

from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Sampling
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.engine import Engine

BAGS = Path(__file__).resolve().parent.parent / "bags"


def start_node(*params: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.stdout.read() if proc.stdout else ""


def test_offline_equals_online(rclpy_context, tmp_path, trossen):
    from arm_ros_msgs.msg import ArmReward

    bag = BAGS / "episode_0901_drop"
    listener = rclpy_context.create_node("test_reward_listener")
    got: list[ArmReward] = []
    listener.create_subscription(ArmReward, "/reward_node/reward", got.append, 100)
    # a generous latency allowance: frames stamped at a tick must reach the node by then, even on a busy CI box
    node = start_node("use_sim_time:=true", "preset:=trossen_aloha", "transport:=compressed", "latency:=0.25")
    player = None
    try:
        assert spin_until(listener, lambda: listener.count_publishers("/reward_node/reward") > 0, 60), stop(node)
        player = subprocess.run([sys.executable, "-m", "arm_ros.cli", "play", str(bag), "--clock", "--wait", "20"],
                                capture_output=True, text=True, timeout=120)
        assert player.returncode == 0, player.stderr
        spin_until(listener, lambda: len(got) >= 14, 10)
    finally:
        log = stop(node)
        listener.destroy_node()
    (offline,), _ = annotate([bag], tmp_path / "out", Engine(resolve_model(None)), trossen,
                             AnnotateOptions(mode="causal", plots=False, mcap=False), cache_dir=tmp_path / "c",
                             sampling=Sampling(latency_s=0.25))
    online = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: m for m in got}
    assert len(online) == int(offline.valid.sum()) == 14, log
    for t in range(len(offline.tick_ns)):
        msg = online[int(offline.newest_ns[t])]
        assert msg.advantage == offline.advantage[t]
        assert abs(msg.completion - offline.completion[t]) < 1e-4
        assert abs(msg.progress - offline.progress[t]) < 1e-4
        if t > 0:
            assert np.allclose(msg.advantage_probs, offline.probs[t], atol=1e-4)


class FakeRobot:
    """Publishes the trossen_aloha topics from this process: cameras (raw rgb8) and joint states."""

    def __init__(self, node, trossen) -> None:
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, JointState

        self.node, self.trossen = node, trossen
        self.cams = {c: node.create_publisher(Image, trossen.cameras[c], qos_profile_sensor_data)
                     for c in trossen.cameras}
        self.arms = [node.create_publisher(JointState, s.topic, qos_profile_sensor_data) for s in trossen.state]
        self.Image, self.JointState = Image, JointState
        self.silent: set[str] = set()
        self.encoding, self.joints, self.nan = "rgb8", 7, False

    def publish_for(self, seconds: float, rate_hz: float = 10.0) -> None:
        import rclpy

        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = self.node.get_clock().now().to_msg()
            for cam, pub in self.cams.items():
                if cam in self.silent:
                    continue
                img = self.Image(height=48, width=64, encoding=self.encoding, step=64 * 3)
                img.header.stamp = now
                img.data = bytes(np.full(48 * 64 * 3, 90, np.uint8))
                pub.publish(img)
            for src, pub in zip(self.trossen.state, self.arms):
                js = self.JointState(name=list(src.names[: self.joints]),
                                     position=[float("nan") if self.nan else 0.1] * self.joints)
                js.header.stamp = now
                pub.publish(js)
            rclpy.spin_once(self.node, timeout_sec=1.0 / rate_hz)


@pytest.fixture
def robot(rclpy_context, trossen):
    node = rclpy_context.create_node("test_fake_robot")
    yield FakeRobot(node, trossen)
    node.destroy_node()


def test_bad_and_missing_inputs_skip_ticks_and_recover(robot, rclpy_context):
    from arm_ros_msgs.msg import ArmReward
    from diagnostic_msgs.msg import DiagnosticArray
    from std_srvs.srv import Trigger

    rewards: list[ArmReward] = []
    diags: list[DiagnosticArray] = []
    robot.node.create_subscription(ArmReward, "/reward_node/reward", rewards.append, 100)
    robot.node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 100)
    robot.silent = {"left_wrist"}  # a camera that never publishes
    node = start_node("preset:=trossen_aloha", "rate_hz:=4.0")
    try:
        assert spin_until(robot.node, lambda: robot.node.count_subscribers("/follower_left/joint_states") > 0, 60)
        robot.publish_for(2.0)
        assert not rewards and node.poll() is None  # no tick can start without every stream
        robot.silent = set()
        robot.publish_for(2.5)
        assert len(rewards) >= 4, "ticks at 4 Hz once every stream publishes"

        def phase(**state) -> tuple[int, str]:
            n = len(rewards)
            for k, v in state.items():
                setattr(robot, k, v)
            robot.publish_for(2.0)
            published = len(rewards) - n  # during 2 s of bad input, at 4 Hz
            robot.encoding, robot.joints, robot.nan, robot.silent = "rgb8", 7, False, set()
            robot.publish_for(2.5)
            assert len(rewards) - n - published >= 3, f"node recovers after {state}"
            return published

        assert phase(silent={"high"}) <= 3  # stale once its last frame is older than max_age (0.5 s)
        stale = [s for d in diags for s in d.status if s.hardware_id == "/cam_high/camera/color/image_rect_raw"
                 and s.message == "stale"]
        assert stale, "diagnostics name the stale camera"
        assert phase(encoding="yuv422") <= 1
        assert phase(joints=6) <= 1
        assert phase(nan=True) <= 1
        assert node.poll() is None, "the node survived every bad input"

        client = robot.node.create_client(Trigger, "/reward_node/reset")
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        assert spin_until(robot.node, future.done, 10) and future.result().success
        n = len(rewards)
        robot.publish_for(1.5)
        windows = [len(r.window_stamps) for r in rewards[n:]]
        assert 1 in windows[:3] and windows[-1] > 1, windows  # the window restarted with the new episode
    finally:
        log = stop(node)
    for expected in ("stale", "unsupported Image encoding 'yuv422'", "joints ['gripper'] missing",
                     "non-finite joint positions", "is back", "progress reset"):
        assert expected in log, f"{expected!r} not logged:\n{log}"
    ticks_status = [s for d in diags for s in d.status if s.name.endswith(": ticks")]
    assert ticks_status and int(next(v.value for v in ticks_status[-1].values if v.key == "skipped")) >= 4


def test_model_that_fails_to_load_stops_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args",
                           "-p", f"model_path:={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("reward_node: cannot start:")
    assert "not an arm_ros checkpoint" in proc.stderr and "Traceback" not in proc.stderr

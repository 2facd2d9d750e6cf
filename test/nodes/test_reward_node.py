"""reward_node over real DDS: offline equals online (with a CPU hog beside it), any replay of a bag,
a camera that stops and resumes, bad or missing inputs, and start-up errors."""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers.dds import spin_until

from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS, stamp_ns
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.engine import load_engine
from arm_ros.testing import load
from arm_ros.testing.processes import stop
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic

pytestmark = pytest.mark.ros

BAGS = Path(__file__).resolve().parents[2] / "bags"


def start_node(*params: str, module: str = "arm_ros.nodes.reward_node") -> subprocess.Popen:
    args = [sys.executable, "-m", module, "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stopped(proc: subprocess.Popen) -> str:
    """The node stopped (SIGTERM, then SIGKILL after 10 s); its output."""
    stop(proc, timeout=10)
    return proc.stdout.read() if proc.stdout else ""


PLAYS = 3  # at most, while the player reports that it fell behind (a void play, not a node fault)
LATE = re.compile(r"fell behind the recording by up to ([\d.]+) s over bag time ([\d.]+)-([\d.]+) s")


def play(bag: Path) -> list[tuple[float, float, float]]:
    """Play the bag on /clock; (start s, end s, worst s late) of the bag time over which the player,
    starved of CPU, published late (it says so): the node saw those messages late, as they were."""
    player = subprocess.run([sys.executable, "-m", "arm_ros.cli", "play", str(bag), "--clock", "--wait", "20"],
                            capture_output=True, text=True, timeout=120)
    assert player.returncode == 0, player.stderr
    return [(float(a), float(b), float(worst)) for worst, a, b in LATE.findall(player.stderr)]


def delivered_late(t_s: float, spans: list[tuple[float, float, float]], sampling: Sampling) -> bool:
    """Whether a message tick t could pick (bag time in [t - max_age, t]) reached the node after t + latency
    because the player published it late: such a tick cannot equal the offline one, through no fault of
    the node's."""
    return any(a <= t_s and b >= t_s - sampling.max_age_s and min(b, t_s) + worst > t_s + sampling.latency_s
               for a, b, worst in spans)


@pytest.fixture
def cpu_hog():
    """Another process keeping one core busy for the test's length, as camera drivers and a recorder do."""
    with load.cpu_hog(bound_s=300) as proc:
        yield proc


def test_offline_equals_online(rclpy_context, tmp_path, trossen, cpu_hog):
    """Every tick equals the offline causal annotation, while frames encoded early (halfway through
    the latency allowance) are used wherever they were still the tick's frames. The premise is that the
    player delivers each message within the allowance; a play in which it says it fell behind that far
    (starved of CPU) is void and played again: the node rightly does not use a message that came late."""
    from arm_ros_msgs.msg import ArmReward
    from diagnostic_msgs.msg import DiagnosticArray

    bag = BAGS / "episode_0901_drop"
    listener = rclpy_context.create_node("test_reward_listener")
    got: list[ArmReward] = []
    ticks: list[dict[str, str]] = []
    listener.create_subscription(ArmReward, "/reward_node/reward", got.append, 100)
    listener.create_subscription(DiagnosticArray, "/diagnostics", lambda d: ticks.extend(
        {v.key: v.value for v in s.values} for s in d.status if s.name.endswith(": ticks")), 100)
    # a generous latency allowance: frames stamped at a tick must reach the node by then, even on a busy CI box
    node = start_node("use_sim_time:=true", "preset:=trossen_aloha", "latency:=0.25")
    try:
        assert spin_until(listener, lambda: listener.count_publishers("/reward_node/reward") > 0, 60), stopped(node)
        engine = load_engine(resolve_model(None))
        sampling = Sampling(rate_hz=engine.cfg.rate_hz, latency_s=0.25)
        (offline,), _ = annotate([bag], tmp_path / "out", engine, trossen,
                                 AnnotateOptions(mode="causal", plots=False, mcap=False), cache_dir=tmp_path / "c",
                                 sampling=sampling)
        for plays in range(1, PLAYS + 1):  # a play the player could not deliver on time is void: play again
            got.clear()
            late = play(bag)  # played again, the bag's clock jumps back: the node starts a new episode
            spin_until(listener, lambda: len(got) >= 14 and ticks and int(ticks[-1]["ticks"]) >= 14 * plays, 10)
            if not any(delivered_late(t / NS, late, sampling) for t in offline.tick_ns):
                break
    finally:
        log = stopped(node)
        listener.destroy_node()
    assert not any(delivered_late(t / NS, late, sampling) for t in offline.tick_ns), (late, "player late every time")
    assert int(ticks[-1]["early_encoded"]) > 0, ticks[-1]
    online = {stamp_ns(m.header.stamp): m for m in got}
    assert len(got) == len(online) == int(offline.valid.sum()) == 14, log
    assert set(online) == set(offline.newest_ns.tolist()), (sorted(online), offline.newest_ns, late, log)
    for t in range(len(offline.tick_ns)):
        msg = online[int(offline.newest_ns[t])]
        assert msg.advantage == offline.advantage[t]
        assert abs(msg.completion - offline.completion[t]) < 1e-4
        assert abs(msg.progress - offline.progress[t]) < 1e-4
        if t > 0:
            assert np.allclose(msg.advantage_probs, offline.probs[t], atol=1e-4)


def test_compressed_bag_played_twice_with_only_sim_time(rclpy_context, tmp_path, agilex):
    """The default preset on a bag whose cameras are TOPIC/compressed, node started with use_sim_time
    only: every tick is published, and again when the bag is played a second time."""
    from arm_ros_msgs.msg import ArmReward

    bag = write_synthetic(tmp_path / "compressed", agilex, SyntheticSpec(duration_s=5.0, encoding="jpeg"))
    listener = rclpy_context.create_node("test_replay_listener")
    got: list[ArmReward] = []
    listener.create_subscription(ArmReward, "/reward_node/reward", got.append, 100)
    node = start_node("use_sim_time:=true")
    engine = load_engine(resolve_model(None))
    (offline,), _ = annotate([bag], tmp_path / "out", engine, agilex, AnnotateOptions(mode="causal", plots=False,
                             mcap=False), sampling=Sampling(rate_hz=engine.cfg.rate_hz))
    ticks = offline.tick_ns[offline.valid]
    try:
        assert spin_until(listener, lambda: listener.count_publishers("/reward_node/reward") > 0, 60), stopped(node)
        for k in (1, 2):
            play(bag)
            assert spin_until(listener, lambda k=k: len(got) >= k * len(ticks), 10), f"play {k}: {len(got)} rewards"
    finally:
        log = stopped(node)
        listener.destroy_node()
    assert len(ticks) == 5 and len(got) == 2 * len(ticks), log
    for k in (0, 1):  # one reward per tick of each play, stamped with its newest input (at most max_age old)
        stamps = np.array([stamp_ns(m.header.stamp) for m in got[k * len(ticks):(k + 1) * len(ticks)]])
        assert ((ticks - stamps >= 0) & (ticks - stamps <= NS // 2)).all(), (k, ticks, stamps)
    assert [len(m.window_stamps) for m in got[len(ticks):len(ticks) + 2]] == [1, 2], "play 2 is a new episode"
    assert log.count("(CompressedImage), the transport published") == 3, log
    assert log.count("clock jumped back") == 1, log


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
        self.sent: dict[str, list[int]] = {c: [] for c in trossen.cameras}  # stamps of the frames published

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
                self.sent[cam].append(stamp_ns(now))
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
        # a stream whose every message is malformed: each dropped at intake, so the last good one serves until it
        # is older than max_age, as when the stream stops, then the stream is stale (saying why)
        assert phase(encoding="yuv422") <= 3
        assert phase(joints=6) <= 3
        assert phase(nan=True) <= 3
        assert node.poll() is None, "the node survived every bad input"
        high = [s for d in diags for s in d.status if s.hardware_id == "/cam_high/camera/color/image_rect_raw"]
        assert any(s.message == "stale: every message dropped (image_encoding)" for s in high), \
            {s.message for s in high}
        dropped = {v.key: int(v.value) for v in high[-1].values if v.key.startswith("dropped_")}
        assert list(dropped) == ["dropped_image_encoding"] and dropped["dropped_image_encoding"] >= 10, dropped
        left = [s for d in diags for s in d.status if s.hardware_id == "/follower_left/joint_states"]
        assert {v.key for v in left[-1].values} >= {"dropped_state_names", "dropped_state_nonfinite"}

        client = robot.node.create_client(Trigger, "/reward_node/reset")
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        assert spin_until(robot.node, future.done, 10) and future.result().success
        n = len(rewards)
        robot.publish_for(1.5)
        windows = [len(r.window_stamps) for r in rewards[n:]]
        assert 1 in windows[:3] and windows[-1] > 1, windows  # the window restarted with the new episode
    finally:
        log = stopped(node)
    for expected in ("stale", "unsupported Image encoding 'yuv422'", "joints ['gripper'] missing",
                     "non-finite joint positions", "is back", "progress reset",
                     "every message dropped (image_encoding); skipping ticks until it recovers"):
        assert expected in log, f"{expected!r} not logged:\n{log}"
    for topic, kind in (("/cam_high/camera/color/image_rect_raw", "image_encoding"),
                        ("/follower_left/joint_states", "state_names"), ("/follower_right/joint_states", "state_nonfinite")):
        assert log.count(f"dropping malformed messages on {topic} ({kind})") == 1, log  # once, not per message
    ticks_status = [s for d in diags for s in d.status if s.name.endswith(": ticks")]
    assert ticks_status and int(next(v.value for v in ticks_status[-1].values if v.key == "skipped")) >= 4


def test_camera_that_stops_for_3_s_skips_ticks_then_starts_a_new_window(robot):
    from arm_ros_msgs.msg import ArmReward

    rewards: list[ArmReward] = []
    robot.node.create_subscription(ArmReward, "/reward_node/reward", rewards.append, 100)
    node = start_node("preset:=trossen_aloha", "rate_hz:=2.0")
    try:
        assert spin_until(robot.node, lambda: robot.node.count_subscribers("/follower_left/joint_states") > 0, 60)
        robot.publish_for(3.5)
        robot.silent = {"high"}
        robot.publish_for(3.0)
        robot.silent = set()
        n_stopped = len(robot.sent["high"])
        robot.publish_for(2.5)
    finally:
        log = stopped(node)
    last, back = robot.sent["high"][n_stopped - 1], robot.sent["high"][n_stopped]
    stamps = [stamp_ns(r.header.stamp) for r in rewards]
    assert not [s for s in stamps if last + NS // 2 < s < back], "nothing published with a stale frame"
    before = [r for r, s in zip(rewards, stamps, strict=True) if s <= last]
    after = [r for r, s in zip(rewards, stamps, strict=True) if s >= back]
    assert len(before) >= 4 and len(after) >= 3, (len(before), len(after), log)
    assert max(len(r.window_stamps) for r in before) == 5
    assert [len(r.window_stamps) for r in after[:3]] == [1, 2, 3], (  # the first tick after the gap starts a window
        [(round((s - back) / NS, 3), len(r.window_stamps)) for r, s in zip(rewards, stamps, strict=True) if s >= back],
        log)
    topic = "/cam_high/camera/color/image_rect_raw"
    assert log.count(f"{topic} stale") == 1 and log.count("skipping ticks until it recovers") == 1, log
    assert log.count(f"{topic} is back") == 1, log


def test_a_node_slower_than_its_rate_skips_ahead_instead_of_lagging(robot):
    """At 1 kHz a tick's compute takes longer than the period on any CPU: the node passes over due ticks
    and says so in /diagnostics, and what it publishes stays current (a queue would lag by seconds)."""
    from arm_ros_msgs.msg import ArmReward
    from diagnostic_msgs.msg import DiagnosticArray

    lags: list[float] = []
    ticks: list[dict[str, str]] = []
    robot.node.create_subscription(ArmReward, "/reward_node/reward", lambda m: lags.append(
        (robot.node.get_clock().now().nanoseconds - stamp_ns(m.header.stamp)) / NS), 100)
    robot.node.create_subscription(DiagnosticArray, "/diagnostics", lambda d: ticks.extend(
        {v.key: v.value for v in s.values} for s in d.status if s.name.endswith(": ticks")), 100)
    node = start_node("preset:=trossen_aloha", "rate_hz:=1000.0")
    try:
        assert spin_until(robot.node, lambda: robot.node.count_subscribers("/follower_left/joint_states") > 0, 60)
        robot.publish_for(3.0, rate_hz=20.0)
    finally:
        log = stopped(node)
    assert len(lags) >= 10, log
    last = ticks[-1]
    assert int(last["behind"]) > 0 and int(last["overruns"]) > 0, last
    assert max(lags[-10:]) < 1.0 and float(last["worst_tick_latency_s"]) < 1.0, (lags[-10:], last)
    assert "due ticks skipped to stay current" in log, log


def test_on_sim_time_a_frame_that_waited_while_the_clock_ran_on_arrived_in_time(rclpy_context, trossen):
    """The node's intake in this process, spun only when the test says, over real DDS: frames received at
    sim time T wait in their queue while the sim publishes 0.5 s more of /clock (catching up a slow step).
    Their arrival is T, the /clock received before them; the node's clock when they are taken, less the
    few ms they waited, would make them 0.49 s late, past the 50 ms latency allowance, and the tick stale."""
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from arm_ros.core.presets import CAMERAS
    from arm_ros.nodes.params import declare
    from arm_ros.nodes.reward_node import PARAMS, LiveReward

    sim = rclpy_context.create_node("test_sim_publisher")
    robot, clock = FakeRobot(sim, trossen), sim.create_publisher(Clock, "/clock", 10)
    node = rclpy_context.create_node("test_reward_intake", parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("preset", value="trossen_aloha"),
        Parameter("transport", value="raw")])
    live = LiveReward(node, declare(node, PARAMS))
    live.activate()
    t0 = 100 * NS

    def tick(t_ns: int, frames: bool) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = t_ns // NS, t_ns % NS
        clock.publish(msg)
        stamp = msg.clock
        for cam, pub in robot.cams.items():
            if frames:
                img = robot.Image(height=48, width=64, encoding="rgb8", step=64 * 3, data=bytes(48 * 64 * 3))
                img.header.stamp = stamp
                pub.publish(img)
        for src, pub in zip(trossen.state, robot.arms):
            js = robot.JointState(name=list(src.names), position=[0.1] * len(src.names))
            js.header.stamp = stamp
            pub.publish(js)

    try:
        topics = [trossen.cameras[c] for c in CAMERAS] + [s.topic for s in trossen.state] + ["/clock"]
        pubs = [clock, *robot.cams.values(), *robot.arms]
        assert spin_until(node, lambda: all(node.count_publishers(t) for t in topics)
                          and all(p.get_subscription_count() for p in pubs)
                          and clock.get_subscription_count() == 2, 30)  # the node's time source, its intake
        warm, deadline = t0 - 2 * NS, time.monotonic() + 30
        while not all(live.buffers.snapshot()[c] for c in CAMERAS):  # a best-effort reader drops what comes
            assert time.monotonic() < deadline, "no frame reached the intake"  # before it has matched
            tick(warm, frames=True)
            spin_until(node, lambda: False, 0.1)
        tick(t0, frames=True)
        for k in range(1, 26):  # 0.5 s of sim time in a burst, the frames still waiting
            tick(t0 + k * 20 * NS // 1000, frames=False)
        latest = lambda c: live.buffers.snapshot()[c][-1]  # noqa: E731
        assert spin_until(node, lambda: all(latest(c).stamp_ns == t0 for c in CAMERAS), 10)
        arrivals = [latest(c).recv_ns - t0 for c in CAMERAS]
        assert node.get_clock().now().nanoseconds >= t0 + 100 * NS // 1000, "the node's clock ran on"
        assert all(0 <= a <= live.sampling.latency_ns for a in arrivals), [a / NS for a in arrivals]
    finally:
        live.destroy()
        node.destroy_node()
        sim.destroy_node()


def test_help_and_a_parameter_out_of_range():
    help_ = subprocess.run([sys.executable, "-m", "arm_ros.nodes.reward_node", "--help"], capture_output=True,
                           text=True, timeout=60)
    assert help_.returncode == 0 and "camera_queue_depth (integer [1, 10000], default 10)" in help_.stdout
    bad = subprocess.run([sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args", "-p", "threads:=-2"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().splitlines()[-1].startswith("reward_node: cannot start:") and "threads" in bad.stderr


def test_model_that_fails_to_load_stops_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args",
                           "-p", f"model_path:={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("reward_node: cannot start:")
    assert "not an arm_ros checkpoint" in proc.stderr and "Traceback" not in proc.stderr


def test_params_file_lists_every_parameter_with_its_default():
    import yaml

    from arm_ros.core.resources import config_path
    from arm_ros.nodes.reward_node import PARAMS

    values = yaml.safe_load(config_path("reward_node.yaml").read_text())["reward_node"]["ros__parameters"]
    assert values == {p.name: p.default for p in PARAMS}
    assert all(type(values[p.name]) is type(p.default) for p in PARAMS)  # 0.0, not 0: ROS types are strict

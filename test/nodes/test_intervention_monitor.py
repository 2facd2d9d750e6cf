"""intervention_monitor over real DDS: requests on a drop, none on a stall, takeovers from both
signals, and a log whose takeover segments cut into fragments that annotate cleanly."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.dds import spin_until

from arm_ros.cli import main
from arm_ros.core.intervention import REQUEST, TAKEOVER_END, TAKEOVER_START
from arm_ros.core.labels import labels_path, load_labels
from arm_ros.core.resources import resolve_model
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.annotation import reward_messages
from arm_ros.pipeline.engine import load_engine

pytestmark = pytest.mark.ros

BAGS = Path(__file__).resolve().parents[2] / "bags"


@pytest.fixture(scope="module")
def streams(tmp_path_factory, trossen):
    """The ArmReward stream of each sample bag (offline causal: what reward_node publishes live)."""
    engine = load_engine(resolve_model(None))
    anns, _ = annotate([BAGS], tmp_path_factory.mktemp("ann"), engine, trossen,
                       AnnotateOptions(mode="causal", plots=False, mcap=False))
    return {a.episode: [m for _, m in reward_messages(a, engine.model_id)] for a in anns}


class Harness:
    def __init__(self, rclpy_context, tmp_path: Path, *params: str) -> None:
        from arm_ros_msgs.msg import ArmReward, InterventionEvent
        from builtin_interfaces.msg import Time
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool

        self.rclpy, self.log = rclpy_context, tmp_path / "log.parquet"
        self.node = rclpy_context.create_node("test_monitor_driver")
        self.events: list[InterventionEvent] = []
        self.needed: list[bool] = []
        self.node.create_subscription(InterventionEvent, "/intervention_monitor/events", self.events.append, 100)
        self.judged: set[int] = set()  # the stamps of ~/judged: the ticks the monitor has taken in
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Time, "/intervention_monitor/judged",
                                      lambda s: self.judged.add(s.sec * 10**9 + s.nanosec), latched)
        self.reward = self.node.create_publisher(ArmReward, "/reward_node/reward", 100)
        self.flag = self.node.create_publisher(Bool, "/teleop_active", 10)
        self.clock = self.node.create_publisher(Clock, "/clock", 10)
        self.leader = self.node.create_publisher(JointState, "/leader_left/joint_states", 10)
        self.Bool, self.Clock, self.JointState = Bool, Clock, JointState
        args = [sys.executable, "-m", "arm_ros.nodes.intervention_monitor", "--ros-args", "-p", f"log_path:={self.log}",
                "-p", "preset:=trossen_aloha", "-p", "use_sim_time:=true"]
        for p in params:
            args += ["-p", p]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert spin_until(self.node, lambda: self.reward.get_subscription_count() > 0, 60), self.close()

    def set_clock(self, t_ns: int) -> None:
        msg = self.Clock()
        msg.clock.sec, msg.clock.nanosec = t_ns // 10**9, t_ns % 10**9
        self.clock.publish(msg)

    def play(self, messages, flag_at: dict[int, bool] | None = None) -> None:
        """Publish each tick's /clock and ArmReward; at a tick of `flag_at`, the teleop flag once the monitor
        has taken in that tick's reward (its ~/judged), and the next tick only once it has acted on the
        flag: however far the monitor lags on a busy CPU, the takeover lands on that tick."""
        from arm_ros.nodes.ros_msgs import to_ros_reward

        for i, m in enumerate(messages):
            t = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            self.set_clock(t)
            self.reward.publish(to_ros_reward(m))
            if flag_at and i in flag_at:
                assert spin_until(self.node, lambda: t in self.judged, 30), f"the monitor never judged tick {i}"
                kind, seen = (TAKEOVER_START if flag_at[i] else TAKEOVER_END), len(self.events)
                self.flag.publish(self.Bool(data=flag_at[i]))
                assert spin_until(self.node, lambda: kind in self.kinds()[seen:], 30), f"no takeover event at tick {i}"
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        spin_until(self.node, lambda: False, 1.0)

    def kinds(self) -> list[int]:
        return [e.kind for e in self.events]

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"intervention_monitor ignored SIGTERM:\n{self.proc.stdout.read()}") from None
        self.node.destroy_node()
        return self.proc.stdout.read()


def test_drop_raises_a_request_and_stall_does_not(rclpy_context, tmp_path, streams):
    h = Harness(rclpy_context, tmp_path)
    try:
        h.play(streams["episode_0901_drop"])
    finally:
        log = h.close()
    requests = [e for e in h.events if e.kind == REQUEST]
    assert requests, log
    labels = load_labels(labels_path(BAGS / "episode_0901_drop"))
    drop_ns = labels.tick_ns[np.flatnonzero(labels.labels == -1)[0] + 1]
    t_request = requests[0].header.stamp.sec * 10**9 + requests[0].header.stamp.nanosec
    assert 0 <= (t_request - drop_ns) / 1e9 <= 3, "a request within a few ticks of the drop"
    assert requests[0].reason in ("regress_k_of_n", "progress_drop")
    log_rows = pq.read_table(h.log).to_pydict()
    assert log_rows["reason"] == [requests[0].reason] and log_rows["t_request_ns"] == [t_request]

    h = Harness(rclpy_context, tmp_path / "stall")
    try:
        h.play(streams["episode_0902_stall"])
    finally:
        h.close()
    assert REQUEST not in h.kinds(), "a stalled-but-recovering episode raises nothing"


def test_takeover_from_flag_is_logged_and_cut_into_a_fragment(rclpy_context, tmp_path, streams, trossen):
    h = Harness(rclpy_context, tmp_path)
    drop = streams["episode_0901_drop"]
    try:
        h.play(drop, flag_at={10: True, 13: False})  # the operator takes over after the request
    finally:
        h.close()
    assert h.kinds().count(TAKEOVER_START) == 1 and h.kinds().count(TAKEOVER_END) == 1
    assert h.kinds().index(REQUEST) < h.kinds().index(TAKEOVER_START)
    row = pq.read_table(h.log).to_pylist()[0]
    assert abs(row["t_takeover_end_ns"] - row["t_takeover_start_ns"] - 3 * 10**9) < 0.2e9
    assert row["progress_before"] is not None and row["progress_after"] is not None
    out = tmp_path / "fragments"
    assert main(["cut", str(BAGS / "episode_0901_drop"), "--log", str(h.log), "--out", str(out)]) == 0
    fragment = out / "episode_0901_drop_takeover_0"
    assert main(["annotate", str(fragment), "--fragment", "--preset", "trossen_aloha", "--out",
                 str(tmp_path / "ann"), "--no-plots"]) == 0
    progress = pq.read_table(tmp_path / "ann" / "progress.parquet").to_pydict()
    assert 3 <= len(progress["t_ns"]) <= 4  # the 3 s segment at 1 Hz
    assert progress["t_ns"][0] >= row["t_takeover_start_ns"]


def test_a_lockstep_driver_sees_the_match_and_every_judged_stamp(rclpy_context, tmp_path, streams):
    """~/reward_publishers counts the ArmReward publishers the monitor has matched (a driver starts on
    it: a tick sent before the match is lost); ~/judged gives each taken-in stamp, latched, so a reader
    that matched late still gets the latest."""
    from builtin_interfaces.msg import Time
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import UInt32

    from arm_ros.nodes.ros_msgs import to_ros_reward

    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    h = Harness(rclpy_context, tmp_path)
    try:
        sources: list[int] = []
        h.node.create_subscription(UInt32, "/intervention_monitor/reward_publishers", lambda m: sources.append(m.data),
                                   latched)
        assert spin_until(h.node, lambda: sources[-1:] == [1], 30), sources
        judged: list[tuple[int, int]] = []
        h.node.create_subscription(Time, "/intervention_monitor/judged", lambda t: judged.append((t.sec, t.nanosec)),
                                   QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                              reliability=ReliabilityPolicy.RELIABLE))
        messages = streams["episode_0901_drop"][:3]
        stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in messages]
        for m in messages:
            h.set_clock(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            h.reward.publish(to_ros_reward(m))
        assert spin_until(h.node, lambda: judged[-1:] == stamps[-1:], 30), judged
        assert judged == sorted(set(judged)) and set(judged) <= set(stamps), judged  # each once, in order
        late: list[tuple[int, int]] = []
        h.node.create_subscription(Time, "/intervention_monitor/judged", lambda t: late.append((t.sec, t.nanosec)),
                                   latched)
        assert spin_until(h.node, lambda: late == stamps[-1:], 30), late
        second = h.node.create_publisher(type(to_ros_reward(messages[0])), "/reward_node/reward", 10)
        assert spin_until(h.node, lambda: sources[-1:] == [2], 30), sources
        h.node.destroy_publisher(second)
        assert spin_until(h.node, lambda: sources[-1:] == [1], 30), sources
    finally:
        h.close()


def test_takeover_from_leader_motion(rclpy_context, tmp_path):
    h = Harness(rclpy_context, tmp_path, "takeover_source:=leader")
    t0 = 1_700_000_000 * 10**9
    try:
        for k in range(90):  # 4.5 s at 20 Hz: still, moving, still
            t = t0 + k * 50_000_000
            h.set_clock(t)
            moving = 20 <= k < 30
            msg = h.JointState(name=[f"j{i}" for i in range(7)], position=[0.2 * moving * (k - 20) / 10] * 7)
            msg.header.stamp.sec, msg.header.stamp.nanosec = t // 10**9, t % 10**9
            h.leader.publish(msg)
            rclpy_context.spin_once(h.node, timeout_sec=0.05)
        spin_until(h.node, lambda: TAKEOVER_END in h.kinds(), 5)
    finally:
        log = h.close()
    assert h.kinds() == [TAKEOVER_START, TAKEOVER_END], log
    assert h.events[0].reason == "leader_motion"

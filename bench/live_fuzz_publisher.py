"""The fuzz publisher of the live fuzz test and bench: plays a bag over DDS with /clock, `--plays` times,
with `arm_ros.testing.fuzz.plan`'s malformed messages mixed in between the good ones (each made from
the latest good message of its topic), and records what reward_node published meanwhile.

Each play starts with the clock held at the bag's start for a moment (the node sees the clock go back,
a new episode, before the first message), and ends with it held at the bag's end (the last ticks are
computed and reported). The report (JSON, `--report`): plays; bad messages sent per topic and kind;
good messages sent per topic; every reward (wall arrival time, stamp, outputs); and each stream's and
the ticks' last /diagnostics values.

    .venv/bin/python bench/live_fuzz_publisher.py BAG --plays 1 --per-kind 3 --report out.json
"""
from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

from arm_ros.nodes.ros_env import configure_dds

configure_dds()
import rclpy  # noqa: E402
from arm_ros_msgs.msg import ArmReward  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from arm_ros.core.time import NS, stamp_ns  # noqa: E402
from arm_ros.io.recording import open_recording  # noqa: E402
from arm_ros.nodes.player import message_class  # noqa: E402
from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.testing.fuzz import bag_plan, malform, sent_counts  # noqa: E402

CLOCK_PERIOD_S = 0.01
HOLD_START_S = 0.5  # the clock at the bag's start before its first message
HOLD_END_S = 2.0  # the clock at the bag's end after its last message
QUEUE = 1000  # reliable publishers with a deep history: nothing sent is lost on the way


class FuzzPublisher:
    def __init__(self, node, bag: Path, per_kind: int, seed: int) -> None:  # noqa: ANN001 - an rclpy node
        self.node = node  # spun while waiting (one thread: the subscriptions run between two publishes)
        self.events = bag_plan(bag, load_preset("trossen_aloha"), per_kind, seed)
        recording = open_recording(bag)
        try:
            topics = {c.topic: c.msgtype for c in recording.connections}
            self.start_ns, self.end_ns = recording.metadata.start_time, recording.metadata.end_time - 1
            good = [(t, 0, conn.topic, bytes(raw)) for conn, t, raw in recording.messages(list(recording.connections))]
        finally:
            recording.close()
        self.timeline = sorted(good + [(e.t_ns, 1, e.topic, e) for e in self.events], key=lambda x: x[:2])
        self.good = Counter(topic for _, _, topic, _ in good)
        qos = QoSProfile(depth=QUEUE, reliability=ReliabilityPolicy.RELIABLE)
        self.classes = {topic: message_class(t) for topic, t in topics.items()}
        self.pubs = {topic: node.create_publisher(cls, topic, qos) for topic, cls in self.classes.items()}
        self.clock = node.create_publisher(Clock, "/clock", 10)
        self.rewards: list[dict] = []
        self.diagnostics: dict[str, dict[str, str]] = {}
        node.create_subscription(ArmReward, "/reward_node/reward", self.on_reward, QUEUE)
        node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, QUEUE)

    def on_reward(self, msg: ArmReward) -> None:
        self.rewards.append({"wall_s": time.monotonic(), "stamp_ns": stamp_ns(msg.header.stamp),
                             "advantage": int(msg.advantage), "completion": float(msg.completion),
                             "progress": float(msg.progress), "probs": [float(p) for p in msg.advantage_probs],
                             "window": len(msg.window_stamps)})

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        for s in msg.status:
            self.diagnostics["ticks" if s.name.endswith(": ticks") else s.hardware_id] = \
                {v.key: v.value for v in s.values} | {"message": s.message}

    def publish_clock(self, t_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = t_ns // NS, t_ns % NS
        self.clock.publish(msg)

    def hold(self, t_ns: int, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.publish_clock(t_ns)
            self.spin(CLOCK_PERIOD_S)

    def spin(self, seconds: float) -> None:
        """Wait about `seconds`, taking in what the node published meanwhile."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            rclpy.spin_once(self.node, timeout_sec=left)

    def wait_for_node(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() for p in self.pubs.values()):
                self.spin(0.5)  # the subscriber's side of the match
                return True
            self.spin(0.05)
        return False

    def play(self) -> None:
        """One play of the timeline in real time, /clock following the bag's."""
        self.hold(self.start_ns, HOLD_START_S)
        start_wall, latest = time.monotonic(), {}
        for t_ns, bad, topic, payload in self.timeline:
            due = start_wall + (t_ns - self.start_ns) / NS
            while (wait := due - time.monotonic()) > 0:
                self.spin(min(wait, CLOCK_PERIOD_S))
                self.publish_clock(min(t_ns, self.start_ns + int((time.monotonic() - start_wall) * NS)))
            self.publish_clock(t_ns)
            if bad:
                self.pubs[topic].publish(malform(deserialize_message(latest[topic], self.classes[topic]), payload))
            else:
                self.pubs[topic].publish(payload)
                latest[topic] = payload
        self.hold(self.end_ns, HOLD_END_S)

    def report(self, plays: int) -> dict:
        sent: dict[str, dict[str, int]] = {}
        for (topic, kind), n in sent_counts(self.events, plays).items():
            sent.setdefault(topic, {})[kind] = n
        return {"plays": plays, "sent": sent, "good": {t: n * plays for t, n in self.good.items()},
                "rewards": list(self.rewards), "diagnostics": dict(self.diagnostics)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--plays", type=int, default=1)
    parser.add_argument("--per-kind", type=int, default=3, help="bad messages of each kind per topic and play")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", type=Path, required=True)
    parser.add_argument("--wait", type=float, default=120.0, help="s to wait for the node's subscriptions")
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("live_fuzz_publisher")
    fuzz = FuzzPublisher(node, args.bag, args.per_kind, args.seed)
    try:
        if not fuzz.wait_for_node(args.wait):
            raise SystemExit(f"live_fuzz_publisher: no subscriber on every topic of {args.bag} in {args.wait:g} s")
        for _ in range(args.plays):
            fuzz.play()
        args.report.write_text(json.dumps(fuzz.report(args.plays)))
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()

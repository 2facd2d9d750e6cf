"""`arm play BAG`: publish a bag's messages with their original timing (or faster), like
`ros2 bag play`, so anyone can feed the reward node a recording without ros2cli.

Messages go out as their recorded CDR bytes (nothing is decoded), on reliable publishers (which
best-effort subscribers match too). With `--clock`, bag time is published on /clock so nodes
started with use_sim_time run on the recording's clock.
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock

from arm_ros.core.errors import BagError
from arm_ros.core.time import NS
from arm_ros.io.recording import open_recording

CLOCK_PERIOD_S = 0.01
# once a subscriber shows here, time for its side of the match to complete: a best-effort reader drops
# samples from a writer it has not matched yet, and losing a bag's first messages shifts every tick
MATCH_SETTLE_S = 0.5
LATE_S = 0.05  # a message published this much after its due time counts as late
LATE_GAP_S = 1.0  # late messages closer than this in bag time form one late span


@dataclass(frozen=True)
class LateSpan:
    """Bag time [start_ns, end_ns] over which messages went out late (the player was starved of CPU), by up
    to `worst_s`. A node on the player's /clock sees those messages arrive late, as they did."""

    start_ns: int
    end_ns: int
    worst_s: float


def late_spans(late: list[tuple[int, float]]) -> list[LateSpan]:
    """(bag time, seconds late) of each late message, in bag-time order -> the spans they form."""
    spans: list[LateSpan] = []
    for t_ns, late_s in late:
        if spans and t_ns - spans[-1].end_ns <= LATE_GAP_S * NS:
            last = spans[-1]
            spans[-1] = LateSpan(last.start_ns, t_ns, max(last.worst_s, late_s))
        else:
            spans.append(LateSpan(t_ns, t_ns, late_s))
    return spans


def message_class(msgtype: str) -> type:
    """'sensor_msgs/msg/Image' -> sensor_msgs.msg.Image (the rclpy class)."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not installed for rclpy") from None


class BagPlayer(Node):
    def __init__(self, bag: Path, rate: float = 1.0, clock: bool = False, topics: list[str] | None = None) -> None:
        super().__init__("arm_bag_player")
        if rate <= 0:
            raise BagError(f"rate must be positive, got {rate}")
        self.bag, self.rate, self.topics = Path(bag), rate, topics
        self.reader = open_recording(self.bag)  # split, compressed, metadata-less or damaged: one recording
        self.connections = [c for c in self.reader.connections if not topics or c.topic in topics]
        self.publishers_by_topic = {c.topic: self.create_publisher(message_class(c.msgtype), c.topic, QoSProfile(depth=10))
                                    for c in self.connections}
        self.clock_pub = self.create_publisher(Clock, "/clock", 10) if clock else None

    def _publish_clock(self, t_ns: int) -> None:
        if self.clock_pub is not None:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = t_ns // NS, t_ns % NS
            self.clock_pub.publish(msg)

    def wait_for_subscribers(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not any(p.get_subscription_count() for p in self.publishers_by_topic.values()):
            time.sleep(0.05)
        if any(p.get_subscription_count() for p in self.publishers_by_topic.values()):
            time.sleep(MATCH_SETTLE_S)

    def play(self) -> int:
        """Publish everything in bag-time order; return the number of messages sent. Messages that went
        out late (the process starved of CPU) are in `self.late`: (bag time, seconds late)."""
        start_bag = self.reader.metadata.start_time
        start_wall = time.monotonic()
        sent = 0
        self.late: list[tuple[int, float]] = []
        self._publish_clock(start_bag)
        for conn, t_ns, raw in self.reader.messages(self.connections):
            due = start_wall + (t_ns - start_bag) / NS / self.rate
            while (wait := due - time.monotonic()) > 0:  # keep /clock moving while we wait
                time.sleep(min(wait, CLOCK_PERIOD_S))
                # never past the next message: a late wake-up must not run the clock ahead of the bag
                self._publish_clock(min(t_ns, start_bag + int((time.monotonic() - start_wall) * self.rate * NS)))
            self._publish_clock(t_ns)
            self.publishers_by_topic[conn.topic].publish(bytes(raw))
            sent += 1
            if (late := time.monotonic() - due) > LATE_S:
                self.late.append((t_ns, late))
        return sent

    def close(self) -> None:
        self.reader.close()


def play(bag: Path, rate: float, clock: bool, topics: list[str] | None, wait_s: float) -> tuple[int, list[LateSpan]]:
    """Play `bag`: (messages sent, the spans of bag time over which they went out late)."""
    from arm_ros.nodes.ros_env import configure_dds

    configure_dds()
    rclpy.init()
    player = BagPlayer(bag, rate, clock, topics)
    try:
        player.wait_for_subscribers(wait_s)
        sent = player.play()
        return sent, late_spans(player.late)
    finally:
        time.sleep(0.2)  # let the last messages leave before the participant goes away
        player.close()
        player.destroy_node()
        rclpy.shutdown()

"""Which transport the live node reads each camera on, and the camera subscriptions.

The `transport` parameter fixes raw or compressed for every camera. Empty, the node subscribes to
TOPIC and TOPIC/compressed and keeps the one that is published (raw if both, `live.choose_transport`):
decided by the ROS graph (looked up on a timer) or by the first message to arrive, whichever comes
first; the other subscription is then dropped, and the choice logged.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import partial

from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CompressedImage, Image

from arm_ros.core.errors import ArmError
from arm_ros.nodes.live import TRANSPORTS, choose_transport

MSG_TYPES = {"raw": Image, "compressed": CompressedImage}

# (camera, transport, message, message info) -> None: what a camera subscription hands its message to
OnImage = Callable[[str, str, object, Mapping[str, int]], None]


def check_transport(transport: str) -> None:
    """Refuse a `transport` parameter other than raw, compressed or empty (discover)."""
    if transport not in ("", *TRANSPORTS):
        raise ArmError(f"transport must be raw, compressed or empty (discover), got {transport!r}")


class CameraTransports:
    """Each camera's transport (None while discovered) and its subscriptions. `cameras`: camera -> base
    topic; `transport`: the parameter (check_transport); `on_decided(camera)` is called when a
    discovered camera's transport is settled, so the caller can follow its topic."""

    def __init__(self, node: Node, cameras: Mapping[str, str], transport: str,
                 on_decided: Callable[[str], None]) -> None:
        self.node, self.cameras, self.on_decided = node, dict(cameras), on_decided
        self.chosen: dict[str, str | None] = {cam: transport or None for cam in cameras}
        self.subs: dict[tuple[str, str], object] = {}  # (camera, transport) -> subscription

    def topic(self, cam: str) -> str:
        """The camera's topic as logs and /diagnostics name it: TOPIC[/compressed] while undecided."""
        base, transport = self.cameras[cam], self.chosen[cam]
        return base + TRANSPORTS[transport][0] if transport else f"{base}[/compressed]"

    def subscribe(self, on_image: OnImage, qos: QoSProfile) -> None:
        """Subscribe each camera on its transport, or on both while it is undecided."""
        for cam, base in self.cameras.items():
            for transport in [self.chosen[cam]] if self.chosen[cam] else list(TRANSPORTS):
                self.subs[cam, transport] = self.node.create_subscription(
                    MSG_TYPES[transport], base + TRANSPORTS[transport][0], partial(on_image, cam, transport), qos)

    def unsubscribe(self) -> None:
        for sub in self.subs.values():
            self.node.destroy_subscription(sub)
        self.subs.clear()

    def accepts(self, cam: str, transport: str) -> bool:
        """Whether a message on `transport` is on the camera's transport. A first message for a camera still
        being discovered settles it: that transport, unless the raw topic is published too (raw wins)."""
        if self.chosen[cam] is None:
            self.decide(cam, choose_transport(self.cameras[cam], self.published([cam])) or transport)
        return self.chosen[cam] == transport

    def settle(self) -> None:
        """Timer: settle the cameras whose transport now shows in the graph."""
        undecided = [cam for cam, transport in self.chosen.items() if transport is None]
        published = self.published(undecided)
        for cam in undecided:
            chosen = choose_transport(self.cameras[cam], published)
            if chosen:
                self.decide(cam, chosen)

    def published(self, cams: list[str]) -> dict[str, list[str]]:
        """TOPIC and TOPIC/compressed of these cameras -> the message types of their publishers (the graph
        also lists topics that only have subscribers, this node's own included)."""
        topics = [self.cameras[cam] + suffix for cam in cams for suffix, _ in TRANSPORTS.values()]
        return {t: [info.topic_type for info in self.node.get_publishers_info_by_topic(t)] for t in topics}

    def decide(self, cam: str, transport: str) -> None:
        self.chosen[cam] = transport
        self.on_decided(cam)
        other = next(t for t in TRANSPORTS if t != transport)
        if (cam, other) in self.subs:
            self.node.destroy_subscription(self.subs.pop((cam, other)))
        self.node.get_logger().info(f"camera {cam}: {self.topic(cam)} ({MSG_TYPES[transport].__name__}), "
                                    "the transport published")

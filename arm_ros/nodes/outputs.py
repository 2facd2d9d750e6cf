"""The live node's publishers: ~/reward (arm_ros_msgs/ArmReward), ~/advantage (Int8), ~/completion and
~/progress (Float32), and /diagnostics.

On a lifecycle node they are lifecycle publishers, made with `create_lifecycle_publisher` and released
with `destroy_lifecycle_publisher` (as ros2/demos' lifecycle_py talker does): the node's transitions
enable them on activate and disable them on deactivate, so nothing leaves the node while it is inactive.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from arm_ros_msgs.msg import ArmReward
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.lifecycle import LifecycleNode
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Float32, Int8

from arm_ros.pipeline.scorer import Score


class RewardOutputs:
    """The node's publishers, made at construction (configure) and released by `destroy` (cleanup)."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.lifecycle = isinstance(node, LifecycleNode)
        create = node.create_lifecycle_publisher if self.lifecycle else node.create_publisher
        self.pubs = {"reward": create(ArmReward, "~/reward", 10), "advantage": create(Int8, "~/advantage", 10),
                     "completion": create(Float32, "~/completion", 10), "progress": create(Float32, "~/progress", 10),
                     "diag": create(DiagnosticArray, "/diagnostics", 10)}

    def destroy(self) -> None:
        destroy = self.node.destroy_lifecycle_publisher if self.lifecycle else self.node.destroy_publisher
        for pub in self.pubs.values():
            destroy(pub)
        self.pubs.clear()

    def reward(self, newest_ns: int, score: Score, model_id: str) -> None:
        """One tick's outputs, stamped with the newest input stamp of the tick."""
        msg = ArmReward()
        msg.header.stamp = Time(nanoseconds=newest_ns).to_msg()
        p = np.array([0.0, 1.0, 0.0], np.float32) if score.probs is None else score.probs.astype(np.float32)
        msg.advantage = int(np.argmax(p)) - 1 if score.probs is not None else 0
        msg.advantage_probs = p
        msg.completion, msg.progress, msg.model_id = float(score.completion), float(score.progress), model_id
        msg.window_stamps = [Time(nanoseconds=s).to_msg() for s in score.window_stamps_ns]
        self.pubs["reward"].publish(msg)
        self.pubs["advantage"].publish(Int8(data=msg.advantage))
        self.pubs["completion"].publish(Float32(data=msg.completion))
        self.pubs["progress"].publish(Float32(data=msg.progress))

    def diagnostics(self, statuses: Sequence[DiagnosticStatus]) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = list(statuses)
        self.pubs["diag"].publish(array)

"""Conversions between rosbags message objects (the core's) and rclpy messages (the nodes').

Both follow the same .msg definitions, so a field-by-field copy is exact. Imported by nodes only.
"""
from __future__ import annotations

import numpy as np
from arm_ros_msgs.msg import ArmReward
from builtin_interfaces.msg import Time


def ros_time(t: object) -> Time:
    return Time(sec=int(t.sec), nanosec=int(t.nanosec))


def to_ros_reward(msg: object) -> ArmReward:
    out = ArmReward()
    out.header.stamp = ros_time(msg.header.stamp)
    out.header.frame_id = msg.header.frame_id
    out.advantage = int(msg.advantage)
    out.advantage_probs = np.asarray(msg.advantage_probs, dtype=np.float32)
    out.completion = float(msg.completion)
    out.progress = float(msg.progress)
    out.window_stamps = [ros_time(t) for t in msg.window_stamps]
    out.model_id = msg.model_id
    return out


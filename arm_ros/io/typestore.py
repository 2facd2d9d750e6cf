"""The rosbags typestore: ROS 2 Jazzy types plus arm_ros_msgs, registered from the same .msg files
that `msg_schemas/arm_ros_msgs` builds for rclpy, so recorded and live messages share one schema
and one RIHS01 type hash."""
from __future__ import annotations

from functools import lru_cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from arm_ros.core.resources import msg_dir

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
ARM_REWARD = "arm_ros_msgs/msg/ArmReward"
INTERVENTION_EVENT = "arm_ros_msgs/msg/InterventionEvent"


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"arm_ros_msgs/msg/{path.stem}"))
    store.register(types)
    return store


def stamp(t_ns: int) -> object:
    """builtin_interfaces/Time for a nanosecond timestamp."""
    time_cls = typestore().types["builtin_interfaces/msg/Time"]
    return time_cls(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def header(t_ns: int, frame_id: str = "") -> object:
    return typestore().types["std_msgs/msg/Header"](stamp=stamp(t_ns), frame_id=frame_id)

"""Load generator for online_bench: the trossen_aloha topics from a separate process, as a robot
publishes them: three 640x480 rgb8 cameras at 30 Hz and two 7-joint arms at 50 Hz, stamped now."""
from __future__ import annotations

import sys

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState

from arm_ros.core.presets import load_preset
from arm_ros.nodes.ros_env import configure_dds


def main() -> None:
    duration_s = float(sys.argv[1])
    configure_dds()
    rclpy.init()
    node = rclpy.create_node("online_bench_robot")
    preset = load_preset("trossen_aloha")
    frames = {}
    cams = {}
    for i, (cam, topic) in enumerate(preset.cameras.items()):
        cams[cam] = node.create_publisher(Image, topic, qos_profile_sensor_data)
        img = np.random.default_rng(i).integers(0, 255, (480, 640, 3), dtype=np.uint8)
        frames[cam] = Image(height=480, width=640, encoding="rgb8", step=640 * 3, data=img.tobytes())
    arms = [(node.create_publisher(JointState, s.topic, qos_profile_sensor_data), s) for s in preset.state]
    start = node.get_clock().now()

    def publish_cameras() -> None:
        now = node.get_clock().now().to_msg()
        for cam, pub in cams.items():
            frames[cam].header.stamp = now
            pub.publish(frames[cam])

    def publish_joints() -> None:
        now = node.get_clock().now()
        t = (now - start).nanoseconds / 1e9
        for pub, src in arms:
            js = JointState(name=list(src.names), position=[0.1 * np.sin(t + j) for j in range(7)])
            js.header.stamp = now.to_msg()
            pub.publish(js)

    node.create_timer(1 / 30, publish_cameras)
    node.create_timer(1 / 50, publish_joints)
    end = start.nanoseconds + int(duration_s * 1e9)
    while rclpy.ok() and node.get_clock().now().nanoseconds < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()

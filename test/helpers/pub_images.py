"""A second process for the DDS tests: publishes 640x480 rgb8 Images best-effort at 30 Hz."""
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image

from arm_ros.nodes.ros_env import configure_dds


def main() -> None:
    count, topic = int(sys.argv[1]), sys.argv[2]
    configure_dds()
    rclpy.init()
    node = rclpy.create_node("test_image_pub")
    pub = node.create_publisher(Image, topic, qos_profile_sensor_data)
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)  # matched on our side; give the subscriber's side a moment too
    frame = np.zeros((480, 640, 3), np.uint8)
    msg = Image(height=480, width=640, encoding="rgb8", step=640 * 3)
    for i in range(count):
        frame[:] = i % 256
        msg.header.stamp.sec = i
        msg.data = frame.tobytes()
        pub.publish(msg)
        time.sleep(1 / 30)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()

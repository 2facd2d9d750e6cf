"""A second process for the DDS tests: publishes N ArmReward messages once a subscriber matches."""
import sys
import time

import rclpy
import rclpy.duration
from arm_ros_msgs.msg import ArmReward
from builtin_interfaces.msg import Time
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from arm_ros.nodes.ros_env import configure_dds


def main() -> None:
    count = int(sys.argv[1])
    configure_dds()
    rclpy.init()
    node = rclpy.create_node("test_arm_reward_pub")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = node.create_publisher(ArmReward, "/test/reward", qos)
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    for i in range(count):
        msg = ArmReward()
        msg.header.stamp = Time(sec=100 + i, nanosec=500)
        msg.advantage = (i % 3) - 1
        msg.advantage_probs = [0.1, 0.2, 0.7]
        msg.completion = i / count
        msg.progress = 0.5
        msg.window_stamps = [Time(sec=100 + j) for j in range(max(0, i - 4), i + 1)]
        msg.model_id = "test-model"
        pub.publish(msg)
        time.sleep(0.02)
    # let reliable delivery finish before the participant goes away: wait until every sample is acknowledged
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=20))
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()

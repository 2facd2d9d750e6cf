"""Thin rclpy adapters over the ROS-free core: each node is parameters -> core call -> topics."""

__all__ = ["bag_annotator", "intervention_monitor", "live", "params", "player", "reward_lifecycle", "reward_node",
           "ros_env", "ros_msgs", "spin"]

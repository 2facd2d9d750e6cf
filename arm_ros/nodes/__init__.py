"""Thin rclpy adapters over the ROS-free core: each node is parameters -> core call -> topics."""

__all__ = ["bag_annotator", "intervention_monitor", "player", "reward_node", "ros_env", "ros_msgs", "spin"]

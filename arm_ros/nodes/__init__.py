"""Thin rclpy adapters over the ROS-free core: each node is parameters -> core call -> topics."""

__all__ = ["bag_annotator", "diagnostics", "intervention_monitor", "live", "outputs", "params", "player",
           "reward_lifecycle", "reward_node", "ros_env", "ros_msgs", "spin", "transport"]

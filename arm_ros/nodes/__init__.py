"""Thin rclpy adapters over the ROS-free core: each node is parameters -> core call -> topics."""

"""The ROS-free core: time, the one causal 1 Hz sampling rule, the per-message check (`messages`) and the one
image decoder (`images`), presets, labels, progress reconstruction, AW-BC weights, intervention rules, errors,
atomic writes, package resources and what the CPU runs natively (`cpu`).

Nothing here imports rclpy or arm_ros_msgs; the nodes and the offline tools share all of it.
"""
__all__ = ["atomic", "awbc", "cpu", "errors", "images", "intervention", "labels", "messages", "presets", "progress",
           "resources", "sampling", "time"]

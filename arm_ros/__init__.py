"""arm_ros: ARM (Advantage Reward Modeling) for bimanual ALOHA robots on ROS 2 Jazzy.

The modules directly under this package are the ROS-free core (presets, 1 Hz sampling, bag I/O,
tables, the sim); `arm_ros.nodes` holds the thin rclpy adapters on top.
"""

__version__ = "0.1.0"

"""Start reward_node with a topic preset and a model (for a ROS 2 Jazzy install with launch_ros).

    ros2 launch arm_ros reward_node.launch.py preset:=trossen_aloha model_path:=/path/to/checkpoint
"""
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    params = Path(get_package_share_directory("arm_ros")) / "config" / "reward_node.yaml"
    args = {
        "preset": "agilex",
        "model_path": "",
        "transport": "",
        "precision": "fp32",
        "use_sim_time": "false",
    }
    return LaunchDescription([
        *[DeclareLaunchArgument(name, default_value=value) for name, value in args.items()],
        Node(
            package="arm_ros",
            executable="reward_node",
            name="reward_node",
            output="screen",
            parameters=[str(params), {name: LaunchConfiguration(name) for name in args}],
        ),
    ])

"""ament_python set-up for arm_ros (works with colcon on a ROS install and with plain pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "arm_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    package_data={f"{PACKAGE}.labeler": ["static/*.html", "static/*.js", "static/*.css"]},  # the labelling page
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/config/presets", glob("config/presets/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/msg_schemas/arm_ros_msgs/msg", glob("msg_schemas/arm_ros_msgs/msg/*.msg")),
        (f"share/{PACKAGE}/models/arm_sim_cnn", glob("models/arm_sim_cnn/*")),
    ],
    install_requires=["setuptools"],
    extras_require={"ray": ["ray==2.61.0"]},  # arm annotate --ray (docs/scaling.md)
    zip_safe=True,
    maintainer="arm_ros developers",
    maintainer_email="arm-ros@example.com",
    description="ARM (Advantage Reward Modeling) for bimanual ALOHA robots on ROS 2 Jazzy.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "arm = arm_ros.cli:main",
            "bag_annotator = arm_ros.nodes.bag_annotator:main",
            "reward_node = arm_ros.nodes.reward_node:main",
            "reward_lifecycle_node = arm_ros.nodes.reward_lifecycle:main",
            "intervention_monitor = arm_ros.nodes.intervention_monitor:main",
            "sim_rollout = arm_ros.nodes.sim_rollout:main",
        ],
    },
)

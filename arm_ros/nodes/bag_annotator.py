"""bag_annotator: the offline annotator as a ROS node.

Takes the same inputs as `arm annotate` as parameters, annotates as fast as it can (the same
`arm_ros.annotate` code), optionally publishes each episode's ArmReward stream on `~/reward` for
visualisation, then exits (status 0, or 1 if a bag failed).

    ros2 run arm_ros bag_annotator --ros-args -p paths:="['/data/demos']" -p out:=/data/annotations \\
        -p preset:=trossen_aloha -p publish:=true
"""
from __future__ import annotations

import sys

import rclpy
from arm_ros_msgs.msg import ArmReward
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node

from arm_ros.core import awbc
from arm_ros.core.errors import ArmError
from arm_ros.core.presets import DEFAULT_PRESET, load_preset
from arm_ros.core.resources import resolve_model, user_cache_dir
from arm_ros.nodes.params import Param, declare
from arm_ros.nodes.ros_env import configure_dds
from arm_ros.nodes.ros_msgs import to_ros_reward
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.annotation import EpisodeAnnotation, reward_messages
from arm_ros.pipeline.engine import load_engine
from arm_ros.pipeline.weights import WeightOptions

PARAMS = [
    Param("paths", [], "bag directories, .mcap files or folders of them, to annotate"),
    Param("out", "annotations", "output directory"),
    Param("model_path", "", "checkpoint directory; empty = the bundled model"),
    Param("preset", DEFAULT_PRESET, "topic preset: a name in config/presets/ or a YAML file"),
    Param("mode", AnnotateOptions.mode, "mimo (the paper's parallel windows) | causal (the live node's sliding "
          "window)"),
    Param("horizon", WeightOptions.horizon, "AW-BC action horizon H, in control frames", 1, 1_000_000),
    Param("rule", WeightOptions.rule, "sample-weight rule: " + " | ".join(awbc.RULES)),
    Param("publish", False, "publish each episode's ArmReward stream on ~/reward"),
    Param("cache_dir", str(user_cache_dir()), "decoded-step cache directory"),
    Param("threads", 0, "torch CPU threads; 0 = torch's default", 0, 1024),
    Param("publish_wait_s", 5.0, "s; how long to wait for a subscriber before publishing", 0.0, 3600.0),
]


class BagAnnotator(Node):
    def __init__(self) -> None:
        super().__init__("bag_annotator")
        self.values = declare(self, PARAMS)
        self.publisher = self.create_publisher(ArmReward, "~/reward", 100)
        self.published = 0

    def param(self, name: str):
        return self.values[name]

    def run(self) -> int:
        paths = self.param("paths")
        if not paths:
            self.get_logger().error("parameter 'paths' is empty: give bag directories, .mcap files or folders")
            return 2
        engine = load_engine(resolve_model(self.param("model_path")), threads=self.param("threads") or None)
        opts = AnnotateOptions(mode=self.param("mode"),
                               weights=WeightOptions(horizon=self.param("horizon"), rule=self.param("rule")))
        annotations, failures = annotate(paths, self.param("out"), engine, load_preset(self.param("preset")), opts,
                                         cache_dir=self.param("cache_dir"),
                                         on_episode=lambda a: self.publish_episode(a, engine.model_id))
        for bag, error in failures.items():
            self.get_logger().error(f"skipped {bag}: {error}")
        self.get_logger().info(f"annotated {len(annotations)} bags into {self.param('out')}"
                               f" ({self.published} ArmReward messages published)")
        return 1 if failures else 0

    def publish_episode(self, annotation: EpisodeAnnotation, model_id: str) -> None:
        if not self.param("publish"):
            return
        deadline = self.get_clock().now() + Duration(seconds=self.param("publish_wait_s"))
        while self.publisher.get_subscription_count() == 0 and self.get_clock().now() < deadline:
            rclpy.spin_once(self, timeout_sec=0.05)
        for _, msg in reward_messages(annotation, model_id):
            self.publisher.publish(to_ros_reward(msg))
            self.published += 1
        self.publisher.wait_for_all_acked(Duration(seconds=5))  # reliable delivery before moving on


def main(args: list[str] | None = None) -> None:
    """Exit 0 when every bag was annotated, 1 when some failed, 2 when the node could not run at all
    (a bad parameter, a model or preset that does not load): then with one line on stderr."""
    configure_dds()
    rclpy.init(args=args)
    node = None
    try:
        node = BagAnnotator()
        code = node.run()
    except (ArmError, OSError, ValueError, ParameterException) as exc:
        print(f"bag_annotator: {' '.join(str(exc).split())}", file=sys.stderr)
        code = 2
    if node is not None:
        node.destroy_node()
    rclpy.shutdown()
    sys.exit(code)


if __name__ == "__main__":
    main()

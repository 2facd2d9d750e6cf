"""reward_lifecycle_node: reward_node as a managed (lifecycle) node, for systems brought up with
lifecycle_msgs transitions (a launch file's LifecycleNode, nav2's lifecycle manager, `ros2 lifecycle`).

The parameters are reward_node's, declared at construction. configure reads them, loads the
model (a checkpoint that does not load fails the transition with one error line) and makes the
publishers, lifecycle publishers (`create_lifecycle_publisher`, nodes/outputs.py), and the
discovery timer; activate enables the publishers, subscribes and starts the timer and the ticks, a
fresh episode each time; deactivate stops them and disables the publishers; cleanup and shutdown
release the model, the publishers and the timer, so a new configure rereads the parameters. The
node's name and topics are reward_node's.

    reward_lifecycle_node --ros-args -p preset:=trossen_aloha
    ros2 lifecycle set /reward_node configure && ros2 lifecycle set /reward_node activate
"""
from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from arm_ros.core.errors import ArmError
from arm_ros.nodes.params import declare, help_text
from arm_ros.nodes.reward_node import PARAMS, LiveReward
from arm_ros.nodes.spin import spin_node


class RewardLifecycleNode(LifecycleNode):
    """reward_node under lifecycle management: LiveReward lives from configure to cleanup."""

    def __init__(self) -> None:
        super().__init__("reward_node")
        declare(self, PARAMS)
        self.live: LiveReward | None = None

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.live = LiveReward(self, {p.name: self.get_parameter(p.name).value for p in PARAMS})
        except (ArmError, OSError, ValueError) as exc:
            self.get_logger().error(f"cannot configure: {exc}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        enabled = super().on_activate(state)  # the publishers first: the first tick must not be dropped
        self.live.activate()
        return enabled

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.live.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def release(self) -> None:
        if self.live is not None:
            self.live.destroy()
            self.live = None

    def destroy_node(self) -> None:
        self.release()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    spin_node(RewardLifecycleNode, "reward_lifecycle_node", args, usage=help_text(__doc__, PARAMS))


if __name__ == "__main__":
    main()

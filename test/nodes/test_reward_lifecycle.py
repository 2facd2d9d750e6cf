"""The managed reward node driven over DDS with lifecycle_msgs services (configure loads the model,
activate subscribes and ticks, deactivate stops), its publishers and timer made by configure with the
lifecycle API and released by cleanup and shutdown, and every node parameter described as
`ros2 param describe` shows it."""
from __future__ import annotations

import pytest
from helpers.dds import spin_until
from test_reward_node import FakeRobot, start_node, stopped

from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.testing.models import small_model

pytestmark = pytest.mark.ros

NODE = "/reward_node"
OUTPUTS = {f"{NODE}/reward", f"{NODE}/advantage", f"{NODE}/completion", f"{NODE}/progress", "/diagnostics"}


def call(node, srv_type, name: str, request):
    client = node.create_client(srv_type, name)
    try:
        assert client.wait_for_service(timeout_sec=60), f"{name} not offered"
        future = client.call_async(request)
        assert spin_until(node, future.done, 60), f"{name} did not answer"
        return future.result()
    finally:
        node.destroy_client(client)


def transition(node, transition_id: int) -> bool:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    return call(node, ChangeState, f"{NODE}/change_state", ChangeState.Request(
        transition=Transition(id=transition_id))).success


def state(node) -> str:
    from lifecycle_msgs.srv import GetState

    return call(node, GetState, f"{NODE}/get_state", GetState.Request()).current_state.label


def assert_described(descriptors, params) -> None:
    """What `ros2 param describe` shows: a description, the type, and a range for every number."""
    from rcl_interfaces.msg import ParameterType

    for p, d in zip(params, descriptors, strict=True):
        assert d.name == p.name and d.description == p.description and d.type == p.type, (p, d)
        if d.type == ParameterType.PARAMETER_INTEGER:
            assert [(r.from_value, r.to_value) for r in d.integer_range] == [(p.low, p.high)], p.name
        if d.type == ParameterType.PARAMETER_DOUBLE:
            assert [(r.from_value, r.to_value) for r in d.floating_point_range] == [(p.low, p.high)], p.name


@pytest.fixture
def robot(rclpy_context, trossen):
    node = rclpy_context.create_node("test_lifecycle_robot")
    yield FakeRobot(node, trossen)
    node.destroy_node()


def test_lifecycle_configure_activate_deactivate(robot, tmp_path):
    from arm_ros_msgs.msg import ArmReward
    from lifecycle_msgs.msg import Transition
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, SetParameters

    from arm_ros.nodes.reward_node import PARAMS

    rewards: list[ArmReward] = []
    robot.node.create_subscription(ArmReward, f"{NODE}/reward", rewards.append, 100)
    proc = start_node(f"model_path:={tmp_path}", "preset:=trossen_aloha", "rate_hz:=4.0",
                      module="arm_ros.nodes.reward_lifecycle")
    try:
        described = call(robot.node, DescribeParameters, f"{NODE}/describe_parameters",
                         DescribeParameters.Request(names=[p.name for p in PARAMS]))
        assert_described(described.descriptors, PARAMS)
        assert state(robot.node) == "unconfigured"
        assert not transition(robot.node, Transition.TRANSITION_CONFIGURE), "no checkpoint in model_path"
        bundled = Parameter(name="model_path", value=ParameterValue(type=ParameterType.PARAMETER_STRING))
        assert call(robot.node, SetParameters, f"{NODE}/set_parameters",
                    SetParameters.Request(parameters=[bundled])).results[0].successful
        assert transition(robot.node, Transition.TRANSITION_CONFIGURE) and state(robot.node) == "inactive"
        robot.publish_for(1.5)
        assert not rewards, "inactive: no ticks"
        assert transition(robot.node, Transition.TRANSITION_ACTIVATE) and state(robot.node) == "active"
        robot.publish_for(2.0)
        assert len(rewards) >= 4, "active: ticks at 4 Hz"
        assert transition(robot.node, Transition.TRANSITION_DEACTIVATE) and state(robot.node) == "inactive"
        robot.publish_for(0.3)  # let a reward already on the wire arrive
        n = len(rewards)
        robot.publish_for(1.5)
        assert len(rewards) == n, "deactivated: ticking stopped"
        assert transition(robot.node, Transition.TRANSITION_ACTIVATE)
        robot.publish_for(1.5)
        assert len(rewards) > n and len(rewards[n].window_stamps) == 1, "activated again: a new episode"
        assert transition(robot.node, Transition.TRANSITION_DEACTIVATE)
        assert transition(robot.node, Transition.TRANSITION_CLEANUP) and state(robot.node) == "unconfigured"
        assert transition(robot.node, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert state(robot.node) == "finalized"
    finally:
        log = stopped(proc)
    assert "cannot configure" in log and "not an arm_ros checkpoint" in log and "Traceback" not in log, log


def test_monitor_and_annotator_parameters_are_described(rclpy_context, tmp_path, monkeypatch):
    from arm_ros.nodes import bag_annotator, intervention_monitor

    monkeypatch.chdir(tmp_path)  # the monitor's default log path is relative
    for module, cls in ((intervention_monitor, intervention_monitor.InterventionMonitor),
                        (bag_annotator, bag_annotator.BagAnnotator)):
        node = cls()
        try:
            assert_described(node.describe_parameters([p.name for p in module.PARAMS]), module.PARAMS)
        finally:
            node.destroy_node()


def test_lifecycle_publishers_and_timer_exist_only_while_configured(rclpy_context, tmp_path):
    from rclpy.lifecycle import LifecyclePublisher, TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from arm_ros.nodes.reward_lifecycle import RewardLifecycleNode

    ok = TransitionCallbackReturn.SUCCESS
    node = RewardLifecycleNode()
    try:
        node.set_parameters([Parameter("model_path", value=str(save_checkpoint(small_model(), tmp_path / "m")))])

        def outputs() -> dict[str, object]:
            return {pub.topic_name: pub for pub in node.publishers if pub.topic_name in OUTPUTS}

        assert not outputs() and not list(node.timers), "unconfigured: nothing made yet"
        for _ in range(2):  # a second configure makes them afresh
            assert node.trigger_configure() == ok
            pubs, timer = outputs(), node.live.timer
            assert set(pubs) == OUTPUTS and all(isinstance(p, LifecyclePublisher) for p in pubs.values())
            assert not any(p.is_activated for p in pubs.values()) and list(node.timers) == [timer]
            assert timer.is_canceled(), "inactive: no discovery"
            assert node.trigger_activate() == ok
            assert all(p.is_activated for p in pubs.values()) and not timer.is_canceled()
            assert node.trigger_deactivate() == ok
            assert not any(p.is_activated for p in pubs.values()) and timer.is_canceled()
            assert node.trigger_cleanup() == ok
            assert node.live is None and not outputs() and not list(node.timers), "cleanup releases them"
        assert node.trigger_configure() == ok and outputs()
        assert node.trigger_shutdown() == ok
        assert node.live is None and not outputs() and not list(node.timers), "shutdown releases them"
    finally:
        node.destroy_node()

"""The transfer expert (arm_ros.sim.expert) cutting in on the scripted operator wherever it is: it finishes
the task by the sim truth's rule from an untouched cube, mid-carry, a dropped cube and a miss; says
why it cannot for a cube out of reach or off the table; starts from the arms' current pose; and its
commands, as leader-arm positions, trip the intervention monitor's leader-motion takeover over DDS.
Physics only, no renders."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from helpers.dds import spin_until

from arm_ros.core.intervention import TAKEOVER_START
from arm_ros.core.presets import load_preset
from arm_ros.sim.expert import OPEN, Expert, look, scripted_episode, take_over
from arm_ros.sim.ik import ARM_QPOS
from arm_ros.sim.record import JOINT_NAMES

MAX_S = 30.0  # a takeover from any of these states ends within 11 s of sim time unless it has to re-plan


def arm_joints(qpos: np.ndarray) -> np.ndarray:
    """Both arms' 6 joints from the full physics qpos, in the action's order (left, right)."""
    return np.r_[qpos[ARM_QPOS[0]], qpos[ARM_QPOS[1]]]


def action_joints(actions: np.ndarray) -> np.ndarray:
    return actions[..., np.r_[0:6, 7:13]]


@pytest.fixture(scope="module")
def carry():
    """Seed 2's scripted success cut at 4.5 s, the cube in the right gripper on its way to the middle:
    the joints at the cut and the expert's takeover from there."""
    episode = scripted_episode(2, "success", 4.5)
    joints = arm_joints(episode.env.physics.data.qpos)
    return joints, episode.steps, take_over(episode, max_s=MAX_S)


def test_untouched_cube_is_picked_and_handed_over():
    episode = scripted_episode(0, "success", 0.5)  # the right arm on its way, the cube where it was put
    takeover = take_over(episode, max_s=MAX_S)
    assert takeover.stages == ["pick"] and takeover.outcome == "success", takeover
    assert takeover.success and takeover.progress[-1] == 1.0
    assert takeover.progress[0] < 0.3  # it started from the reach, not from a later stage


def test_cube_in_the_right_gripper_is_carried_and_handed_over(carry):
    _, _, takeover = carry
    assert takeover.stages == ["carry"] and takeover.success, takeover
    assert takeover.progress[0] > 0.4  # held at the cut


def test_dropped_cube_is_grasped_again_where_it_lies():
    """The drop variant past its drop: the cube lies where it fell, the right gripper open above it."""
    episode = scripted_episode(1, "drop", 7.0)
    fell = look(episode.env, episode.ik).cube
    start = np.array(episode.truth["cube"][0])
    assert fell[2] < 0.03 and np.linalg.norm(fell[:2] - start[:2]) > 0.01, "the drop moved the cube"
    takeover = take_over(episode, max_s=MAX_S)
    assert takeover.stages[0] == "pick" and takeover.success, takeover
    assert takeover.progress[0] < 0.4 < takeover.progress.max()  # fallen at the cut, then held again


def test_after_a_miss_the_gripper_opens_before_it_grasps_again():
    """The miss variant hovering in the middle with its gripper shut on nothing."""
    episode = scripted_episode(4, "miss", 7.0)
    assert look(episode.env, episode.ik).grippers[1] < 0.2  # shut (fully open reads 0.97)
    takeover = take_over(episode, max_s=MAX_S)
    assert takeover.stages[0] == "pick" and takeover.success, takeover
    right_gripper = takeover.actions[:, 13]
    opened = np.flatnonzero(right_gripper >= OPEN - 1e-6)
    assert opened.size, "the right gripper never opened"
    assert (np.diff(right_gripper[:opened[0] + 1]) >= 0).all(), "it opens from where it was, straight away"
    assert (right_gripper[opened[0]:] < 0.05).any(), "then shuts on the cube"


@pytest.mark.parametrize("place, reason", [((-0.45, 0.9, 0.02), "out of the right arm's reach"),
                                           ((0.1, 0.5, -0.3), "off the table")])
def test_a_cube_it_cannot_reach_is_refused_with_a_reason(place, reason):
    episode = scripted_episode(3, "success", 0.5)
    physics = episode.env.physics
    physics.named.data.qpos["red_box_joint"][:3] = place
    physics.named.data.qvel["red_box_joint"][:] = 0
    physics.forward()
    plan = Expert(episode.ik).plan(episode.env)
    assert plan.status == "cannot" and reason in plan.reason and plan.timelines is None
    takeover = take_over(episode, max_s=MAX_S)
    assert takeover.outcome == "cannot" and reason in takeover.reason and not takeover.success
    assert len(takeover.actions) == 0 and len(takeover.progress) == 1  # it did nothing: one look


def test_commands_start_at_the_current_pose_and_move_smoothly(carry):
    joints, _, takeover = carry
    steps = action_joints(takeover.actions)
    assert np.abs(steps[0] - joints).max() < 1e-3, "the first command is where the arms are"
    assert np.abs(np.diff(steps, axis=0)).max() < 0.05, "no jumps: under 2.5 rad/s at 50 Hz"
    assert np.ptp(steps, axis=0).max() > 0.3, "and they do move"


@pytest.mark.ros
def test_the_takeover_trips_the_monitors_leader_detection(rclpy_context, tmp_path, carry):
    """The expert's joint commands published as the leader arms (still while the policy drove, then the
    takeover's): the intervention monitor, detecting takeovers from leader motion with its default
    threshold and window, starts a takeover within a second of the expert's first command."""
    from arm_ros_msgs.msg import InterventionEvent
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    _, cut_step, takeover = carry
    node = rclpy_context.create_node("test_expert_leader")
    events: list = []
    node.create_subscription(InterventionEvent, "/intervention_monitor/events", events.append, 10)
    clock = node.create_publisher(Clock, "/clock", 10)
    leaders = [node.create_publisher(JointState, topic, 50) for topic in load_preset("trossen_aloha").leader]
    proc = subprocess.Popen([sys.executable, "-m", "arm_ros.nodes.intervention_monitor", "--ros-args",
                             "-p", "takeover_source:=leader", "-p", "preset:=trossen_aloha", "-p", "use_sim_time:=true",
                             "-p", f"log_path:={tmp_path / 'log.parquet'}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = 1_700_000_000 * 10**9
    dt_ns = round(takeover.dt * 1e9)
    cut_ns = t0 + cut_step * dt_ns
    try:
        assert spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in leaders), 60)
        # the leader arms held still while the policy drove (1 s), then the expert's first 2 s
        positions = [takeover.actions[0]] * 50 + list(takeover.actions[:100])
        for i, action in enumerate(positions):
            t = cut_ns + (i - 50) * dt_ns
            stamp = Clock()
            stamp.clock.sec, stamp.clock.nanosec = t // 10**9, t % 10**9
            clock.publish(stamp)
            for arm, pub in enumerate(leaders):
                msg = JointState(name=list(JOINT_NAMES[:7]), position=[float(v) for v in action[7 * arm: 7 * arm + 7]])
                msg.header.stamp = stamp.clock
                pub.publish(msg)
            rclpy_context.spin_once(node, timeout_sec=0.005)
        spin_until(node, lambda: any(e.kind == TAKEOVER_START for e in events), 10)
    finally:
        proc.terminate()
        log = proc.communicate(timeout=10)[0]
        node.destroy_node()
    starts = [e for e in events if e.kind == TAKEOVER_START]
    assert starts and starts[0].reason == "leader_motion", log
    t_start = starts[0].header.stamp.sec * 10**9 + starts[0].header.stamp.nanosec
    assert cut_ns < t_start <= cut_ns + 10**9, (t_start - cut_ns) / 1e9

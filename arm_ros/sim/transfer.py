"""The transfer-cube task as the recorder drives it: both arms' timelines (arm_ros.sim.script), the
state the script reads, what the truth records per control step and the dense progress from it
(arm_ros.sim.truth)."""
from __future__ import annotations

import numpy as np

OBJECT_JOINT = "red_box_joint"


def orientations(ik, qpos0: np.ndarray) -> dict:
    """The grip-site rotations the script names, from the arms' starting poses: (rotations, start poses)."""
    from scipy.spatial.transform import Rotation

    poses = [ik.site_pose(qpos0, arm) for arm in (0, 1)]
    side = {0: Rotation.from_matrix(poses[0][1]), 1: Rotation.from_matrix(poses[1][1])}
    pick = side[1] * Rotation.from_euler("y", 60, degrees=True)  # right gripper tilted down to pick
    # the left gripper turns its fingers vertical so they pinch the cube's top and bottom faces,
    # clear of the right gripper's fingers on its sides
    handover = side[0] * Rotation.from_euler("x", 90, degrees=True)
    right = {"pick": lambda s: pick, "pick_aligned": lambda s: Rotation.from_euler("z", s["cube_yaw"]) * pick}
    # "flat": the left gripper's fingers back to horizontal, so that opening lets the cube go (the long task)
    return {"right": right, "left": {"side": lambda s: handover, "flat": lambda s: side[0]},
            "start": {arm: (poses[arm][0], side[arm], 0.5) for arm in (0, 1)}}


def timelines(variant: str, slowdown: float, rng: np.random.RandomState, ik, qpos0: np.ndarray):
    """Both arms' scripted timelines and their starting commands (grip-site pose, gripper)."""
    from arm_ros.sim import script

    rot = orientations(ik, qpos0)
    right_segments, left_segments = script.build(variant, rng, slowdown)
    return ({1: script.ArmTimeline(right_segments, rot["right"]), 0: script.ArmTimeline(left_segments, rot["left"])},
            rot["start"])


def state(physics) -> dict:
    """What the script's targets read: the cube's position and folded yaw."""
    from arm_ros.sim.script import cube_yaw

    box = physics.named.data.qpos[OBJECT_JOINT]
    return {"cube": box[:3].copy(), "cube_yaw": cube_yaw(box[3:7])}


def observe(physics, s: dict, ee: list) -> dict:
    """The truth's per-step sample: contact flags, the cube's and the right grip site's positions."""
    from arm_ros.sim.truth import contact_flags

    return {"flags": contact_flags(physics), "cube": s["cube"], "grip": ee[1][0]}


def progress(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Dense progress per control step, and no extra truth."""
    from arm_ros.sim.truth import dense_progress

    return dense_progress(truth["flags"], truth["cube"], truth["grip"]), {}

"""Ground truth from the sim state: contacts (as gym-aloha's reward reads them) and dense progress in
[0, 1] (reach, lift, carry, handover); the tri-state labels per 1 Hz interval follow from it by
the labelling rule, `arm_ros.core.labels.labels_from_progress`.

gym-aloha's stage reward flickers as contacts make and break within a grasp, so contact flags are
smoothed with a centred median over 0.5 s before they define a stage.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import median_filter

from arm_ros.sim.script import MEET

SMOOTH_STEPS = 25  # 0.5 s at 50 Hz

CUBE_GEOM = "red_box"
FINGERS = {
    "left": ("vx300s_left/10_left_gripper_finger", "vx300s_left/10_right_gripper_finger"),
    "right": ("vx300s_right/10_left_gripper_finger", "vx300s_right/10_right_gripper_finger"),
}


def contact_flags(physics) -> tuple[bool, bool, bool]:
    """(left gripper touches cube, right gripper touches cube, cube touches table)."""
    ids = _geom_ids(physics)
    n = physics.data.ncon
    g1, g2 = physics.data.contact.geom1[:n], physics.data.contact.geom2[:n]
    other = np.r_[g2[g1 == ids["cube"]], g1[g2 == ids["cube"]]]  # what touches the cube
    return (bool(np.isin(other, ids["left"]).any()), bool(np.isin(other, ids["right"]).any()),
            bool((other == ids["table"]).any()))


def _geom_ids(physics) -> dict:
    """Geom ids of the cube, each gripper's fingers and the table, looked up once per model (the
    contacts are compared by id: by name it cost as much as a physics step)."""
    cached = getattr(physics, "_arm_geom_ids", None)
    if cached is None:
        gid = lambda name: physics.model.name2id(name, "geom")  # noqa: E731
        cached = {"cube": gid(CUBE_GEOM), "table": gid("table"),
                  **{side: [gid(f) for f in fingers] for side, fingers in FINGERS.items()}}
        physics._arm_geom_ids = cached
    return cached


def smooth_contacts(flags: np.ndarray) -> np.ndarray:
    """(N, 3) contact flags with the flicker of a grasp taken out: a centred median over 0.5 s."""
    return median_filter(flags.astype(np.uint8), size=(SMOOTH_STEPS, 1), mode="nearest").astype(bool)


def dense_progress(flags: np.ndarray, cube: np.ndarray, right_grip: np.ndarray) -> np.ndarray:
    """Progress per control step from (N, 3) contact flags, (N, 3) cube and right grip positions."""
    left, right, table = smooth_contacts(flags).T
    z_rest = cube[0, 2]
    d0 = max(np.linalg.norm(right_grip[0] - cube[0]), 1e-3)
    reach = 0.3 * (1 - np.clip(np.linalg.norm(right_grip - cube, axis=1) / d0, 0, 1))
    lift = np.clip((cube[:, 2] - z_rest) / 0.10, 0, 1)
    carry = 1 - np.clip(np.linalg.norm(cube - MEET, axis=1) / 0.3, 0, 1)
    progress = reach.copy()
    progress[right & table] = 0.35
    held = right & ~table & ~left
    progress[held] = 0.4 + 0.15 * lift[held] + 0.25 * carry[held]
    # Once the left gripper has touched the cube in the air, the handover has begun: contact can
    # break for a moment while its fingers settle, which is not a regression.
    handover = np.zeros_like(left)
    for i in range(1, len(left)):
        handover[i] = ~table[i] & (left[i] | (handover[i - 1] & right[i]))
    both = handover & right
    progress[both] = 0.85
    done = left & ~right & ~table
    progress[done] = 1.0
    return progress.astype(np.float32)

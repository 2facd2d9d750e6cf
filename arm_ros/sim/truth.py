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
    pairs = set()
    for c in physics.data.contact[: physics.data.ncon]:
        a, b = physics.model.id2name(c.geom1, "geom"), physics.model.id2name(c.geom2, "geom")
        pairs.add((a, b))
        pairs.add((b, a))
    left = any((CUBE_GEOM, f) in pairs for f in FINGERS["left"])
    right = any((CUBE_GEOM, f) in pairs for f in FINGERS["right"])
    return left, right, (CUBE_GEOM, "table") in pairs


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

"""The long-horizon task: three transfers of the cube in a row. In stages 1 and 2 the right arm picks
the cube and hands it to the left arm, which lowers it over a spot on the right arm's side and lets it
drop the last 8 cm (as low as its horizontal grasp reaches there); in stage
3 the handover ends the episode with the cube held in the air by the left gripper, as the transfer does.

Variants: `success`, or one flaw in one stage: `drop{k}` (the cube falls in stage k and stays: the
episode fails there), `regrasp{k}` (it falls and the right arm picks it up again), `stall{k}` (the
operator hesitates holding it), `miss{k}` (the right gripper closes beside it and hovers: fails).
The other stages run clean.

Progress: stage k of 3 covers [(k-1)/3, k/3]. Within stages 1 and 2 the transfer's dense progress
(arm_ros.sim.truth) fills 0.85 of the stage and putting the cube down the rest (how far it has been
lowered, then 1 once it rests released); stage 3 is the transfer's progress. A stage starts where the
last one put its cube down; `stage_starts` in the truth gives the 1 Hz tick at which each stage
reached in the episode begins.
"""
from __future__ import annotations

import numpy as np

from arm_ros.sim import script, transfer
from arm_ros.sim.script import CLOSED, LEFT_GRASP, OPEN, Segment, fixed_target
from arm_ros.sim.tasks import LONG_VARIANTS as VARIANTS
from arm_ros.sim.tasks import STAGES
from arm_ros.sim.truth import dense_progress, smooth_contacts

FAILS = ("drop", "miss")  # flaws that end the episode in their stage
PLACES = ((0.06, 0.56), (0.10, 0.46))  # where the left arm puts the cube down after stages 1 and 2 (x, y)
CUBE_REST_Z = 0.02  # the cube's centre resting on the table (its half size)
SET_DOWN_HEIGHT = 0.08  # the cube's height above its resting place when the left gripper lets it go
HANDOVER_SHARE = 0.85  # of a put-down stage, the part the transfer fills
STEPS_PER_TICK = 50  # control steps per 1 Hz tick (gym-aloha's 50 Hz control)
RIGHT_FOREARM_ROLL = "vx300s_right/forearm_roll"
YAW_TOLERANCE = np.radians(2.0)  # a cube this little the wrong way is picked as it lies
LYING_MARGIN = 0.01  # the cube's centre at most this far above its resting height: lying on the table

OBJECT_JOINT = transfer.OBJECT_JOINT
observe = transfer.observe


def face_yaw(quat_wxyz: np.ndarray) -> float:
    """The yaw of the cube's side faces folded into [-45, 45] degrees, whichever face is up. A set-down
    cube can land upside down, where script.cube_yaw's Euler angle (kept as it is for the transfer's
    recorded episodes) points the fingers at its edges."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = quat_wxyz
    axes = Rotation.from_quat([x, y, z, w]).as_matrix()
    up = int(np.argmax(np.abs(axes[2])))
    side = axes[:, (up + 1) % 3]
    return float((np.arctan2(side[1], side[0]) + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def reachable_yaw(yaw: float, forearm_roll: float) -> float:
    """The right gripper's yaw for picking a cube whose faces are at `yaw` (folded into [-45, 45]), turned
    the way its wrist can turn from where it is. The first pick leaves the arm with forearm roll and
    wrist rotate at opposite joint limits (+-pi): from there the IK can yaw the pitched gripper one way
    only (to negative yaw with the roll at +pi, to positive at -pi), and a cube set down 20 degrees the other way made it stall against the limits, then jump to
    another solution and shove the cube away (stage 2 failed in most seeds). A cube looks the same
    every 90 degrees, so the same faces are also reachable at yaw -+ 90 in the free direction."""
    wrong_way = yaw > YAW_TOLERANCE if forearm_roll > 0 else yaw < -YAW_TOLERANCE
    return float(yaw - np.copysign(np.pi / 2, yaw)) if wrong_way else yaw


def state(physics) -> dict:
    """What the script's targets read: the cube's position and the yaw of its side faces, turned the way
    the right wrist can turn while the cube lies on the table (only the right arm picks it there; the
    left gripper's handover grasp in the air reads the folded yaw)."""
    box = physics.named.data.qpos[OBJECT_JOINT]
    yaw = face_yaw(box[3:7])
    if box[2] < CUBE_REST_Z + LYING_MARGIN:
        yaw = reachable_yaw(yaw, float(physics.named.data.qpos[RIGHT_FOREARM_ROLL][0]))
    return {"cube": box[:3].copy(), "cube_yaw": yaw}


def parse(variant: str) -> tuple[str, int | None]:
    """('drop', 2) for 'drop2', ('success', None) for 'success'."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    return (variant, None) if variant == "success" else (variant[:-1], int(variant[-1]))


def _put_down(place: tuple[float, float], k: float) -> list[Segment]:
    """The left arm's put-down: over the spot, fingers turned horizontal (the cube, held between vertical
    fingers, rests on the lower one: opening them would not let it go), down as low as the horizontal
    grasp reaches there (the cube 8 cm above the table: lower, the forearm would meet the table), open,
    back up and away."""
    grip = np.array([place[0], place[1], CUBE_REST_Z]) + LEFT_GRASP
    return [Segment(1.5 * k, fixed_target(grip + [0, 0, 0.14], "side", CLOSED)),
            Segment(1.0 * k, fixed_target(grip + [0, 0, 0.14], "flat", CLOSED)),
            Segment(1.2 * k, fixed_target(grip + [0, 0, SET_DOWN_HEIGHT], "flat", CLOSED)),
            Segment(0.6 * k, fixed_target(grip + [0, 0, SET_DOWN_HEIGHT], "flat", OPEN)),
            Segment(1.2 * k, fixed_target(grip + [-0.12, 0, 0.16], "flat", OPEN))]


def _hold(duration: float) -> list[Segment]:
    return [Segment(duration, None)] if duration > 0 else []


def build(variant: str, rng: np.random.RandomState, slowdown: float) -> tuple[list[Segment], list[Segment]]:
    """Right-arm and left-arm segments: the stages one after another, each arm waiting for the other."""
    flaw, flaw_stage = parse(variant)
    right: list[Segment] = []
    left: list[Segment] = []
    for stage in range(1, STAGES + 1):
        kind = flaw if stage == flaw_stage else "success"
        r, lf = script.build(kind, rng, slowdown)
        end = max(sum(s.duration for s in r), sum(s.duration for s in lf))
        right += r + _hold(end - sum(s.duration for s in r))
        left += lf + _hold(end - sum(s.duration for s in lf))
        if kind in FAILS:
            break
        if stage < STAGES:
            put = _put_down(PLACES[stage - 1], slowdown)
            left += put
            right += _hold(sum(s.duration for s in put))
    return right, left


def timelines(variant: str, slowdown: float, rng: np.random.RandomState, ik, qpos0: np.ndarray):
    """Both arms' scripted timelines and their starting commands (grip-site pose, gripper)."""
    rot = transfer.orientations(ik, qpos0)
    right_segments, left_segments = build(variant, rng, slowdown)
    return ({1: script.ArmTimeline(right_segments, rot["right"]), 0: script.ArmTimeline(left_segments, rot["left"])},
            rot["start"])


def _put_down_progress(cube_z: np.ndarray, placed: np.ndarray) -> np.ndarray:
    """From the handover's end: how far the cube has come down towards the table, 1 once it rests released."""
    lowered = np.clip((cube_z[0] - cube_z) / max(cube_z[0] - CUBE_REST_Z, 1e-3), 0, 1)
    return np.where(placed, 1.0, np.minimum(lowered, 0.99))


def progress(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Dense progress across the stages, and the stage starts (control step and 1 Hz tick)."""
    flags, cube, grip = truth["flags"], truth["cube"], truth["grip"]
    left, _, table = smooth_contacts(flags).T
    out = np.zeros(len(flags), np.float32)
    starts, start = [], 0
    for stage in range(1, STAGES + 1):
        starts.append(start)
        p = dense_progress(flags[start:], cube[start:], grip[start:])
        done = np.flatnonzero(p >= 1.0)
        if stage == STAGES or not len(done):
            out[start:] = (stage - 1 + p) / STAGES
            break
        h = start + int(done[0])
        placed = table[h:] & ~left[h:]
        end = h + int(np.argmax(placed)) if placed.any() else len(flags)
        out[start:h] = (stage - 1 + HANDOVER_SHARE * p[:h - start]) / STAGES
        share = HANDOVER_SHARE + (1 - HANDOVER_SHARE) * _put_down_progress(cube[h:end, 2], placed[:end - h])
        out[h:end] = (stage - 1 + share) / STAGES
        if end == len(flags):
            break
        start = end
    return out, {"stages": STAGES, "stage_start_steps": starts,
                 "stage_starts": [int(np.ceil(s / STEPS_PER_TICK)) for s in starts]}

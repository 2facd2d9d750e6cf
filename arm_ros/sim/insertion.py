"""The insertion task (gym-aloha's InsertionTask): the left arm picks the socket, the right arm the peg,
both lift, they meet in the middle and the peg goes into the socket until it touches the pin inside.

Variants, as for the transfer (arm_ros.sim.script):
- success: both picks, the meeting, the insertion.
- drop: the right gripper opens while carrying the peg to the meeting; it falls and stays (fails).
- regrasp: as drop, then the right arm picks the peg up again where it landed and inserts it.
- stall: the operator hesitates holding both objects in the air, then finishes.
- miss: the right gripper closes beside the peg (past its end), lifts nothing; the left arm brings
  the socket to the meeting and waits (fails).

The insertion is closed loop, as a teleoperator's is: the right arm first stops with the peg's tip a
few centimetres in front of the socket's mouth, then corrects its command by the error it sees (the
held peg sags and tilts in the gripper), then slides the peg in slowly along the socket's axis.

Progress from the sim state: both arms' shares (each: reach, grasp, carry its object to its meeting
position) fill 0.5; with both objects in the air, bringing the peg's tip the last 10 cm to the
socket's mouth fills 0.25; the tip going into the socket (2 cm from the mouth to the pin) the rest,
and 1 once the peg touches the pin with both objects off the table: gym-aloha's reward 4.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from arm_ros.sim import script
from arm_ros.sim.script import CLOSED, OPEN, Segment, fixed_target
from arm_ros.sim.tasks import VARIANTS
from arm_ros.sim.truth import FINGERS, SMOOTH_STEPS

OBJECT_JOINT = "red_peg_joint"  # the policy sidecar's object pose: the peg
SOCKET_JOINT = "blue_socket_joint"
PEG_HALF = 0.06  # half the peg's length (x): its tip is this far from its centre
MOUTH = 0.06  # the socket's open ends, from its centre along its axis (x)
PIN_DEPTH = 0.02  # from the mouth to the pin's end: how deep the tip goes before it touches the pin
LATERAL_CLEARANCE = 0.008  # the peg (2 cm square) inside the socket's bore (3.6 cm square)
MEET = np.array([0.0, 0.5, 0.22])  # where the socket's mouth waits for the peg
SOCKET_AT = MEET - [MOUTH, 0, 0]  # the socket's centre there
APPROACH = 0.10  # the peg's tip stops this far in front of the mouth when it arrives
PEG_AT = MEET + [PEG_HALF + APPROACH, 0, 0]  # the peg's centre then
INSIDE = LATERAL_CLEARANCE + 0.004  # the tip's centre this near the socket's axis is in its bore (a tilted peg's too)
# Grip-site offsets from each object's centre. The peg's is below where the fingertips can go (they meet
# the table first): the gripper closes as low as it gets, and the peg hangs from the fingertips.
PEG_GRASP = (0.0, 0.0, 0.03)
SOCKET_GRASP = (0.0, 0.0, 0.01)
MISS_OFFSET = (0.10, 0.12)  # the miss variant's grip site past the peg's end, metres from its centre along x
# Each gripper's tilt down from its starting pose, degrees. At 60 the right one's fingertips meet the
# table above the 2 cm peg and it pivots 30 degrees in the grasp; at 90 they cannot close on it.
PEG_TILT, SOCKET_TILT = 75.0, 60.0


def _x_axis(quat_wxyz: np.ndarray) -> np.ndarray:
    """The body's x axis in the world (the rotation matrix's first column), without building a Rotation."""
    w, x, y, z = quat_wxyz
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


def state(physics) -> dict:
    """What the script's targets read: both objects' centres, the peg's yaw (folded: it looks the same
    turned by 180 degrees), its tip (the end that goes in, towards -x) and the socket's axis (towards +x)."""
    d = physics.named.data
    peg, socket = d.qpos[OBJECT_JOINT], d.qpos[SOCKET_JOINT]
    peg_axis, socket_axis = _x_axis(peg[3:7]), _x_axis(socket[3:7])
    peg_axis = peg_axis if peg_axis[0] >= 0 else -peg_axis
    yaw = float(np.arctan2(peg_axis[1], peg_axis[0]))
    return {"peg": peg[:3].copy(), "socket": socket[:3].copy(), "peg_yaw": yaw, "tip": peg[:3] - PEG_HALF * peg_axis,
            "socket_axis": socket_axis if socket_axis[0] >= 0 else -socket_axis}


class _Timeline(script.ArmTimeline):
    """An arm's timeline whose targets also read the arm's current command (`state["command"]`), so that
    a correction can move the command by the error seen."""

    def command(self, t: float, state: dict, pos: np.ndarray, rot: Rotation, grip: float
                ) -> tuple[np.ndarray, Rotation, float]:
        return super().command(t, {**state, "command": pos}, pos, rot, grip)


def _on(obj: str, offset: tuple[float, float, float], orientation: str, grip: float, yawed: bool = False):
    """A target relative to an object's centre; with `yawed`, the offset turns with the peg's yaw."""
    def target(s: dict):
        off = Rotation.from_euler("z", s["peg_yaw"]).apply(offset) if yawed else np.asarray(offset)
        return s[obj] + off, orientation, grip
    return target


def _tip_to(gap: float, grip: float = CLOSED):
    """The right arm's command moved by the error between the peg's tip and the point `gap` in front of
    the socket's mouth along its axis (negative: inside)."""
    def target(s: dict):
        goal = s["socket"] + (MOUTH + gap) * s["socket_axis"]
        return s["command"] + (goal - s["tip"]), "pick", grip
    return target


def _pick(obj: str, grasp: tuple[float, float, float], k: float, yawed: bool = False) -> list[Segment]:
    dx, dy, dz = grasp
    orientation = "pick_aligned" if yawed else "pick"
    return [Segment(1.5 * k, _on(obj, (dx, dy, dz + 0.10), orientation, OPEN, yawed)),
            Segment(1.0 * k, _on(obj, (dx, dy, dz), orientation, OPEN, yawed)),
            Segment(0.6 * k, _on(obj, (dx, dy, dz), orientation, CLOSED, yawed)),
            Segment(1.0 * k, _on(obj, (dx, dy, dz + 0.12), orientation, CLOSED, yawed))]


def _duration(segments: list[Segment]) -> float:
    return sum(s.duration for s in segments)


def _hold(duration: float) -> list[Segment]:
    return [Segment(duration, None)] if duration > 0 else []


def build(variant: str, rng: np.random.RandomState, slowdown: float) -> tuple[list[Segment], list[Segment]]:
    """Right-arm (peg) and left-arm (socket) segments for one episode of `variant`."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    k = slowdown
    left = _pick("socket", SOCKET_GRASP, k) + [Segment(1.5 * k, fixed_target(SOCKET_AT + SOCKET_GRASP, "pick", CLOSED))]
    if variant == "miss":
        off = rng.uniform(*MISS_OFFSET)
        side = rng.uniform(-0.01, 0.01)
        right = [Segment(1.5 * k, _on("peg", (off, side, 0.10), "pick", OPEN)),
                 Segment(1.0 * k, _on("peg", (off, side, PEG_GRASP[2]), "pick", OPEN)),
                 Segment(0.6 * k, _on("peg", (off, side, PEG_GRASP[2]), "pick", CLOSED)),
                 Segment(1.0 * k, _on("peg", (off, side, 0.12), "pick", CLOSED)),
                 Segment(1.5 * k, fixed_target(PEG_AT, "pick", CLOSED)),
                 Segment(3.0 * k, None)]
        return right, left + _hold(_duration(right) - _duration(left))
    right = _pick("peg", PEG_GRASP, k)
    if variant in ("drop", "regrasp"):
        drop_at = MEET + [rng.uniform(0.12, 0.16), rng.uniform(-0.04, 0.04), rng.uniform(-0.08, -0.04)]
        right += [Segment(1.0 * k, fixed_target(drop_at, "pick", CLOSED)),
                  Segment(0.4 * k, fixed_target(drop_at, "pick", OPEN)),
                  Segment(1.5 * k, None)]
        if variant == "drop":
            right += [Segment(2.5 * k, fixed_target(drop_at + [0.05, 0, 0.05], "pick", OPEN)), Segment(1.0 * k, None)]
            return right, left + _hold(_duration(right) - _duration(left))
        right += _pick("peg", PEG_GRASP, k, yawed=True)  # from where it landed
    right += [Segment(1.5 * k, fixed_target(PEG_AT, "pick", CLOSED))]
    right += _hold(_duration(left) - _duration(right))  # until the socket is there
    if variant == "stall":  # both objects held still in the air, face to face
        right += [Segment(rng.uniform(2.5, 4.0) * k, None)]
    right += [Segment(1.0 * k, _tip_to(0.03)),
              Segment(0.4 * k, None),
              Segment(0.6 * k, _tip_to(0.02)),
              Segment(0.3 * k, None),
              Segment(2.0 * k, _tip_to(-PIN_DEPTH - 0.005)),
              Segment(1.0 * k, None)]
    return right, left + _hold(_duration(right) - _duration(left))


def orientations(ik, qpos0: np.ndarray) -> dict:
    """Both grippers tilted down from their starting poses (PEG_TILT, SOCKET_TILT), fingers closing along
    y; the right one also turned with a fallen peg's yaw for a regrasp."""
    poses = [ik.site_pose(qpos0, arm) for arm in (0, 1)]
    side = {arm: Rotation.from_matrix(poses[arm][1]) for arm in (0, 1)}
    right_down = side[1] * Rotation.from_euler("y", PEG_TILT, degrees=True)
    left_down = side[0] * Rotation.from_euler("y", SOCKET_TILT, degrees=True)
    right = {"pick": lambda s: right_down,
             "pick_aligned": lambda s: Rotation.from_euler("z", s["peg_yaw"]) * right_down}
    return {"right": right, "left": {"pick": lambda s: left_down},
            "start": {arm: (poses[arm][0], side[arm], 0.5) for arm in (0, 1)}}


def timelines(variant: str, slowdown: float, rng: np.random.RandomState, ik, qpos0: np.ndarray):
    """Both arms' scripted timelines and their starting commands (grip-site pose, gripper)."""
    rot = orientations(ik, qpos0)
    right_segments, left_segments = build(variant, rng, slowdown)
    return {1: _Timeline(right_segments, rot["right"]), 0: _Timeline(left_segments, rot["left"])}, rot["start"]


_PAIRS = {"left": ("socket", "left"), "right": ("peg", "right"), "socket_table": ("socket", "table"),
          "peg_table": ("peg", "table"), "pin": ("peg", "pin")}  # contact_flags' order
_CLASSES = ("peg", "socket", "pin", "table", "left", "right")  # what a geom is, for the contacts
_WIDTH = len(_CLASSES) + 1


def _pair_code(x: int, y: int) -> int:
    """One number for an unordered pair of geom classes."""
    return min(x, y) * _WIDTH + max(x, y)


_PAIR_CODES = tuple(_pair_code(_CLASSES.index(x) + 1, _CLASSES.index(y) + 1) for x, y in _PAIRS.values())


def _geom_classes(physics) -> np.ndarray:
    """Per geom id its class (1 + index in _CLASSES; 0 for any other geom), built once per model: the
    contacts are compared by class, not by name (by name they cost as much as a physics step)."""
    cached = getattr(physics, "_arm_insertion_classes", None)
    if cached is None:
        names = {"peg": ["red_peg"], "socket": [f"socket-{i}" for i in range(1, 5)], "pin": ["pin"],
                 "table": ["table"], **{side: list(fingers) for side, fingers in FINGERS.items()}}
        cached = np.zeros(physics.model.ngeom, np.int64)
        for c, cls in enumerate(_CLASSES, 1):
            cached[[physics.model.name2id(n, "geom") for n in names[cls]]] = c
        physics._arm_insertion_classes = cached
    return cached


def contact_flags(physics) -> tuple[bool, ...]:
    """(left gripper touches socket, right gripper touches peg, socket touches table, peg touches table,
    peg touches pin), as gym-aloha's reward reads contacts (the socket is its four walls, the pin apart)."""
    classes = _geom_classes(physics)
    n = physics.data.ncon
    a, b = classes[physics.data.contact.geom1[:n]], classes[physics.data.contact.geom2[:n]]
    seen = set((np.minimum(a, b) * _WIDTH + np.maximum(a, b)).tolist())
    return tuple(code in seen for code in _PAIR_CODES)


def observe(physics, s: dict, ee: list) -> dict:
    """The truth's per-step sample: contact flags, both objects, the peg's tip, the socket's axis and
    both grip sites."""
    return {"flags": contact_flags(physics), "peg": s["peg"], "socket": s["socket"], "tip": s["tip"],
            "axis": s["socket_axis"], "left_grip": ee[0][0], "right_grip": ee[1][0]}


def _arm_share(grip: np.ndarray, obj: np.ndarray, held: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """One arm's progress in [0, 1]: reach 0-0.4, grasp 0.5, carry its object to its meeting position
    0.5-1 (the distance left, relative to where it was first grasped)."""
    d0 = max(np.linalg.norm(grip[0] - obj[0]), 1e-3)
    reach = 0.4 * (1 - np.clip(np.linalg.norm(grip - obj, axis=1) / d0, 0, 1))
    to_goal = np.linalg.norm(obj - goal, axis=1)
    carry_from = max(float(to_goal[held][0]), 0.05) if held.any() else 1.0
    return np.where(held, 0.5 + 0.5 * (1 - np.clip(to_goal / carry_from, 0, 1)), reach)


def progress(truth: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Dense progress per control step, and no extra truth."""
    flags = median_filter(truth["flags"].astype(np.uint8), size=(SMOOTH_STEPS, 1), mode="nearest").astype(bool)
    left, right, socket_table, peg_table, pin = flags.T
    peg, socket, tip, axis = truth["peg"], truth["socket"], truth["tip"], truth["axis"]
    held_socket, held_peg = left & ~socket_table, right & ~peg_table
    arms = 0.5 * (_arm_share(truth["left_grip"], socket, held_socket, SOCKET_AT)
                  + _arm_share(truth["right_grip"], peg, held_peg, PEG_AT))  # both arms' mean share
    rel = tip - socket
    along = np.sum(rel * axis, axis=1)  # the tip from the socket's centre along its axis
    lateral = np.linalg.norm(rel - along[:, None] * axis, axis=1)
    bring = 1 - np.clip(np.linalg.norm(tip - (socket + MOUTH * axis), axis=1) / APPROACH, 0, 1)
    both = held_socket & held_peg
    depth = np.clip((MOUTH - along) / PIN_DEPTH, 0, 1)
    p = 0.5 * arms
    p = np.where(both, p + 0.25 * bring, p)
    p = np.where(both & (lateral < INSIDE) & (along < MOUTH), 0.75 + 0.24 * depth, p)
    p = np.where(pin & ~socket_table & ~peg_table, 1.0, p)
    return p.astype(np.float32), {}

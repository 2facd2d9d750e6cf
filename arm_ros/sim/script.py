"""Scripted transfer-cube episodes: timelines of grip-site targets per arm, with the variants that
real demonstrations contain.

- success: the right arm picks the cube, lifts it, carries it to the middle, the left arm takes it.
- drop: the right gripper opens while carrying; the cube falls and nobody picks it up (fails).
- regrasp: as drop, then the right arm picks the cube up again and the handover succeeds.
- stall: the operator hesitates for a few seconds holding the cube, then finishes (succeeds).
- miss: the right gripper closes beside the cube (never touching it), lifts nothing and hovers
  (fails).

Each segment moves an arm from where it is to a target evaluated when the segment starts (so a
regrasp goes to where the cube actually fell), with smooth-step timing; `slowdown` stretches every
duration (teleoperation is 2-4x slower than a script), and a warp (arm_ros.sim.warp) can make the
timeline's clock run unevenly, holds included.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

VARIANTS = ("success", "drop", "regrasp", "stall", "miss", "letgo")  # tasks.VARIANTS + tasks.TRANSFER_EXTRA
MEET = np.array([0.0, 0.5, 0.25])  # where the cube changes hands
OPEN, CLOSED = 1.0, 0.0  # gym-aloha's normalised gripper command
# Grip-site offsets from the cube centre: the right gripper holds the cube's +x half from above,
# leaving its -x half free for the left gripper's horizontal grasp at the handover.
RIGHT_GRASP = (0.012, 0.0, 0.006)
LEFT_GRASP = (-0.016, 0.0, -0.006)
MISS_OFFSET = (0.075, 0.095)  # the miss variant's grip site, metres from the cube's centre along x
LEFT_LEAD = 1.5  # the left arm sets off for the handover this long (times the slowdown) before the right arrives


@dataclass
class Segment:
    duration: float
    target: Callable[[dict], tuple[np.ndarray, str, float]] | None  # state -> (pos, orientation, grip); None = hold


@dataclass
class _Active:
    start_t: float
    end_t: float
    from_pos: np.ndarray
    from_rot: Rotation
    from_grip: float
    to_pos: np.ndarray
    to_rot: Rotation
    to_grip: float

    def __post_init__(self) -> None:
        # built once per segment, not per control step: building one costs as much as the IK
        self.slerp = Slerp([0, 1], Rotation.concatenate([self.from_rot, self.to_rot]))


class ArmTimeline:
    """One arm's segments, played against sim time."""

    def __init__(self, segments: list[Segment], rotations: dict[str, Callable[[dict], Rotation]],
                 clock: Callable[[float], float] | None = None) -> None:
        self.segments = segments
        self.rotations = rotations
        self.clock = clock  # sim time -> timeline time (arm_ros.sim.warp); None: the same
        self.index = -1
        self.active: _Active | None = None
        self.start_next = 0.0

    @property
    def end_t(self) -> float:
        return sum(s.duration for s in self.segments)

    def command(self, t: float, state: dict, pos: np.ndarray, rot: Rotation, grip: float
                ) -> tuple[np.ndarray, Rotation, float]:
        """Target (pos, rot, grip) at sim time t; `pos, rot, grip` is the arm's current command."""
        if self.clock is not None:
            t = self.clock(t)
        while self.index + 1 < len(self.segments) and t >= self.start_next:
            self.index += 1
            seg = self.segments[self.index]
            to_pos, to_rot, to_grip = pos, rot, grip
            if seg.target is not None:
                p, r, g = seg.target(state)
                to_pos, to_rot, to_grip = np.asarray(p, float), self.rotations[r](state), g
            self.active = _Active(self.start_next, self.start_next + seg.duration, pos, rot, grip,
                                  to_pos, to_rot, to_grip)
            self.start_next += seg.duration
        a = self.active
        if a is None:
            return pos, rot, grip
        u = 1.0 if a.end_t <= a.start_t else float(np.clip((t - a.start_t) / (a.end_t - a.start_t), 0, 1))
        u = u * u * (3 - 2 * u)  # smooth step: no jerks at the waypoints
        return a.from_pos + u * (a.to_pos - a.from_pos), a.slerp(u), a.from_grip + u * (a.to_grip - a.from_grip)


def cube_yaw(quat_wxyz: np.ndarray) -> float:
    """The cube's yaw folded into [-45, 45] degrees: a square cube looks the same every 90 degrees."""
    w, x, y, z = quat_wxyz
    yaw = Rotation.from_quat([x, y, z, w]).as_euler("zyx")[0]
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _cube(offset: tuple[float, float, float], orientation: str, grip: float):
    """A target relative to the cube; offsets turn with the cube's yaw (a fallen cube lies askew)."""
    return lambda s: (s["cube"] + Rotation.from_euler("z", s["cube_yaw"]).apply(offset), orientation, grip)


def fixed_target(point, orientation: str, grip: float):
    """A segment's target that ignores the scene: `point` with `orientation` and gripper `grip`."""
    point = np.asarray(point, float)
    return lambda s: (point, orientation, grip)


def build(variant: str, rng: np.random.RandomState, slowdown: float) -> tuple[list[Segment], list[Segment]]:
    """Right-arm and left-arm segments for one episode of `variant`."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    k = slowdown
    pick = pick_segments(k)
    right: list[Segment] = []
    if variant == "miss":
        # Beside the cube along x (the fingers close along y): the grip site 7.5-9.5 cm from the
        # cube's centre, 5.5-7.5 cm from its face. Offsets of 4.5-6.5 cm sometimes caught the cube by
        # its edge and carried it (held-out seeds 804, 809 and 819 of docs/training.md's cold-start check).
        off = rng.uniform(MISS_OFFSET[0], MISS_OFFSET[1]) * rng.choice([-1, 1])
        side = rng.uniform(-0.02, 0.02)
        missed = [Segment(1.5 * k, _cube((off, side, 0.10), "pick_aligned", OPEN)),
                  Segment(1.0 * k, _cube((off, side, 0.0), "pick_aligned", OPEN)),
                  Segment(0.6 * k, _cube((off, side, 0.0), "pick_aligned", CLOSED)),
                  Segment(1.0 * k, _cube((off, side, 0.12), "pick_aligned", CLOSED)),
                  Segment(1.5 * k, fixed_target(MEET + [0.0, 0, 0], "pick", CLOSED)),
                  Segment(3.0 * k, None)]
        return missed, [Segment(sum(s.duration for s in missed), None)]
    right += pick
    if variant in ("drop", "regrasp"):
        drop_at = MEET + [rng.uniform(0.08, 0.12), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.0)]
        right += [Segment(1.0 * k, fixed_target(drop_at, "pick", CLOSED)),
                  Segment(0.4 * k, fixed_target(drop_at, "pick", OPEN)),
                  Segment(1.5 * k, None)]
        if variant == "drop":
            right += [Segment(2.5 * k, fixed_target(drop_at + [0.05, 0, 0.05], "pick", OPEN)), Segment(1.0 * k, None)]
            return right, [Segment(sum(s.duration for s in right), None)]
        right += pick  # regrasp from where the cube landed
    if variant == "stall":
        right += [Segment(rng.uniform(2.5, 4.0) * k, None)]
    right += [Segment(1.5 * k, fixed_target(MEET, "pick", CLOSED))]
    t_meet = sum(s.duration for s in right)
    right_release, left_take = handover_segments(k, let_go=variant == "letgo")
    return right + right_release, [Segment(max(0.0, t_meet - LEFT_LEAD * k), None), *left_take]


def pick_segments(k: float) -> list[Segment]:
    """The right arm's pick, `k` times the script's pace: above the cube with the gripper open, down,
    close, lift. Targets follow the cube where it lies when each segment starts (so a regrasp, or the
    expert of arm_ros.sim.expert, goes where the cube actually is)."""
    dx, dy, dz = RIGHT_GRASP
    return [
        Segment(1.5 * k, _cube((dx, dy, dz + 0.10), "pick_aligned", OPEN)),
        Segment(1.0 * k, _cube((dx, dy, dz), "pick_aligned", OPEN)),
        Segment(0.6 * k, _cube((dx, dy, dz), "pick_aligned", CLOSED)),
        Segment(1.0 * k, _cube((dx, dy, dz + 0.12), "pick_aligned", CLOSED)),
    ]


def handover_segments(k: float, let_go: bool = False) -> tuple[list[Segment], list[Segment]]:
    """The handover at MEET once the right arm has brought the cube there: the right arm's (hold, let go,
    back off) and the left arm's (to the side of the cube, grasp, take it away; with `let_go`, the letgo
    variant's failure after that: turn the fingers flat and open, and the cube falls to the table). The
    left arm's segments start LEFT_LEAD * k before the right arm arrives, the right arm's when it has."""
    right = [Segment(3.0 * k, None),
             Segment(0.6 * k, fixed_target(MEET, "pick", OPEN)),
             Segment(1.0 * k, fixed_target(MEET + [0.10, 0, 0.05], "pick", OPEN)),
             Segment(1.0 * k, None)]
    away = MEET + [-0.10, 0, 0.02]
    left = [Segment(2.0 * k, fixed_target(MEET + [-0.12, 0, 0], "side", OPEN)),
            Segment(1.5 * k, _cube(LEFT_GRASP, "side", OPEN)),
            Segment(0.6 * k, _cube(LEFT_GRASP, "side", CLOSED)),
            Segment(0.9 * k, None),
            Segment(1.0 * k, fixed_target(away, "side", CLOSED))]
    if let_go:
        left += [Segment(0.8 * k, fixed_target(away, "flat", CLOSED)),
                 Segment(0.4 * k, fixed_target(away, "flat", OPEN)),
                 Segment(2.0 * k, None)]
    else:
        left += [Segment(1.0 * k, None)]
    return right, left

"""The transfer-cube expert: takes over from whatever state a policy left the sim in and finishes the
task, as a person at the leader arms would (issue 26's DAgger loop: ARM's intervention monitor asks
for help, the expert answers).

It looks at the physics state (where the cube is, which gripper holds it: privileged state, no
cameras), decides which part of the task is left, and plans the rest with the scripted operator's
own machinery (arm_ros.sim.script's segments and timelines, through the project's IK), starting
from the arms' current poses so that nothing jumps:

- pick: the cube lies on the table (untouched, dropped, missed): the right gripper opens and rises
  clear of the cube, picks it where it lies, carries it to the middle and the left arm takes it;
- carry: the right gripper holds it in the air: carry to the middle, hand over;
- handover: both grippers hold it: the left one closes, the right one lets go and backs off;
- finish: the left gripper holds it alone: the right one lets go if it is near, the left one holds;
- wait: it is in the air with no gripper near (falling): hold still and look again;
- cannot: it is off the table or out of the right arm's reach (the reason says which).

`take_over` plays the plan in the sim, physics only, and plans again when a plan ends without the
task done or the cube falls from a grasp, up to `max_plans` plans. While the expert drives, its joint
commands are the leader arms' positions (`Takeover.leader`): a bag of a takeover has its leader
topics moving, which is what the intervention monitor reads as a human taking over.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from dm_control.rl.control import PhysicsError
from scipy.spatial.transform import Rotation

from arm_ros.sim import transfer
from arm_ros.sim.ik import ARM_QPOS, ArmIK
from arm_ros.sim.long_horizon import face_yaw
from arm_ros.sim.record import EpisodeSpec, timeline_action, command_vector, start_episode
from arm_ros.sim.rollout import DONE_HOLD_S
from arm_ros.sim.script import (
    CLOSED,
    LEFT_LEAD,
    MEET,
    OPEN,
    RIGHT_GRASP,
    ArmTimeline,
    Segment,
    fixed_target,
    handover_segments,
    pick_segments,
)
from arm_ros.sim.truth import dense_progress

REST_Z = 0.02  # the cube's centre resting on the table (its half size)
TABLE_MARGIN = 0.01  # the cube's centre at most this far above REST_Z: lying on the table
OFF_TABLE_Z = -0.01  # the cube's centre below this: fallen off the table (the table top is at z = 0)
HOLD_DIST = 0.045  # the right grip site this close to the cube's centre, gripper closed: the cube is in it
# Where the left grip site heads at a handover half done: the script's own targets (coming in, closing),
# x and y from the right grip site (which holds still), z from the cube (which can hang low in the grasp)
LEFT_APPROACH = np.array([-0.016, 0.0, -0.006])
LEFT_SHUT = np.array([0.012, 0.0, -0.010])
LEFT_HOLD_DIST = 0.06  # the left gripper holds the cube this far from its grip site (it grasps the cube's end)
NEAR_DIST = 0.08  # a gripper this close to the cube lets go of it (or backs off) before the other one works
CLOSED_BELOW = 0.85  # normalised gripper position below this: closed on something (fully open reads 0.97)
CLEAR_Z = 0.10  # the right grip site rises to this above its grasp before reaching for the cube
REACH_TOL = 0.01  # m; the IK's best grasp further than this from the target: out of reach
AIRBORNE_Z = 0.03  # the cube this far above REST_Z has been lifted
DROP_S = 0.25  # lifted during a plan, then on the table untouched this long: fallen, plan again
WAIT_S = 0.3  # how long the expert watches a falling cube before it looks again


@dataclass(frozen=True)
class Scene:
    """What the expert sees: the cube's centre, whether it lies on the table, whether each gripper
    touches it, each grip site's distance to it, pose, and normalised gripper position (left, right).

    A grasp's contacts flicker; a cube between closed fingers stays there, so holding is read from
    geometry first. The right gripper holds the cube's middle; the left one, at the handover, grasps
    its far end, pushing it as it comes (its grip site ends 5 cm from the cube's centre)."""

    cube: np.ndarray
    on_table: bool
    touch: tuple[bool, bool]
    dist: tuple[float, float]
    sites: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    grippers: tuple[float, float]

    @property
    def right_holds(self) -> bool:
        """The right gripper holds the cube in the air."""
        return not self.on_table and self.dist[1] < HOLD_DIST and (self.grippers[1] < CLOSED_BELOW or self.touch[1])

    @property
    def left_at_grasp(self) -> bool:
        """The left gripper is where it grasps the cube in the air (holding it, or about to)."""
        return not self.on_table and (self.dist[0] < LEFT_HOLD_DIST or (self.touch[0] and self.grippers[0] < CLOSED_BELOW))

    @property
    def left_coming(self) -> bool:
        """The left gripper is on its way in to the cube in the air (touching it or nearly there)."""
        return not self.on_table and (self.dist[0] < NEAR_DIST or self.touch[0])

    def closed(self, arm: int) -> bool:
        return self.grippers[arm] < CLOSED_BELOW

    def near(self, arm: int) -> bool:
        return self.dist[arm] < NEAR_DIST


def look(env, ik: ArmIK) -> Scene:
    """The scene of `env` (gym-aloha's transfer-cube env) now."""
    from arm_ros.sim.truth import contact_flags

    physics = env.physics
    qpos = physics.data.qpos.copy()
    cube = physics.named.data.qpos[transfer.OBJECT_JOINT][:3].copy()
    obs = env.task.get_qpos(physics)
    sites = (ik.site_pose(qpos, 0), ik.site_pose(qpos, 1))
    touch_left, touch_right, touch_table = contact_flags(physics)
    return Scene(cube, bool(touch_table or cube[2] < REST_Z + TABLE_MARGIN), (touch_left, touch_right),
                 tuple(float(np.linalg.norm(s[0] - cube)) for s in sites), sites, (float(obs[6]), float(obs[13])))


def expert_state(physics) -> dict:
    """What the expert's segment targets read: the cube's centre and the yaw of its side faces (folded,
    whichever face is up: a dropped cube can land on its side)."""
    box = physics.named.data.qpos[transfer.OBJECT_JOINT]
    return {"cube": box[:3].copy(), "cube_yaw": face_yaw(box[3:7])}


@dataclass
class Plan:
    """The rest of the task as the expert sees it: `stage` (pick, carry, handover, finish, wait) with
    both arms' timelines and starting commands (their current poses), or `stage` "cannot" and no
    timelines. `reason` says what was seen."""

    stage: str
    reason: str
    timelines: dict[int, ArmTimeline] | None = None
    commands: dict[int, tuple[np.ndarray, Rotation, float]] | None = None

    @property
    def status(self) -> str:
        return "cannot" if self.timelines is None else "planned"

    @property
    def end_t(self) -> float:
        return max(t.end_t for t in self.timelines.values()) if self.timelines else 0.0


class Expert:
    """Plans the rest of the transfer from any state; `slowdown` stretches every segment as the
    script's does (a teleoperator is 2-4x slower than the script)."""

    def __init__(self, ik: ArmIK, slowdown: float = 1.0) -> None:
        self.ik, self.k = ik, slowdown

    def plan(self, env) -> Plan:
        """What is left to do in `env` now, planned from the arms' current poses."""
        from gym_aloha.constants import START_ARM_POSE

        scene = look(env, self.ik)
        qpos = env.physics.data.qpos.copy()
        start = qpos.copy()
        start[:16] = START_ARM_POSE
        rot = transfer.orientations(self.ik, start)  # the script's named orientations, from the start pose
        stage, why = self._stage(scene, qpos, start, expert_state(env.physics), rot["right"]["pick_aligned"])
        if stage == "cannot":
            return Plan(stage, why)
        (right, left), shut = self._segments(stage, scene)
        here = {arm: Rotation.from_matrix(scene.sites[arm][1]) for arm in (0, 1)}
        rotations = {1: {**rot["right"], "here": lambda s: here[1]}, 0: {**rot["left"], "here": lambda s: here[0]}}
        timelines = {1: ArmTimeline(right, rotations[1]), 0: ArmTimeline(left, rotations[0])}
        # a gripper on the cube stays shut; any other starts where it is
        commands = {arm: (scene.sites[arm][0], here[arm], CLOSED if arm in shut else
                          float(np.clip(scene.grippers[arm], CLOSED, OPEN))) for arm in (0, 1)}
        return Plan(stage, why, timelines, commands)

    def _stage(self, scene: Scene, qpos: np.ndarray, start: np.ndarray, state: dict, pick) -> tuple[str, str]:
        """The stage left and what was seen: `pick` is the script's pick_aligned rotation (the reach check)."""
        if scene.cube[2] < OFF_TABLE_Z:
            return "cannot", f"the cube is off the table: its centre is at z = {scene.cube[2]:.2f} m, below the table top"
        if scene.right_holds and scene.left_coming:
            return "handover", "both grippers are on the cube"
        if scene.left_at_grasp:
            return "finish", "the left gripper holds the cube"
        if scene.right_holds:
            return "carry", "the right gripper holds the cube in the air"
        if not scene.on_table:
            return "wait", "the cube is falling"
        miss = self._reach_error(qpos, start, state, pick)
        if miss > REACH_TOL:
            x, y, z = scene.cube
            return "cannot", (f"the cube at ({x:.2f}, {y:.2f}, {z:.2f}) is out of the right arm's reach: "
                              f"its best grasp misses by {miss * 100:.0f} cm")
        return "pick", "the cube lies on the table"

    def _segments(self, stage: str, scene: Scene) -> tuple[tuple[list[Segment], list[Segment]], set[int]]:
        """The right and left arms' segments for `stage`, and the arms whose grippers start shut (on the cube)."""
        if stage == "handover":  # an open left gripper is still coming in: it grasps, then shuts
            return self._handover(scene), {0, 1} if scene.closed(0) else {1}
        if stage == "finish":
            return self._finish(scene), {0}
        if stage == "carry":
            return self._carry(), {1}
        if stage == "wait":
            return ([Segment(WAIT_S, None)], [Segment(WAIT_S, None)]), set()
        return self._pick(scene), set()

    def _reach_error(self, qpos: np.ndarray, start: np.ndarray, state: dict, pick) -> float:
        """How far the right grip site stays from the cube's grasp at best: the IK run to convergence from
        the current joints and from the start pose. `pick` is the script's pick_aligned rotation."""
        target = state["cube"] + Rotation.from_euler("z", state["cube_yaw"]).apply(RIGHT_GRASP)
        rot = pick(state).as_matrix()
        best = np.inf
        for q in (qpos.copy(), start.copy()):
            for _ in range(8):
                q[ARM_QPOS[1]] = self.ik.solve(q, 1, target, rot)
            best = min(best, float(np.linalg.norm(self.ik.site_pose(q, 1)[0] - target)))
        return best

    def _pick(self, scene: Scene) -> tuple[list[Segment], list[Segment]]:
        """The right gripper opens while it rises clear of the cube (opens where it is if high enough; an
        open one high enough sets off at once), then the script's pick where the cube lies, the carry and the handover. A left gripper
        near the cube first lets go and backs off; otherwise it waits where it is until the script's left
        arm would set off."""
        k = self.k
        here = scene.sites[1][0]
        rise = np.r_[here[:2], max(here[2], scene.cube[2] + RIGHT_GRASP[2] + CLEAR_Z)]
        clear = [] if rise[2] == here[2] and scene.grippers[1] >= CLOSED_BELOW else [Segment(0.8 * k, fixed_target(rise, "here", OPEN))]
        right = [*clear, *pick_segments(k), Segment(1.5 * k, fixed_target(MEET, "pick", CLOSED))]
        t_meet = sum(s.duration for s in right)
        release, take = handover_segments(k)
        left: list[Segment] = []
        if scene.near(0):  # the left gripper on the cube: let go and back off first
            here = scene.sites[0][0]
            left = [Segment(0.6 * k, fixed_target(here, "here", OPEN)), Segment(1.0 * k, fixed_target(here + [-0.08, 0, 0.08], "here", OPEN))]
        wait = max(0.0, t_meet - LEFT_LEAD * k - sum(s.duration for s in left))
        return right + release, [*left, Segment(wait, None), *take]

    def _carry(self) -> tuple[list[Segment], list[Segment]]:
        """The script's carry to the middle and its handover."""
        k = self.k
        release, take = handover_segments(k)
        right = [Segment(1.5 * k, fixed_target(MEET, "pick", CLOSED)), *release]
        return right, [Segment(max(0.0, 1.5 * k - LEFT_LEAD * k), None), *take]

    def _handover(self, scene: Scene) -> tuple[list[Segment], list[Segment]]:
        """Both grippers on the cube, wherever they are. A closed left gripper keeps it and takes it away
        once the right one has let go; an open one is still coming: it finishes the script's approach
        (to the cube's side, grasp, hold, away) and the right one lets go once it holds. The right one
        lets go where it is and backs off as at the script's handover."""
        k = self.k
        (left_at, _), (right_at, _) = scene.sites
        if scene.closed(0):
            hold = 1.2 * k
            left = [Segment(0.6 * k, fixed_target(left_at, "here", CLOSED)), Segment(1.4 * k, None),
                    Segment(1.0 * k, fixed_target(left_at + [-0.08, 0, 0.02], "here", CLOSED)), Segment(1.0 * k, None)]
        else:
            # The script's left gripper pushes the cube along the right grasp as it comes in and closes,
            # its targets set from where the cube is when each segment starts. From a grasp half done the
            # cube has been pushed already, and targets set from it shove it out of the right gripper:
            # the expert sets them from the right grip site, which holds still, as the script's were
            # relative to the cube seated there (measured on seeds 0, 3 and 5), at the cube's height.
            base = np.array([right_at[0], right_at[1], scene.cube[2]])
            approach, shut_at = base + LEFT_APPROACH, base + LEFT_SHUT
            hold = 2.5 * k  # the left grasps for 1.5 k and shuts by 2.1 k
            left = [Segment(1.5 * k, fixed_target(approach, "side", OPEN)), Segment(0.6 * k, fixed_target(shut_at, "side", CLOSED)),
                    *handover_segments(k)[1][3:]]
        right = [Segment(hold, None), Segment(0.6 * k, fixed_target(right_at, "here", OPEN)),
                 Segment(1.0 * k, fixed_target(right_at + [0.10, 0, 0.05], "here", OPEN)), Segment(1.0 * k, None)]
        return right, left

    def _finish(self, scene: Scene) -> tuple[list[Segment], list[Segment]]:
        """The left gripper shuts and holds where it is; the right one opens, and backs off if it is near."""
        k = self.k
        right_at = scene.sites[1][0]
        right = [Segment(0.6 * k, fixed_target(right_at, "here", OPEN))]
        if scene.near(1):
            right.append(Segment(1.0 * k, fixed_target(right_at + [0.10, 0, 0.05], "here", OPEN)))
        left = [Segment(0.6 * k, fixed_target(scene.sites[0][0], "here", CLOSED))]
        return right + [Segment(1.0 * k, None)], left + [Segment(1.0 * k, None)]


@dataclass
class SimEpisode:
    """A transfer-cube episode in progress, whoever drives it: gym-aloha's env, its control period, the
    IK, and the truth sampled so far (one sample per control step, before its action, as the
    recorder's: contact flags, cube position, right grip site), so that progress is the episode's."""

    env: object
    dt: float
    ik: ArmIK
    truth: dict[str, list] = field(default_factory=lambda: {"flags": [], "cube": [], "grip": []})

    @property
    def steps(self) -> int:
        return len(self.truth["flags"])

    def observe(self) -> tuple[bool, bool, bool]:
        """Sample the truth now; returns the raw contact flags (left, right, table)."""
        physics = self.env.physics
        qpos = physics.data.qpos
        ee = [self.ik.site_pose(qpos, arm) for arm in (0, 1)]
        for key, v in transfer.observe(physics, transfer.state(physics), ee).items():
            self.truth[key].append(v)
        return self.truth["flags"][-1]

    def progress(self) -> np.ndarray:
        """The sim's dense progress (arm_ros.sim.truth) over every sample so far."""
        return dense_progress(*(np.array(self.truth[k]) for k in ("flags", "cube", "grip")))


def scripted_episode(seed: int, variant: str, cut_s: float, slowdown: float = 1.0, rig: str = "default"
                     ) -> SimEpisode:
    """The scripted operator's episode of `variant` (arm_ros.sim.script) stepped for `cut_s` seconds (or
    to its end), as the recorder steps it: a state to cut in at."""
    env, dt, ik, timelines, commands, n_steps = start_episode(
        EpisodeSpec(name="cut_in", seed=seed, variant=variant, slowdown=slowdown, rig=rig))
    episode = SimEpisode(env, dt, ik)
    physics = env.physics
    for step in range(min(n_steps, round(cut_s / dt))):
        episode.observe()
        env.step(timeline_action(timelines, commands, ik, physics.data.qpos.copy(), transfer.state(physics), step * dt))
    return episode


@dataclass
class Takeover:
    """What a takeover did: `outcome` (success, cannot, timeout, gave_up, unstable) and why, the stage of each plan
    made, per control step the 20-D command (record.command_vector) and the 14-D joint action it became
    (gym-aloha's: per arm 6 joints and the normalised gripper: the leader arms' positions), and the
    sim's dense progress at each step's start and after the last (one more than the actions)."""

    outcome: str
    reason: str
    stages: list[str]
    commands: np.ndarray
    actions: np.ndarray
    progress: np.ndarray
    dt: float

    @property
    def success(self) -> bool:
        """The truth's rule (as rollout's): the episode's dense progress ends at 1.0."""
        return bool(len(self.progress) and self.progress[-1] >= 1.0)

    def leader(self, arm: int) -> np.ndarray:
        """The leader arm's joint positions per step (left 0, right 1): 6 joints and the gripper, in the
        follower JointState's order (arm_ros.sim.record.JOINT_NAMES[:7])."""
        return self.actions[:, 7 * arm: 7 * arm + 7]


def take_over(episode: SimEpisode, max_s: float | None = None, slowdown: float = 1.0, max_plans: int = 5
              ) -> Takeover:
    """Let the expert drive `episode` from its current state, physics only, until the task has been done
    for rollout.DONE_HOLD_S, it cannot go on, `max_plans` plans were spent, or `max_s` seconds passed.
    A step that drives MuJoCo's state invalid (dm_control's PhysicsError) ends it as `unstable`,
    without that step: nothing can act on the state it left."""
    expert, env, dt = Expert(episode.ik, slowdown), episode.env, episode.dt
    limit = None if max_s is None else round(max_s / dt)
    first = episode.steps
    commands, actions, stages = [], [], []
    plan, plan_step, outcome, reason = None, 0, "timeout", f"not done after {max_s} s"
    done_run = fallen_run = 0
    lifted = False
    while True:
        i = len(actions)
        left, right, table = episode.observe()
        done_run = done_run + 1 if left and not right and not table else 0
        if done_run * dt >= DONE_HOLD_S:
            outcome, reason = "success", "the left gripper holds the cube in the air, the right one let go"
            break
        if i == limit:
            break
        lifted = lifted or float(episode.truth["cube"][-1][2]) > REST_Z + AIRBORNE_Z
        fallen_run = fallen_run + 1 if lifted and table and not (left or right) else 0
        ended = plan is not None and (i - plan_step) * dt >= plan.end_t and done_run == 0
        if plan is None or ended or fallen_run * dt >= DROP_S:
            if len(stages) == max_plans:
                outcome, reason = "gave_up", f"not done after {max_plans} plans"
                break
            plan, plan_step, lifted, fallen_run = expert.plan(env), i, False, 0
            stages.append(plan.stage)
            if plan.timelines is None:
                outcome, reason = "cannot", plan.reason
                break
        actions.append(timeline_action(plan.timelines, plan.commands, episode.ik, env.physics.data.qpos.copy(),
                               expert_state(env.physics), (i - plan_step) * dt))
        commands.append(command_vector(plan.commands))
        try:
            env.step(actions[-1])
        except PhysicsError as exc:
            actions.pop(), commands.pop()
            outcome, reason = "unstable", f"the physics went invalid ({exc})"
            break
    progress = episode.progress()[first:]
    return Takeover(outcome, reason, stages, np.array(commands).reshape(-1, 20), np.array(actions).reshape(-1, 14),
                    progress, dt)

"""DAgger's closed loop in the transfer-cube sim, the physics side (issue 26): a policy drives, and when
help is asked for the expert (arm_ros.sim.expert) takes over, for a bounded time or to the end, as a
person at the leader arms would.

What asks for help is a `Link` (arm_ros.nodes.sim_rollout's is ARM over DDS: the rollout published to
reward_node, intervention_monitor's request read back). The link sees every control step before its
action, with the leader arms' positions while the expert drives (its joint commands, `Takeover.leader`)
and None while the policy does, and it says whether a request stands. The expert drives gym-aloha's
env through a wrapper whose `step` passes each action to the link first, so `expert.take_over` runs
unchanged and the link sees its steps as they happen.

What starts a takeover is a `Trigger`, asked at every control step while the policy drives: the link's
request (ARM's monitor), moments fixed in advance (`AtTimes`: the DAgger benchmark's random trigger), or
the sim's truth (`TruthFalls`: the oracle, a takeover when the true progress fell over the last second).
A budget of expert seconds bounds what the takeovers of one rollout may use, whatever asks.

The policy is a chunk-policy checkpoint (arm_ros.sim.policy, executed as rollout.rollout does) or, for
tests and demos, `scripted:VARIANT`: the scripted operator's variant played as the policy's commands
(`scripted:drop` drops the cube and never picks it up: it regresses, and help is needed).

Every control step is kept as the recorder's policy sidecar keeps it (`LoopResult.rows`: the state
seen, the 20-D command and the joint action taken, and who drove), so the expert's steps of a takeover
become training samples for the next DAgger round.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from dm_control.rl.control import PhysicsError

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_from_progress
from arm_ros.sim import transfer
from arm_ros.sim.script import VARIANTS
from arm_ros.sim.expert import SimEpisode, take_over
from arm_ros.sim.record import (
    POLICY_FIELDS,
    EpisodeSpec,
    command_vector,
    pose_vector,
    reset_env,
    start_episode,
    timeline_action,
    write_policy_data,
)
from arm_ros.sim.rollout import DONE_HOLD_S, ChunkExecutor, command_action

SCRIPTED = "scripted:"  # the policy parameter's prefix for a scripted variant
ENDS = ("cannot", "gave_up", "unstable")  # takeover outcomes after which nobody can finish the task: the rollout ends


class Link(Protocol):
    """What the loop reports each control step to, and asks whether help is requested."""

    def step(self, step: int, env, qpos: np.ndarray, leader: np.ndarray | None) -> None:
        """Control step `step` is about to act from state `env` (`qpos` its physics qpos); `leader` is the
        expert's 14-D joint action (the leader arms' positions) while it drives, else None."""

    @property
    def requested(self) -> bool:
        """Whether a request for help stands (as of the link's latest look)."""

    @property
    def takeover_open(self) -> bool:
        """Whether the watcher has seen a takeover start that it has not seen end."""


class ScriptedPolicy:
    """The scripted operator's timelines (arm_ros.sim.script) as the policy: past their end they hold."""

    def __init__(self, timelines: dict, commands: dict) -> None:
        self.timelines, self.commands = timelines, commands

    def act(self, episode: SimEpisode, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(command, joint action) at control step `step`."""
        physics = episode.env.physics
        action = timeline_action(self.timelines, self.commands, episode.ik, physics.data.qpos.copy(),
                                 transfer.state(physics), step * episode.dt)
        return command_vector(self.commands), action

    def reset(self) -> None:
        """After a takeover: nothing to drop (the timelines read the scene as it is)."""


class CheckpointPolicy:
    """A chunk policy executed as rollout.rollout executes it (privileged state, IK to joints)."""

    def __init__(self, policy, replan: int = 5, ensemble: bool = False) -> None:
        self.executor = ChunkExecutor(policy, replan, ensemble)

    def act(self, episode: SimEpisode, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(command, joint action) at control step `step`."""
        from arm_ros.sim.policy import observation

        state = policy_state(episode)
        obs = observation(state["qpos"], state["ee"], state["cube"], step * episode.dt)
        command = self.executor(step, obs)
        return command, command_action(episode.ik, episode.env.physics.data.qpos.copy(), command)

    def reset(self) -> None:
        """After a takeover: chunks predicted before it are not averaged into the policy's next steps."""
        self.executor.chunks = []


def policy_state(episode: SimEpisode) -> dict[str, np.ndarray]:
    """What the policy sees now, as the recorder's policy sidecar stores it: gym-aloha's 14-D qpos, both
    grip sites' pose_vector (18) and the cube's pose (7)."""
    env, ik = episode.env, episode.ik
    physics = env.physics
    qpos = physics.data.qpos.copy()
    return {"qpos": env.task.get_qpos(physics), "ee": np.concatenate([pose_vector(*ik.site_pose(qpos, arm)) for arm in (0, 1)]),
            "cube": physics.named.data.qpos[transfer.OBJECT_JOINT].copy()}


class Trigger(Protocol):
    """Whether the expert should take over now (asked at every control step while the policy drives)."""

    def wants(self, loop: "ClosedLoop", t_s: float) -> bool:
        """At sim time t_s (the control step about to act)."""


class LinkTrigger:
    """The link's request: ARM's intervention monitor, over DDS in sim_rollout."""

    def wants(self, loop: "ClosedLoop", t_s: float) -> bool:
        return loop.link.requested


@dataclass
class AtTimes:
    """At moments fixed in advance (sim seconds); one that comes while the expert drives fires as soon
    as the policy has the arms again, so every moment costs a takeover."""

    times: list[float]

    def __post_init__(self) -> None:
        self.times = sorted(self.times)

    def wants(self, loop: "ClosedLoop", t_s: float) -> bool:
        if self.times and self.times[0] <= t_s + 1e-9:
            self.times.pop(0)
            return True
        return False


@dataclass
class TruthFalls:
    """The oracle: at `reaction_s` past each 1 Hz tick, a takeover when the sim's true progress fell over
    the second before it (the labelling rule's -1: it dropped by more than the label threshold)."""

    reaction_s: float = 0.5
    next_tick: int = 1  # the first tick not yet read

    def wants(self, loop: "ClosedLoop", t_s: float) -> bool:
        tick = int(np.floor(t_s - self.reaction_s + 1e-9))  # the latest tick whose reaction point has come
        if tick < self.next_tick:
            return False
        self.next_tick = tick + 1
        per_s = round(1 / loop.episode.dt)
        progress = loop.episode.progress()
        if len(progress) <= tick * per_s:
            return False
        return bool(labels_from_progress(progress[[(tick - 1) * per_s, tick * per_s]])[0] == -1)


def start(policy: str, seed: int, slowdown: float = 1.0, rig: str = "default", replan: int = 5,
          ensemble: bool = False) -> tuple[SimEpisode, ScriptedPolicy | CheckpointPolicy]:
    """The episode from seed's cube pose and its policy: `scripted:VARIANT` or a checkpoint path."""
    if policy.startswith(SCRIPTED):
        variant = policy.removeprefix(SCRIPTED)
        if variant not in VARIANTS:
            raise ArmError(f"policy {policy}: the transfer task's variants are {', '.join(VARIANTS)}")
        env, dt, ik, timelines, commands, _ = start_episode(
            EpisodeSpec(name="rollout", seed=seed, variant=variant, slowdown=slowdown, rig=rig))
        return SimEpisode(env, dt, ik), ScriptedPolicy(timelines, commands)
    from pathlib import Path

    from arm_ros.sim.policy import load_policy

    if not Path(policy).is_file():
        raise ArmError(f"policy {policy}: no such checkpoint (or give scripted:VARIANT)")
    env, dt, ik = reset_env(rig, seed)
    return SimEpisode(env, dt, ik), CheckpointPolicy(load_policy(policy), replan, ensemble)


class _Relayed:
    """gym-aloha's env, each `step` reported to `before(action)` first (the expert drives through it); a
    step that drives the physics invalid (dm_control's PhysicsError) is reported to `failed()`, then
    raised on."""

    def __init__(self, env, before, failed) -> None:
        self._env, self._before, self._failed = env, before, failed

    def __getattr__(self, name: str):
        return getattr(self._env, name)

    def step(self, action: np.ndarray):
        self._before(action)
        try:
            return self._env.step(action)
        except PhysicsError:
            self._failed()
            raise


@dataclass
class TakeoverRun:
    """One expert takeover: sim seconds from the episode's start, its outcome and why, the plans' stages."""

    start_s: float
    end_s: float
    outcome: str
    reason: str
    stages: list[str]


@dataclass
class LoopResult:
    """The rollout: success by the sim's truth (its dense progress ends at 1), the progress at every
    1 Hz tick, the takeovers and the expert's seconds, the control steps and why it ended; `rows` and
    `dense` are every control step's policy-sidecar row and true progress (not in as_dict)."""

    success: bool
    progress: list[float]
    takeovers: list[TakeoverRun] = field(default_factory=list)
    steps: int = 0
    ended: str = ""
    unstable: bool = False  # a step drove MuJoCo's state invalid: the rollout ended there, scored as it stood
    rows: dict[str, list] = field(default_factory=dict, repr=False)
    dense: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def expert_s(self) -> float:
        return round(sum(t.end_s - t.start_s for t in self.takeovers), 3)

    def as_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("rows", "dense")}
        return {**d, "expert_s": self.expert_s}

    def write_policy_data(self, path: str | Path, seed: int, dt: float) -> Path:
        """`<episode>.policy.npz` as the recorder writes it (arm_ros.sim.record.write_policy_data, variant
        "rollout"), with `expert` (1 where the expert drove that step): `arm_ros.sim.policy.load_demos`
        reads it, and a takeover's steps sliced out of it are a demo of the expert's correction."""
        write_policy_data(Path(path), EpisodeSpec(name=Path(path).name, seed=seed, variant="rollout"), dt,
                          self.rows, self.dense)
        return Path(path)


class ClosedLoop:
    """One rollout: the policy drives until the link asks for help, the expert drives for `takeover_s`
    (0: to the end), the policy again, ... until the task has been done for rollout.DONE_HOLD_S, the
    expert cannot go on, or `max_s` passed; then, while the watcher's takeover is still open, the arms
    hold for up to `settle_s` so that it sees the end (a leader takeover ends after the arms stop).
    A step that drives the physics invalid (a diverged policy's command; dm_control's PhysicsError)
    ends the rollout at the state before it, `unstable`, scored as it stood: one such rollout is a
    failure of the policy, not of the evaluation or the node that runs it."""

    def __init__(self, episode: SimEpisode, policy, link: Link, max_s: float, takeover_s: float = 0.0,
                 slowdown: float = 1.0, settle_s: float = 3.0, trigger: Trigger | None = None,
                 budget_s: float = float("inf")) -> None:
        self.episode, self.policy, self.link = episode, policy, link
        self.max_s, self.takeover_s, self.slowdown, self.settle_s = max_s, takeover_s, slowdown, settle_s
        self.trigger, self.budget_s = trigger or LinkTrigger(), budget_s
        self.expert_driving, self.sampled = False, False
        self.last_action: np.ndarray | None = None
        self.command: np.ndarray | None = None  # the policy's command for the step about to act
        self.rows: dict[str, list] = {k: [] for k in (*POLICY_FIELDS, "expert")}
        self.expert_steps = 0  # control steps the expert has driven (asked every step: not summed anew)
        self.unstable = False
        self.env = _Relayed(episode.env, self._before, self._failed)
        self.expert_episode = SimEpisode(self.env, episode.dt, episode.ik, episode.truth)  # one truth, one clock

    def _before(self, action: np.ndarray) -> None:
        """Every control step, before its action: the state sampled last, to the link and to the rows
        (the expert's command is filled in when its takeover returns)."""
        env = self.episode.env
        self.link.step(self.episode.steps - 1, env, env.physics.data.qpos.copy(), action if self.expert_driving else None)
        self._row(None if self.expert_driving else self.command, action)
        self.last_action, self.sampled = action, False

    def _failed(self) -> None:
        """The step just reported drove the physics invalid: it never happened for the rows, which end at
        the state it started from (sampled, so the truth ends there too)."""
        self.rows["command"].pop(), self.rows["action"].pop()
        self.unstable, self.sampled = True, True

    def _row(self, command: np.ndarray | None, action: np.ndarray | None) -> None:
        for key, v in policy_state(self.episode).items():
            self.rows[key].append(v)
        if action is not None:
            self.rows["command"].append(command)
            self.rows["action"].append(action)
        self.rows["expert"].append(float(self.expert_driving))

    def _observe(self) -> tuple[bool, bool, bool]:
        """The truth sampled at the current state (once: take_over samples the state it leaves)."""
        if not self.sampled:
            self.episode.observe()
            self.sampled = True
        return self.episode.truth["flags"][-1]

    def run(self) -> LoopResult:
        dt, n = self.episode.dt, round(self.max_s / self.episode.dt)
        takeovers: list[TakeoverRun] = []
        done_run, ended = 0, f"max_s ({self.max_s:g} s) passed"
        while self.episode.steps < n:
            t_s = (self.episode.steps - (1 if self.sampled else 0)) * dt
            if self.budget_left() >= dt and self.trigger.wants(self, t_s):
                run = self._take_over(n)
                takeovers.append(run)
                if run.outcome == "success" or run.outcome in ENDS:
                    ended = f"the expert's takeover ended: {run.outcome} ({run.reason})"
                    break
                continue
            left, right, table = self._observe()
            done_run = done_run + 1 if left and not right and not table else 0
            if done_run * dt >= DONE_HOLD_S:
                ended = "the policy did the task"
                break
            self.command, action = self.policy.act(self.episode, self.episode.steps - 1)
            try:
                self.env.step(action)
            except PhysicsError as exc:
                ended = f"the policy's action drove the physics invalid at {t_s:.2f} s ({exc})"
                break
        if not self.unstable:  # else the rows and the truth already end at the last valid state
            self._settle()
            self._observe()
            self._row(None, None)  # the state the last action left, as the recorder's sidecar ends
        progress = self.episode.progress()
        ticks = progress[:: round(1 / dt)]
        return LoopResult(bool(progress[-1] >= 1.0), [round(float(p), 4) for p in ticks], takeovers,
                          self.episode.steps, ended, self.unstable, self.rows, progress)

    def budget_left(self) -> float:
        """Expert seconds this rollout may still use."""
        return self.budget_s - self.expert_steps * self.episode.dt

    def _take_over(self, n: int) -> TakeoverRun:
        """The expert drives from here for takeover_s (or to the end of max_s)."""
        if self.sampled:  # take_over samples the state it starts from: not twice (after a takeover, again)
            for samples in self.episode.truth.values():
                samples.pop()
        dt, first = self.episode.dt, self.episode.steps
        limit = min((n - first) * dt, self.budget_left(), self.takeover_s or float("inf"))
        self.expert_driving = True
        try:
            t = take_over(self.expert_episode, limit, self.slowdown)
        finally:
            self.expert_driving = False
        self.sampled = True  # every way out of take_over samples the state first
        self.expert_steps += len(t.actions)
        for i, command in enumerate(t.commands):
            self.rows["command"][first + i] = command
        if len(t.commands):
            self.command = t.commands[-1]  # what the arms hold if the rollout settles now
        self.policy.reset()
        return TakeoverRun(round(first * dt, 3), round((first + len(t.actions)) * dt, 3), t.outcome, t.reason, t.stages)

    def _settle(self) -> None:
        """Hold the last action while the watcher's takeover is open, up to settle_s."""
        if self.last_action is None:
            return
        for _ in range(round(self.settle_s / self.episode.dt)):
            if not self.link.takeover_open:
                return
            self._observe()
            self.env.step(self.last_action)

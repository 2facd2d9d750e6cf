"""Closed-loop evaluation of a chunk policy in gym-aloha's transfer-cube task, scored by the sim's own
ground truth (arm_ros.sim.truth): success, final progress, and how often the cube was dropped.

No camera is rendered: the policy sees privileged state. A rollout starts from the cube pose of an
evaluation seed (gym-aloha's `sample_box_pose(seed)`, as the recorder does) and ends when the task
has been complete for `DONE_HOLD_S` or after `max_s`.

- success: the dense progress of the rollout ends at 1.0 (left gripper holds the cube in the air,
  the right one has let go), the rule the recorder's truth uses for a demo;
- final progress: that progress at the last step;
- drops: how many times the cube, after being held in the air by a gripper, touched the table again
  (contacts smoothed as the truth smooths them).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import cache
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from dm_control.rl.control import PhysicsError

DONE_HOLD_S = 1.0  # complete this long (raw contacts) ends a rollout early
LIFT_M = 0.02  # the cube counts as in the air this far above its resting height


@dataclass(frozen=True)
class RolloutResult:
    seed: int
    success: bool
    final_progress: float
    max_progress: float
    drops: int
    steps: int
    max_reward: int  # gym-aloha's own stage reward (4 = transferred)
    unstable: bool = False  # the policy drove the physics invalid (MuJoCo's bad accelerations): ended there


def count_drops(flags: np.ndarray, cube_z: np.ndarray) -> int:
    """Times the cube went from held in the air (by either gripper) back to touching the table."""
    from arm_ros.sim.truth import smooth_contacts

    left, right, table = smooth_contacts(flags).T
    airborne = (left | right) & ~table & (cube_z - cube_z[0] > LIFT_M)
    drops, lifted = 0, False
    for up, down in zip(airborne, table):
        if up:
            lifted = True
        elif down and lifted:
            drops, lifted = drops + 1, False
    return drops


class ChunkExecutor:
    """Turns a chunk policy into one action per control step: a new chunk every `replan` steps, or with
    `ensemble` ACT's temporal ensembling (every step, the overlapping chunks' actions for this step
    averaged with weights exp(-0.01 i), i = 0 for the oldest)."""

    def __init__(self, policy, replan: int = 5, ensemble: bool = False) -> None:
        self.policy, self.replan, self.ensemble = policy, replan, ensemble
        self.chunks: list[tuple[int, np.ndarray]] = []  # (first step, chunk)

    def __call__(self, step: int, obs: np.ndarray) -> np.ndarray:
        import torch

        h = self.policy.config.horizon
        if self.ensemble or not self.chunks or step - self.chunks[-1][0] >= self.replan:
            with torch.no_grad():
                chunk = self.policy(torch.as_tensor(obs[None], dtype=torch.float32))[0].numpy()
            self.chunks = [c for c in self.chunks if step - c[0] < h] + [(step, chunk)]
        if not self.ensemble:
            start, chunk = self.chunks[-1]
            return chunk[min(step - start, h - 1)]
        acts = np.array([c[step - s] for s, c in self.chunks])
        w = np.exp(-0.01 * np.arange(len(acts)))
        return (w[:, None] * acts).sum(0) / w.sum()


def command_action(ik, qpos: np.ndarray, command: np.ndarray) -> np.ndarray:
    """gym-aloha's 14-D joint action for a 20-D command (record.command_vector), through the IK the
    scripted demos use, warm-started from the current joint state `qpos` (the full physics qpos)."""
    from arm_ros.sim.ik import ARM_QPOS

    qpos, action = qpos.copy(), np.zeros(14)
    for arm in (0, 1):
        c = command[10 * arm: 10 * arm + 10]
        x = c[3:6] / (np.linalg.norm(c[3:6]) + 1e-9)  # Gram-Schmidt: the nearest rotation to two columns
        y = c[6:9] - x * (x @ c[6:9])
        y /= np.linalg.norm(y) + 1e-9
        q = ik.solve(qpos, arm, c[:3], np.stack([x, y, np.cross(x, y)], axis=1))
        qpos[ARM_QPOS[arm]] = q
        action[7 * arm: 7 * arm + 6] = q
        action[7 * arm + 6] = np.clip(c[9], 0.0, 1.0)
    return action


def rollout(policy, seed: int, max_s: float = 25.0, rig: str = "default", replan: int = 5,
            ensemble: bool = False) -> RolloutResult:
    """One closed-loop episode from evaluation seed `seed`'s cube pose, scored by the sim's truth. A policy
    that drives the physics invalid ends its episode there, scored as it stood (a failure, unless done)."""
    from arm_ros.sim.policy import observation
    from arm_ros.sim.record import pose_vector, reset_env
    from arm_ros.sim.truth import contact_flags, dense_progress

    env, dt, ik = reset_env(rig, seed)
    physics = env.physics
    act = ChunkExecutor(policy, replan, ensemble)
    flags, cube, grip, max_reward, done_run, unstable = [], [], [], 0, 0, False
    for step in range(round(max_s / dt) + 1):
        box = physics.named.data.qpos["red_box_joint"].copy()
        flags.append(contact_flags(physics))
        cube.append(box[:3])
        qpos = physics.data.qpos.copy()
        ee = [ik.site_pose(qpos, arm) for arm in (0, 1)]
        grip.append(ee[1][0])
        left, right, table = flags[-1]
        done_run = done_run + 1 if (left and not right and not table) else 0
        if done_run * dt >= DONE_HOLD_S:
            break
        obs = observation(env.task.get_qpos(physics), np.concatenate([pose_vector(*e) for e in ee]), box, step * dt)
        try:
            ts = env.step(command_action(ik, qpos, act(step, obs)))
        except PhysicsError:
            unstable = True
            break
        max_reward = max(max_reward, int(ts.reward or 0))
    flags_a, cube_a = np.array(flags), np.array(cube)
    progress = dense_progress(flags_a, cube_a, np.array(grip))
    return RolloutResult(seed, bool(progress[-1] >= 1.0), float(progress[-1]), float(progress.max()),
                         count_drops(flags_a, cube_a[:, 2]), len(progress), max_reward, unstable)


@cache
def _cached_policy(path: str):
    import torch

    from arm_ros.sim.policy import load_policy

    torch.set_num_threads(1)  # one core per rollout process
    return load_policy(path)


def _rollout_task(path: str, seed: int, kwargs: dict) -> tuple[str, RolloutResult]:
    return path, rollout(_cached_policy(path), seed, **kwargs)


def map_processes(fn: Callable, *iterables: Iterable, workers: int, chunksize: int = 1) -> Iterator:
    """fn over the iterables, in order: inline with `workers` <= 1, else in that many fresh interpreters
    (spawn: no torch or OpenMP thread state forked from the caller's)."""
    if workers <= 1:
        yield from map(fn, *iterables)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        yield from pool.map(fn, *iterables, chunksize=chunksize)


def evaluate(policy_paths: Sequence[str | Path], seeds: Sequence[int], workers: int = 2,
             done: Callable[[int, int], None] | None = None, **kwargs) -> dict[str, list[RolloutResult]]:
    """Every policy on every seed, in `workers` processes; results per policy path, in seed order.
    `done(finished, total)` is called after each rollout (for a progress line)."""
    tasks = [(str(p), int(s)) for p in policy_paths for s in seeds]
    results: dict[str, list[RolloutResult]] = {str(p): [] for p in policy_paths}
    outcomes = map_processes(_rollout_task, *zip(*tasks), [kwargs] * len(tasks), workers=workers, chunksize=4)
    for i, (p, r) in enumerate(outcomes, 1):
        results[p].append(r)
        if done is not None:
            done(i, len(tasks))
    return results

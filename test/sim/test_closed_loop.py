"""The closed loop's physics side (arm_ros.sim.closed_loop), physics only: bounded takeovers hand the
arms back to the policy, the watcher sees every control step once, in order, with the leader arms only
while the expert drives, and a chunk-policy checkpoint drives as well as a scripted variant. (Over DDS,
with the real nodes: test/nodes/test_sim_rollout.py.)"""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.sim.closed_loop import ClosedLoop, start
from arm_ros.sim.policy import ACT_DIM, OBS_DIM, ChunkDataset, PolicyConfig, make_policy, save_policy


class AskAt:
    """A watcher that asks for help at given sim seconds, until the expert's first step answers it."""

    def __init__(self, dt: float, ask_s: list[float]) -> None:
        self.dt, self.asks = dt, list(ask_s)
        self.steps: list[int] = []
        self.leader: list[bool] = []

    def step(self, step: int, env, qpos: np.ndarray, leader: np.ndarray | None) -> None:
        if leader is not None and self.requested:
            self.asks.pop(0)
        self.steps.append(step)
        self.leader.append(leader is not None)

    @property
    def requested(self) -> bool:
        return bool(self.asks and self.steps and self.steps[-1] * self.dt >= self.asks[0] - 1e-9)

    @property
    def takeover_open(self) -> bool:
        return False


def runs(flags: list[bool]) -> list[tuple[int, int]]:
    """[first, end) of each run of True."""
    edges = np.flatnonzero(np.diff(np.r_[0, np.array(flags, int), 0]))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def test_bounded_takeovers_hand_back_to_the_policy():
    episode, policy = start("scripted:drop", 3)
    link = AskAt(episode.dt, [6.5, 9.5])
    result = ClosedLoop(episode, policy, link, max_s=12.0, takeover_s=2.0).run()
    assert [(t.start_s, t.end_s, t.outcome) for t in result.takeovers] == [(6.52, 8.52, "timeout"), (9.52, 11.52, "timeout")]
    assert result.expert_s == pytest.approx(4.0) and result.ended == "max_s (12 s) passed"
    assert link.steps == list(range(len(link.steps))), "every control step once, in order"
    assert len(episode.truth["flags"]) == result.steps == len(link.steps) + 1  # one sample per step, and the last
    assert runs(link.leader) == [(326, 426), (476, 576)], "the leader arms move while the expert drives, only"


def test_a_checkpoint_policy_drives_before_and_after_the_expert(tmp_path):
    rng = np.random.default_rng(0)
    data = ChunkDataset(rng.normal(size=(64, OBS_DIM)).astype(np.float32),
                        rng.normal(size=(64, 5, ACT_DIM)).astype(np.float32), np.ones(64, np.float32), np.zeros(64))
    path = save_policy(make_policy(data, PolicyConfig(horizon=5, hidden=16, layers=1)), tmp_path / "policy.pt")
    episode, policy = start(str(path), 1000)
    link = AskAt(episode.dt, [0.3])
    result = ClosedLoop(episode, policy, link, max_s=1.0, takeover_s=0.3).run()
    assert [(t.start_s, t.end_s) for t in result.takeovers] == [(0.32, 0.62)]
    assert runs(link.leader) == [(16, 31)] and len(link.steps) == 50


@pytest.mark.parametrize("policy, says", [("scripted:fly", "variants are success, drop"),
                                          ("missing.pt", "no such checkpoint")])
def test_a_policy_that_is_not_one_is_refused_in_one_line(policy, says):
    with pytest.raises(ArmError, match=says):
        start(policy, 0)


def test_moments_fixed_in_advance_spend_at_most_the_budget_and_the_rows_are_a_demo(tmp_path):
    from arm_ros.sim.closed_loop import AtTimes
    from arm_ros.sim.policy import load_demos

    episode, policy = start("scripted:drop", 3)
    result = ClosedLoop(episode, policy, AskAt(episode.dt, []), max_s=10.0, takeover_s=2.0, trigger=AtTimes([5.0, 2.0, 3.0]),
                        budget_s=3.0).run()
    assert [(t.start_s, t.end_s) for t in result.takeovers] == [(2.0, 4.0), (4.0, 5.0)], \
        "3 s, inside the first, starts the second as it ends; the budget cuts that one short, and 5 s never comes"
    assert result.expert_s == pytest.approx(3.0)
    (demo,) = load_demos(result.write_policy_data(tmp_path / "rollout.policy.npz", 3, episode.dt).parent)
    assert len(demo) == result.steps and demo.progress[-1] == pytest.approx(result.progress[-1], abs=1e-4)
    with np.load(tmp_path / "rollout.policy.npz") as d:
        expert = d["expert"]
    assert runs(list(expert > 0)) == [(100, 250)] and np.isfinite(demo.action).all()
    assert demo.obs[150, -1] == pytest.approx(150 * episode.dt), "the clock is the policy's last input"


def test_the_truth_trigger_answers_half_a_second_after_the_second_that_fell():
    from arm_ros.core.labels import labels_from_progress
    from arm_ros.sim.closed_loop import AtTimes, TruthFalls

    episode, policy = start("scripted:drop", 3)
    alone = ClosedLoop(episode, policy, AskAt(episode.dt, []), max_s=12.0, trigger=AtTimes([])).run()
    fell = int(np.flatnonzero(labels_from_progress(np.array(alone.progress)) == -1)[0])  # the second [fell, fell + 1]
    episode, policy = start("scripted:drop", 3)
    result = ClosedLoop(episode, policy, AskAt(episode.dt, []), max_s=12.0, takeover_s=1.0,
                        trigger=TruthFalls(reaction_s=0.5)).run()
    assert result.takeovers[0].start_s == pytest.approx(fell + 1.5), (fell, result.takeovers)


class Diverged:
    """A policy whose commands went NaN after `good_s` seconds of the scripted drop (its weights diverged)."""

    def __init__(self, policy, good_s: float) -> None:
        self.policy, self.good_s = policy, good_s

    def act(self, episode, step: int) -> tuple[np.ndarray, np.ndarray]:
        command, action = self.policy.act(episode, step)
        return command, action if step * episode.dt < self.good_s else np.full_like(action, np.nan)

    def reset(self) -> None:
        self.policy.reset()


def test_a_policy_that_breaks_the_physics_ends_its_rollout_as_it_stood_and_the_rows_stay_a_demo(tmp_path):
    """MuJoCo's state gone invalid (dm_control raises PhysicsError) ends the rollout at the state before
    the bad step, flagged: the node running it does not crash, and its sidecar is still a demo."""
    from arm_ros.sim.policy import load_demos

    episode, policy = start("scripted:drop", 3)
    link = AskAt(episode.dt, [])
    result = ClosedLoop(episode, Diverged(policy, 1.0), link, max_s=5.0).run()
    assert result.unstable and not result.success and "drove the physics invalid at 1.00 s" in result.ended
    assert result.steps == 51 and len(link.steps) == 51, "50 good steps were taken; the 51st was tried, then undone"
    (demo,) = load_demos(result.write_policy_data(tmp_path / "rollout.policy.npz", 3, episode.dt).parent)
    assert len(demo) == result.steps and np.isfinite(demo.action).all() and np.isfinite(demo.obs).all()
    assert result.as_dict()["unstable"] is True


class ThrowThenAsk:
    """A trigger that, at `at_s`, throws the cube at an absurd speed and asks for help: the expert's first
    step then drives the physics invalid (real MuJoCo, no stand-in)."""

    def __init__(self, at_s: float) -> None:
        self.at_s, self.fired = at_s, False

    def wants(self, loop, t_s: float) -> bool:
        if self.fired or t_s < self.at_s:
            return False
        loop.episode.env.physics.named.data.qvel["red_box_joint"][:3] = 1e30
        self.fired = True
        return True


def test_a_takeover_that_breaks_the_physics_ends_the_rollout_unstable():
    episode, policy = start("scripted:drop", 3)
    result = ClosedLoop(episode, policy, AskAt(episode.dt, []), max_s=5.0, takeover_s=2.0, trigger=ThrowThenAsk(1.0)).run()
    (run,) = result.takeovers
    assert run.outcome == "unstable" and "invalid" in run.reason and run.start_s == run.end_s == 1.0
    assert result.unstable and not result.success and result.ended.startswith("the expert's takeover ended: unstable")
    assert result.expert_s == 0 and len(result.rows["action"]) == result.steps - 1

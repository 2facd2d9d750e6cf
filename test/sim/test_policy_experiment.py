"""The AW-BC experiment (bench/policy_bench.py, docs/awbc_experiment.md) at the smallest scale: every
step runs (2 demos, ARM trained and annotating, 4 weightings x 10 training steps, 2 rollouts each),
the shapes line up, the weights reach the loss, and rollouts are scored by the sim's truth."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from arm_ros.sim.policy import (
    ACT_DIM,
    OBS_DIM,
    PolicyConfig,
    annotation_weights,
    chunk_dataset,
    load_demos,
    load_policy,
    make_policy,
    oracle_weights,
    weighted_loss,
)
from arm_ros.sim.rollout import count_drops, rollout

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import policy_bench

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("awbc")
    assert policy_bench.main(["--out", str(out), "--small", "--workers", "1", "--truth-awbc"]) == 0
    return out


def test_every_step_runs_and_the_shapes_line_up(small_run):
    demos = load_demos(small_run / "demos")
    assert [d.variant for d in demos] == ["success", "drop"]
    for d in demos:
        truth = json.loads((small_run / "truth" / f"{d.name}.truth.json").read_text())
        assert len(d) == len(truth["sim"]["dense_progress"])  # one sidecar row per control step
        assert d.obs.shape == (len(d), OBS_DIM) and d.action.shape == (len(d), ACT_DIM)
    for rule in ("awbc", "rabc"):  # ARM's per-frame weights at --fps 50 map one to one onto control steps
        w = annotation_weights(small_run / f"ann_{rule}", demos)
        assert [len(x) for x in w] == [len(d) for d in demos]
        assert all(((x >= 0) & (x <= 1)).all() for x in w)
    data = chunk_dataset(demos, oracle_weights(demos), 25)
    n = sum(len(d) for d in demos)
    assert data.obs.shape == (n, OBS_DIM) and data.target.shape == (n, 25, ACT_DIM) and data.weight.shape == (n,)
    assert data.weight[:len(demos[0])].min() == 1 and data.weight[len(demos[0]):].max() == 0  # oracle: clean only
    # the chunk of the last step holds the last command
    assert np.array_equal(data.target[len(demos[0]) - 1], np.repeat(demos[0].action[-1:], 25, axis=0))
    policies = sorted((small_run / "policies").glob("*.pt"))
    assert [p.stem for p in policies] == ["awbc_seed0", "bc_seed0", "oracle_seed0", "rabc_seed0", "truth_awbc_seed0"]
    chunk = load_policy(policies[0])(torch.as_tensor(demos[0].obs[:3]))
    assert chunk.shape == (3, 25, ACT_DIM)


def test_rollouts_are_scored(small_run):
    results = json.loads((small_run / "results.json").read_text())
    assert set(results["rows"]) == {*policy_bench.WEIGHTINGS, policy_bench.TRUTH_AWBC}
    for name in ("awbc", "rabc", policy_bench.TRUTH_AWBC):  # the weights were not all 1
        assert results["mean_weight_per_variant"][name]["drop"] < 1
    for row in results["rows"].values():
        assert row["rollouts"] == 2 and 0 <= row["success"] <= 1 and 0 <= row["final_progress"] <= 1
        assert row["ci95"][0] <= row["success"] <= row["ci95"][1]
    for rs in results["rollouts"].values():
        assert [r["seed"] for r in rs] == [1000, 1001]  # held-out seeds only
        assert all(isinstance(r["success"], bool) and r["drops"] >= 0 and r["steps"] == 51 for r in rs)
    assert (small_run / "awbc_policy.png").stat().st_size > 1000


def test_replayed_demo_commands_are_scored_as_the_demo(small_run):
    """The rollout's command -> IK -> joint path and its scoring reproduce the recorded outcome:
    the success demo's commands succeed, the drop demo's drop the cube once."""
    class Replay:
        config = PolicyConfig(horizon=1)

        def __init__(self, demo):
            self.demo, self.i = demo, -1

        def __call__(self, obs):
            self.i += 1
            return torch.as_tensor(self.demo.action[min(self.i, len(self.demo) - 1)][None, None])

    success, drop = load_demos(small_run / "demos")
    r = rollout(Replay(success), success.seed, max_s=len(success) / 50, replan=1)
    assert r.success and r.final_progress == 1.0 and r.drops == 0 and r.max_reward == 4
    r = rollout(Replay(drop), drop.seed, max_s=len(drop) / 50, replan=1)
    assert not r.success and r.drops == 1


def test_a_policy_that_breaks_the_physics_fails_its_episode_instead_of_the_evaluation():
    """A diverged policy's NaN commands make MuJoCo's state invalid (dm_control raises PhysicsError):
    that episode ends there as a failure, flagged, and the other rollouts of the evaluation go on."""
    class Diverged:
        config = PolicyConfig(horizon=1)

        def __call__(self, obs):
            return torch.full((1, 1, ACT_DIM), float("nan"))

    r = rollout(Diverged(), 1000, max_s=2.0, replan=1)
    assert r.unstable and not r.success and r.steps == 1


def test_weights_reach_the_loss():
    """The loss is sum(w l) / sum(w) (awbc.weighted_bc_loss): a zero weight removes its sample's
    gradient, and doubling every weight changes nothing."""
    rng = np.random.default_rng(0)
    n = 6
    from arm_ros.sim.policy import ChunkDataset

    data = ChunkDataset(rng.normal(size=(n, OBS_DIM)).astype(np.float32),
                        rng.normal(size=(n, 4, ACT_DIM)).astype(np.float32), np.ones(n, np.float32), np.zeros(n))
    policy = make_policy(data, PolicyConfig(horizon=4, hidden=16, layers=1))
    obs, target = torch.as_tensor(data.obs), torch.as_tensor(data.target)

    def grad(w):
        policy.zero_grad()
        loss = weighted_loss(policy, obs, target, torch.as_tensor(w, dtype=torch.float32))
        loss.backward()
        return float(loss.detach()), torch.cat([p.grad.flatten() for p in policy.parameters()])

    w = np.array([1, 0, 1, 0.5, 0, 1])
    loss_w, g_w = grad(w)
    keep = w > 0
    policy.zero_grad()
    sub = weighted_loss(policy, obs[keep], target[keep], torch.as_tensor(w[keep], dtype=torch.float32))
    sub.backward()
    g_sub = torch.cat([p.grad.flatten() for p in policy.parameters()])
    assert loss_w == pytest.approx(float(sub.detach()), rel=1e-5) and torch.allclose(g_w, g_sub, atol=1e-6)
    assert grad(2 * w)[0] == pytest.approx(loss_w, rel=1e-5)
    nll = policy.per_sample_nll(obs, target).detach().numpy()
    assert loss_w == pytest.approx(float((w * nll).sum() / w.sum()), rel=1e-4)
    assert grad(np.ones(n))[0] != pytest.approx(loss_w, rel=1e-3)


def test_drop_counting_and_wilson_interval():
    # held by the right gripper in the air, back on the table, lifted again, on the table again: 2 drops
    phases = [((0, 1, 1), 0.0, 40), ((0, 1, 0), 0.1, 60), ((0, 0, 1), 0.0, 60), ((0, 1, 0), 0.1, 60),
              ((0, 0, 1), 0.0, 60)]
    flags = np.concatenate([np.tile(f, (k, 1)) for f, _, k in phases]).astype(bool)
    z = np.concatenate([np.full(k, 0.02 + dz) for _, dz, k in phases])
    assert count_drops(flags, z) == 2
    assert count_drops(flags[:100], z[:100]) == 0  # lifted, never back down
    lo, hi = policy_bench.wilson(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    assert policy_bench.wilson(0, 2) == (0.0, pytest.approx(0.6576, abs=1e-3))


def test_map_processes_gives_the_same_in_order_inline_and_in_processes():
    import math

    from arm_ros.sim.rollout import map_processes

    expected = [float(i * i) for i in range(7)]
    assert list(map_processes(math.pow, range(7), [2] * 7, workers=1)) == expected
    assert list(map_processes(math.pow, range(7), [2] * 7, workers=2, chunksize=3)) == expected

"""AW-BC and RA-BC weights on hand-built progress curves: gains, gates, one formula for numpy and torch,
dataset statistics and their file, the fixed-rate frame grid."""
import numpy as np
import pytest
import torch

from arm_ros.core import awbc
from arm_ros.core.errors import ArmError


def test_frame_progress_interpolates_between_ticks():
    ticks = np.array([0, 10, 20])
    out = awbc.frame_progress(ticks, np.array([0.0, 0.5, 1.0]), np.array([-5, 0, 5, 15, 20, 25]))
    assert np.allclose(out, [0, 0, 0.25, 0.75, 1.0, 1.0])


def test_gain_is_length_adaptive_and_delta_is_raw():
    p = np.linspace(0, 1, 100, dtype=np.float32)
    assert np.isclose(awbc.gains(p, horizon=10, l_mean=100)[0], 10 / 99, atol=1e-6)
    assert np.isclose(awbc.gains(p, 10, l_mean=50)[0], 2 * 10 / 99, atol=1e-6)  # longer than average: scaled up
    assert awbc.gains(p, 10, 100)[-1] == 0  # t + H held at the last frame
    assert np.array_equal(awbc.rule_gains(p, "rabc", 10, l_mean=50), awbc.deltas(p, 10))  # RA-BC: no L scaling
    assert np.array_equal(awbc.rule_gains(p, "awbc", 10, l_mean=50), awbc.gains(p, 10, 50))


def test_regression_gets_weight_zero_and_steady_progress_weight_one():
    p = np.concatenate([np.linspace(0, 0.6, 60), np.linspace(0.6, 0.2, 20), np.linspace(0.2, 1.0, 80)])
    g = awbc.gains(p.astype(np.float32), horizon=8, l_mean=len(p))
    w = awbc.weights(g, "awbc")
    assert np.all(w[65:75] == 0)  # inside the drop
    assert np.all(w[5:50] == 1)  # steady progress
    soft = awbc.weights(g, "clamp")
    between = (g > 0) & (g <= 0.01)
    assert np.array_equal(w[between], soft[between])  # the table only overrides outside (0, 0.01]


def test_outliers_are_capped_by_the_statistical_clamp():
    g = np.r_[np.random.default_rng(0).normal(0.05, 0.01, 500), 5.0, -5.0]
    w = awbc.weights(g, "clamp")
    assert w[-2] == 1.0 and w[-1] == 0.0  # the outliers saturate instead of dominating
    assert 0.3 < np.median(w[:500]) < 0.7
    assert w.min() >= 0 and w.max() <= 1


def test_rabc_gate_clipped_statistics_and_fallback():
    g = np.r_[-0.01, 0.0, 0.005, 0.02, np.nan, np.linspace(-0.05, 0.05, 50)]
    w = awbc.weights(g, "rabc", thresholds=awbc.Thresholds(kappa=0.01, fallback=0.7))
    assert w[0] == 0 and w[3] == 1 and 0 < w[1] < w[2] < 1 and np.isclose(w[4], 0.7)
    falling = -np.abs(np.random.default_rng(2).normal(0.05, 0.02, 100))
    mean, _, count = awbc.moments(falling, "rabc")
    assert mean == 0.0 and count == 100  # a negative mean is clipped at 0
    assert awbc.moments(np.zeros(10), "rabc")[1] == awbc.EPS  # and a zero std at eps
    assert awbc.moments(falling, "awbc")[0] < 0  # the paper's rule does not clip
    with pytest.raises(ValueError):
        awbc.weights(g, "nope")


@pytest.mark.parametrize("rule", awbc.RULES)
def test_numpy_and_torch_are_one_formula(rule):
    g = np.r_[np.random.default_rng(1).normal(0.0, 0.02, 256), np.nan, 0.0, 0.01]
    batch = torch.from_numpy(g)
    assert np.allclose(awbc.torch_weights(batch, rule).numpy(), awbc.weights(g, rule), atol=1e-7, equal_nan=True)
    stats = awbc.statistics([g[:100], g[100:]], rule, horizon=8, l_mean=130)  # dataset statistics, 2 episodes
    assert stats.count == 258
    assert np.allclose(awbc.torch_weights(batch[:64], rule, stats).numpy(), awbc.weights(g[:64], rule, stats),
                       atol=1e-7)
    with pytest.raises(ValueError):
        awbc.weights(g, "clamp" if rule != "clamp" else "awbc", stats)  # statistics of another quantity


def test_loss_matches_lerobots_rescaled_batch():
    w = torch.tensor([1.0, 0.0, 0.5, 1.0])
    nll = torch.tensor([1.0, 2.0, 3.0, 4.0])
    rescaled = awbc.rescale_batch(w)
    assert torch.isclose(rescaled.sum(), torch.tensor(4.0), atol=1e-5)
    lerobot = (nll * rescaled).sum() / (rescaled.sum() + awbc.EPS)  # LeRobot's train loop on rescaled weights
    assert torch.isclose(awbc.weighted_bc_loss(nll, w), lerobot, atol=1e-5)
    assert torch.isclose(awbc.weighted_bc_loss(nll, w), torch.tensor(6.5 / 2.5), atol=1e-5)


def test_fixed_rate_frames():
    control = 1_000_000_000 + np.cumsum(np.r_[0, np.full(99, 20_000_000)])  # 50 Hz for 1.98 s
    t0, frames = awbc.frame_times(control, 30.0)
    assert t0 == control[0] and len(frames) == int(1.98 * 30) + 1 and frames[-1] <= control[-1]
    assert np.array_equal(np.round((frames - t0) * 30 / 1e9), np.arange(len(frames)))
    assert np.array_equal(awbc.frame_times(control, None)[1], control)  # default: one frame per message


def test_stats_file_round_trip_and_mismatch(tmp_path):
    stats = awbc.statistics([np.linspace(0, 0.1, 20)], "rabc", 16, 20.0, fps=30.0, episodes=["a"])
    stats.save(tmp_path / "s.json", source=None)
    loaded = awbc.GainStats.load(tmp_path / "s.json")
    assert loaded == stats
    loaded.check(tmp_path / "s.json", "rabc", 16, 30.0)
    with pytest.raises(ArmError, match="statistics are for --rule rabc --horizon 16"):
        loaded.check(tmp_path / "s.json", "rabc", 32, 30.0)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ArmError, match="bad.json: not AW-BC statistics"):
        awbc.GainStats.load(tmp_path / "bad.json")

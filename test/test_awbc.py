"""AW-BC gains and weights on hand-built progress curves."""
import numpy as np
import pytest
import torch

from arm_ros.core import awbc


def test_frame_progress_interpolates_between_ticks():
    ticks = np.array([0, 10, 20])
    out = awbc.frame_progress(ticks, np.array([0.0, 0.5, 1.0]), np.array([-5, 0, 5, 15, 20, 25]))
    assert np.allclose(out, [0, 0, 0.25, 0.75, 1.0, 1.0])


def test_gain_is_length_adaptive():
    p = np.linspace(0, 1, 100, dtype=np.float32)
    g_short = awbc.gains(p, horizon=10, l_mean=100)
    assert np.isclose(g_short[0], 10 / 99, atol=1e-5)
    assert np.isclose(awbc.gains(p, 10, l_mean=50)[0], 2 * 10 / 99, atol=1e-5)  # longer than average: scaled up
    assert awbc.gains(p, 10, 100)[-1] == 0  # t + H clipped to the last frame


def test_regression_gets_weight_zero_and_steady_progress_weight_one():
    rise = np.linspace(0, 0.6, 60)
    fall = np.linspace(0.6, 0.2, 20)
    p = np.concatenate([rise, fall, np.linspace(0.2, 1.0, 80)]).astype(np.float32)
    g = awbc.gains(p, horizon=8, l_mean=len(p))
    w = awbc.weights(g, "awbc")
    assert np.all(w[65:75] == 0)  # inside the drop
    assert np.all(w[5:50] == 1)  # steady progress
    assert set(np.unique(w)) <= set(np.unique(np.r_[0, 1, awbc.clamp_weights(g)]))


def test_outliers_are_capped_by_the_statistical_clamp():
    g = np.r_[np.random.default_rng(0).normal(0.05, 0.01, 500), 5.0, -5.0].astype(np.float32)
    w = awbc.clamp_weights(g)
    assert w[-2] == 1.0 and w[-1] == 0.0  # the outliers saturate instead of dominating
    assert 0.3 < np.median(w[:500]) < 0.7
    assert w.min() >= 0 and w.max() <= 1


def test_rabc_kappa_gate():
    g = np.array([-0.01, 0.0, 0.005, 0.02], np.float32)
    w = awbc.weights(np.r_[g, np.linspace(-0.05, 0.05, 50)].astype(np.float32), "rabc", kappa=0.01)[:4]
    assert w[0] == 0 and w[3] == 1 and 0 < w[2] < 1
    with pytest.raises(ValueError):
        awbc.weights(g, "nope")


def test_torch_helper_matches_numpy_and_weights_the_loss():
    g = np.random.default_rng(1).normal(0.0, 0.02, 64).astype(np.float32)
    for rule in awbc.RULES:
        assert np.allclose(awbc.torch_weights(torch.from_numpy(g), rule).numpy(), awbc.weights(g, rule), atol=1e-5)
    nll = torch.tensor([1.0, 2.0, 3.0])
    w = torch.tensor([1.0, 0.0, 1.0])
    assert float(awbc.weighted_bc_loss(nll, w)) == 2.0

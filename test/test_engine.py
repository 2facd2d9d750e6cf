"""The engine's MIMO windowing (overlap by one tick, tail padding) and the causal session."""
from __future__ import annotations

import numpy as np
import pytest
from test_model import small_model

from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.pipeline.engine import Engine


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "small"
    save_checkpoint(small_model(), path)
    return Engine(path)


def episode(n: int, engine: Engine, seed: int = 0):
    rng = np.random.default_rng(seed)
    w, h = engine.cfg.image_size
    images = rng.integers(0, 256, (n, 3, h, w, 3), dtype=np.uint8)
    return engine.encode(images), rng.normal(size=(n, 14)).astype(np.float32), np.ones(n, bool)


@pytest.mark.parametrize("n", [1, 2, 5, 7, 9, 12])
def test_mimo_matches_unpadded_windows(engine, n):
    feats, states, valid = episode(n, engine, seed=n)
    (probs, comp), = engine.mimo([(feats, states, valid)])
    assert probs.shape == (n - 1, 3) and comp.shape == (n,)
    assert not np.isnan(probs).any() and not np.isnan(comp).any()
    # every interval i comes from the window starting at 4 * (i // 4), computed here without padding
    for i in range(n - 1):
        s = 4 * (i // 4)
        e = min(s + 5, n)
        p, _ = engine.forward(feats[None, s:e], states[None, s:e])
        assert np.allclose(probs[i], p[0, i - s], atol=1e-5)
    # completion at a shared frame comes from the window where it has the most context
    for t in range(n):
        s = 0 if t == 0 else 4 * ((t - 1) // 4)
        _, c = engine.forward(feats[None, s:min(s + 5, n)], states[None, s:min(s + 5, n)])
        assert np.isclose(comp[t], c[0, t - s], atol=1e-5)


def test_mimo_batches_episodes_and_skips_invalid_ticks(engine):
    a = episode(6, engine, 1)
    b_feats, b_states, b_valid = episode(8, engine, 2)
    b_valid[3] = False
    (pa, ca), (pb, cb) = engine.mimo([a, (b_feats, b_states, b_valid)])
    (pa_alone, _), = engine.mimo([a])
    assert np.allclose(pa, pa_alone, atol=1e-5)  # batching across episodes changes nothing
    assert np.isnan(cb[3]) and np.isnan(pb[2]).all() and np.isnan(pb[3]).all()
    assert not np.isnan(pb[[0, 1, 4, 5, 6]]).any()


def test_causal_session_uses_the_last_five_steps(engine):
    feats, states, _ = episode(8, engine, 3)
    session = engine.session()
    outs = [session.push(feats[t], states[t], t) for t in range(8)]
    assert outs[0][0] is None
    for t in range(1, 8):
        s = max(0, t - 4)
        p, c = engine.forward(feats[None, s:t + 1], states[None, s:t + 1])
        assert np.allclose(outs[t][0], p[0, -1], atol=1e-6) and np.isclose(outs[t][1], c[0, -1], atol=1e-6)
    assert session.window_stamps_ns == [3, 4, 5, 6, 7]
    session.reset()
    assert session.push(feats[0], states[0], 0)[0] is None

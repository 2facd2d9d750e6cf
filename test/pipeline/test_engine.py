"""The engine's MIMO windowing (overlap by one tick, tail padding), the causal scorer, and an engine built
without a checkpoint."""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.pipeline.backends import TorchEncoder, select_encoder
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.pipeline.scorer import CausalScorer
from arm_ros.testing.models import small_model


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "small"
    save_checkpoint(small_model(), path)
    return load_engine(path)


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


def test_causal_scorer_uses_the_last_five_steps(engine):
    feats, states, _ = episode(8, engine, 3)
    scorer = CausalScorer(engine)
    outs = [scorer.push(feats[t], states[t], t, t) for t in range(8)]
    assert outs[0].probs is None
    for t in range(1, 8):
        s = max(0, t - 4)
        p, c = engine.forward(feats[None, s:t + 1], states[None, s:t + 1])
        assert np.allclose(outs[t].probs, p[0, -1], atol=1e-6) and np.isclose(outs[t].completion, c[0, -1], atol=1e-6)
    assert outs[-1].window_stamps_ns == (3, 4, 5, 6, 7)
    scorer.reset()
    assert scorer.push(feats[0], states[0], 0, 0).probs is None


def test_an_engine_needs_no_checkpoint_on_disk(engine, tmp_path):
    """Engine(model, encoder) over a model in memory encodes and scores as load_engine's engine does; its id
    keeps the weights apart from how the features were computed."""
    model = small_model()  # the weights the fixture's checkpoint holds
    direct = Engine(model, select_encoder(model, tmp_path / "never_written"))
    assert not (tmp_path / "never_written").exists()
    w, h = engine.cfg.image_size
    images = np.random.default_rng(4).integers(0, 256, (7, 3, h, w, 3), dtype=np.uint8)
    feats = engine.encode(images)
    assert np.array_equal(direct.encode(images), feats) and direct.encoder.id == engine.encoder.id
    states, valid = np.random.default_rng(5).normal(size=(7, 14)).astype(np.float32), np.ones(7, bool)
    (p_direct, c_direct), = direct.mimo([(feats, states, valid)])
    (p_loaded, c_loaded), = engine.mimo([(feats, states, valid)])
    assert np.array_equal(p_direct, p_loaded) and np.array_equal(c_direct, c_loaded)
    assert engine.model_id == engine.weights_id and engine.weights_id.startswith("small@")
    cast = small_model()
    bf16 = Engine(cast, TorchEncoder(cast, "bf16"), weights_id=engine.weights_id)
    assert bf16.model_id == f"{engine.weights_id}+torch-bf16" and bf16.encoder.id != engine.encoder.id

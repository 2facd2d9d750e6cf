"""A progress-input model (ModelConfig.progress_input, `arm train --progress-input`): every window also
sees how far the task had got before it, core.progress.progress_before at its first tick, accumulated
from the model's own earlier intervals, causally (the live node's scorer) and in MIMO alike, from a
fragment's start; training feeds the labels' own. The input reaches the network, and a model without
it is unchanged."""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.core.progress import accumulate, progress_before
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.pipeline.engine import Engine, load_engine, mimo_windows
from arm_ros.pipeline.scorer import CausalScorer
from arm_ros.testing.models import small_model


@pytest.fixture(scope="module")
def engine(tmp_path_factory) -> Engine:
    model = small_model(progress_input=True, ref_progress_steps=6.0, regress_fraction=0.4)
    return load_engine(save_checkpoint(model, tmp_path_factory.mktemp("progress_input") / "small"))


def episode(n: int, engine: Engine, seed: int = 0):
    rng = np.random.default_rng(seed)
    w, h = engine.cfg.image_size
    images = rng.integers(0, 256, (n, 3, h, w, 3), dtype=np.uint8)
    return engine.encode(images), rng.normal(size=(n, 14)).astype(np.float32), np.ones(n, bool)


def test_progress_before_accumulates_expected_steps_unanchored_and_counts_unknown_as_stagnant():
    probs = np.array([[0, 0, 1], [0, 0, 1], [np.nan] * 3, [1, 0, 0], [0, 0, 1]], float)
    got = progress_before(probs, ref_steps=4.0, regress_fraction=0.5)
    assert got.tolist() == pytest.approx([0, 0.25, 0.5, 0.5, 0.25, 0.5])
    assert progress_before(probs, 4.0, 0.5, start=0.5)[:3].tolist() == pytest.approx([0.5, 0.75, 1.0])
    assert progress_before(np.tile([0, 0, 1.0], (9, 1)), 4.0, 0.5).max() == 1.0, "clipped at 1"
    assert progress_before(np.zeros((0, 3)), 4.0, 0.5).tolist() == [0.0]
    mixed = np.array([[0.2, 0.3, 0.5]] * 3)
    assert progress_before(mixed, 2.0, 0.5).tolist() == pytest.approx((accumulate(mixed, 0.5) / 2).tolist())


def test_the_input_reaches_the_network_and_is_required(engine):
    feats, states, _ = episode(5, engine)
    low, high = engine.forward(feats[None], states[None], progress=0.0), engine.forward(feats[None], states[None], progress=1.0)
    assert not np.allclose(low[0], high[0], atol=1e-4) and not np.allclose(low[1], high[1], atol=1e-4)
    with pytest.raises(ArmError, match="progress before each window"):
        engine.forward(feats[None], states[None])
    plain = small_model()
    assert not hasattr(plain.aggregator, "progress_proj") or plain.aggregator.progress_proj is None
    assert not any(k.startswith("aggregator.progress_proj") for k in plain.state_dict())


def test_the_causal_scorer_feeds_each_window_the_progress_its_own_intervals_reached(engine):
    feats, states, valid = episode(14, engine, seed=1)
    valid[7] = False  # a gap: the window restarts after it, the progress carries over
    scorer = CausalScorer(engine)
    scorer.reset(0.25)
    scores = {t: scorer.push(feats[t], states[t], t, t) for t in np.flatnonzero(valid)}
    probs = np.full((len(valid) - 1, 3), np.nan)
    for t, score in scores.items():
        if score.probs is not None:
            probs[t - 1] = score.probs
    before = progress_before(probs, engine.task_of().ref_steps, engine.task_of().regress_fraction, start=0.25)
    for t, score in scores.items():
        s = score.window_start
        p, c = engine.forward(feats[None, s:t + 1], states[None, s:t + 1], progress=before[s])
        assert np.isclose(c[0, -1], score.completion, atol=1e-5), t
        if score.probs is not None:
            assert np.allclose(p[0, -1], score.probs, atol=1e-5), t
    assert scores[8].window_start == 8 and before[8] == before[6] > 0.25 - 1e-9


@pytest.mark.parametrize("start", [0.0, 0.4])
def test_mimo_feeds_each_window_the_progress_the_windows_before_it_reached(engine, start):
    eps = [episode(n, engine, seed=n) for n in (13, 6)]
    results = engine.mimo(eps, starts=[start, 0.0])
    assert engine.mimo(eps[:1], starts=[start])[0][0] == pytest.approx(results[0][0], abs=1e-5), "batching changes nothing"
    (feats, states, valid), (probs, comp) = eps[0], results[0]
    task = engine.task_of()
    before = progress_before(probs, task.ref_steps, task.regress_fraction, start=start)
    for s, n in mimo_windows(valid, engine.cfg.window):
        p, c = engine.forward(feats[None, s:s + n], states[None, s:s + n], progress=before[s])
        assert np.allclose(p[0], probs[s:s + n - 1], atol=1e-5), s
    assert before[4] > start, "the second window's input counts the first window's intervals"

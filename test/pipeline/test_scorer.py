"""The causal scorer: the live node and `arm annotate --mode causal` build the same CausalScorer with equal
settings from one checkpoint and score a sample bag alike, tick by tick; its settings refuse nonsense
and `reset(start)` starts a fragment's progress where the policy left it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.io import EpisodeReader
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.pipeline import annotate as annotate_module
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.core.progress import ScorerSettings
from arm_ros.pipeline.scorer import CausalScorer, Score
from arm_ros.testing.models import small_model

BAG = Path(__file__).resolve().parents[2] / "bags" / "episode_0900_regrasp"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[bool, Path]:
    """A small checkpoint without and with the progress input (ModelConfig.progress_input)."""
    folder = tmp_path_factory.mktemp("scorer")
    return {p: save_checkpoint(small_model(progress_input=p), folder / f"small_{p}") for p in (False, True)}


@pytest.fixture(scope="module")
def checkpoint(checkpoints) -> Path:
    return checkpoints[False]


@pytest.mark.ros
@pytest.mark.parametrize("settings, progress_input", [(ScorerSettings(), False), (ScorerSettings("argmax", 0.3), False),
                                                      (ScorerSettings(), True)])
def test_node_and_annotate_score_alike(rclpy_context, checkpoints, trossen, tmp_path, monkeypatch, settings,
                                       progress_input):
    from arm_ros.nodes.reward_node import PARAMS, LiveReward

    checkpoint = checkpoints[progress_input]

    made: list[CausalScorer] = []

    class Recorded(CausalScorer):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(annotate_module, "CausalScorer", Recorded)
    node = rclpy_context.create_node("reward_node_scorer")
    params = {p.name: p.default for p in PARAMS} | {"model_path": str(checkpoint), "preset": "trossen_aloha",
                                                    "progress_mode": settings.progress_mode,
                                                    "completion_threshold": settings.completion_threshold}
    live = LiveReward(node, params)
    try:
        published: list[Score] = []  # what the node hands its publishers, tick by tick
        monkeypatch.setattr(live.outputs, "reward", lambda newest_ns, score, model_id: published.append(score))
        scores: dict[int, Score] = {}
        with EpisodeReader(BAG, trossen, image_size=tuple(live.engine.cfg.image_size)) as reader:
            for tick in reader.ticks():
                if tick.valid:
                    live.compute(tick)
                    scores[tick.index] = published[-1]
        (offline,), failures = annotate([BAG], tmp_path / "out", live.engine, trossen,
                                        AnnotateOptions(mode="causal", scoring=settings, plots=False, mcap=False))
    finally:
        live.destroy()
        node.destroy_node()
    assert not failures and len(made) == 1
    assert type(live.scorer) is CausalScorer and isinstance(made[0], CausalScorer)
    assert made[0].settings == live.scorer.settings == settings and made[0].engine is live.engine
    assert sorted(scores) == np.flatnonzero(offline.valid).tolist() and len(scores) > 5
    for t, score in scores.items():
        assert (score.probs is None) == np.isnan(offline.probs[t]).all(), t
        if score.probs is not None:
            assert np.allclose(score.probs, offline.probs[t], atol=1e-5), t
        assert np.isclose(score.completion, offline.completion[t], atol=1e-5), t
        assert np.isclose(score.progress, offline.progress[t], atol=1e-5), t
        assert score.window_start == offline.window_start[t], t
        assert list(score.window_stamps_ns) == offline.newest_ns[score.window_start:t + 1].tolist(), t


def test_node_parameters_default_to_the_scorer_settings():
    from arm_ros.nodes.reward_node import PARAMS, scorer_settings

    assert scorer_settings({p.name: p.default for p in PARAMS}) == ScorerSettings() == AnnotateOptions().scoring


def test_settings_refuse_an_unknown_mode_or_threshold():
    with pytest.raises(ArmError, match="progress mode"):
        ScorerSettings(progress_mode="median")
    with pytest.raises(ArmError, match="completion threshold"):
        ScorerSettings(completion_threshold=1.5)


def test_reset_starts_the_progress_at_start(checkpoint):
    from arm_ros.pipeline.engine import load_engine

    engine = load_engine(checkpoint)
    scorer = CausalScorer(engine)
    feature, state = np.zeros(engine.model.encoder.feature_dim, np.float32), np.zeros(14, np.float32)
    scorer.push(feature, state, 0, 0)
    scorer.reset(start=0.4)
    assert scorer.progress == 0.4 and not scorer.steps
    first = scorer.push(feature, state, 1, 7)
    assert first.probs is None and first.window_start == 7 and first.window_stamps_ns == (1,)
    assert first.progress == 0.4  # a window's first step adds no interval

"""The annotation result (pipeline/annotation.py), the one `annotate_episodes`, the weight options and
`arm eval` (training/evaluate.py) scoring through them."""
from __future__ import annotations

import ast
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.errors import ArmError
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Sampling
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate, annotate_episodes
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.cache import read_encoded
from arm_ros.pipeline.engine import load_engine
from arm_ros.pipeline.weights import WeightOptions

ROOT = Path(__file__).resolve().parents[2]
BAGS = ROOT / "bags"
NAMES = ("episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall")
FIELDS = ("tick_ns", "valid", "probs", "completion", "progress", "window_start", "newest_ns", "frame_ns")


def same(a: EpisodeAnnotation, b: EpisodeAnnotation) -> bool:
    return (a.episode == b.episode and a.warnings == b.warnings and a.completion_threshold == b.completion_threshold
            and a.success_threshold == b.success_threshold and all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in FIELDS))


@pytest.mark.parametrize("mode", ["mimo", "causal"])
def test_annotate_episodes_is_what_annotate_writes(tmp_path, trossen, mode):
    """annotate_episodes called on its own (as the labeller and `arm eval` call it) gives annotate's
    annotations, and a part file loads back as it was saved."""
    engine, cache = load_engine(resolve_model(None)), tmp_path / "cache"
    bags = [BAGS / n for n in NAMES]
    opts = AnnotateOptions(mode=mode, plots=False, mcap=False)
    written, failures = annotate(bags, tmp_path / "out", engine, trossen, opts, cache_dir=cache)
    assert not failures
    sampling = Sampling(rate_hz=engine.cfg.rate_hz)
    encoded = [EncodedEpisode(b.name, *read_encoded(b, trossen, engine.encoder, sampling, cache_dir=cache))
               for b in bags]
    direct = annotate_episodes(engine, encoded, opts)
    assert [a.episode for a in direct] == list(NAMES) and all(same(a, b) for a, b in zip(direct, written))
    direct[0].save(tmp_path / "part.npz")
    assert same(EpisodeAnnotation.load(tmp_path / "part.npz"), direct[0])
    own_bar = replace(direct[0], success_threshold=0.25)  # a checkpoint with the task's success threshold
    own_bar.save(tmp_path / "bar.npz")
    assert same(EpisodeAnnotation.load(tmp_path / "bar.npz"), own_bar) and own_bar.decision_threshold == 0.25


@pytest.mark.parametrize("bad", [{"rule": "bogus"}, {"horizon": 0}, {"fps": 0.0}])
def test_weight_options_refuse_a_bad_value_before_any_bag(bad):
    with pytest.raises(ArmError, match=next(iter(bad))):
        WeightOptions(**bad)


def test_the_result_type_is_a_leaf():
    """annotation imports neither annotate nor weights, and weights not annotate: no circle to hide."""
    def imported(module: str) -> set[str]:
        tree = ast.parse((ROOT / "arm_ros" / "pipeline" / f"{module}.py").read_text())
        return {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}

    assert not imported("annotation") & {"arm_ros.pipeline.annotate", "arm_ros.pipeline.weights"}
    assert "arm_ros.pipeline.annotate" not in imported("weights")


@pytest.mark.slow
def test_eval_scores_the_stage_baseline_beside_arm(tmp_path, capsys):
    """`arm eval --baseline`: the stage baseline's predictions come as annotations too and are scored
    by the same metrics, per episode."""
    bags = tmp_path / "bags"
    for name in NAMES:
        shutil.copytree(BAGS / name, bags / name)
        shutil.copy(BAGS / f"{name}.truth.json", bags / f"{name}.truth.json")
    stage, out = tmp_path / "stage", tmp_path / "eval.json"
    assert main(["train", str(bags), "--stage-baseline", "--out", str(stage), "--cache", str(tmp_path / "cache"),
                 "--preset", "trossen_aloha", "--d-model", "32", "--layers", "1", "--heads", "2",
                 "--image-size", "32", "24", "--epochs", "1"]) == 0
    assert main(["eval", str(bags), "--preset", "trossen_aloha", "--baseline", str(stage), "--json", str(out),
                 "--cache", str(tmp_path / "cache")]) == 0
    assert "stage baseline" in capsys.readouterr().out
    results = json.loads(out.read_text())
    for name in ("ARM", "stage baseline"):
        assert [e["episode"] for e in results[name]["per_episode"]] == list(NAMES)
        assert 0 <= results[name]["tri_state_accuracy"] <= 1 and np.isfinite(results[name]["progress_mse"])

"""`arm train --step-size motion`: the checkpoint stores the motion scale (pooled and per task) and
counts its reference steps in motion; `arm annotate` and the causal scorer (the live node's) then size
each progressive second by how far the state moved, offline and causally alike."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_path, load_labels, write_labels
from arm_ros.core.presets import load_preset
from arm_ros.core.progress import RunningProgress, motion_sizes, reconstruct_predictions
from arm_ros.core.sampling import Sampling
from arm_ros.model.checkpoint import load_config
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes
from arm_ros.pipeline.cache import read_steps
from arm_ros.pipeline.engine import load_engine
from arm_ros.training.config import LabelOptions
from arm_ros.training.dataset import load_episodes

BAGS = Path(__file__).resolve().parents[2] / "bags"
TINY = ["--preset", "trossen_aloha", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24",
        "--epochs", "1", "--batch-size", "8", "--chunk", "8", "--threads", "2"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """The sample bags with human labels, and two models of them: seconds and motion."""
    root = tmp_path_factory.mktemp("sizes")
    for bag in sorted(BAGS.glob("episode_*")):
        if bag.is_dir():
            shutil.copytree(bag, root / "bags" / bag.name)
            truth = load_labels(labels_path(bag))
            write_labels(root / "bags" / f"{bag.name}.labels.json", bag.name, truth.tick_ns, truth.labels.tolist(),
                         truth.success, "human")
    out = {}
    for size in ("seconds", "motion"):
        out[size] = root / size
        assert main(["train", str(root / "bags"), "--out", str(out[size]), "--cache", str(root / "cache"),
                     "--step-size", size, *TINY]) == 0
    return root, out


def test_the_checkpoint_counts_its_reference_in_motion(models):
    root, out = models
    seconds, _ = load_config(out["seconds"])
    motion, _ = load_config(out["motion"])
    assert seconds.step_scale == 0 and seconds.task_step_scales == ()
    eps = load_episodes([root / "bags"], load_preset("trossen_aloha"), (32, 24), labels=LabelOptions(),
                        cache_dir=root / "cache")
    moves = [(motion_sizes(e.steps.state, np.asarray(motion.state_std), 1.0), e) for e in eps]
    scale = np.mean(np.concatenate([m[(e.labels.labels == 1)] for m, e in moves]))
    assert motion.step_scale == pytest.approx(scale, rel=1e-5) and motion.task_step_scales == (motion.step_scale,)
    done = [m[e.labels.labels == 1].sum() / scale for m, e in moves if e.labels.success]
    assert motion.ref_progress_steps == pytest.approx(np.mean(done), rel=1e-5)
    assert motion.ref_progress_steps != pytest.approx(seconds.ref_progress_steps)


def test_annotate_sizes_steps_by_motion_offline_and_causally(models):
    """The motion model's curves are its own outputs reconstructed with motion sizes, in MIMO and in the
    live node's causal scorer: checked against core.progress directly."""
    root, out = models
    steps = read_steps(root / "bags" / "episode_0900_regrasp", load_preset("trossen_aloha"), (32, 24), Sampling())
    engine = load_engine(out["motion"])
    task = engine.task_of()
    sizes = motion_sizes(steps.state, np.asarray(engine.cfg.state_std), engine.cfg.step_scale)
    assert task.steps.scale == engine.cfg.step_scale > 0
    episode = EncodedEpisode("ep", steps, engine.encode(steps.images))
    mimo, causal = (annotate_episodes(engine, [episode], AnnotateOptions(mode))[0] for mode in ("mimo", "causal"))
    want = reconstruct_predictions(mimo.probs[1:], mimo.completion, task.ref_steps, task.regress_fraction,
                                   hold=engine.cfg.anchor_hold, sizes=sizes)
    np.testing.assert_allclose(mimo.progress, want, atol=1e-6)
    assert not np.allclose(want, reconstruct_predictions(mimo.probs[1:], mimo.completion, task.ref_steps,
                                                         task.regress_fraction, hold=engine.cfg.anchor_hold), atol=1e-3)
    running = RunningProgress(task.ref_steps, task.regress_fraction, hold=engine.cfg.anchor_hold)
    want = [running.update(None if k == 0 else causal.probs[k], causal.completion[k], 1.0 if k == 0 else sizes[k - 1])
            for k in range(len(steps))]
    np.testing.assert_allclose(causal.progress, want, atol=1e-6)

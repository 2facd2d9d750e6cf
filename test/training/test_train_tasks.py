"""`arm train` learns every task in its data: the sample bags as two instructions (one from its
metadata.yaml, two from their labels files), a checkpoint that lists both with each task's own
statistics and success threshold, windows that carry their episode's task, and `arm eval` per task and
overall."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_path, load_labels, write_labels
from arm_ros.core.presets import load_preset
from arm_ros.model.checkpoint import load_config
from arm_ros.pipeline.engine import load_engine
from arm_ros.testing.tasks import set_bag_task
from arm_ros.training.config import LabelOptions
from arm_ros.training.dataset import load_episodes
from arm_ros.training.train import chunk_tensors, chunks_of

BAGS = Path(__file__).resolve().parents[2] / "bags"
TASK_OF = {"episode_0900_regrasp": "regrasp the cube", "episode_0901_drop": "transfer the cube",
           "episode_0902_stall": "transfer the cube"}
TINY = ["--preset", "trossen_aloha", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24",
        "--epochs", "1", "--batch-size", "8", "--chunk", "8", "--threads", "2"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The sample bags with human labels (tri-state + success), the regrasp's task in its metadata.yaml,
    the others' in their labels files; and the 2-task model `arm train` makes of them."""
    root = tmp_path_factory.mktemp("tasks")
    for name, task in TASK_OF.items():
        shutil.copytree(BAGS / name, root / "bags" / name)
        truth = load_labels(labels_path(BAGS / name))
        in_labels = task if name != "episode_0900_regrasp" else None
        write_labels(root / "bags" / f"{name}.labels.json", name, truth.tick_ns, truth.labels.tolist(),
                     truth.success, "human", task=in_labels)
    set_bag_task(root / "bags" / "episode_0900_regrasp", TASK_OF["episode_0900_regrasp"])
    out = root / "model"
    assert main(["train", str(root / "bags"), "--out", str(out), "--cache", str(root / "cache"), *TINY]) == 0
    return root, out


def test_the_checkpoint_lists_every_task_with_its_own_statistics(trained, capsys):
    root, out = trained
    cfg, _ = load_config(out)
    assert cfg.tasks == ("regrasp the cube", "transfer the cube")  # sorted
    labels = {n: load_labels(root / "bags" / f"{n}.labels.json").labels for n in TASK_OF}
    # each task's reference: its own successful episode's progressive seconds (the drop failed)
    assert cfg.task_ref_progress_steps == pytest.approx(
        ((labels["episode_0900_regrasp"] == 1).sum(), (labels["episode_0902_stall"] == 1).sum()))
    assert cfg.task_ref_progress_steps[0] != cfg.task_ref_progress_steps[1]
    # neither task alone has a clean and a recovered success: both take the pooled regress fraction
    assert cfg.task_regress_fractions == pytest.approx((cfg.regress_fraction,) * 2)


def test_each_task_has_its_own_success_threshold_and_the_scorer_uses_it(trained, tmp_path, capsys):
    """The checkpoint stores a final-state success threshold per task (the regrasp task has no failed
    episode to place one on: 0.5); an annotation of an episode decides its success by its task's."""
    root, out = trained
    cfg, meta = load_config(out)
    assert len(cfg.task_success_thresholds) == 2 and cfg.task_success_thresholds[0] == 0.5
    assert all(0 < t <= 1 for t in cfg.task_success_thresholds)
    strict = tmp_path / "strict"  # the same weights, the regrasp task's bar at 1, the transfer task's near 0
    shutil.copytree(out, strict)
    meta["config"]["task_success_thresholds"] = [1.0, 1e-6]
    (strict / "config.json").write_text(json.dumps(meta))
    report = tmp_path / "eval.json"
    for name in TASK_OF:
        shutil.copytree(root / "bags" / name, tmp_path / "held" / name)
        shutil.copy(root / "bags" / f"{name}.labels.json", tmp_path / "held" / f"{name}.labels.json")
    assert main(["eval", str(tmp_path / "held"), "--model", str(strict), "--json", str(report),
                 "--cache", str(root / "cache"), "--preset", "trossen_aloha"]) == 0
    called = {r["episode"]: r["predicted_success"] for r in json.loads(report.read_text())["ARM"]["per_episode"]}
    assert called == {"episode_0900_regrasp": False, "episode_0901_drop": True, "episode_0902_stall": True}


def test_windows_carry_their_episode_task_and_the_task_reaches_the_network(trained):
    root, out = trained
    preset = load_preset("trossen_aloha")
    episodes = load_episodes([root / "bags"], preset, (32, 24), root / "cache", labels=LabelOptions())
    assert {e.bag.name: e.task for e in episodes} == TASK_OF
    cfg, _ = load_config(out)
    for e in episodes:
        e.task_index = cfg.tasks.index(e.task)
    chunks = chunks_of(episodes, cfg.window, 8)
    batch = chunk_tensors(episodes, chunks, 8, cfg.window)
    assert batch["task"].tolist() == [episodes[c.episode].task_index for c in chunks]
    engine = load_engine(out)
    e = episodes[0]
    feats, states = engine.encode(e.steps.images[:5])[None], e.steps.state[None, :5]
    a, b = (engine.forward(feats, states, k) for k in (0, 1))
    assert np.abs(a[0] - b[0]).max() > 1e-5  # the trained model's outputs for the same frames differ by task


def test_eval_reports_per_task_and_overall(trained, tmp_path, capsys):
    root, out = trained
    for name in TASK_OF:  # held out: the same bags with the sim's truth (progress), tasks from a map file
        shutil.copytree(root / "bags" / name, tmp_path / "held" / name)
        shutil.copy(BAGS / f"{name}.truth.json", tmp_path / "held" / f"{name}.truth.json")
    task_map = tmp_path / "tasks.json"
    task_map.write_text(json.dumps(TASK_OF))
    report = tmp_path / "eval.json"
    assert main(["eval", str(tmp_path / "held"), "--model", str(out), "--task-map", str(task_map),
                 "--json", str(report), "--cache", str(root / "cache"), "--preset", "trossen_aloha"]) == 0
    printed = capsys.readouterr().out
    assert "task 1: regrasp the cube" in printed and "ARM, task 2" in printed
    results = json.loads(report.read_text())["ARM"]
    per_task = results["per_task"]
    assert set(per_task) == {"regrasp the cube", "transfer the cube"}
    assert per_task["transfer the cube"]["episodes"] == 2 and results["episodes"] == 3
    assert {r["episode"]: r["task"] for r in results["per_episode"]} == TASK_OF
    assert (per_task["transfer the cube"]["n_successful"], per_task["transfer the cube"]["n_failed"]) == (1, 1)
    assert per_task["regrasp the cube"]["progress_mse"] == pytest.approx(results["per_episode"][0]["progress_mse"])
    assert main(["eval", str(tmp_path / "held"), "--model", str(out), "--task", "fold the towel",
                 "--cache", str(root / "cache"), "--preset", "trossen_aloha"]) == 2
    assert "'fold the towel' is not one of the checkpoint's tasks" in capsys.readouterr().err

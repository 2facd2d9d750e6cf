"""`arm inspect`, `arm train` and `arm eval` on a LeRobot dataset root, run as a user runs them: the sample bags
exported with `arm export lerobot` (10 fps, 32x24 PNG images, task "stack the cubes"), each episode labelled
where `arm label` saves its labels (`<root>.episodes/`, outside the dataset) or in a `--labels` folder. The
labels are the sim's (the bags' .truth.json) at the dataset's own ticks (1 Hz from its frame 0): the dataset's
clock, not the bag's, so a labels file made on the bag would be refused as not matching."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_path, load_labels, write_labels
from arm_ros.core.presets import load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.io.episodes import open_episode
from arm_ros.labeler.episodes import labels_dest
from arm_ros.model.checkpoint import load_config

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAMES = ("episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall")
TASK = "stack the cubes"
TINY = ["--preset", "lerobot_aloha", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24",
        "--epochs", "1", "--batch-size", "8", "--chunk", "8", "--threads", "2"]


def fit(values: np.ndarray, n: int) -> np.ndarray:
    """The first n values, the last one repeated where there are fewer (the bag has its own tick count)."""
    return np.concatenate([values, np.repeat(values[-1:], n)])[:n]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """The exported dataset with the sim's labels of each episode in `<root>.episodes/`, at the dataset's ticks."""
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    assert main(["export", "lerobot", str(BAGS), "--preset", "trossen_aloha", "--fps", "10", "--size", "32x24",
                 "--video", "none", "--task", TASK, "--out", str(root)]) == 0
    preset = load_preset("lerobot_aloha")
    for episode, name in zip(find_bags([root]), NAMES, strict=True):
        with open_episode(episode, preset, Sampling()) as reader:
            ticks = np.array(reader.tick_times(), np.int64)
        truth = load_labels(labels_path(BAGS / name))
        dest = labels_dest(episode)
        dest.parent.mkdir(exist_ok=True)
        write_labels(dest, episode.name, ticks, fit(truth.labels, len(ticks) - 1).tolist(), truth.success, "human",
                     progress=fit(truth.progress, len(ticks)).tolist())
    return root


def test_inspect_lists_the_datasets_episodes_and_their_ticks(dataset, capsys):
    assert main(["inspect", str(dataset), "--preset", "lerobot_aloha"]) == 0
    out = capsys.readouterr().out
    lengths = json.loads((dataset / "meta" / "info.json").read_text())["total_frames"]
    heads = [line for line in out.splitlines() if not line.startswith(" ")]
    assert [Path(h.split("  ")[0]).name for h in heads] == [f"ds_episode_{k:06d}" for k in range(3)]
    assert "observation.images.cam_high  [image, 252 msgs]" in out
    assert "observation.state  [float32 vector, 139 msgs]" in out
    counts = [int(line.split("msgs]")[0].split()[-1]) for line in out.splitlines() if "observation.state" in line]
    assert sum(counts) == lengths
    ticks = [line.strip() for line in out.splitlines() if "ticks at" in line]
    assert ticks == ["ticks at 1 Hz: 26 (26 valid)", "ticks at 1 Hz: 14 (14 valid)", "ticks at 1 Hz: 23 (23 valid)"]


def test_train_then_eval_on_the_dataset(dataset, tmp_path, capsys):
    """Train reads the labels beside the dataset and the dataset's task; eval, with the labels in a --labels
    folder instead, scores every episode under that task and writes the per-episode rows to its JSON."""
    model = tmp_path / "model"
    assert main(["train", str(dataset), "--out", str(model), "--cache", str(tmp_path / "cache"), *TINY]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == f"checkpoint: {model}"
    assert "training on 3 episodes (63 ticks; labels: 3 human)" in captured.err, captured.err
    assert f"task '{TASK}': 3 episodes" in captured.err
    cfg, meta = load_config(model)
    assert cfg.tasks == (TASK,) and meta["history"][0]["train_loss"] > 0

    moved = tmp_path / "labels"
    shutil.move(dataset.parent / "ds.episodes", moved)
    try:
        out = tmp_path / "eval.json"
        assert main(["eval", str(dataset), "--model", str(model), "--preset", "lerobot_aloha", "--labels", str(moved),
                     "--json", str(out), "--cache", str(tmp_path / "cache")]) == 0
    finally:
        shutil.move(moved, dataset.parent / "ds.episodes")
    table = capsys.readouterr().out
    assert "episodes (successful / failed)" in table and "3 (2 / 1)" in table
    arm = json.loads(out.read_text())["ARM"]
    assert [(e["episode"], e["task"]) for e in arm["per_episode"]] == [(f"ds_episode_{k:06d}", TASK) for k in range(3)]
    assert [e["success"] for e in arm["per_episode"]] == [True, False, True]
    assert list(arm["per_task"]) == [TASK] and arm["per_task"][TASK]["episodes"] == 3
    assert all(np.isfinite(e["progress_mse"]) for e in arm["per_episode"])
    weighted = sum(e["progress_mse"] * n for e, n in zip(arm["per_episode"], (26, 14, 23))) / 63
    assert weighted == pytest.approx(arm["progress_mse"], rel=1e-5)


def test_labels_on_the_bags_clock_are_refused_in_one_line(dataset, tmp_path, capsys):
    """A bag's own labels file put beside the dataset's episode: its ticks are on the bag's clock, refused."""
    copy = shutil.copytree(dataset, tmp_path / "ds")
    episode = find_bags([copy])[0]
    labels_dest(episode).parent.mkdir()
    shutil.copy(labels_path(BAGS / NAMES[0]), labels_dest(episode))
    assert main(["train", str(copy), "--out", str(tmp_path / "m"), "--cache", str(tmp_path / "cache"), *TINY]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("arm: error:")]
    assert errors == [f"arm: error: {labels_dest(episode)}: tick times do not match the bag's 26 ticks at 1 Hz "
                      "(labels made with other sampling settings?)"], errors

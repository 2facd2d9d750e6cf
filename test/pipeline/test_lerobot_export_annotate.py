"""`arm export lerobot --video none` of the sample bags, then `arm annotate` on that dataset, against `arm
annotate` on the bags.

How the two sets of ticks relate: the exporter's frame clock starts at the first message of the preset's
first state topic, t0 (frame k at t0 + k / fps, awbc.frame_times, the rule of `arm annotate --fps`, so
sarm_progress's index lines up), and a frame before a stream's first message takes that first message; the
dataset reader's 1 Hz ticks start at frame 0 (timestamp 0, i.e. t0) and tick j picks frame j * fps. The bag
reader's ticks start at the first instant every stream has a message that counts (EpisodeReader.
first_tick_ns). So the dataset's tick j is the bag's tick j when every stream starts at t0: then it holds
the same causal picks (the exporter's and the bag reader's rule, same latency allowance), and with the images
exported at the model's size, losslessly, annotating the dataset gives the bags' values exactly, on a clock
shifted by t0. The sample bags start every stream at one instant, so this is tested on them; a bag whose
cameras start later has its ticks later by that much, while the dataset's still start at t0."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.presets import load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.io.episodes import open_episode
from arm_ros.io.reader import EpisodeReader, Reader
from arm_ros.io.writer import BagWriter

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
TASK = "transfer the cube from the right gripper to the left gripper"  # the bundled model's only task
STATE = "/follower_left/joint_states"  # trossen_aloha's first state topic: the exporter's clock


def export(bags: Path, out: Path, size: str, task: str) -> Path:
    assert main(["export", "lerobot", str(bags), "--preset", "trossen_aloha", "--fps", "10", "--size", size,
                 "--video", "none", "--task", task, "--out", str(out)]) == 0
    return out


def annotate(path: Path, preset: str, out: Path, cache: Path) -> dict:
    assert main(["annotate", str(path), "--preset", preset, "--out", str(out), "--cache", str(cache), "--no-plots",
                 "--no-mcap"]) == 0
    return pq.read_table(out / "progress.parquet").to_pydict()


def t0(bag: Path) -> int:
    with EpisodeReader(bag, load_preset("trossen_aloha"), Sampling()) as reader:
        return int(reader.stream_stamps_ns(STATE).min())


def test_annotating_the_export_is_annotating_the_bags(tmp_path):
    root = export(BAGS, tmp_path / "ds", "96x72", TASK)  # the bundled model's image size
    ours = annotate(root, "lerobot_aloha", tmp_path / "ann_ds", tmp_path / "cache")
    theirs = annotate(BAGS, "trossen_aloha", tmp_path / "ann_bags", tmp_path / "cache")
    names = [f"ds_episode_{k:06d}" for k in range(3)]
    assert [e.name for e in find_bags([root])] == names
    assert list(dict.fromkeys(ours["episode"])) == names  # every episode annotated
    mapping = json.loads((tmp_path / "ann_ds" / "mapping.json").read_text())["episodes"]
    assert [(e["episode"], e["frames"]) for e in mapping] == \
        [(n, int(k)) for n, k in zip(names, pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
                                     .column("length").to_pylist())]
    starts = {e: t0(BAGS / n) for e, n in zip(names, NAMES)}
    with EpisodeReader(BAGS / NAMES[0], load_preset("trossen_aloha"), Sampling()) as reader:
        assert reader.first_tick_ns() == starts[names[0]]  # the clocks are aligned: every stream starts at t0
    shifted = [t + starts[e] for e, t in zip(ours["episode"], ours["t_ns"])]
    assert shifted == theirs["t_ns"]
    for key in ("advantage", "p_regress", "p_stagnant", "p_progress", "completion", "progress"):
        np.testing.assert_array_equal(np.array(ours[key], float), np.array(theirs[key], float), err_msg=key)
    assert max(theirs["progress"]) > 0.5  # a real curve, not zeros on both sides


def test_the_datasets_task_reaches_the_model(tmp_path, capsys):
    """No --task: each episode is scored as the dataset's `tasks` say, one the bundled model refuses."""
    root = export(BAGS / NAMES[1], tmp_path / "ds", "16x12", "stack the cubes")
    capsys.readouterr()
    assert main(["annotate", str(root), "--preset", "lerobot_aloha", "--out", str(tmp_path / "ann"), "--cache",
                 str(tmp_path / "cache"), "--no-plots", "--no-mcap"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("arm: error:")]
    assert len(errors) == 1 and "task 'stack the cubes' is not one of the checkpoint's tasks" in errors[0], errors


def late_cameras(src: Path, dest: Path, delay_ns: int) -> Path:
    """A copy of the bag whose camera messages before t0 + delay are dropped: the cameras start later."""
    start = t0(src)
    with Reader(src) as r, BagWriter(dest) as w:
        for c, t, raw in r.messages():
            if not c.topic.startswith("/cam_") or t >= start + delay_ns:
                w.write_raw(c.topic, c.msgtype, t, raw)
    return dest


def test_cameras_starting_late_shift_the_bags_ticks_not_the_datasets(tmp_path):
    bag = late_cameras(BAGS / NAMES[1], tmp_path / "bags" / "late_0901", 2_500_000_000)
    root = export(bag.parent, tmp_path / "ds", "16x12", TASK)
    with EpisodeReader(bag, load_preset("trossen_aloha"), Sampling()) as reader:
        bag_first = reader.tick_times()[0]
    (episode,) = find_bags([root])
    with open_episode(episode, load_preset("lerobot_aloha"), Sampling()) as reader:
        assert reader.tick_times()[0] == 0 and reader.frames_decoded == 0
        first = next(reader.ticks())
    assert first.valid  # frame 0 holds the cameras' first images, though they came later
    assert bag_first - t0(bag) == pytest.approx(2.5e9, abs=0.25e9)  # the first camera message after the cut

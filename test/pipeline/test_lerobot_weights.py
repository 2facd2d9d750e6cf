"""The LeRobot-facing side of the per-frame weights that runs without LeRobot: FrameWeights' devices and
statistics, weighted_sampler's draws (the ACT/diffusion route), and --dataset-episodes' index-range and
fps checks. test_lerobot_parity.py checks the same objects against LeRobot's installed code."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from arm_ros.core import awbc
from arm_ros.core.errors import ArmError
from arm_ros.io.tables import write_table
from arm_ros.pipeline.weights import (AWBC_SCHEMA, STATS_FILE, EpisodeFrames, FrameWeights, check_dataset,
                                      weighted_sampler)

WEIGHTS = np.array([0.0, 1.0, 0.25, 1.0, 0.5, 0.0, 1.0, 0.75, 0.1, 1.0], np.float32)


def weights_table(folder: Path, weights: np.ndarray = WEIGHTS, stats: bool = True) -> Path:
    """An awbc_weights.parquet of two episodes (6 and 4 frames), with awbc_stats.json beside it."""
    n = len(weights)
    gains = np.linspace(-0.2, 0.3, n)
    write_table(folder / "awbc_weights.parquet", {
        "index": np.arange(n), "episode_index": np.repeat([0, 1], [6, n - 6]), "episode": ["a"] * 6 + ["b"] * (n - 6),
        "frame_index": np.r_[np.arange(6), np.arange(n - 6)], "t_ns": np.arange(n) * 33_333_333,
        "progress": np.linspace(0, 1, n), "gain": gains, "weight": weights}, AWBC_SCHEMA)
    if stats:
        awbc.statistics([gains[:6], gains[6:]], "rabc", 4, 0.0, fps=30.0, episodes=["a", "b"]).save(folder / STATS_FILE)
    return folder / "awbc_weights.parquet"


def test_frame_weights_follow_the_batch_device_unless_given_one(tmp_path):
    path = weights_table(tmp_path)
    batch = {"index": torch.tensor([1, 2, 3, 99]), "action": torch.zeros(4, 14)}
    w, stats = FrameWeights(path).compute_batch_weights(batch)
    raw = np.array([1.0, 0.25, 1.0, 1.0], np.float32)  # 99 is no frame of the table: the fallback, 1
    assert w.device == batch["index"].device and np.allclose(w.numpy(), raw * 4 / (raw.sum() + 1e-6))
    assert stats == {"mean_weight": pytest.approx(raw.mean()), "raw_mean_weight": pytest.approx(raw.mean()),
                     "num_zero_weight": 0, "num_full_weight": 3}
    given, _ = FrameWeights(path, device="meta").compute_batch_weights(batch)
    assert given.device.type == "meta"
    # a batch without indices weighs uniformly, sized as LeRobot sizes it (the action's first dimension)
    ones, stats = FrameWeights(path).compute_batch_weights({"action": torch.zeros(5, 14)})
    assert ones.tolist() == [1.0] * 5 and stats["num_full_weight"] == 5


def test_get_stats_are_those_the_weights_came_from(tmp_path):
    path = weights_table(tmp_path)
    saved = json.loads((tmp_path / STATS_FILE).read_text())
    assert FrameWeights(path).get_stats() == {"type": "arm_rabc", "num_frames": 10, "chunk_size": 4,
                                              "delta_mean": saved["mean"], "delta_std": saved["std"], "fps": 30.0}
    (tmp_path / "alone").mkdir()
    stats = FrameWeights(weights_table(tmp_path / "alone", stats=False)).get_stats()  # no awbc_stats.json: the gains
    assert stats["num_frames"] == 10 and stats["delta_mean"] == pytest.approx(0.05)


class Frames(torch.utils.data.Dataset):
    """A plain dataset: position k is frame k."""

    def __len__(self) -> int:
        return len(WEIGHTS)

    def __getitem__(self, k: int) -> dict:
        return {"index": torch.tensor(k)}


def test_weighted_sampler_draws_frames_in_proportion_to_their_weight(tmp_path):
    path = weights_table(tmp_path)
    draws = 200_000
    sampler = weighted_sampler(path, Frames(), num_samples=draws, generator=torch.Generator().manual_seed(0))
    loader = torch.utils.data.DataLoader(Frames(), batch_size=1000, sampler=sampler)
    counts = np.bincount(torch.cat([b["index"] for b in loader]).numpy(), minlength=len(WEIGHTS))
    expected = WEIGHTS / WEIGHTS.sum()
    assert counts.sum() == draws and (counts[WEIGHTS == 0] == 0).all()
    sigma = np.sqrt(draws * expected * (1 - expected))
    assert (np.abs(counts - draws * expected) < 5 * sigma + 1e-9).all(), counts
    assert len(weighted_sampler(FrameWeights(path), Frames())) == len(WEIGHTS)  # one epoch by default


def test_weighted_sampler_refuses_a_dataset_with_nothing_to_draw(tmp_path):
    path = weights_table(tmp_path, np.zeros(10, np.float32))
    with pytest.raises(ArmError, match="no positive weight"):
        weighted_sampler(path, Frames())


def dataset_root(root: Path, lengths: list[int], fps: float | None = 30, shift: int = 0) -> Path:
    """A LeRobot v3 layout: meta/info.json and meta/episodes with each episode's global index range."""
    ends = np.cumsum(lengths) + shift
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": list(range(len(lengths))), "length": lengths,
                             "dataset_from_index": (ends - lengths).tolist(), "dataset_to_index": ends.tolist(),
                             "tasks": [["t"]] * len(lengths)}), path)
    if fps is not None:
        (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": fps}))
    return root


def frames(*lengths: int) -> list[EpisodeFrames]:
    return [EpisodeFrames(f"ep{k}", 0, np.arange(n), np.zeros(n, np.float32)) for k, n in enumerate(lengths)]


def test_dataset_check_passes_a_matching_dataset_from_any_of_its_paths(tmp_path):
    root = dataset_root(tmp_path / "ds", [5, 7, 3])
    for path in (root, root / "meta", root / "meta" / "episodes", root / "meta/episodes/chunk-000/file-000.parquet"):
        check_dataset(path, frames(5, 7, 3), 30.0)


@pytest.mark.parametrize("case, fps, message", [
    ("shifted", 30.0, "episode 0 (ep0) has index 2..7 in the dataset but 0..5 here"),
    ("rate", 15.0, "the dataset is at 30 fps but --fps is 15"),
    ("no-rate", None, "the dataset is at 30 fps but this annotation has one frame per control message: "
                      "annotate with --fps 30")])
def test_dataset_check_refuses_other_index_ranges_or_fps(tmp_path, case, fps, message):
    root = dataset_root(tmp_path / case, [5, 7, 3], shift=2 if case == "shifted" else 0)
    with pytest.raises(ArmError) as err:
        check_dataset(root, frames(5, 7, 3), fps)
    where = root / "meta" / ("episodes" if case == "shifted" else "info.json")
    assert str(err.value).startswith(str(root if case == "shifted" else where)) and message in str(err.value)
    assert "\n" not in str(err.value)


def test_dataset_without_info_json_is_checked_by_counts_and_ranges_only(tmp_path):
    root = dataset_root(tmp_path / "bare", [5, 7], fps=None)
    check_dataset(root, frames(5, 7), None)
    with pytest.raises(ArmError, match="episode 1 .ep1. has 7 frames in the dataset but 6 here"):
        check_dataset(root, frames(5, 6), None)

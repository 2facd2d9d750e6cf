"""The per-frame outputs of `arm annotate` that a policy trainer reads, and the checks that keep them aligned.

    awbc_weights.parquet   one row per frame: index, episode_index, episode, frame_index, t_ns, progress,
                           gain (what the rule weighs), weight
    sarm_progress.parquet  LeRobot's RA-BC input (index, episode_index, frame_index, progress_sparse,
                           progress_dense), with reward_model_path, model_id and fps in its schema
                           metadata, as LeRobot's own writer (compute_rabc_weights.py) records the model
    mapping.json           per episode: bag, episode_index, t0, fps, frames, topic: how frames map to the bag
    awbc_stats.json        the weight statistics (core/awbc.GainStats) and the episodes they came from

Frames are one per message of the preset's first state topic, or with `fps` the frames of a fixed-rate
resampling t0 + k / fps (t0 = that topic's earliest stamp), so frame_index = round((t - t0) * fps).
Episodes are numbered in the order `annotate` lists the bags (sorted by path) and `index` runs over the
whole set, as in a LeRobot dataset converted from the same bags in the same order; `dataset_episodes`
checks every episode's frame count against the dataset's own and refuses a mismatch.

`FrameWeights` serves awbc_weights.parquet to a training loop by each sample's global `index`, with the
interface of LeRobot's RA-BC weight provider, so LeRobot's train loop can weigh by AW-BC too.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core import awbc
from arm_ros.core.atomic import write_json
from arm_ros.core.errors import ArmError
from arm_ros.io.lerobot import episode_lengths
from arm_ros.io.tables import write_table
from arm_ros.pipeline.annotation import EpisodeAnnotation

AWBC_SCHEMA = pa.schema([
    ("index", pa.int64()), ("episode_index", pa.int64()), ("episode", pa.string()), ("frame_index", pa.int64()),
    ("t_ns", pa.int64()), ("progress", pa.float32()), ("gain", pa.float32()), ("weight", pa.float32())])
SARM_SCHEMA = pa.schema([
    ("index", pa.int64()), ("episode_index", pa.int64()), ("frame_index", pa.int64()),
    ("progress_sparse", pa.float32()), ("progress_dense", pa.float32())])
MAPPING_FORMAT = "arm_ros.frame_mapping/1"
STATS_FILE = "awbc_stats.json"


@dataclass
class WeightOptions:
    """How the per-frame weights are made and checked (`arm annotate`'s weight options)."""

    horizon: int = 32  # action horizon H in frames (RA-BC: LeRobot's chunk_size, the policy's)
    rule: str = "awbc"  # core/awbc.RULES
    kappa: float = 0.01  # RA-BC's kappa (LeRobot's rabc_kappa)
    fps: float | None = None  # frames resampled at this rate (a LeRobot dataset's fps); None: one per message
    stats_from: Path | None = None  # reuse the weight statistics of an earlier annotation (DIR/awbc_stats.json)
    dataset_episodes: Path | None = None  # a LeRobot meta/episodes table (or CSV) the frame counts must match

    def __post_init__(self) -> None:
        """Refuse a bad option before any bag is annotated, not when the weights are written at the end."""
        if self.rule not in awbc.RULES:
            raise ArmError(f"weight rule must be one of {awbc.RULES}, got {self.rule!r}")
        if self.horizon < 1:
            raise ArmError(f"horizon must be at least 1 frame, got {self.horizon}")
        if self.fps is not None and self.fps <= 0:
            raise ArmError(f"fps must be positive, got {self.fps}")


@dataclass(frozen=True)
class FrameSource:
    """Where an episode's frames come from (mapping.json)."""

    bag: str
    topic: str  # the control topic whose messages (or time span, with fps) define the frames
    stamp_source: str  # which time of its messages: "header" stamp or "receive" time


@dataclass
class EpisodeFrames:
    """An episode's frames: t0, their times and the progress at each (interpolated from the 1 Hz curve)."""

    episode: str
    t0_ns: int
    frame_ns: np.ndarray
    progress: np.ndarray

    def __len__(self) -> int:
        return len(self.frame_ns)


def episode_frames(a: EpisodeAnnotation, fps: float | None) -> EpisodeFrames:
    t0, frame_ns = awbc.frame_times(a.frame_ns, fps)
    return EpisodeFrames(a.episode, t0, frame_ns, awbc.frame_progress(a.tick_ns[a.valid], a.progress[a.valid],
                                                                      frame_ns))


def check_dataset_lengths(path: Path, frames: Sequence[EpisodeFrames], fps: float | None) -> None:
    """Refuse to write weights for a dataset whose episodes do not have these frame counts, in this order."""
    lengths = episode_lengths(path)
    if len(lengths) != len(frames):
        raise ArmError(f"{path}: the dataset has {len(lengths)} episodes, this annotation {len(frames)} "
                       f"({', '.join(f.episode for f in frames)})")
    for k, (n, f) in enumerate(zip(lengths, frames)):
        if n != len(f):
            raise ArmError(f"{path}: episode {k} ({f.episode}) has {n} frames in the dataset but {len(f)} here "
                           f"({'--fps ' + format(fps, 'g') if fps else 'one frame per control message'})")


def weight_stats(frames: Sequence[EpisodeFrames], opts: WeightOptions
                 ) -> tuple[awbc.GainStats, str | None, list[np.ndarray]]:
    """(statistics, where they came from if reused, each episode's gains): the dataset's own statistics,
    or with `opts.stats_from` those of an earlier annotation, frozen, so later bags share its scale."""
    stats = source = None
    if opts.stats_from is not None:
        path = Path(opts.stats_from)
        path = path / STATS_FILE if path.is_dir() else path
        stats = awbc.GainStats.load(path)
        stats.check(path, opts.rule, opts.horizon, opts.fps)
        source = str(path)
    l_mean = stats.l_mean if stats else float(np.mean([len(f) for f in frames]))
    gains = [awbc.rule_gains(f.progress, opts.rule, opts.horizon, l_mean) for f in frames]
    if stats is None:
        stats = awbc.statistics(gains, opts.rule, opts.horizon, l_mean, fps=opts.fps,
                                episodes=[f.episode for f in frames])
    return stats, source, gains


def write_frame_outputs(annotations: Sequence[EpisodeAnnotation], out: Path, opts: WeightOptions,
                        model_path: str, model_id: str, sources: Mapping[str, FrameSource]) -> np.ndarray:
    """Check, then write the four per-frame outputs; returns every frame's weight (dataset order)."""
    frames = [episode_frames(a, opts.fps) for a in annotations]
    if opts.dataset_episodes is not None:
        check_dataset_lengths(Path(opts.dataset_episodes), frames, opts.fps)
    stats, source, gains = weight_stats(frames, opts)
    weights = awbc.weights(np.concatenate(gains), opts.rule, stats, awbc.Thresholds(kappa=opts.kappa))
    columns = _columns(frames, gains, weights)
    write_table(out / "awbc_weights.parquet", columns, AWBC_SCHEMA)
    metadata = {"reward_model_path": model_path, "model_id": model_id, "fps": "" if opts.fps is None else
                format(opts.fps, "g")}
    write_table(out / "sarm_progress.parquet", {**columns, "progress_sparse": columns["progress"],
                                                "progress_dense": columns["progress"]},
                SARM_SCHEMA.with_metadata(metadata))
    write_mapping(out / "mapping.json", frames, opts.fps, sources)
    stats.save(out / STATS_FILE, source)
    return weights


def _columns(frames: Sequence[EpisodeFrames], gains: Sequence[np.ndarray], weights: np.ndarray) -> dict:
    """The awbc_weights columns; `index` runs over the set, `frame_index` within each episode."""
    lengths = [len(f) for f in frames]
    return {"index": np.arange(sum(lengths)), "episode_index": np.repeat(np.arange(len(frames)), lengths),
            "episode": [f.episode for f in frames for _ in range(len(f))],
            "frame_index": np.concatenate([np.arange(n) for n in lengths]),
            "t_ns": np.concatenate([f.frame_ns for f in frames]),
            "progress": np.concatenate([f.progress for f in frames]),
            "gain": np.concatenate(gains).astype(np.float32), "weight": weights}


def write_mapping(path: Path, frames: Sequence[EpisodeFrames], fps: float | None,
                  sources: Mapping[str, FrameSource]) -> None:
    """mapping.json: for every episode, the bag and the frame clock (t0, fps, count, topic) it was cut on."""
    episodes, offset = [], 0
    for k, f in enumerate(frames):
        src = sources.get(f.episode)
        episodes.append({"episode_index": k, "episode": f.episode, "bag": src.bag if src else None,
                         "t0_ns": f.t0_ns, "fps": fps, "frames": len(f), "topic": src.topic if src else None,
                         "stamp_source": src.stamp_source if src else None,
                         "index_from": offset, "index_to": offset + len(f)})
        offset += len(f)
    write_json(path, {"format": MAPPING_FORMAT, "fps": fps, "frames": offset, "episodes": episodes})


class FrameWeights:
    """Precomputed per-frame weights (awbc_weights.parquet) for a training loop, looked up by each
    sample's global `index`. `compute_batch_weights(batch)` has the signature and return value of
    LeRobot's `RABCWeights.compute_batch_weights`: weights rescaled to sum to the batch size, and the
    raw mean and counts at 0 and 1 for logging; frames not in the table weigh `fallback`."""

    def __init__(self, path: str | Path, fallback: float = 1.0, eps: float = awbc.EPS, device=None) -> None:
        try:
            table = pq.read_table(path, columns=["index", "weight"]).to_pydict()
        except (OSError, pa.ArrowException) as exc:
            raise ArmError(f"{path}: not an awbc_weights table ({exc})") from None
        index = np.asarray(table["index"], np.int64)
        self.table = np.full(int(index.max(initial=-1)) + 1, np.nan, np.float32)
        self.table[index] = table["weight"]
        self.fallback, self.eps, self.device = fallback, eps, device

    def lookup(self, index) -> np.ndarray:
        """Raw weights of global frame indices (fallback where the table has none)."""
        index = np.asarray(index, np.int64).reshape(-1)
        known = (index >= 0) & (index < len(self.table))
        w = np.full(len(index), self.fallback, np.float32)
        w[known] = self.table[index[known]]
        return np.where(np.isnan(w), self.fallback, w).astype(np.float32)

    def compute_batch_weights(self, batch: dict):
        import torch

        if batch.get("index") is None:  # as LeRobot: uniform weights for a batch without indices
            size = len(next(iter(batch.values()))) if batch else 1
            return torch.ones(size, device=self.device), {"raw_mean_weight": 1.0}
        index = batch["index"]
        w = self.lookup(index.cpu().numpy() if isinstance(index, torch.Tensor) else index)
        stats = {"raw_mean_weight": float(w.mean()), "num_zero_weight": int((w == 0).sum()),
                 "num_full_weight": int((w == 1).sum())}
        return awbc.rescale_batch(torch.tensor(w, device=self.device), self.eps), stats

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
checks every episode's frame count and global index range, and the frame rate, against the dataset's own
and refuses a mismatch.

Two ways into a LeRobot training loop (docs/annotating.md gives the commands per LeRobot version):
- `FrameWeights` serves awbc_weights.parquet by each sample's global `index` as a LeRobot `SampleWeighter`
  (v0.6's ABC, or the duck-typed `RABCWeights` interface of 0.4.3-0.5.x), for the policies whose
  `forward(batch, reduction="none")` gives per-sample losses (pi0, pi05, smolvla);
- `weighted_sampler` draws frames with probability proportional to their weight, for the policies without
  per-sample losses (ACT, diffusion): the same expected gradient, no change to the policy.
LeRobot itself is imported only when present and only when these are used.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core import awbc
from arm_ros.core.atomic import write_json
from arm_ros.core.errors import ArmError
from arm_ros.io.lerobot import dataset_episodes, dataset_fps
from arm_ros.io.tables import write_table

if TYPE_CHECKING:  # a type only: the weights must import where bags cannot be read (a LeRobot environment)
    import torch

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
    dataset_episodes: Path | None = None  # a LeRobot dataset (or episodes table, CSV) the frames must match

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


def check_dataset(path: Path, frames: Sequence[EpisodeFrames], fps: float | None) -> None:
    """Refuse to write weights for a dataset whose frames are not these: its fps (meta/info.json), and
    every episode's frame count and global index range (dataset_from_index/to_index), in this order."""
    _check_fps(path, fps)
    episodes = dataset_episodes(path)
    if len(episodes) != len(frames):
        raise ArmError(f"{path}: the dataset has {len(episodes)} episodes, this annotation {len(frames)} "
                       f"({', '.join(f.episode for f in frames)})")
    start = 0
    for k, (e, f) in enumerate(zip(episodes, frames)):
        if e.length != len(f):
            raise ArmError(f"{path}: episode {k} ({f.episode}) has {e.length} frames in the dataset but {len(f)} "
                           f"here ({'--fps ' + format(fps, 'g') if fps else 'one frame per control message'})")
        if e.index_from is not None and (e.index_from, e.index_to) != (start, start + len(f)):
            raise ArmError(f"{path}: episode {k} ({f.episode}) has index {e.index_from}..{e.index_to} in the "
                           f"dataset but {start}..{start + len(f)} here (dataset_from_index/dataset_to_index)")
        start += len(f)


def _check_fps(path: Path, fps: float | None) -> None:
    found = dataset_fps(path)
    if found is None:
        return
    info, dataset = found
    if fps is None:
        raise ArmError(f"{info}: the dataset is at {dataset:g} fps but this annotation has one frame per control "
                       f"message: annotate with --fps {dataset:g}")
    if abs(dataset - fps) > 1e-9 * dataset:
        raise ArmError(f"{info}: the dataset is at {dataset:g} fps but --fps is {fps:g}")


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
        check_dataset(Path(opts.dataset_episodes), frames, opts.fps)
    stats, source, gains = weight_stats(frames, opts)
    weights = awbc.weights(np.concatenate(gains), opts.rule, stats, awbc.Thresholds(kappa=opts.kappa))
    columns = _columns(frames, gains, weights)
    write_table(out / "awbc_weights.parquet", columns, AWBC_SCHEMA)
    write_sarm(out / "sarm_progress.parquet", columns, model_path, model_id, opts.fps)
    write_mapping(out / "mapping.json", frames, opts.fps, sources)
    stats.save(out / STATS_FILE, source)
    return weights


def write_sarm(path: Path, columns: Mapping[str, Sequence], model_path: str, model_id: str,
               fps: float | None) -> Path:
    """LeRobot's RA-BC input at `path`: `columns` gives each frame's index, episode_index, frame_index and
    progress (ARM's one progress is both the sparse and the dense head's); the model and fps as metadata."""
    metadata = {"reward_model_path": model_path, "model_id": model_id, "fps": "" if fps is None else format(fps, "g")}
    return write_table(path, {**{k: columns[k] for k in ("index", "episode_index", "frame_index")},
                              "progress_sparse": columns["progress"], "progress_dense": columns["progress"]},
                       SARM_SCHEMA.with_metadata(metadata))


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
    """Precomputed per-frame weights (awbc_weights.parquet) for a LeRobot training loop, looked up by each
    sample's global `index`: a LeRobot `SampleWeighter` (registered with v0.6's ABC when LeRobot is
    importable; 0.4.x has no ABC and duck-types `RABCWeights`). `compute_batch_weights(batch)` returns what
    `RABCWeights` does: the weights rescaled to sum to the batch size, on the batch's device (or `device`),
    and the raw mean and counts at 0 and 1 under the keys both LeRobot lines log; frames not in the table
    weigh `fallback`. `get_stats()` gives the statistics the weights came from (awbc_stats.json beside the
    table), under the keys LeRobot's train script logs."""

    def __init__(self, path: str | Path, fallback: float = 1.0, eps: float = awbc.EPS, device=None) -> None:
        try:
            table = pq.read_table(path, columns=["index", "weight", "gain"]).to_pydict()
        except (OSError, pa.ArrowException) as exc:
            raise ArmError(f"{path}: not an awbc_weights table ({exc})") from None
        index = np.asarray(table["index"], np.int64)
        self.table = np.full(int(index.max(initial=-1)) + 1, np.nan, np.float32)
        self.table[index] = table["weight"]
        self.fallback, self.eps, self.device = fallback, eps, device
        self._stats = _table_stats(Path(path), np.asarray(table["gain"], np.float64), len(index))
        _register_with_lerobot()

    def lookup(self, index) -> np.ndarray:
        """Raw weights of global frame indices (fallback where the table has none)."""
        index = np.asarray(index, np.int64).reshape(-1)
        known = (index >= 0) & (index < len(self.table))
        w = np.full(len(index), self.fallback, np.float32)
        w[known] = self.table[index[known]]
        return np.where(np.isnan(w), self.fallback, w).astype(np.float32)

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """(weights summing to the batch size, batch statistics) for a training batch with an `index`."""
        import torch

        index = batch.get("index")
        if index is None:  # as LeRobot: uniform weights for a batch without indices
            size = _batch_size(batch)
            return (torch.ones(size, device=self._device(batch)),
                    {"mean_weight": 1.0, "raw_mean_weight": 1.0, "num_zero_weight": 0, "num_full_weight": size})
        w = self.lookup(index.cpu().numpy() if isinstance(index, torch.Tensor) else index)
        mean = float(w.mean())
        stats = {"mean_weight": mean, "raw_mean_weight": mean, "num_zero_weight": int((w == 0).sum()),
                 "num_full_weight": int((w == 1).sum())}
        return awbc.rescale_batch(torch.tensor(w, device=self._device(batch)), self.eps), stats

    def get_stats(self) -> dict:
        """The weighting's global statistics: what LeRobot's train script logs (delta_mean, delta_std,
        num_frames; 0.6 logs every key)."""
        return dict(self._stats)

    def _device(self, batch: dict):
        """The given device, else that of the batch's tensors (a CUDA loss needs CUDA weights), else CPU."""
        if self.device is not None:
            return self.device
        tensors = [v for v in (batch.get("index"), *batch.values()) if hasattr(v, "device") and hasattr(v, "shape")]
        return tensors[0].device if tensors else "cpu"


def _batch_size(batch: dict) -> int:
    """LeRobot's rule: the first dimension of `action`, `index` or `observation.state`, else of any tensor."""
    values = [batch[k] for k in ("action", "index", "observation.state") if k in batch] + list(batch.values())
    return next((int(v.shape[0]) for v in values if getattr(v, "ndim", 0) >= 1), 1)


def _table_stats(path: Path, gains: np.ndarray, frames: int) -> dict:
    """get_stats(): from the awbc_stats.json written beside the table (the statistics the weights were
    made with, reused ones included), else from the table's own gains."""
    stats_file = path.parent / STATS_FILE
    if stats_file.is_file():
        s = awbc.GainStats.load(stats_file)
        return {"type": f"arm_{s.rule}", "num_frames": frames, "chunk_size": s.horizon, "delta_mean": s.mean,
                "delta_std": s.std, "fps": s.fps}
    valid = gains[~np.isnan(gains)]
    return {"type": "arm", "num_frames": frames, "delta_mean": float(valid.mean()) if len(valid) else 0.0,
            "delta_std": float(valid.std()) if len(valid) else 0.0}


def _register_with_lerobot() -> None:
    """Make FrameWeights a virtual subclass of LeRobot's SampleWeighter (v0.6+) when LeRobot is installed:
    imported here, not at module level, so that arm_ros runs without LeRobot (and its torch pin)."""
    try:
        from lerobot.utils.sample_weighting import SampleWeighter
    except ImportError:
        return
    SampleWeighter.register(FrameWeights)


def weighted_sampler(weights: str | Path | FrameWeights, dataset, num_samples: int | None = None,
                     generator: torch.Generator | None = None) -> torch.utils.data.WeightedRandomSampler:
    """A sampler for LeRobot policies whose forward has no per-sample loss (ACT, diffusion): it draws the
    dataset's frames, with replacement, with probability proportional to their weight, so the expected
    gradient of the mean loss is that of the weighted loss LeRobot uses for pi0/pi05/smolvla.

    `weights` is an awbc_weights.parquet (or a FrameWeights); each of the dataset's positions is matched by
    its global `index`: a LeRobotDataset's `index` column (`dataset.hf_dataset`), else position k is
    frame k. `num_samples` defaults to the dataset's length (one epoch)."""
    import torch

    fw = weights if isinstance(weights, FrameWeights) else FrameWeights(weights)
    w = fw.lookup(_dataset_index(dataset)).astype(np.float64)
    if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ArmError("weighted_sampler: the dataset's frames have no positive weight to draw by")
    return torch.utils.data.WeightedRandomSampler(torch.from_numpy(w), num_samples or len(w), replacement=True,
                                                  generator=generator)


def _dataset_index(dataset) -> np.ndarray:
    """The global `index` of each of the dataset's positions."""
    hf = getattr(dataset, "hf_dataset", None)
    if hf is not None and "index" in hf.column_names:
        return np.asarray(hf["index"], np.int64)
    return np.arange(len(dataset))

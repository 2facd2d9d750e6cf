"""Training labels: one JSON file per episode, beside its bag.

`<bag>.labels.json` (human labels, pseudo-labels from `arm annotate --emit-labels`) or
`<bag>.truth.json` (the sim's ground truth, a superset). Keys:

    format    "arm_ros.labels/1"
    episode   bag name
    source    "sim" | "human" | "pseudo"
    tick_ns   [int]            1 Hz tick instants, as EpisodeReader produces them
    labels    [int | null]     tri-state label of each interval (tick i-1, tick i]: -1 regressive,
                               0 stagnant, +1 progressive; null = unlabelled (ignored in training);
                               len(labels) == len(tick_ns) - 1
    success   bool             the episode ends with the task complete
    progress  [float] optional task progress at each tick; the completion target is
                               1[progress >= 1 - eps] in successful episodes (paper eq. 3)
    completion [0|1] optional  explicit completion target per tick, used when progress is absent
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError

LABELS_FORMAT = "arm_ros.labels/1"
SUFFIXES = (".labels.json", ".truth.json")


@dataclass
class EpisodeLabels:
    episode: str
    tick_ns: np.ndarray  # (N,) int64
    labels: np.ndarray  # (N-1,) int8, -2 where unlabelled
    success: bool
    completion: np.ndarray  # (N,) float32 completion target
    progress: np.ndarray | None  # (N,) float32, when known
    source: str

    UNLABELLED = -2


def labels_path(bag: Path) -> Path | None:
    """The labels file of a bag, if it has one (`.labels.json` wins over `.truth.json`)."""
    stem = bag.with_suffix("") if bag.suffix == ".mcap" else bag
    for suffix in SUFFIXES:
        candidate = stem.parent / f"{stem.name}{suffix}"
        if candidate.is_file():
            return candidate
    return None


def load_labels(path: Path, completion_eps: float = 1e-3) -> EpisodeLabels:
    try:
        data = json.loads(path.read_text())
        tick_ns = np.asarray(data["tick_ns"], dtype=np.int64)
        raw = data["labels"]
        success = bool(data["success"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{path}: not a labels file ({type(exc).__name__}: {exc})") from None
    if len(raw) != len(tick_ns) - 1:
        raise ArmError(f"{path}: {len(raw)} labels for {len(tick_ns)} ticks (expected {len(tick_ns) - 1})")
    labels = np.array([EpisodeLabels.UNLABELLED if v is None else v for v in raw], dtype=np.int8)
    if not np.isin(labels, (-2, -1, 0, 1)).all():
        raise ArmError(f"{path}: labels must be -1, 0, +1 or null")
    progress = np.asarray(data["progress"], dtype=np.float32) if data.get("progress") is not None else None
    if progress is not None:
        completion = ((progress >= 1 - completion_eps) & success).astype(np.float32)
    elif data.get("completion") is not None:
        completion = np.asarray(data["completion"], dtype=np.float32)
    else:
        completion = np.zeros(len(tick_ns), np.float32)
    return EpisodeLabels(str(data.get("episode", path.name.split(".")[0])), tick_ns, labels, success,
                         completion, progress, str(data.get("source", "human")))


def write_labels(path: Path, episode: str, tick_ns, labels, success: bool, source: str,
                 progress=None, completion=None) -> Path:
    body = {"format": LABELS_FORMAT, "episode": episode, "source": source,
            "tick_ns": [int(t) for t in tick_ns],
            "labels": [None if v is None else int(v) for v in labels], "success": bool(success)}
    if progress is not None:
        body["progress"] = [round(float(p), 4) for p in progress]
    if completion is not None:
        body["completion"] = [int(c) for c in completion]
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(body))
    return path

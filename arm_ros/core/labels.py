"""Training labels: one JSON file per episode, beside its bag or in a labels folder.

`<bag>.labels.json` (human labels from `arm label`, pseudo-labels from `arm annotate --emit-labels`)
or `<bag>.truth.json` (the sim's ground truth, a superset). Keys:

    format     "arm_ros.labels/1"
    episode    bag name
    source     "sim" | "human" | "pseudo"
    tick_ns    [int]            1 Hz tick instants, as EpisodeReader produces them
    labels     [int | null]     tri-state label of each interval (tick i-1, tick i]: -1 regressive,
                                0 stagnant, +1 progressive; null = unlabelled (ignored in training);
                                len(labels) == len(tick_ns) - 1
    success    bool             the episode ends with the task complete
    progress   [float] optional task progress at each tick (the sim's); the completion target is
                                1[progress >= 1 - eps] in successful episodes (paper eq. 3)
    completion [0|1] optional   explicit completion target per tick, used when progress is absent
    confidence [float] optional the model's probability of each pseudo-label (null where unlabelled)
    task       str optional     the task instruction the episode shows (`arm label --task`; core.tasks
                                says where else it can come from); files without it still load

What a person gives is a tri-state per second and a success flag. Without `progress` or
`completion`, the completion target of a successful episode is derived from the labels
(`completion_from_labels`): the task is complete from the tick that ends the last interval which
is not stagnant (progressive, regressive or unlabelled), to the end. Nothing changes after that
tick, so the robot holds the final state from there; if the last interval is progressive, only the
last tick is complete. Failed episodes never complete.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.core.tasks import is_instruction

LABELS_FORMAT = "arm_ros.labels/1"
SUFFIXES = (".labels.json", ".truth.json")
SOURCES = ("sim", "human", "pseudo")
LABEL_THRESHOLD = 0.02  # |change of progress| per 1 Hz interval below this is stagnant


@dataclass
class EpisodeLabels:
    episode: str
    tick_ns: np.ndarray  # (N,) int64
    labels: np.ndarray  # (N-1,) int8, -2 where unlabelled
    success: bool
    completion: np.ndarray  # (N,) float32 completion target
    progress: np.ndarray | None  # (N,) float32, when known
    source: str
    confidence: np.ndarray | None = None  # (N-1,) float32 for pseudo-labels, NaN where unlabelled
    path: Path | None = None  # the file the labels came from
    task: str | None = None  # the instruction, when the file names one (core.tasks)

    UNLABELLED = -2


def labels_from_progress(progress_at_ticks: np.ndarray, threshold: float = LABEL_THRESHOLD) -> np.ndarray:
    """The labelling rule, given progress at each tick: each interval is +1 (it rose by more than
    `threshold`), -1 (it fell by more) or 0 (int8); how the sim labels, and how a progress curve
    maps back to tri-state."""
    delta = np.diff(np.asarray(progress_at_ticks, dtype=np.float64))
    return np.where(delta > threshold, 1, np.where(delta < -threshold, -1, 0)).astype(np.int8)


def completion_from_labels(labels: np.ndarray, success: bool) -> np.ndarray:
    """(N,) completion target from (N-1,) tri-state labels (UNLABELLED = -2): in a successful
    episode 1 from the tick that ends the last non-stagnant interval to the end, else all 0."""
    completion = np.zeros(len(labels) + 1, np.float32)
    if success:
        moving = np.flatnonzero(np.asarray(labels) != 0)
        completion[(moving[-1] + 1) if len(moving) else 0:] = 1.0
    return completion


def candidate_paths(bag: Path, label_dirs: Sequence[Path] = ()) -> list[Path]:
    """Every labels file for a bag: in each of `label_dirs` in order, then beside the bag; in each
    place `.labels.json` before `.truth.json`."""
    stem = bag.with_suffix("") if bag.suffix == ".mcap" else bag
    places = [Path(d) for d in label_dirs] + [stem.parent]
    return [p / f"{stem.name}{suffix}" for p in places for suffix in SUFFIXES if (p / f"{stem.name}{suffix}").is_file()]


def labels_path(bag: Path) -> Path | None:
    """The labels file beside a bag, if it has one (`.labels.json` wins over `.truth.json`)."""
    found = candidate_paths(bag)
    return found[0] if found else None


def labels_task(bag: Path, label_dirs: Sequence[Path] = ()) -> str | None:
    """The task instruction the bag's labels files name: the first that names one, in `candidate_paths`'
    order (commands that only read a bag's task, like `arm annotate`, need no valid labels otherwise)."""
    for path in candidate_paths(bag, label_dirs):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # not a labels file: whoever trains on it says so
        if isinstance(data, dict) and data.get("task") is not None:
            return _task(path, data)
    return None


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise TypeError("top level is not an object")
        data["tick_ns"] = np.asarray(data["tick_ns"], dtype=np.int64)
        data["success"] = bool(data["success"])
        if not isinstance(data["labels"], list):
            raise TypeError("labels is not a list")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{path}: not a labels file ({type(exc).__name__}: {exc})") from None
    return data


def _per_tick(path: Path, data: dict, key: str, n: int) -> np.ndarray | None:
    """An optional per-tick (or per-interval) float array, checked for length."""
    if data.get(key) is None:
        return None
    try:
        values = np.array([np.nan if v is None else v for v in data[key]], dtype=np.float32)
    except (TypeError, ValueError):
        raise ArmError(f"{path}: {key} must be a list of numbers") from None
    if len(values) != n:
        raise ArmError(f"{path}: {len(values)} {key} values for {n} expected")
    return values


def load_labels(path: Path, completion_eps: float = 1e-3) -> EpisodeLabels:
    data = _read(path)
    tick_ns, raw, success = data["tick_ns"], data["labels"], data["success"]
    if len(raw) != len(tick_ns) - 1:
        raise ArmError(f"{path}: {len(raw)} labels for {len(tick_ns)} ticks (expected {len(tick_ns) - 1})")
    if not all(v is None or (not isinstance(v, (bool, str)) and v in (-1, 0, 1)) for v in raw):
        raise ArmError(f"{path}: labels must be -1, 0, +1 or null")
    labels = np.array([EpisodeLabels.UNLABELLED if v is None else v for v in raw], dtype=np.int8)
    source = str(data.get("source", "human"))
    if source not in SOURCES:
        raise ArmError(f"{path}: source must be one of {', '.join(SOURCES)}, got {source!r}")
    progress = _per_tick(path, data, "progress", len(tick_ns))
    completion = _per_tick(path, data, "completion", len(tick_ns))
    if progress is not None:
        completion = ((progress >= 1 - completion_eps) & success).astype(np.float32)
    elif completion is None:
        completion = completion_from_labels(labels, success)
    return EpisodeLabels(str(data.get("episode", path.name.split(".")[0])), tick_ns, labels, success,
                         np.nan_to_num(completion), progress, source,
                         _per_tick(path, data, "confidence", len(tick_ns) - 1), path, _task(path, data))


def _task(path: Path, data: dict) -> str | None:
    """The optional `task` field: non-empty text, or absent (null) in older files."""
    task = data.get("task")
    if task is not None and not is_instruction(task):
        raise ArmError(f"{path}: task must be a non-empty instruction, got {task!r}")
    return task


def write_labels(path: Path, episode: str, tick_ns, labels, success: bool, source: str,
                 progress=None, completion=None, confidence=None, task: str | None = None) -> Path:
    """Write a labels file atomically; `labels` may hold None for unlabelled intervals, `task` names the
    instruction (omitted when None)."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    body = {"format": LABELS_FORMAT, "episode": episode, "source": source,
            "tick_ns": [int(t) for t in tick_ns],
            "labels": [None if v is None else int(v) for v in labels], "success": bool(success)}
    if progress is not None:
        body["progress"] = [round(float(p), 4) for p in progress]
    if completion is not None:
        body["completion"] = [int(c) for c in completion]
    if task is not None:
        body["task"] = task
    if confidence is not None:
        body["confidence"] = [None if c is None or np.isnan(c) else round(float(c), 4) for c in confidence]
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(body))
    return path

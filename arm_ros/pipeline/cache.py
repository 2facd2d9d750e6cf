"""Decoded 1 Hz steps of an episode (frames at the encoder's size, 14-D state), cached on disk.

Decoding JPEGs dominates annotation time; the cache makes re-annotating a bag with a new head or
retraining on the same bags cheap. The key covers the bag's files (size, mtime), the preset and
every sampling parameter, so a changed input is never served stale.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import Sampling
from arm_ros.io import EpisodeReader
from arm_ros.io.discover import bag_fingerprint


@dataclass
class EpisodeSteps:
    name: str
    tick_ns: np.ndarray  # (N,) int64
    valid: np.ndarray  # (N,) bool
    images: np.ndarray  # (N, cameras, H, W, 3) uint8; zeros where invalid
    state: np.ndarray  # (N, 14) float32; zeros where invalid
    newest_ns: np.ndarray  # (N,) int64, newest input stamp of each tick
    frame_ns: np.ndarray  # control frames: the times of every message of the first state topic
    warnings: list[str]
    key: str = ""  # identifies the bag contents and sampling settings (cache key)

    def __len__(self) -> int:
        return len(self.tick_ns)


def _cache_key(bag: Path, preset: Preset, params: dict) -> str:
    blob = json.dumps([*bag_fingerprint(bag), asdict(preset), params], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def read_steps(bag: str | Path, preset: Preset, image_size: tuple[int, int], sampling: Sampling = Sampling(), *,
               cache_dir: str | Path | None = None) -> EpisodeSteps:
    bag = Path(bag)
    params = {"image_size": list(image_size), **asdict(sampling), "v": 2}
    key = _cache_key(bag, preset, params)
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{bag.name}-{key}.npz"
        if cache.is_file():
            with np.load(cache, allow_pickle=False) as z:
                return EpisodeSteps(str(z["name"]), z["tick_ns"], z["valid"], z["images"], z["state"],
                                    z["newest_ns"], z["frame_ns"], list(z["warnings"]), key)
    w, h = image_size
    with EpisodeReader(bag, preset, sampling, image_size=(w, h)) as reader:
        ticks = list(reader.ticks())
        frame_ns = reader.stream_stamps_ns(preset.state[0].topic)
        warnings = list(reader.warnings)
        name = reader.name
    n = len(ticks)
    images = np.zeros((n, len(CAMERAS), h, w, 3), np.uint8)
    state = np.zeros((n, 14), np.float32)
    for i, tick in enumerate(ticks):
        if tick.valid:
            images[i] = np.stack([tick.images[c] for c in CAMERAS])
            state[i] = tick.state
    steps = EpisodeSteps(name, np.array([t.t_ns for t in ticks], np.int64), np.array([t.valid for t in ticks]),
                         images, state, np.array([t.newest_stamp_ns for t in ticks], np.int64), frame_ns,
                         warnings, key)
    if cache is not None:
        with atomic_path(cache) as tmp:
            with tmp.open("wb") as f:
                np.savez(f, name=steps.name, tick_ns=steps.tick_ns, valid=steps.valid, images=steps.images,
                         state=steps.state, newest_ns=steps.newest_ns, frame_ns=steps.frame_ns,
                         warnings=np.array(warnings, dtype=str))
    return steps

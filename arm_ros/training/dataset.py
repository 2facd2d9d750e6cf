"""Labelled episodes for training and evaluation: decoded steps aligned with their labels file."""
from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import EpisodeLabels, labels_path, load_labels
from arm_ros.core.presets import Preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.model.losses import IGNORE
from arm_ros.pipeline.cache import EpisodeSteps, read_steps

log = logging.getLogger("arm_ros.dataset")


@dataclass
class Episode:
    bag: Path
    steps: EpisodeSteps
    labels: EpisodeLabels

    @property
    def interval_target(self) -> np.ndarray:
        """(N-1,) class indices 0 regress, 1 stagnant, 2 progress; IGNORE where unlabelled or invalid."""
        y = self.labels.labels.astype(np.int64) + 1
        bad = (self.labels.labels == EpisodeLabels.UNLABELLED) | ~self.steps.valid[1:] | ~self.steps.valid[:-1]
        y[bad] = IGNORE
        return y


def load_episodes(paths: Iterable[str | Path], preset: Preset, image_size: tuple[int, int],
                  cache_dir: str | Path | None = None, require_labels: bool = True,
                  sampling: Sampling = Sampling()) -> list[Episode]:
    """Every bag under `paths` with its labels; bags without labels are skipped with a warning."""
    bags = find_bags(paths)
    episodes = []
    for bag in tqdm(bags, desc="reading bags", unit="bag", leave=False):
        lp = labels_path(bag)
        if lp is None:
            if require_labels:
                log.warning("%s: no .labels.json or .truth.json beside it; skipped", bag)
            continue
        labels = load_labels(lp)
        steps = read_steps(bag, preset, image_size, sampling, cache_dir=cache_dir)
        if len(steps.tick_ns) != len(labels.tick_ns) or (steps.tick_ns != labels.tick_ns).any():
            raise ArmError(f"{lp}: tick times do not match the bag's {len(steps.tick_ns)} ticks at "
                           f"{sampling.rate_hz:g} Hz (labels made with other sampling settings?)")
        episodes.append(Episode(bag, steps, labels))
    if not episodes:
        raise ArmError(f"no labelled bags in {' '.join(map(str, paths))}")
    return episodes


def dataset_statistics(episodes: list[Episode]) -> dict:
    """Normalisation and reconstruction statistics stored in the checkpoint."""
    states = np.concatenate([e.steps.state[e.steps.valid] for e in episodes])
    ok = [e for e in episodes if e.labels.success]
    ref = float(np.mean([(e.labels.labels == 1).sum() for e in ok])) if ok else 10.0
    lost = []  # fraction of the progress lost in each regressive interval
    for e in episodes:
        if e.labels.progress is None:
            continue
        p = e.labels.progress
        idx = np.flatnonzero((e.labels.labels == -1) & (p[:-1] > 0.05))
        lost.extend(np.clip((p[idx] - p[idx + 1]) / p[idx], 0, 1))
    fraction = float(np.mean(lost)) if lost else 0.5
    return {"state_mean": tuple(states.mean(0).tolist()), "state_std": tuple((states.std(0) + 1e-3).tolist()),
            "ref_progress_steps": max(ref, 1.0), "regress_fraction": fraction}

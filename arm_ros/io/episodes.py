"""One door to an episode's reader, whatever holds it: a bag (io.reader.EpisodeReader) or an episode of a
LeRobot dataset (io.lerobot_dataset.DatasetEpisodeReader), both giving the same causal ticks."""
from __future__ import annotations

from pathlib import Path

from arm_ros.core.presets import Preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.lerobot_dataset import DatasetEpisodeReader, episode_ref
from arm_ros.io.reader import EpisodeReader


def open_episode(path: str | Path, preset: Preset, sampling: Sampling = Sampling(), *,
                 image_size: tuple[int, int] | None = None) -> EpisodeReader | DatasetEpisodeReader:
    """The reader of the episode at `path` (find_bags' paths: a bag, or a dataset episode's path)."""
    kind = DatasetEpisodeReader if episode_ref(Path(path)) is not None else EpisodeReader
    return kind(path, preset, sampling, image_size=image_size)

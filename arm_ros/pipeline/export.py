"""`arm export lerobot`: bags -> a LeRobot v3.0 dataset (io.lerobot_write), frame for frame what
`arm annotate --fps F` weighs, so its sarm_progress.parquet indexes the dataset's own `index`.

Frames: an episode's frames are those of annotate's frame mapping (pipeline.weights, mapping.json):
t0 + k / fps up to the last message of the preset's first state topic, t0 its first. At each frame
time every camera and arm contributes its latest good message at or before it (core.sampling's
causal rule: by header stamp, received by t + latency, or by receive time; ties to the one received
last), with no staleness limit: a dataset frame needs every feature. A frame before a stream's first
message takes that first message.

    observation.state   the preset's 14-D state (left arm, then right), named `left_<joint>`, `right_<joint>`
    action              the leader arms (the preset's `leader` topics, same joints) when every bag has them;
                        else the next frame's follower state (the last frame repeats its own): the
                        position the follower was commanded to next, a stand-in recorded bags permit
    observation.images.cam_<camera>   each camera's image, resized to --size (default: the bag's own)
    task                core.tasks' rule (--task, --task-map, the labels file's task, metadata.yaml)

With a model, the bags are annotated (pipeline.annotate, `--rule rabc` at the dataset's fps) and checked
against the dataset just written (fps, frame counts, index ranges), then ROOT gets sarm_progress.parquet,
where `lerobot-train` looks, and the annotation's tables in ROOT/arm_annotation/ (awbc_weights.parquet
for `weighted_sampler`). ROOT is written in a temporary folder renamed into place.
"""
from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm_ros.core import awbc
from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.core.images import decode_image
from arm_ros.core.labels import labels_task
from arm_ros.core.presets import CAMERAS, Preset, StateSource
from arm_ros.core.sampling import Sampling, assemble_state
from arm_ros.core.tasks import TaskChoice
from arm_ros.core.time import seconds
from arm_ros.io.discover import bag_name, bag_task, find_named_bags
from arm_ros.io.lerobot_write import LeRobotWriter
from arm_ros.io.reader import EpisodeReader
from arm_ros.io.recording import open_recording

log = logging.getLogger("arm_ros.export")
ANNOTATION_DIR = "arm_annotation"


@dataclass(frozen=True)
class ExportOptions:
    """What `arm export lerobot` writes: the frame rate, image size (width, height; None: the bag's own),
    video codec (io.lerobot_write.VIDEO_CHOICES), cameras, tasks and whether to replace a non-empty --out."""

    fps: float
    size: tuple[int, int] | None = None
    video: str = "av1"
    cameras: tuple[str, ...] = CAMERAS
    tasks: TaskChoice = field(default_factory=TaskChoice)
    overwrite: bool = False
    robot_type: str | None = None

    def __post_init__(self) -> None:
        if not self.fps > 0 or self.fps != int(self.fps):
            raise ArmError(f"--fps must be a positive whole number (LeRobot's info.json fps is an integer), "
                           f"got {self.fps:g}")
        if self.size is not None and self.video != "none" and (self.size[0] % 2 or self.size[1] % 2):
            raise ArmError(f"--size {self.size[0]}x{self.size[1]}: {self.video} video (yuv420p) needs an even width "
                           "and height; choose another --size or --video none")
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ArmError(f"--cameras: unknown {', '.join(unknown) or 'nothing'}; known: {', '.join(CAMERAS)}")


@dataclass(frozen=True)
class Export:
    """What was written: the episodes and where their action came from ("leader" or "next_state")."""

    episodes: list[ExportedEpisode]
    action: str


@dataclass(frozen=True)
class ExportedEpisode:
    """One episode as written: its name, bag, frame count, first global index and task."""

    name: str
    bag: Path
    frames: int
    index_from: int
    task: str


def feature_key(preset: Preset, camera: str) -> str:
    """The LeRobot feature of an ARM camera: the preset's `lerobot:` key, else ALOHA's name
    (observation.images.cam_high, ...), which io.lerobot_dataset reads back with preset lerobot_aloha."""
    return preset.lerobot.cameras[camera] if preset.lerobot else f"observation.images.cam_{camera}"


def state_names(preset: Preset) -> list[str]:
    """The 14 state (and action) names: the preset's `lerobot:` state names when it has one list of them,
    else each arm's joints with `left_`/`right_` in front (lerobot_aloha's names for trossen_aloha's joints)."""
    if preset.lerobot and len(preset.lerobot.state) == 1 and preset.lerobot.state[0].names:
        return list(preset.lerobot.state[0].names)
    sides = ("left", "right") if len(preset.state) == 2 else [f"arm{k}" for k in range(len(preset.state))]
    return [f"{side}_{name}" for side, src in zip(sides, preset.state)
            for name in (src.names or [f"joint{i}" for i in src.indices])]


def leader_preset(preset: Preset) -> Preset | None:
    """The preset with the leader arms as its state (the follower's joints on each), None without leaders."""
    if len(preset.leader) != len(preset.state):
        return None
    state = tuple(StateSource(topic, src.indices, src.names) for topic, src in zip(preset.leader, preset.state))
    return dataclasses.replace(preset, state=state)


def has_topics(bag: Path, topics: Sequence[str]) -> bool:
    """Whether the bag records every one of `topics` (read from its index, no message decoded)."""
    recording = open_recording(bag)
    try:
        return set(topics) <= {c.topic for c in recording.connections}
    finally:
        recording.close()


def pick(times: np.ndarray, recv: np.ndarray, frame_ns: np.ndarray, latency_ns: int) -> np.ndarray:
    """For each frame time, the position (in the given order) of the latest message at or before it and
    received by it + latency_ns (ties: received last, then given last); the earliest message before any."""
    order = np.lexsort((np.arange(len(times)), recv, times))
    t, r = times[order], recv[order]
    out = np.empty(len(frame_ns), np.int64)
    for k, (f, end) in enumerate(zip(frame_ns, np.searchsorted(t, frame_ns, side="right"))):
        j = end - 1
        while j >= 0 and r[j] > f + latency_ns:
            j -= 1
        out[k] = order[max(j, 0)]
    return out


def picked(reader: EpisodeReader, key: str, frame_ns: np.ndarray, decode: Callable[[object], object]) -> Iterator:
    """decode(message) of each frame's message on stream `key`, in frame order: two passes over the
    stream (times, then the picked messages), each message decoded once and held only while a frame
    still needs it."""
    times = [(rec.time(reader.stamp_source), rec.recv_ns) for rec in reader.good_records(key)]
    if not times:
        raise ArmError(f"{reader.path}: {reader.streams[key][0]}: no good message to take frames from")
    stamps = np.array(times, np.int64)
    picks = pick(stamps[:, 0], stamps[:, 1], frame_ns, reader.latency_ns)
    last_use = {int(p): k for k, p in enumerate(picks)}
    held: dict[int, object] = {}
    k = 0
    for pos, rec in enumerate(reader.good_records(key)):
        if pos in last_use:
            try:
                held[pos] = decode(reader.message(key, rec))
            except ArmError as exc:  # passed the check, yet does not decode: a frame cannot be made of it
                raise ArmError(f"{reader.path}: {reader.streams[key][0]} at {seconds(rec.recv_ns)}: {exc}") from None
        while k < len(picks) and int(picks[k]) in held:
            yield held[int(picks[k])]
            if last_use[int(picks[k])] == k:
                del held[int(picks[k])]
            k += 1
        if k == len(picks):
            return


def arm_values(reader: EpisodeReader, preset: Preset, frame_ns: np.ndarray) -> np.ndarray:
    """(frames, 14) joint values of the reader's preset's state topics at each frame."""
    per_topic = [list(picked(reader, s.topic, frame_ns, lambda m: m)) for s in preset.state]
    return np.stack([assemble_state(msgs, preset.state) for msgs in zip(*per_topic)])


def export_episode(writer: LeRobotWriter, bag: Path, preset: Preset, sampling: Sampling, opts: ExportOptions,
                   task: str, leaders: Preset | None) -> int:
    """One bag into the writer; returns its frame count. The frames are annotate's frame mapping
    (awbc.frame_times over the first state topic's good messages, as pipeline.cache records them)."""
    with EpisodeReader(bag, preset, sampling) as reader:
        _, frame_ns = awbc.frame_times(reader.stream_stamps_ns(preset.state[0].topic), opts.fps)
        state = arm_values(reader, preset, frame_ns)
        images = {feature_key(preset, cam): picked(reader, cam, frame_ns, lambda m: decode_image(m, opts.size))
                  for cam in opts.cameras}
        if leaders is not None:
            with EpisodeReader(bag, leaders, sampling) as leader_reader:
                action = arm_values(leader_reader, leaders, frame_ns)
        else:
            action = np.concatenate([state[1:], state[-1:]])
        return writer.add_episode(task, state, action, images)


def export_lerobot(paths: Sequence[str | Path], out: str | Path, preset: Preset, opts: ExportOptions,
                   sampling: Sampling = Sampling(), known_tasks: Sequence[str] = (),
                   annotate_into: Callable[[Path], Path] | None = None) -> Export:
    """Write the bags under `paths` as a LeRobot dataset at `out`; returns what it wrote.

    `annotate_into(root)` (with a model) annotates the same bags against the dataset written in `root`
    and returns the annotation folder, whose sarm_progress.parquet is copied into the root."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not opts.overwrite:
        raise ArmError(f"{out}: exists and is not empty; give another --out or --overwrite to replace it")
    bags = find_named_bags(paths)
    names = [bag_name(b) for b in bags]
    tasks = [bag_task(b, opts.tasks, known_tasks, labels_task(b)) for b in bags]
    leaders = leader_preset(preset)
    if leaders is not None and not all(has_topics(b, preset.leader) for b in bags):
        log.warning("not every bag has the leader topics %s: action is the next frame's follower state",
                    ", ".join(preset.leader))
        leaders = None
    episodes = []
    with atomic_path(out, directory=True) as root:
        root.mkdir()
        keys = [feature_key(preset, c) for c in opts.cameras]
        writer = LeRobotWriter(root, int(opts.fps), state_names(preset), keys, opts.video,
                               opts.robot_type or preset.name)
        for bag, name, task in tqdm(list(zip(bags, names, tasks)), desc="exporting", unit="episode"):
            start = sum(e.frames for e in episodes)
            try:
                n = export_episode(writer, bag, preset, sampling, opts, task, leaders)
            except ArmError as exc:
                raise ArmError(exc if str(bag) in str(exc) else f"{bag}: {exc}") from None
            episodes.append(ExportedEpisode(name, bag, n, start, task))
        writer.finish()
        if annotate_into is not None:
            annotation = annotate_into(root)
            shutil.copy2(annotation / "sarm_progress.parquet", root / "sarm_progress.parquet")
    return Export(episodes, "next_state" if leaders is None else "leader")

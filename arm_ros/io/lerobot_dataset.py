"""LeRobot v3.0 datasets read as episodes: each of a dataset's episodes is one unit wherever a bag is one.

A dataset root (a folder with `meta/info.json`) given among PATHs expands into its episodes, each named by a
path that is not on disk, `<parent>/<root>.episodes/<root>_episode_<k:06d>` (`episode_path`): its name
(`<root>_episode_000003`) names the episode's outputs, and the sidecars the project writes beside a bag
(labels from `arm label`, `--emit-labels`) land in `<root>.episodes/`, outside the dataset, which is only read.

What is read (LeRobot's own layout and rules, lerobot/datasets/{utils,video_utils,dataset_reader}.py):
- `meta/info.json`: codebase_version (v3.x only), fps, features (dtype "video" or "image", shapes, names),
  the `data_path` and `video_path` templates;
- `meta/episodes/chunk-*/file-*.parquet`: per episode its length, tasks, global index range, data file and,
  per video key, its file and `from_timestamp` (episodes lie back to back in one video file);
- the episode's rows of its data file: `timestamp` (the frames' clock), `observation.state`, image columns.

Ticks are the causal rule's (core.sampling.TickSampler, the one the bag reader and the live node use): at the
Sampling's rate from the episode's first frame, each stream contributing its latest frame at or before the
tick and within max_age. A frame has one time, its `timestamp`, so the streams are judged by it as by a
receive time (no header stamp to check, no latency allowance). Only the frames the ticks pick are decoded: a
video is sought to the keyframe at or before the frame (LeRobot's PyAV rule: `from_timestamp + timestamp`,
backward seek; with B-frames, as hevc has, sought again until the keyframe is shown at or before
the frame) and decoded forward to it, matched within LeRobot's tolerance (1e-4 s). `frames_decoded`
counts every frame the video decoders produced, `frames_picked` the frames the ticks used.

The preset's `lerobot:` section (core.presets) maps the feature keys to ARM's cameras and state; state joints
are picked by the feature's `names` (or by index), so a dataset whose state is in another order, or lacks a
joint, is refused in one line rather than misread.
"""
from __future__ import annotations

import bisect
import functools
import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.errors import ArmError, BagError
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import Record, Sampling, Tick, TickSampler, tick_times
from arm_ros.core.time import NS, seconds
from arm_ros.io.salvage import Conn
from arm_ros.io.writer import image_msg, joint_state_msg

EPISODES_SUFFIX = ".episodes"  # <root>.episodes/: the folder, beside the dataset, that its episodes' paths name
CODEBASE_MAJOR = "v3."
TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s: a frame is at a timestamp within this
CODECS = ("av1", "h264", "hevc")  # what LeRobot writes (libsvtav1 by default, h264/hevc on request)
_NAME = re.compile(r"(?P<root>.+)_episode_(?P<index>\d{6,})")


def is_dataset(path: Path) -> bool:
    """Whether `path` is a LeRobot dataset root: a folder with meta/info.json, or with meta/episodes/ (whose
    missing info.json is then reported when it is read)."""
    meta = path / "meta"
    return path.is_dir() and ((meta / "info.json").is_file() or (meta / "episodes").is_dir())


def episode_path(root: Path, index: int) -> Path:
    """The path that names episode `index` of the dataset at `root` (not on disk; see the module's doc)."""
    root = root.resolve()
    return root.parent / f"{root.name}{EPISODES_SUFFIX}" / f"{root.name}_episode_{index:06d}"


@dataclass(frozen=True)
class EpisodeRef:
    """One episode of a dataset: its root and episode_index."""

    root: Path
    index: int


def episode_ref(path: Path) -> EpisodeRef | None:
    """The dataset episode `path` names (`episode_path`), or None when it names none (a bag)."""
    path = Path(path)
    folder, match = path.parent, _NAME.fullmatch(path.name)
    if match is None or not folder.name.endswith(EPISODES_SUFFIX):
        return None
    root = folder.parent / folder.name[:-len(EPISODES_SUFFIX)]
    if match["root"] != root.name or not is_dataset(root):
        return None
    return EpisodeRef(root, int(match["index"]))


def dataset_episode_paths(root: Path) -> list[Path]:
    """The paths of every episode of the dataset at `root`, by episode_index."""
    return [episode_path(root, k) for k in sorted(load_dataset(root).episodes)]


@dataclass(frozen=True)
class Dataset:
    """A dataset's metadata: info.json and the episodes table (statistics left unread)."""

    root: Path
    info: dict
    episodes: dict[int, dict]  # episode_index -> its row of meta/episodes
    meta_files: tuple[Path, ...]  # info.json and the episodes tables: what every episode's cache key covers

    @property
    def info_path(self) -> Path:
        return self.root / "meta" / "info.json"

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    def episode(self, index: int) -> dict:
        if index not in self.episodes:
            raise BagError(f"{self.root}: no episode {index} in meta/episodes (it has {len(self.episodes)})")
        return self.episodes[index]

    def feature(self, key: str, what: str, preset: str) -> dict:
        """The feature `key` of info.json; its absence is refused naming the preset that asked for it."""
        features = self.info["features"]
        if key not in features:
            have = ", ".join(k for k in features if k.startswith("observation.")) or "none"
            raise BagError(f"{self.info_path}: no feature {key!r} ({what} for preset {preset!r}); "
                           f"observation features: {have}")
        return features[key]

    def data_file(self, index: int) -> Path:
        ep = self.episode(index)
        return self.root / self.info["data_path"].format(chunk_index=ep["data/chunk_index"],
                                                         file_index=ep["data/file_index"])

    def video_file(self, index: int, key: str) -> tuple[Path, float]:
        """(the video file holding episode `index` of camera feature `key`, where the episode starts in it)."""
        ep = self.episode(index)
        try:
            path = self.root / self.info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                              file_index=ep[f"videos/{key}/file_index"])
            return path, float(ep[f"videos/{key}/from_timestamp"])
        except (KeyError, TypeError) as exc:
            raise BagError(f"{self.root}/meta/episodes: episode {index} has no video location for {key!r} "
                           f"({type(exc).__name__}: {exc})") from None

    def task(self, index: int) -> str | None:
        """The episode's task instruction (its `tasks` in meta/episodes, from meta/tasks.parquet), None without."""
        tasks = self.episode(index).get("tasks") or []
        if len(tasks) > 1:
            raise ArmError(f"{self.root}/meta/episodes: episode {index} has {len(tasks)} tasks {list(tasks)}; give "
                           "the one it is scored as with --task or --task-map")
        return str(tasks[0]) if tasks else None


def load_dataset(root: Path) -> Dataset:
    """The dataset at `root`, read once per state of its metadata files (many episodes share it)."""
    root = Path(root).resolve()
    files = [root / "meta" / "info.json", *sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))]
    return _load(root, tuple((str(f), f.stat().st_mtime_ns, f.stat().st_size) for f in files if f.is_file()))


@functools.lru_cache(maxsize=8)
def _load(root: Path, stamp: tuple) -> Dataset:
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise BagError(f"{info_path}: missing; a LeRobot dataset's meta/ holds it (fps, features, file layout)")
    try:
        info = json.loads(info_path.read_text())
        version, fps, features = str(info["codebase_version"]), float(info["fps"]), info["features"]
        info["data_path"], info.setdefault("video_path", None)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BagError(f"{info_path}: not a LeRobot info.json ({type(exc).__name__}: {exc})") from None
    if not version.startswith(CODEBASE_MAJOR):
        raise BagError(f"{info_path}: codebase_version {version!r}; arm_ros reads LeRobot v3.x datasets (convert "
                       "older ones with LeRobot's convert_dataset_v21_to_v30)")
    if fps <= 0 or not isinstance(features, dict):
        raise BagError(f"{info_path}: fps must be positive and features a mapping")
    tables = [Path(f) for f, *_ in stamp[1:]]
    if not tables:
        raise BagError(f"{root}/meta/episodes: no chunk-*/file-*.parquet episodes table")
    episodes: dict[int, dict] = {}
    for table in tables:
        for row in _rows(table):
            episodes[int(row["episode_index"])] = row
    return Dataset(root, info, episodes, (info_path, *tables))


def _rows(table: Path) -> list[dict]:
    """The rows of an episodes table, without its statistics columns."""
    try:
        names = [n for n in pq.read_schema(table).names if not n.startswith("stats/")]
        rows = pq.read_table(table, columns=names).to_pylist()
    except (OSError, pa.ArrowException) as exc:
        raise BagError(f"{table}: cannot read parquet ({exc})") from None
    if rows and not {"episode_index", "length", "data/chunk_index", "data/file_index"} <= set(rows[0]):
        raise BagError(f"{table}: not a v3 episodes table (needs episode_index, length, data/chunk_index, "
                       "data/file_index)")
    return rows


def dataset_fingerprint(ref: EpisodeRef) -> list:
    """What identifies an episode's contents for caches: its path, index, and the name, size and mtime of the
    metadata, its data file and its video files (an edited or re-written dataset is never served stale)."""
    ds = load_dataset(ref.root)
    files = [*ds.meta_files, ds.data_file(ref.index)]
    files += [ds.video_file(ref.index, k)[0] for k, f in ds.info["features"].items() if f.get("dtype") == "video"]
    return [str(episode_path(ref.root, ref.index)), ref.index,
            [(str(p.relative_to(ds.root)), p.stat().st_size, p.stat().st_mtime_ns) for p in files if p.is_file()]]


def episode_task(ref: EpisodeRef) -> str | None:
    return load_dataset(ref.root).task(ref.index)


class _Video:
    """One camera's video file, decoded only at the frames asked for: seek to the keyframe at or before
    the frame, decode forward to it (LeRobot's PyAV rule). `counts[0]` is incremented per decoded frame."""

    def __init__(self, path: Path, offset_s: float, counts: list[int]) -> None:
        if not path.is_file():
            raise BagError(f"{path}: video file missing")
        self.path, self.offset_s, self.counts = path, offset_s, counts
        try:
            self.container = av.open(str(path))
            self.stream = self.container.streams.video[0]
        except (av.FFmpegError, IndexError, OSError) as exc:
            raise BagError(f"{path}: not a readable video ({type(exc).__name__}: {exc})") from None
        self.codec = self.stream.codec_context.name

    def _seek(self, target: float) -> Iterator[av.Packet]:
        """The stream's packets from the keyframe at or before `target` (by presentation time). FFmpeg
        seeks an mp4 by decode time, so with B-frames (hevc) it can land on a keyframe shown after the
        target: then seek again a frame earlier, until the keyframe it lands on is shown by the target."""
        tb = float(self.stream.time_base)
        step = max(1, round(1 / (float(self.stream.average_rate or 1000) * tb)))
        ts, start = round(target / tb), self.stream.start_time or 0
        while True:
            self.container.seek(ts, backward=True, any_frame=False, stream=self.stream)
            packets = self.container.demux(self.stream)
            first = next((p for p in packets if p.pts is not None), None)
            if first is None or first.pts * tb <= target + TOLERANCE_S or ts < start:
                break
            ts -= step
        if first is not None:
            yield first
        yield from packets

    def frame(self, t_s: float) -> np.ndarray:
        """The RGB frame at episode time `t_s` (HxWx3 uint8)."""
        target = self.offset_s + t_s
        tb = float(self.stream.time_base)
        try:
            for frame in (f for packet in self._seek(target) for f in packet.decode()):
                self.counts[0] += 1
                if frame.pts is None or frame.pts * tb < target - TOLERANCE_S:
                    continue
                if frame.pts * tb > target + TOLERANCE_S:
                    break
                return frame.to_ndarray(format="rgb24")
        except av.FFmpegError as exc:
            raise BagError(f"{self.path}: cannot decode its {self.codec} video at {target:.3f} s "
                           f"({type(exc).__name__}: {exc})") from None
        raise BagError(f"{self.path}: no frame at {target:.4f} s (within {TOLERANCE_S:g} s; from_timestamp "
                       f"{self.offset_s:g} + timestamp {t_s:g})")

    def close(self) -> None:
        self.container.close()


def _state_names(feature: dict) -> list[str] | None:
    """A state feature's names: a list, or LeRobot's older {"motors": [...]} form."""
    names = feature.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    return [str(n) for n in names] if isinstance(names, list) else None


class DatasetEpisodeReader:
    """Causal ticks of one dataset episode, as the preset's `lerobot:` section maps its features: what
    io.reader.EpisodeReader gives for a bag (ticks, tick_times, stream_stamps_ns, name, warnings)."""

    def __init__(self, path: str | Path, preset: Preset, sampling: Sampling = Sampling(), *,
                 image_size: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        ref = episode_ref(self.path)
        if ref is None:
            raise BagError(f"{self.path}: not an episode of a LeRobot dataset")
        if preset.lerobot is None:
            raise BagError(f"{self.path}: preset {preset.name!r} has no lerobot: section mapping a dataset's "
                           "features to ARM's cameras and state (use --preset lerobot_aloha, or add one)")
        self.name, self.preset, self.keys = self.path.name, preset, preset.lerobot
        self.dataset, self.index = load_dataset(ref.root), ref.index
        # one clock per frame, its timestamp: judged as a receive time (no stamp to check, no latency)
        self.sampling = replace(sampling, stamp_source="receive")
        self.rate_hz, self.max_age_ns = sampling.rate_hz, sampling.max_age_ns
        self.warnings: list[str] = []
        self._warned: set[tuple[str, str]] = set()
        self._decoded = [0]
        self.frames_picked = 0
        self.state_names: dict[str, list[str]] = {}  # state feature -> its names (positions where it has none)
        self._videos: dict[str, _Video] = {}
        self._memo: dict[str, tuple[int, np.ndarray]] = {}
        try:
            self._read_rows()
            self._open_cameras()
        except BaseException:
            self.close()
            raise
        self.streams = self._streams()
        self._sampler = TickSampler(self.keys, {k: v[0] for k, v in self.streams.items()}, self.sampling,
                                    image_size=image_size,
                                    source=str(self.path), warn=self._warn)

    def _streams(self) -> dict[str, tuple[str, str, list[Conn]]]:
        """stream key -> (feature key, what it holds, one Conn counting its frames), as EpisodeReader.streams."""
        n, out = len(self.times_ns), {}
        for cam in CAMERAS:
            key = self.keys.cameras[cam]
            kind = f"video {self._videos[cam].codec}" if cam in self._videos else "image"
            out[cam] = (key, kind, [Conn(len(out), key, kind, n)])
        for src in self.keys.state:
            out[src.topic] = (src.topic, "float32 vector", [Conn(len(out), src.topic, "float32 vector", n)])
        return out

    @property
    def frames_decoded(self) -> int:
        """Frames the video decoders produced (the picked ones and those between a keyframe and them)."""
        return self._decoded[0]

    def _read_rows(self) -> None:
        """The episode's rows of its data file: timestamps (ns), state features, image columns."""
        ds, preset = self.dataset, self.preset.name
        ep = ds.episode(self.index)
        self.state_features = {s.topic: ds.feature(s.topic, "state", preset) for s in self.keys.state}
        image_keys = [key for cam, key in self.keys.cameras.items()
                      if ds.feature(key, f"camera {cam}", preset).get("dtype") == "image"]
        path = ds.data_file(self.index)
        if not path.is_file():
            raise BagError(f"{path}: data file missing (episode {self.index})")
        try:
            table = pq.read_table(path, columns=["timestamp", "frame_index", *self.state_features, *image_keys],
                                  filters=[("episode_index", "=", self.index)]).to_pydict()
        except (OSError, pa.ArrowException) as exc:
            raise BagError(f"{path}: cannot read episode {self.index}'s rows ({exc})") from None
        order = np.argsort(table["frame_index"])
        if len(order) != int(ep["length"]) or not len(order):
            raise BagError(f"{path}: episode {self.index} has {len(order)} rows, meta/episodes says {ep['length']}")
        self.times_ns = np.round(np.asarray(table["timestamp"], np.float64)[order] * 1e6).astype(np.int64) * 1000
        if (np.diff(self.times_ns) <= 0).any():
            raise BagError(f"{path}: episode {self.index}'s timestamps do not increase with frame_index")
        self.state = {key: self._state_values(path, key, table[key], order) for key in self.state_features}
        self.images = {key: [table[key][i] for i in order] for key in image_keys}

    def _state_values(self, path: Path, key: str, column: list, order: np.ndarray) -> np.ndarray:
        try:
            values = np.asarray(column, np.float32)[order]
        except (TypeError, ValueError) as exc:
            raise BagError(f"{path}: {key} is not a fixed-size float vector ({exc})") from None
        names = _state_names(self.state_features[key]) or [str(i) for i in range(values.shape[1])]
        source = next(s for s in self.keys.state if s.topic == key)
        missing = [n for n in source.names if n not in names]
        if missing or (source.indices and max(source.indices) >= values.shape[1]) or len(names) != values.shape[1]:
            raise BagError(f"{self.dataset.info_path}: {key} has names {names}, preset {self.preset.name!r} needs "
                           + (f"joints {missing}" if missing else f"{max(source.indices, default=0) + 1} values"))
        self.state_names[key] = names
        return values

    def _open_cameras(self) -> None:
        for cam in CAMERAS:
            key = self.keys.cameras[cam]
            feature = self.dataset.feature(key, f"camera {cam}", self.preset.name)
            if feature.get("dtype") == "video":
                codec = (feature.get("info") or {}).get("video.codec")
                if codec is not None and codec not in CODECS:
                    raise BagError(f"{self.dataset.info_path}: {key} is {codec} video; arm_ros reads "
                                   f"{', '.join(CODECS)}")
                self._videos[cam] = _Video(*self.dataset.video_file(self.index, key), self._decoded)
            elif feature.get("dtype") != "image":
                raise BagError(f"{self.dataset.info_path}: {key} has dtype {feature.get('dtype')!r}, not video or "
                               "image")

    def __enter__(self) -> DatasetEpisodeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for video in self._videos.values():
            video.close()

    def _warn(self, key: tuple[str, str], text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(text)

    @property
    def start_ns(self) -> int:
        return int(self.times_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.times_ns[-1])

    def stream_stamps_ns(self, key: str) -> np.ndarray:
        """The frames' times: every stream of a dataset is on its one frame clock."""
        return self.times_ns.copy()

    def tick_times(self) -> list[int]:
        """At the sampling's rate from the episode's first frame to its last."""
        return tick_times(self.start_ns, self.end_ns, self.rate_hz)

    def ticks(self) -> Iterator[Tick]:
        for index, t_ns in enumerate(self.tick_times()):
            lo = bisect.bisect_left(self.times_ns, t_ns - self.max_age_ns)
            hi = bisect.bisect_right(self.times_ns, t_ns)
            window = [Record(stamp_ns=int(self.times_ns[k]), recv_ns=int(self.times_ns[k]), msg=k) for k in range(lo, hi)]
            yield self._sampler.build(index, t_ns, {key: window for key in self.streams}, self._decode)

    def _decode(self, key: str, rec: Record) -> object:
        """The frame `rec` stands for, as the message the sampler checks and decodes (sensor_msgs Image or
        JointState): decoded from its video only now, once per camera and frame."""
        k = rec.msg
        if key not in CAMERAS:
            return joint_state_msg(rec.stamp_ns, self.state_names[key], self.state[key][k])
        memo = self._memo.get(key)
        if memo is None or memo[0] != k:
            self._memo[key] = memo = (k, self._frame(key, k))
            self.frames_picked += 1
        return image_msg(rec.stamp_ns, memo[1])

    def _frame(self, cam: str, k: int) -> np.ndarray:
        if cam in self._videos:
            return self._videos[cam].frame(self.times_ns[k] / NS)
        cell = self.images[self.keys.cameras[cam]][k]
        data = cell.get("bytes") if isinstance(cell, dict) else None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if img is None:
            raise BagError(f"{self.dataset.data_file(self.index)}: {self.keys.cameras[cam]} at {seconds(int(self.times_ns[k]))}: "
                           "not an encoded image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

"""A LeRobot v3.0 dataset writer (the layout LeRobot 0.4.x-0.6.x read), without LeRobot or pandas.

    meta/info.json                          codebase_version v3.0, fps, features, path templates, totals
    meta/stats.json                         per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet                      task_index by task (pandas-indexed by task, as LeRobot reads it)
    meta/episodes/chunk-000/file-000.parquet  per episode: length, tasks, dataset_from_index/to_index, the
                                            data and video file of each, from/to timestamps, its stats
    data/chunk-000/file-000.parquet         per frame: observation.state, action, timestamp, frame_index,
                                            episode_index, index, task_index (and PNG images with no video)
    videos/<key>/chunk-000/file-000.mp4     per camera: every episode back to back, frame k at k / fps

One data file and one video file per camera: LeRobot splits at 100 / 200 MB when it writes, but its reader
takes any size. An episode's images are encoded as they come, camera by camera, never all held. Image
statistics come from per-channel histograms of every frame (exact, in [0, 1] as LeRobot computes them);
the rest from the values themselves. LeRobot 0.4.4 and 0.6.1 both load what this writes (test/pipeline/
test_lerobot_export.py).
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.errors import ArmError
from arm_ros.core.images import encode_png

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
# --video: (FFmpeg encoder, the name LeRobot records as video.codec, its options); LeRobot's defaults
# (g=2 so any frame decodes from at most one before it, crf 30, SVT-AV1 preset 12)
CODECS: dict[str, tuple[str, str, dict[str, str]]] = {
    "av1": ("libsvtav1", "av1", {"g": "2", "crf": "30", "preset": "12"}),
    "h264": ("libx264", "h264", {"g": "2", "crf": "23", "preset": "veryfast"}),
    "hevc": ("libx265", "hevc", {"g": "2", "crf": "28", "preset": "veryfast", "x265-params": "log-level=error"}),
}
VIDEO_CHOICES = (*CODECS, "none")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_COLUMNS = ("frame_index", "episode_index", "index", "task_index")


@dataclass
class _Camera:
    """One camera's output: its size (from its first image), its video stream (None: PNG in the data
    table, `pngs`) and its pixel histograms, over the dataset and the episode being added."""

    key: str
    height: int = 0
    width: int = 0
    container: object | None = None
    stream: object | None = None
    frames: int = 0
    pngs: list[bytes] = field(default_factory=list)
    hist: np.ndarray = field(default_factory=lambda: np.zeros((3, 256), np.int64))


class LeRobotWriter:
    """Write a v3.0 dataset into `root` (a new, empty folder): `add_episode` per episode, then `finish()`.
    `cameras` are the image feature keys (each camera's size is its first image's); `names` the state's
    (and action's) joint names; `action=False` writes no action feature."""

    def __init__(self, root: Path, fps: int, names: Sequence[str], cameras: Sequence[str], video: str = "av1",
                 robot_type: str | None = None, action: bool = True) -> None:
        if video not in VIDEO_CHOICES:
            raise ArmError(f"video must be one of {', '.join(VIDEO_CHOICES)}, got {video!r}")
        self.root, self.fps, self.names, self.video = Path(root), int(fps), list(names), video
        self.robot_type, self.action = robot_type, action
        self.cameras = [_Camera(k) for k in cameras]
        self.rows: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", *INDEX_COLUMNS)}
        self.episodes: list[dict] = []
        self.tasks: dict[str, int] = {}

    def add_episode(self, task: str, state: np.ndarray, action: np.ndarray | None,
                    images: Mapping[str, Iterable[np.ndarray]]) -> int:
        """One episode showing `task`: (n, D) state and action, and for each camera its n HxWx3 RGB uint8
        images in frame order, consumed one camera after the other (so they are never all held)."""
        n, start, k = len(state), len(self.rows["index"]), len(self.episodes)
        if n == 0:
            raise ArmError("an episode needs at least one frame")
        episode = {"episode_index": k, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": start, "dataset_to_index": start + n}
        stats = {}
        for cam in self.cameras:
            hist = self._add_images(cam, images[cam.key], n)
            stats[cam.key] = histogram_stats(hist, n)
            cam.hist += hist
            if cam.stream is not None:
                episode.update({f"videos/{cam.key}/chunk_index": 0, f"videos/{cam.key}/file_index": 0,
                                f"videos/{cam.key}/from_timestamp": start / self.fps,
                                f"videos/{cam.key}/to_timestamp": (start + n) / self.fps})
        self.rows["observation.state"] += list(np.asarray(state, np.float32))
        if self.action:
            self.rows["action"] += list(np.asarray(action, np.float32))
        self.rows["timestamp"] += (np.arange(n) / self.fps).astype(np.float32).tolist()
        self.rows["frame_index"] += range(n)
        self.rows["episode_index"] += [k] * n
        self.rows["index"] += range(start, start + n)
        self.rows["task_index"] += [self.tasks.setdefault(task, len(self.tasks))] * n
        stats.update({key: numeric_stats(np.asarray(self.rows[key][start:], np.float64)) for key in self._numeric()})
        episode.update({f"stats/{key}/{name}": value for key, s in stats.items() for name, value in s.items()})
        episode.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        self.episodes.append(episode)
        return n

    def _add_images(self, cam: _Camera, images: Iterable[np.ndarray], n: int) -> np.ndarray:
        """Encode (or keep as PNG) one camera's images of an episode; returns their pixel histogram."""
        hist, count = np.zeros((3, 256), np.int64), 0
        for image in images:
            image = np.ascontiguousarray(image, np.uint8)
            if not cam.height:
                self._open(cam, image.shape)
            if image.shape != (cam.height, cam.width, 3):
                raise ArmError(f"{cam.key}: an image of shape {image.shape} where the feature is "
                               f"{(cam.height, cam.width, 3)}")
            hist += np.stack([np.bincount(image[..., c].ravel(), minlength=256) for c in range(3)])
            if cam.stream is None:
                cam.pngs.append(encode_png(image))
            else:
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts = cam.frames
                cam.container.mux(cam.stream.encode(frame))
            cam.frames += 1
            count += 1
        if count != n:
            raise ArmError(f"{cam.key}: {count} images for an episode of {n} frames")
        return hist

    def _open(self, cam: _Camera, shape: tuple[int, ...]) -> None:
        """Fix a camera's size from its first image and, with video, open its file."""
        cam.height, cam.width = shape[:2]
        if self.video == "none":
            return
        if cam.height % 2 or cam.width % 2:
            raise ArmError(f"{cam.key}: {self.video} video (yuv420p) needs an even width and height, got "
                           f"{cam.width}x{cam.height}: choose another --size or --video none")
        path = self.root / VIDEO_PATH.format(video_key=cam.key, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        encoder, _, options = CODECS[self.video]
        cam.container = av.open(str(path), "w")
        cam.stream = cam.container.add_stream(encoder, rate=self.fps, options=options)
        cam.stream.width, cam.stream.height, cam.stream.pix_fmt = cam.width, cam.height, "yuv420p"

    def _numeric(self) -> list[str]:
        return ["observation.state", *(["action"] if self.action else []), "timestamp", *INDEX_COLUMNS]

    def finish(self) -> None:
        """Flush the videos and write the data, episodes, tasks, stats and info."""
        for cam in self.cameras:
            if cam.stream is not None:
                cam.container.mux(cam.stream.encode())
                cam.container.close()
        self._write_data()
        self._write_parquet(self.root / EPISODES_FILE, pa.Table.from_pylist(self.episodes))
        self._write_tasks()
        stats = {key: numeric_stats(np.asarray(self.rows[key], np.float64)) for key in self._numeric()}
        stats.update({cam.key: histogram_stats(cam.hist, len(self.rows["index"])) for cam in self.cameras})
        (self.root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
        (self.root / "meta" / "info.json").write_text(json.dumps(self.info(), indent=4))

    def _write_data(self) -> None:
        width = len(self.names)
        columns: dict[str, pa.Array] = {}
        for key in ("observation.state", *(["action"] if self.action else [])):
            flat = pa.array(np.concatenate(self.rows[key]).astype(np.float32) if self.rows[key] else [], pa.float32())
            columns[key] = pa.FixedSizeListArray.from_arrays(flat, width)
        for cam in self.cameras:
            if cam.stream is None:
                columns[cam.key] = pa.array([{"bytes": b, "path": None} for b in cam.pngs],
                                            pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        columns["timestamp"] = pa.array(self.rows["timestamp"], pa.float32())
        for key in INDEX_COLUMNS:
            columns[key] = pa.array(self.rows[key], pa.int64())
        hf = {"info": {"features": {key: _hf_feature(key, width, self.cameras) for key in columns}}}
        table = pa.table(columns).replace_schema_metadata({"huggingface": json.dumps(hf)})
        self._write_parquet(self.root / DATA_PATH.format(chunk_index=0, file_index=0), table)

    def _write_tasks(self) -> None:
        """tasks.parquet as pandas writes a frame indexed by task, which is how LeRobot's `load_tasks`
        (pd.read_parquet) gets its task -> task_index lookup."""
        pandas = {"index_columns": ["task"],
                  "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                      "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                  "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                               "numpy_type": "int64", "metadata": None},
                              {"name": "task", "field_name": "task", "pandas_type": "unicode",
                               "numpy_type": "object", "metadata": None}],
                  "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
                  "pandas_version": "2.3.3"}
        table = pa.table({"task_index": pa.array(list(self.tasks.values()), pa.int64()),
                          "task": pa.array(list(self.tasks), pa.string())})
        self._write_parquet(self.root / "meta" / "tasks.parquet",
                            table.replace_schema_metadata({"pandas": json.dumps(pandas)}))

    @staticmethod
    def _write_parquet(path: Path, table: pa.Table) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    def info(self) -> dict:
        """meta/info.json: LeRobot's keys, in its order."""
        vector = {"dtype": "float32", "shape": [len(self.names)], "names": self.names}
        features: dict[str, dict] = {"observation.state": vector, **({"action": vector} if self.action else {})}
        for cam in self.cameras:
            features[cam.key] = {"dtype": "image" if cam.stream is None else "video",
                                 "shape": [cam.height, cam.width, 3], "names": ["height", "width", "channels"]}
            if cam.stream is not None:
                _, codec, options = CODECS[self.video]
                features[cam.key]["info"] = {
                    "video.height": cam.height, "video.width": cam.width, "video.codec": codec,
                    "video.pix_fmt": "yuv420p", "video.fps": self.fps, "video.channels": 3, "has_audio": False,
                    "video.g": int(options["g"]), "video.crf": int(options["crf"]), "video.is_depth_map": False}
        features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        features.update({key: {"dtype": "int64", "shape": [1], "names": None} for key in INDEX_COLUMNS})
        n = len(self.episodes)
        return {"codebase_version": CODEBASE_VERSION, "fps": self.fps, "features": features, "total_episodes": n,
                "total_frames": len(self.rows["index"]), "total_tasks": len(self.tasks), "chunks_size": 1000,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.video != "none" else None, "robot_type": self.robot_type,
                "splits": {"train": f"0:{n}"}}


def _hf_feature(key: str, width: int, cameras: Sequence[_Camera]) -> dict:
    """The `datasets` feature of a data column (the parquet's huggingface metadata)."""
    if key in ("observation.state", "action"):
        return {"feature": {"dtype": "float32", "_type": "Value"}, "length": width, "_type": "List"}
    if any(c.key == key for c in cameras):
        return {"_type": "Image"}
    return {"dtype": "float32" if key == "timestamp" else "int64", "_type": "Value"}


def numeric_stats(values: np.ndarray) -> dict[str, list]:
    """A feature's statistics over frames (axis 0), as lists: LeRobot's keys."""
    values = values.reshape(len(values), -1)
    out = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0)}
    out = {k: v.tolist() for k, v in out.items()}
    out["count"] = [len(values)]
    out.update({f"q{round(q * 100):02d}": np.quantile(values, q, axis=0).tolist() for q in QUANTILES})
    return out


def histogram_stats(hist: np.ndarray, frames: int) -> dict[str, list]:
    """An image feature's per-channel statistics in [0, 1] from (3, 256) pixel counts, shaped (3, 1, 1)
    as LeRobot stores them; `count` is the number of frames."""
    levels = np.arange(256) / 255.0
    total = hist.sum(1)
    mean = (hist * levels).sum(1) / total
    std = np.sqrt(np.maximum((hist * levels ** 2).sum(1) / total - mean ** 2, 0))
    cdf = np.cumsum(hist, 1) / total[:, None]
    out = {"min": levels[(hist > 0).argmax(1)], "max": levels[255 - (hist[:, ::-1] > 0).argmax(1)], "mean": mean,
           "std": std}
    out.update({f"q{round(q * 100):02d}": levels[(cdf >= q).argmax(1)] for q in QUANTILES})
    shaped = {k: v.reshape(3, 1, 1).tolist() for k, v in out.items()}
    shaped["count"] = [frames]
    order = ("min", "max", "mean", "std", "count", *(f"q{round(q * 100):02d}" for q in QUANTILES))
    return {k: shaped[k] for k in order}

"""The two disk caches: an episode's decoded 1 Hz steps (frames at the encoder's size, 14-D state),
and their features per encoder.

Decoding JPEGs dominates annotation time; the steps cache makes re-annotating a bag with a new head
or retraining on the same bags cheap. Its key covers the bag's files (size, mtime), the preset and
every sampling parameter, so a changed input is never served stale. The features cache is keyed by
the steps' key and the encoder's id (its weights, backend and precision): a new head on the same
encoder reuses the features.
"""
from __future__ import annotations

import hashlib
import json
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path, clean_stale_temps
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import Sampling, Tick
from arm_ros.io.discover import bag_fingerprint
from arm_ros.io.episodes import open_episode
from arm_ros.io.lerobot_dataset import DatasetEpisodeReader, episode_ref
from arm_ros.io.reader import EpisodeReader
from arm_ros.pipeline.encoding import StepEncoder, encode

STREAM_CHUNK = 8  # steps the decode thread hands the encoder at a time (24 frames of 3 cameras)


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
    """A bag's key covers the preset's topics, a dataset episode's its `lerobot:` section: what it is read by."""
    used = preset.lerobot if episode_ref(bag) is not None else preset
    mapping = {k: v for k, v in asdict(used).items() if k != "lerobot"} if used is not None else None
    blob = json.dumps([*bag_fingerprint(bag), mapping, params], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def steps_key(bag: str | Path, preset: Preset, image_size: tuple[int, int], sampling: Sampling) -> str:
    """The cache key of a bag's steps (EpisodeSteps.key), known before anything is decoded."""
    # v: the reader's version; bumped when it reads the same files differently (v3: split recordings as
    # one; v4: JPEGs decoded at a reduced DCT scale)
    params = {"image_size": list(image_size), **asdict(sampling), "v": 4}
    return _cache_key(Path(bag), preset, params)


def read_steps(bag: str | Path, preset: Preset, image_size: tuple[int, int], sampling: Sampling = Sampling(), *,
               cache_dir: str | Path | None = None, on_chunk: Callable[[np.ndarray], None] | None = None,
               chunk: int = 64) -> EpisodeSteps:
    """The bag's steps. With `on_chunk`, the images of each `chunk` consecutive steps are handed to it
    (on this thread) as soon as they are decoded, while a decode thread reads and decodes the next
    ones: an encoder given as `on_chunk` overlaps the decoding. Cached steps are handed over too."""
    bag = Path(bag)
    key = steps_key(bag, preset, image_size, sampling)
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{bag.name}-{key}.npz"
        if cache.is_file():
            with np.load(cache, allow_pickle=False) as z:
                steps = EpisodeSteps(str(z["name"]), z["tick_ns"], z["valid"], z["images"], z["state"],
                                     z["newest_ns"], z["frame_ns"], list(z["warnings"]), key)
            for k in range(0, len(steps), chunk) if on_chunk else ():
                on_chunk(steps.images[k:k + chunk])
            return steps
    w, h = image_size
    with open_episode(bag, preset, sampling, image_size=(w, h)) as reader:
        ticks, images, state = _collect(reader, len(CAMERAS), (h, w), on_chunk, chunk)
        frame_ns = reader.stream_stamps_ns(preset.state[0].topic)
        warnings = list(reader.warnings)
        name = reader.name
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


def clean_cache(cache_dir: str | Path | None) -> None:
    """Remove what killed writers left in the cache (core.atomic.clean_stale_temps): called on start by
    the commands that fill it, so an interrupted run leaves no temporary behind for good."""
    if cache_dir is not None:
        clean_stale_temps(cache_dir, Path(cache_dir) / "features")


def _features_path(key: str, encoder_id: str, cache_dir: str | Path | None) -> Path | None:
    return None if cache_dir is None or not key else Path(cache_dir) / "features" / f"{key}-{encoder_id}.npy"


def cached_features(key: str, encoder_id: str, cache_dir: str | Path | None) -> np.ndarray | None:
    """The features of the steps with cache key `key` by the encoder `encoder_id`, None if not cached."""
    path = _features_path(key, encoder_id, cache_dir)
    return np.load(path) if path is not None and path.is_file() else None


def store_features(feats: np.ndarray, key: str, encoder_id: str, cache_dir: str | Path | None) -> None:
    path = _features_path(key, encoder_id, cache_dir)
    if path is not None:
        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.save(f, feats)


def encode_cached(encoder: StepEncoder, images: np.ndarray, key: str, cache_dir: str | Path | None) -> np.ndarray:
    """The features of `images` (the steps with cache key `key`), memoised on disk per (key, encoder):
    re-annotating the same bags with a new head (same encoder) reuses the features."""
    feats = cached_features(key, encoder.id, cache_dir)
    if feats is None:
        feats = encode(encoder, images)
        store_features(feats, key, encoder.id, cache_dir)
    return feats


def read_encoded(bag: str | Path, preset: Preset, encoder: StepEncoder, sampling: Sampling, *,
                 cache_dir: str | Path | None = None) -> tuple[EpisodeSteps, np.ndarray]:
    """read_steps + encode_cached in one pass: unless the features are cached, the encoder encodes
    each chunk of steps as soon as it is decoded while the decode thread works on the next, so
    decoding hides behind the encoder instead of adding to it. Chunks are small, so the encoder
    starts early (but a torch.compile'd encoder, which pads every batch, gets full batches)."""
    key = steps_key(bag, preset, encoder.image_size, sampling)
    cached = cached_features(key, encoder.id, cache_dir)
    encoding = encoder.encoding()
    steps = read_steps(bag, preset, encoder.image_size, sampling, cache_dir=cache_dir,
                       chunk=encoder.batch_steps or STREAM_CHUNK, on_chunk=None if cached is not None else encoding.add)
    if cached is not None:
        return steps, cached
    feats = encoding.features()
    store_features(feats, key, encoder.id, cache_dir)
    return steps, feats


def _collect(reader: EpisodeReader | DatasetEpisodeReader, cameras: int, hw: tuple[int, int], on_chunk: Callable[[np.ndarray], None] | None,
             chunk: int) -> tuple[list[Tick], np.ndarray, np.ndarray]:
    """The reader's ticks with their images (N, cameras, H, W, 3) and states (N, 14), zeros where invalid;
    each full chunk of images (and the last, partial one) goes to `on_chunk` as soon as it is complete."""
    n = len(reader.tick_times())
    images = np.zeros((n, cameras, *hw, 3), np.uint8)
    state = np.zeros((n, 14), np.float32)
    ticks: list[Tick] = []
    for i, tick in enumerate(_decoded_ahead(reader.ticks()) if on_chunk else reader.ticks()):
        ticks.append(tick)
        if tick.valid:
            images[i] = np.stack([tick.images[c] for c in CAMERAS])
            state[i] = tick.state
        if on_chunk and (i + 1) % chunk == 0:
            on_chunk(images[i + 1 - chunk:i + 1])
    n = len(ticks)  # fewer than planned when a damaged tail ends the episode
    if on_chunk and n % chunk:
        on_chunk(images[n - n % chunk:n])
    return ticks, images[:n], state[:n]


_DONE = object()


def _decoded_ahead(ticks: Iterator[Tick], depth: int = 128) -> Iterator[Tick]:
    """`ticks`, produced by a decode thread that runs up to `depth` ticks ahead of the consumer; an
    error in the thread is raised here, and a consumer that stops early stops the thread."""
    out: queue.Queue = queue.Queue(depth)
    stop = threading.Event()

    def put(item: object) -> bool:
        """Queue `item` unless the consumer has gone; False once it has."""
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def produce() -> None:
        try:
            if all(put(tick) for tick in ticks):
                put(_DONE)
        except Exception as exc:  # handed to the consumer, which raises it
            put(exc)

    thread = threading.Thread(target=produce, name="arm-decode", daemon=True)
    thread.start()
    try:
        while (item := out.get()) is not _DONE:
            if isinstance(item, Exception):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()

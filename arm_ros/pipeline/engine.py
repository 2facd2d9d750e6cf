"""The one inference engine, shared by the live node and the offline annotator.

Step features are computed once per tick (`encode`); the aggregator then runs either
- MIMO (offline, paper Sec. 3.3): windows of `window` ticks overlapping by one tick, so every
  interval is predicted exactly once, batched across episodes in one forward pass; a short tail
  window is padded by repeating its last frame and the padded predictions are dropped; or
- causal (`CausalSession`, the live node's path): at each tick the window of the last <= `window`
  valid steps, keeping the outputs of its newest frame.

One gap rule for both: a gap (invalid or skipped ticks) ends a window. The first valid tick after
it starts a new window and no interval spans the gap, so the two paths agree exactly on the
first window after a gap, and ArmReward's `window_stamps` list only the window's own ticks.
"""
from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.model.checkpoint import ARM_KIND, frozen_encoder_digest, load_checkpoint, model_id
from arm_ros.model.network import ArmModel
from arm_ros.model.openvino import TowerRun
from arm_ros.pipeline.backends import Calibration, OpenVinoEncoder, load_openvino, resolve_precision

ENCODE_BATCH = 64


class StepEncoding:
    """Features of consecutive chunks of steps: `add` hands one over, `features` gathers them all in order.

    Torch encodes a chunk as it is added. OpenVINO's tower queues it on its streams and `add` returns,
    so a caller that reads the next chunk meanwhile (pipeline.cache.read_encoded) overlaps the two,
    and the streams never wait for each other between chunks.
    """

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.run = TowerRun(engine.ov_encoder.tower) if engine.ov_encoder else None
        self.parts: list[np.ndarray] = []  # torch's features, chunk by chunk

    def add(self, images: np.ndarray) -> None:
        for k in range(0, len(images), ENCODE_BATCH):
            chunk = np.ascontiguousarray(images[k:k + ENCODE_BATCH])
            if self.run:
                self.run.add(chunk)
            else:
                self.parts.append(self.engine._encode_torch(chunk))

    def features(self) -> np.ndarray:
        """float32 (steps, feature_dim), once every chunk is encoded."""
        if self.run and self.run.steps:
            return self.run.result()
        return np.concatenate(self.parts) if self.parts else np.zeros((0, self.engine.model.encoder.feature_dim),
                                                                      np.float32)


class Engine:
    checkpoint_kind = ARM_KIND  # the kind of checkpoint this engine runs (checkpoint.check_kind)
    ov_encoder: OpenVinoEncoder | None = None  # the openvino backend, once its tower passed the gate
    amp: torch.dtype | None = None  # torch's reduced precision (bf16, fp16); None: fp32

    def __init__(self, model_path: str | Path, *, device: str = "cpu", threads: int | None = None,
                 precision: str = "fp32", clip_path: str | None = None, expect: dict | None = None,
                 compile: bool = False, task: str | None = None, encoder_backend: str = "torch",
                 calibration: Calibration | None = None) -> None:
        """`precision`: fp32, bf16, fp16 (CUDA), int8 (openvino) or auto; `encoder_backend`: torch or
        openvino (a CLIP encoder's tower; int8 is calibrated on `calibration`'s frames when no
        calibrated graph is cached). See pipeline.backends for auto, the gate and the fallbacks."""
        self.device = torch.device(device)
        precision, note = resolve_precision(precision, encoder_backend, self.device.type)
        if compile and encoder_backend != "torch":
            raise ArmError("compile is for the torch backend (OpenVINO compiles its graph itself)")
        if threads:
            torch.set_num_threads(threads)
        self.model: ArmModel = load_checkpoint(model_path, expect=expect, clip_path=clip_path,
                                               kind=self.checkpoint_kind).to(self.device)
        self.cfg = self.model.cfg
        self.model_path = str(model_path)  # recorded in outputs (sarm_progress.parquet's reward_model_path)
        self.model_id = model_id(model_path, self.model)  # covers CLIP's weights too (not in the checkpoint)
        if task and task not in self.cfg.tasks:
            raise ArmError(f"{model_path}: task {task!r} is not one of the checkpoint's tasks {list(self.cfg.tasks)}")
        self.task_index = self.cfg.tasks.index(task) if task else 0
        self.backend_notes = [note] if note else []  # what auto picked, what the gate refused
        if encoder_backend == "openvino":
            precision = self._load_openvino(model_path, precision, calibration, threads)
        self.precision = precision
        self.amp = None if self.ov_encoder else {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
        self.encoder_id = self._encoder_id(self.ov_encoder.id if self.ov_encoder else precision)
        self.model_id += self.backend_suffix
        if self.ov_encoder:
            self.model.encoder.clip = None  # the torch CLIP is not used again: frees its memory (~600 MB for ViT-B/32)
        elif self.amp is not None and not self.model.encoder.trainable:
            self.model.encoder.to(self.amp)  # a frozen encoder runs fastest cast, not autocast
        # torch.compile specialises on shapes: batches are padded to ENCODE_BATCH so it compiles for
        # that shape and for single steps only
        self.compiled = compile
        if compile:
            import torch._inductor.config as inductor

            inductor.freezing = True  # constant weights: lets inductor pre-pack them for oneDNN (inference only)
        self._encode = torch.compile(self.model.encode_steps, dynamic=False) if compile else self.model.encode_steps

    def _load_openvino(self, model_path: str | Path, precision: str, calibration: Calibration | None,
                       threads: int | None) -> str:
        """Run CLIP's tower on OpenVINO at the best precision from `precision` down that passes the
        equivalence gate; returns the precision in use (fp32 on torch, the reference, if none passed)."""
        self.ov_encoder, notes = load_openvino(self, model_path, precision, calibration=calibration, threads=threads)
        self.backend_notes += notes
        return self.ov_encoder.precision if self.ov_encoder else "fp32"

    @property
    def backend_suffix(self) -> str:
        """What model_id records about how features were computed; empty for the torch fp32 CPU reference."""
        backend = "openvino" if self.ov_encoder else "torch"
        if backend == "torch" and self.precision == "fp32" and self.device.type == "cpu":
            return ""
        return f"+{backend}-{self.precision}" + ("" if self.device.type == "cpu" else f"-{self.device.type}")

    def _encoder_id(self, precision: str) -> str:
        """What step features depend on: the encoder's weights (or CLIP's path) and the precision."""
        h = hashlib.sha256(precision.encode())
        if self.model.encoder.trainable:
            for name, tensor in sorted(self.model.encoder.state_dict().items()):
                h.update(name.encode())
                h.update(tensor.detach().cpu().numpy().tobytes())
        else:  # CLIP's own weights, not its path: swapped weights must not be served stale features
            h.update(frozen_encoder_digest(self.model).encode())
        return h.hexdigest()[:12]

    def encode_cached(self, images: np.ndarray, key: str, cache_dir: str | Path | None) -> np.ndarray:
        """encode(), memoised on disk per (steps key, encoder): re-annotating the same bags with a
        new head (same encoder) reuses the features."""
        feats = self.cached_features(key, cache_dir)
        if feats is None:
            feats = self.encode(images)
            self.store_features(feats, key, cache_dir)
        return feats

    def _features_path(self, key: str, cache_dir: str | Path | None) -> Path | None:
        return None if cache_dir is None or not key else Path(cache_dir) / "features" / f"{key}-{self.encoder_id}.npy"

    def cached_features(self, key: str, cache_dir: str | Path | None) -> np.ndarray | None:
        """The features of the steps with cache key `key` from the disk cache, None if not there."""
        path = self._features_path(key, cache_dir)
        return np.load(path) if path is not None and path.is_file() else None

    def store_features(self, feats: np.ndarray, key: str, cache_dir: str | Path | None) -> None:
        path = self._features_path(key, cache_dir)
        if path is not None:
            with atomic_path(path) as tmp, tmp.open("wb") as f:
                np.save(f, feats)

    def encode(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, cameras, H, W, 3) at cfg.image_size -> float32 (N, feature_dim); all cameras of a
        chunk of steps go through the encoder as one batch."""
        encoding = self.encoding()
        encoding.add(images)
        return encoding.features()

    def encoding(self) -> StepEncoding:
        """An encoding of steps handed over chunk by chunk (see StepEncoding)."""
        return StepEncoding(self)

    @torch.no_grad()
    def _encode_torch(self, chunk: np.ndarray) -> np.ndarray:
        n = len(chunk)
        if self.compiled and 1 < n < ENCODE_BATCH:  # one step (the live node) has a shape of its own
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], ENCODE_BATCH - n, axis=0)])
        x = torch.from_numpy(chunk).to(self.device)
        with torch.autocast(self.device.type, dtype=self.amp or torch.bfloat16, enabled=self.amp is not None):
            return self._encode(x).float().cpu()[:n].numpy()

    @torch.no_grad()
    def forward(self, feats: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, T, D), (B, T, 14) -> interval probabilities (B, T-1, 3), completion probabilities (B, T)."""
        f = torch.from_numpy(np.ascontiguousarray(feats, dtype=np.float32)).to(self.device)
        s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)).to(self.device)
        with torch.autocast(self.device.type, dtype=self.amp or torch.bfloat16, enabled=self.amp is not None):
            task = torch.full((len(f),), self.task_index, dtype=torch.long, device=self.device)
            interval, completion = self.model(f, s, task)
        return (torch.softmax(interval.float(), -1).cpu().numpy(), torch.sigmoid(completion.float()).cpu().numpy())

    def mimo(self, episodes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
             ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Offline MIMO over many episodes at once.

        Each episode is (features (N, D), states (N, 14), valid (N,)); returns per episode interval
        probabilities (N-1, 3) and completion (N,), NaN where a tick or interval touches an invalid tick.
        """
        w = self.cfg.window
        windows, owners = [], []  # owners: (episode, first tick, real length)
        for e, (feats, states, valid) in enumerate(episodes):
            for s, n in mimo_windows(valid, w):
                idx = np.r_[np.arange(s, s + n), np.full(w - n, s + n - 1)]  # pad: repeat the last frame
                windows.append((feats[idx], states[idx]))
                owners.append((e, s, n))
        results = [(np.full((len(v) - 1, 3), np.nan, np.float32), np.full(len(v), np.nan, np.float32))
                   for _, _, v in episodes]
        for k in range(0, len(windows), 256):
            chunk = windows[k:k + 256]
            probs, comp = self.forward(np.stack([c[0] for c in chunk]), np.stack([c[1] for c in chunk]))
            for (e, s, n), p, c in zip(owners[k:k + 256], probs, comp):
                results[e][0][s:s + n - 1] = p[:n - 1]
                first = 0 if np.isnan(results[e][1][s]) else 1  # a shared first frame keeps the longer context
                results[e][1][s + first:s + n] = c[first:n]
        return results

    def session(self) -> CausalSession:
        return CausalSession(self)


class CausalSession:
    """Sliding causal window for online use; `push` one valid step per tick."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.steps: deque[tuple[np.ndarray, np.ndarray, int, int]] = deque(maxlen=engine.cfg.window)

    def reset(self) -> None:
        self.steps.clear()

    def push(self, feature: np.ndarray, state: np.ndarray, stamp_ns: int, tick: int | None = None
             ) -> tuple[np.ndarray | None, float]:
        """Add the step of tick index `tick` (default: the tick after the previous step); return the newest
        interval's probabilities (None on a window's first step) and completion. A step that does not
        follow the previous one (a gap) starts a new window: no interval spans a gap."""
        if tick is None:
            tick = self.steps[-1][3] + 1 if self.steps else 0
        elif self.steps and tick != self.steps[-1][3] + 1:
            self.steps.clear()
        self.steps.append((feature, state, stamp_ns, tick))
        feats = np.stack([s[0] for s in self.steps])[None]
        states = np.stack([s[1] for s in self.steps])[None]
        probs, comp = self.engine.forward(feats, states)
        return (probs[0, -1] if len(self.steps) > 1 else None), float(comp[0, -1])

    @property
    def window_stamps_ns(self) -> list[int]:
        return [s[2] for s in self.steps]

    @property
    def window_start(self) -> int:
        """Tick index of the window's first step (the newest step's own on a window's first step)."""
        return self.steps[0][3]


def mimo_windows(valid: np.ndarray, window: int) -> list[tuple[int, int]]:
    """(first tick, length) of each MIMO window: within each run of consecutive valid ticks, windows of
    `window` ticks overlapping by one (a lone valid tick is a window of one); a gap ends a run."""
    return [(s, min(window, stop - s)) for start, stop in _valid_runs(valid)
            for s in range(start, stop - 1 if stop - start > 1 else stop, window - 1)]


def window_starts(valid: np.ndarray, window: int) -> np.ndarray:
    """Per tick, the first tick of the MIMO window that produced its outputs (the interval ending at it,
    and its completion): the earlier of two windows sharing a frame; an invalid tick's own index."""
    starts = np.arange(len(valid), dtype=np.int64)
    for s, n in reversed(mimo_windows(valid, window)):  # reversed: the earlier window wins a shared frame
        starts[s:s + n] = s
    return starts


def _valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of consecutive valid ticks."""
    runs, start = [], None
    for i, v in enumerate(list(valid) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            runs.append((start, i))
            start = None
    return runs

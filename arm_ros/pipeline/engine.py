"""The one inference engine, shared by the live node and the offline annotator.

Step features are computed once per tick (`encode`); the aggregator then runs either
- MIMO (offline, paper Sec. 3.3): windows of `window` ticks overlapping by one tick, so every
  interval is predicted exactly once, batched across episodes in one forward pass; a short tail
  window is padded by repeating its last frame and the padded predictions are dropped; or
- causal (`CausalSession`, the live node's path): at each tick the window of the last <= `window`
  valid steps, keeping the outputs of its newest frame.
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
from arm_ros.model.checkpoint import load_checkpoint, model_id
from arm_ros.model.network import ArmModel

PRECISIONS = ("fp32", "bf16")
ENCODE_BATCH = 64


class Engine:
    def __init__(self, model_path: str | Path, *, device: str = "cpu", threads: int | None = None,
                 precision: str = "fp32", clip_path: str | None = None, expect: dict | None = None,
                 compile: bool = False, task: str | None = None) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if threads:
            torch.set_num_threads(threads)
        self.device = torch.device(device)
        self.model: ArmModel = load_checkpoint(model_path, expect=expect, clip_path=clip_path).to(self.device)
        self.cfg = self.model.cfg
        self.model_id = model_id(model_path)
        self.bf16 = precision == "bf16"
        self.encoder_id = self._encoder_id(precision)
        if task and task not in self.cfg.tasks:
            raise ArmError(f"{model_path}: task {task!r} is not one of the checkpoint's tasks {list(self.cfg.tasks)}")
        self.task_index = self.cfg.tasks.index(task) if task else 0
        if self.bf16 and not self.model.encoder.trainable:
            self.model.encoder.to(torch.bfloat16)  # a frozen encoder runs fastest cast, not autocast
        # torch.compile specialises on shapes: batches are padded to ENCODE_BATCH so it compiles for
        # that shape and for single steps only
        self.compiled = compile
        if compile:
            import torch._inductor.config as inductor

            inductor.freezing = True  # constant weights: lets inductor pre-pack them for oneDNN (inference only)
        self._encode = torch.compile(self.model.encode_steps, dynamic=False) if compile else self.model.encode_steps

    def _encoder_id(self, precision: str) -> str:
        """What step features depend on: the encoder's weights (or CLIP's path) and the precision."""
        h = hashlib.sha256(precision.encode())
        if self.model.encoder.trainable:
            for name, tensor in sorted(self.model.encoder.state_dict().items()):
                h.update(name.encode())
                h.update(tensor.detach().cpu().numpy().tobytes())
        else:
            h.update(str(Path(self.cfg.clip_path).resolve()).encode())
        return h.hexdigest()[:12]

    def encode_cached(self, images: np.ndarray, key: str, cache_dir: str | Path | None) -> np.ndarray:
        """encode(), memoised on disk per (steps key, encoder): re-annotating the same bags with a
        new head (same encoder) reuses the features."""
        if cache_dir is None or not key:
            return self.encode(images)
        path = Path(cache_dir) / "features" / f"{key}-{self.encoder_id}.npy"
        if path.is_file():
            return np.load(path)
        feats = self.encode(images)
        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.save(f, feats)
        return feats

    @torch.no_grad()
    def encode(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, cameras, H, W, 3) at cfg.image_size -> float32 (N, feature_dim)."""
        out = []
        for k in range(0, len(images), ENCODE_BATCH):
            chunk = np.ascontiguousarray(images[k:k + ENCODE_BATCH])
            n = len(chunk)
            if self.compiled and 1 < n < ENCODE_BATCH:  # one step (the live node) has a shape of its own
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], ENCODE_BATCH - n, axis=0)])
            x = torch.from_numpy(chunk).to(self.device)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                out.append(self._encode(x).float().cpu()[:n])
        return torch.cat(out).numpy() if out else np.zeros((0, self.model.encoder.feature_dim), np.float32)

    @torch.no_grad()
    def forward(self, feats: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, T, D), (B, T, 14) -> interval probabilities (B, T-1, 3), completion probabilities (B, T)."""
        f = torch.from_numpy(np.ascontiguousarray(feats, dtype=np.float32)).to(self.device)
        s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)).to(self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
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
            for start, stop in _valid_runs(valid):
                for s in range(start, stop - 1 if stop - start > 1 else stop, w - 1):
                    n = min(w, stop - s)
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
        self.steps: deque[tuple[np.ndarray, np.ndarray, int]] = deque(maxlen=engine.cfg.window)

    def reset(self) -> None:
        self.steps.clear()

    def push(self, feature: np.ndarray, state: np.ndarray, stamp_ns: int) -> tuple[np.ndarray | None, float]:
        """Add a step; return the newest interval's probabilities (None on the first step) and completion."""
        self.steps.append((feature, state, stamp_ns))
        feats = np.stack([s[0] for s in self.steps])[None]
        states = np.stack([s[1] for s in self.steps])[None]
        probs, comp = self.engine.forward(feats, states)
        return (probs[0, -1] if len(self.steps) > 1 else None), float(comp[0, -1])

    @property
    def window_stamps_ns(self) -> list[int]:
        return [s[2] for s in self.steps]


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

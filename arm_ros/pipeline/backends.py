"""Encoder backends: which code and precision encode the frames, and the proof that it is exact enough.

- `torch`: the reference (fp32) and the training path; bf16 on CPU, fp16 or bf16 on CUDA.
- `openvino`: the frozen CLIP vision tower on OpenVINO (arm_ros.model.openvino) in fp32, bf16 or
  int8, on the CPU.

`auto` reads the CPU's flags (/proc/cpuinfo): on openvino bf16 where AMX-BF16 is present, int8
where only VNNI is (avx512_vnni, avx_vnni), fp32 otherwise; on torch bf16 wherever the CPU
computes bf16 natively (amx_bf16, avx512_bf16), else fp32; on CUDA bf16 where the GPU has it, else
fp16. What it picked, and why, is logged and kept in `Engine.backend_notes`.

Equivalence gate (openvino): on load the backend encodes a fixed set of steps and compares them
with torch fp32. The lowest cosine over the frames must be >= 0.995, and the tri-state argmax of
the checkpoint's own aggregator may differ on at most 1 % of a reference window set; otherwise the
precision is refused with a message giving both figures and the next one is tried: int8 -> bf16
(only where the CPU has native bf16) -> fp32 -> torch fp32 (the reference itself, no gate).
The fixed set is the user's own frames wherever there are some: of the first 40 valid steps of
the bags being annotated, every fifth (8 steps, 24 frames), which an int8 calibration on those
bags leaves out; else (the live node) the steps the last calibration held out; else (no
calibration ever) 16 synthetic steps, seeded smooth colour fields. So a graph calibrated on
other frames (a capped lens: all black) is judged on the frames it will encode. The window set
is 256 windows of `window` steps drawn from the set with a fixed seed, with the steps' states.
Torch's fp32 features of a set are computed once and cached.

int8 is calibrated on the user's frames: the other 32 of those 40 steps, from the bags being
annotated when nothing is cached, or from `arm calibrate BAGS --model M` ahead of time.
"""
from __future__ import annotations

import hashlib
import itertools
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.core.presets import Preset
from arm_ros.core.sampling import Sampling
from arm_ros.model.config import ModelConfig
from arm_ros.model.openvino import OpenVinoTower, TowerCache, TowerRun, calibrate_int8, ensure_fp32_ir, ov_version

if TYPE_CHECKING:
    from arm_ros.pipeline.engine import Engine

log = logging.getLogger("arm_ros.backends")

BACKENDS = ("torch", "openvino")
PRECISIONS = ("fp32", "bf16", "fp16", "int8", "auto")
FLAGS = ("amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni")  # what the benchmarks print
NATIVE_BF16 = frozenset({"amx_bf16", "avx512_bf16"})
VNNI = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
GATE_MIN_COSINE = 0.995
GATE_MAX_ARGMAX = 0.01
GATE_WINDOWS = 256
SYNTHETIC_STEPS = 16
HELD_OUT_STEPS = 8
CALIBRATION_STEPS = 32
BLANK_STD = 2.0  # a step whose pixels vary less than this (of 255) shows nothing


@dataclass(frozen=True)
class UserSteps:
    """The user's own steps, for int8 calibration and the gate: images (N, cameras, H, W, 3) uint8,
    states (N, 14), and the bags they came from."""

    images: np.ndarray
    states: np.ndarray
    sources: list[str]

    @property
    def held_out(self) -> np.ndarray:
        """Every fifth step, up to 8: the gate's frames, kept out of the int8 calibration."""
        held = np.zeros(len(self.images), bool)
        held[4::5][:HELD_OUT_STEPS] = True
        return held


Calibration = Callable[[ModelConfig], UserSteps]  # reads the user's steps only when they are needed


def cpu_info(path: str | Path = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, flags) of the first CPU listed; ("unknown", no flags) where the file is missing."""
    name, flags = "unknown", frozenset()
    try:
        text = Path(path).read_text()
    except OSError:
        return name, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and name == "unknown":
            name = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = frozenset(value.split())
    return name, flags


def auto_precision(backend: str, device: str, flags: frozenset[str]) -> tuple[str, str]:
    """The fastest precision that is exact enough on this machine, and why (see the module docstring)."""
    if device == "cuda":
        return ("bf16", "the GPU has bf16") if torch.cuda.is_bf16_supported() else ("fp16", "the GPU lacks bf16")
    if backend == "openvino":
        if "amx_bf16" in flags:
            return "bf16", "the CPU has AMX-BF16"
        if flags & VNNI:
            return "int8", f"the CPU has {'/'.join(sorted(flags & VNNI))} and no AMX-BF16"
        return "fp32", "the CPU has neither AMX-BF16 nor VNNI"
    if flags & NATIVE_BF16:
        return "bf16", f"the CPU has {'/'.join(sorted(flags & NATIVE_BF16))}"
    return "fp32", "the CPU has no native bf16"


def resolve_precision(precision: str, backend: str, device: str) -> tuple[str, str]:
    """Check a backend/precision/device choice and turn `auto` into a precision; returns (precision, note)."""
    if backend not in BACKENDS:
        raise ArmError(f"encoder backend must be one of {BACKENDS}, got {backend!r}")
    if precision not in PRECISIONS:
        raise ArmError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if backend == "openvino" and device != "cpu":
        raise ArmError(f"the openvino backend runs on the CPU; for --device {device} use --encoder-backend torch")
    note = ""
    if precision == "auto":
        precision, why = auto_precision(backend, device, cpu_info()[1])
        note = f"precision auto -> {precision} on {backend} ({why})"
        log.info("%s", note)
    if precision == "int8" and backend != "openvino":
        raise ArmError("int8 runs on the openvino backend (--encoder-backend openvino)")
    if precision == "fp16" and device != "cuda":
        raise ArmError("fp16 is for --device cuda; on the CPU use bf16 or, on openvino, int8")
    return precision, note


def fallbacks(precision: str, flags: frozenset[str]) -> list[str]:
    """The precisions openvino tries, best first, ending with the torch fp32 reference."""
    order = ["int8", "bf16", "fp32"]
    chain = order[order.index(precision):]
    if precision == "int8" and not flags & NATIVE_BF16:
        chain.remove("bf16")  # emulated bf16 is slower than fp32
    return chain + ["torch"]


@dataclass(frozen=True)
class GateResult:
    precision: str
    cosine: float  # lowest over the frames
    argmax_diff: float  # fraction of reference intervals whose tri-state argmax differs from torch fp32
    frames: int
    intervals: int

    @property
    def passed(self) -> bool:
        return self.cosine >= GATE_MIN_COSINE and self.argmax_diff <= GATE_MAX_ARGMAX

    def __str__(self) -> str:
        return (f"lowest cosine vs torch fp32 {self.cosine:.4f} over {self.frames} frames "
                f"(needs >= {GATE_MIN_COSINE}), tri-state argmax differs on {100 * self.argmax_diff:.1f} % of "
                f"{self.intervals} reference intervals (allowed {100 * GATE_MAX_ARGMAX:g} %)")


def synthetic_steps(cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """The gate's fixed steps: seeded smooth colour fields (coarse random grids, bicubically enlarged)
    and states drawn around the checkpoint's state statistics."""
    rng = np.random.default_rng(0)
    w, h = cfg.image_size
    images = np.empty((SYNTHETIC_STEPS, len(cfg.cameras), h, w, 3), np.uint8)
    for idx in np.ndindex(*images.shape[:2]):
        gy, gx = rng.integers(2, 9, 2)
        grid = rng.integers(0, 256, (gy, gx, 3), dtype=np.uint8)
        images[idx] = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    mean, std = np.asarray(cfg.state_mean, np.float32), np.asarray(cfg.state_std, np.float32)
    return images, (mean + std * rng.standard_normal((SYNTHETIC_STEPS, len(mean)))).astype(np.float32)


def gate_steps(cache: TowerCache, cfg: ModelConfig, user: UserSteps | None) -> tuple[np.ndarray, np.ndarray]:
    """The gate's steps: the user's held-out ones, else those the last calibration kept, else synthetic."""
    if user is not None and user.held_out.any():
        return user.images[user.held_out], user.states[user.held_out]
    images, states = synthetic_steps(cfg)
    if cache.frames.is_file():
        with np.load(cache.frames, allow_pickle=False) as z:
            if z["images"].shape[1:] == images.shape[1:]:
                return z["images"], z["states"]
    return images, states


def reference_features(engine: Engine, cache: TowerCache, images: np.ndarray) -> np.ndarray:
    """Torch fp32 features of `images` (the engine's own encoder, still in fp32), cached per frame set."""
    path = cache.reference(hashlib.sha256(images.tobytes()).hexdigest()[:12])
    if path.is_file():
        return np.load(path)
    with torch.no_grad():
        feats = np.concatenate([engine.model.encode_steps(torch.from_numpy(images[k:k + 8])).float().numpy()
                                for k in range(0, len(images), 8)])
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.save(f, feats)
    return feats


def run_gate(engine: Engine, encode: Callable[[np.ndarray], np.ndarray], precision: str, images: np.ndarray,
             states: np.ndarray, reference: np.ndarray) -> GateResult:
    """Compare `encode` with the torch fp32 `reference` features on the gate's frames and windows."""
    feats = encode(images)
    n = images.shape[0] * images.shape[1]
    a, b = feats.reshape(n, -1), reference.reshape(n, -1)
    cosine = np.sum(a * b, 1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    idx = np.random.default_rng(0).integers(0, len(images), (GATE_WINDOWS, engine.cfg.window))
    ref_probs, _ = engine.forward(reference[idx], states[idx])
    new_probs, _ = engine.forward(feats[idx], states[idx])
    differs = ref_probs.argmax(-1) != new_probs.argmax(-1)
    return GateResult(precision, float(cosine.min()), float(differs.mean()), n, differs.size)


class OpenVinoEncoder:
    """Steps (N, cameras, H, W, 3) -> features (N, cameras * dim): all cameras of all steps in one request."""

    def __init__(self, tower: OpenVinoTower) -> None:
        self.tower, self.precision = tower, tower.precision
        self.gate: GateResult | None = None  # set once the tower has passed the equivalence gate
        info = tower.ir.parent / "info.json"  # an int8 graph's features depend on its calibration
        digest = hashlib.sha256(info.read_bytes() if info.is_file() else b"").hexdigest()[:8]
        self.id = f"openvino-{self.precision}-{ov_version()}-{digest}"

    def encode(self, images: np.ndarray) -> np.ndarray:
        run = TowerRun(self.tower)
        run.add(images)
        return run.result()


def _clip_cache(engine: Engine, checkpoint: Path) -> TowerCache:
    cfg = engine.cfg
    if cfg.encoder != "clip":
        raise ArmError(f"{checkpoint}: the openvino backend runs CLIP's frozen vision tower; this checkpoint's "
                       f"encoder is {cfg.encoder!r} (use --encoder-backend torch)")
    return TowerCache.for_checkpoint(checkpoint, cfg.clip_path, tuple(cfg.image_size))


def calibrate(engine: Engine, checkpoint: str | Path, user: UserSteps) -> Path:
    """Quantise the engine's CLIP tower on the user's steps (less the held-out ones, kept as the gate's
    frames for later loads) and cache it beside the checkpoint, replacing an earlier calibration."""
    cfg = engine.cfg
    cache = _clip_cache(engine, Path(checkpoint))
    _check_not_blank(user)
    held = user.held_out
    used = user.images[~held]
    ir = calibrate_int8(cache, engine.model.encoder, tuple(cfg.image_size), used.reshape(-1, *used.shape[2:]),
                        len(cfg.cameras), list(user.sources))
    if held.any():
        with atomic_path(cache.frames) as tmp, tmp.open("wb") as f:
            np.savez(f, images=user.images[held], states=np.asarray(user.states, np.float32)[held])
    else:
        cache.frames.unlink(missing_ok=True)
    return ir


def _check_not_blank(user: UserSteps) -> None:
    """Refuse to calibrate on frames without content (a capped lens, a camera sending black), which would
    set int8's activation ranges for nothing the camera will show."""
    spread = user.images.reshape(len(user.images), -1).std(axis=1)
    blank = int((spread < BLANK_STD).sum())
    if blank > len(spread) // 2:
        raise ArmError(f"{', '.join(user.sources)}: {blank} of {len(spread)} calibration steps are blank (pixel std "
                       f"< {BLANK_STD}/255: a covered or stalled camera?); calibrate on frames of the task")


def try_precision(engine: Engine, checkpoint: str | Path, precision: str, *, user: UserSteps | None = None,
                  threads: int | None = None) -> tuple[OpenVinoEncoder, GateResult]:
    """The tower at `precision` (exported, or calibrated on `user`, first if not cached) and its gate
    result. Raises ArmError for int8 when nothing is cached and there are no user steps."""
    checkpoint = Path(checkpoint)
    cache = _clip_cache(engine, checkpoint)
    if precision == "int8" and not cache.ir("int8").is_file():
        if user is None:
            raise ArmError(f"no int8 calibration cached in {cache.root} for this CLIP and OpenVINO "
                           f"{ov_version()} (run `arm calibrate BAGS --model {checkpoint}`)")
        calibrate(engine, checkpoint, user)
    ir = cache.ir("int8") if precision == "int8" else \
        ensure_fp32_ir(cache, engine.model.encoder, tuple(engine.cfg.image_size))
    encoder = OpenVinoEncoder(OpenVinoTower(ir, precision, cache.blobs, threads))
    images, states = gate_steps(cache, engine.cfg, user)
    return encoder, run_gate(engine, encoder.encode, precision, images, states,
                             reference_features(engine, cache, images))


def load_openvino(engine: Engine, checkpoint: str | Path, precision: str, *, calibration: Calibration | None = None,
                  threads: int | None = None) -> tuple[OpenVinoEncoder | None, list[str]]:
    """The first precision from `precision` down that passes the gate (None: none did, use torch fp32),
    and notes saying what was refused and why."""
    _clip_cache(engine, Path(checkpoint))  # a cnn checkpoint fails here, before any bag is read
    notes: list[str] = []
    try:
        user = calibration(engine.cfg) if calibration else None
    except ArmError as exc:  # no valid step in the bags: each bag's own error is reported when it is annotated
        notes.append(f"no frames of yours for calibration and the gate ({exc})")
        user = None
    chain = fallbacks(precision, cpu_info()[1])
    for p, after in itertools.pairwise(chain):
        next_label = "torch fp32" if after == "torch" else f"openvino {after}"
        try:
            encoder, result = try_precision(engine, checkpoint, p, user=user, threads=threads)
        except ArmError as exc:  # no calibration, blank frames, a graph OpenVINO cannot convert or compile
            notes.append(f"{exc}; using {next_label}")
            log.warning("%s", notes[-1])
            continue
        if result.passed:
            encoder.gate = result
            notes.append(f"openvino {p} passed the equivalence gate: {result}")
            log.info("%s", notes[-1])
            return encoder, notes
        notes.append(f"{checkpoint}: openvino {p} refused by the equivalence gate: {result}; using {next_label}")
        log.warning("%s", notes[-1])
    return None, notes


def calibration_steps(paths: Sequence[str | Path], preset: Preset, image_size: tuple[int, int], sampling: Sampling,
                      cache_dir: str | Path | None, n: int = CALIBRATION_STEPS + HELD_OUT_STEPS) -> UserSteps:
    """The first `n` valid steps of the bags under `paths`, in the order they are annotated (read
    through the decoded-step cache, so annotating them afterwards decodes nothing twice)."""
    from arm_ros.io.discover import find_bags
    from arm_ros.pipeline.cache import read_steps

    images: list[np.ndarray] = []
    states: list[np.ndarray] = []
    sources: list[str] = []
    for bag in find_bags(paths):
        try:
            steps = read_steps(bag, preset, image_size, sampling, cache_dir=cache_dir)
        except ArmError as exc:  # a bad bag is reported by whoever annotates it
            log.warning("calibration skips %s", exc)
            continue
        valid = np.flatnonzero(steps.valid)[:n - len(images)]
        if len(valid):
            images += list(steps.images[valid])
            states += list(steps.state[valid])
            sources.append(str(bag))
        if len(images) >= n:
            break
    if not images:
        raise ArmError(f"no valid steps to calibrate int8 on in {' '.join(map(str, paths))}")
    return UserSteps(np.stack(images), np.stack(states), sources)

"""Encoder backends: which code and precision encode the frames, and the proof that it is exact enough.

- `torch`: the reference (fp32) and the training path; bf16 on CPU, fp16 or bf16 on CUDA.
- `openvino`: the frozen CLIP vision tower on OpenVINO (arm_ros.model.openvino) in fp32, bf16 or
  int8, on the CPU.

`select_encoder` picks one for a model and its checkpoint, as a `StepEncoder` (`TorchEncoder` or
`OpenVinoEncoder`): what the Engine encodes with, and what its features depend on (`id`).

`auto` reads the CPU's flags (core.cpu): on openvino bf16 where AMX-BF16 is present, int8 where
VNNI is, and on AVX-512 without VNNI too (int8 still beats fp32 there, and its overflow-safe
calibration passes the gate), fp32 on AVX2 alone (where int8 runs slower than fp32; figures in
docs/benchmarks.md); on torch bf16 wherever
the CPU computes bf16 natively (amx_bf16, avx512_bf16), else fp32; on CUDA bf16 where the GPU has
it, else fp16. What it picked, and why, is logged and kept in the encoder's `notes`; so is a
warning where bf16 is asked for on a CPU that only emulates it.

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

import cv2
import numpy as np
import torch

from arm_ros.core.atomic import atomic_path
from arm_ros.core.cpu import NATIVE_BF16, VNNI, cpu_class, cpu_info
from arm_ros.core.errors import ArmError
from arm_ros.core.presets import Preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.model.checkpoint import frozen_encoder_digest
from arm_ros.model.config import ModelConfig
from arm_ros.model.network import ArmModel
from arm_ros.model.openvino import OpenVinoTower, TowerCache, TowerRun, calibrate_int8, ensure_fp32_ir, ov_version
from arm_ros.pipeline.cache import read_steps
from arm_ros.pipeline.encoding import BACKENDS, ENCODE_BATCH, PRECISIONS, StepEncoder, StepEncoding

log = logging.getLogger("arm_ros.backends")

GATE_MIN_COSINE = 0.995
GATE_MAX_ARGMAX = 0.01
GATE_WINDOWS = 256
SYNTHETIC_STEPS = 16
HELD_OUT_STEPS = 8
CALIBRATION_STEPS = 32
BLANK_STD = 2.0  # a step whose pixels vary less than this (of 255) shows nothing
AMP = {"bf16": torch.bfloat16, "fp16": torch.float16}  # torch's reduced precisions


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


def auto_precision(backend: str, device: str, flags: frozenset[str]) -> tuple[str, str]:
    """The fastest precision that is exact enough on this machine, and why (see the module docstring)."""
    if device == "cuda":
        return ("bf16", "the GPU has bf16") if torch.cuda.is_bf16_supported() else ("fp16", "the GPU lacks bf16")
    if backend == "openvino":
        if "amx_bf16" in flags:
            return "bf16", "the CPU has AMX-BF16"
        if flags & VNNI:
            return "int8", f"the CPU has {'/'.join(sorted(flags & VNNI))} and no AMX-BF16"
        if "avx512f" in flags:
            return "int8", "an avx512 CPU without VNNI still runs int8 (overflow-safe) faster than fp32"
        return "fp32", "an avx2 CPU without VNNI runs int8 slower than fp32"
    if flags & NATIVE_BF16:
        return "bf16", f"the CPU has {'/'.join(sorted(flags & NATIVE_BF16))}"
    return "fp32", "the CPU has no native bf16"


def emulation_warning(precision: str, device: str, flags: frozenset[str]) -> str:
    """A warning where `precision` is bf16 on a CPU that only emulates it (many times slower than fp32)."""
    if precision != "bf16" or device != "cpu" or flags & NATIVE_BF16:
        return ""
    return (f"precision bf16: this {cpu_class(flags)} CPU has no native bf16 (AMX-BF16 or AVX512-BF16), so bf16 runs "
            "emulated, many times slower than fp32; --precision auto picks the fastest precision it runs natively")


def resolve_precision(precision: str, backend: str, device: str) -> tuple[str, str]:
    """Check a backend/precision/device choice and turn `auto` into a precision; returns (precision, note)."""
    if backend not in BACKENDS:
        raise ArmError(f"encoder backend must be one of {BACKENDS}, got {backend!r}")
    if precision not in PRECISIONS:
        raise ArmError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if backend == "openvino" and device != "cpu":
        raise ArmError(f"the openvino backend runs on the CPU; for --device {device} use --encoder-backend torch")
    note, flags = "", cpu_info()[1]
    if precision == "auto":
        precision, why = auto_precision(backend, device, flags)
        note = f"precision auto -> {precision} on {backend} ({why})"
        log.info("%s", note)
    elif warning := emulation_warning(precision, device, flags):
        note = warning
        log.warning("%s", note)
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


def model_device(model: ArmModel) -> torch.device:
    """Where the model's aggregator runs (the encoder beside it, unless OpenVINO runs the tower)."""
    return next(model.aggregator.parameters()).device


def features_id(model: ArmModel, computed_by: str) -> str:
    """What step features depend on: the encoder's weights (a frozen CLIP's own, not its path) and
    `computed_by` (torch's precision, or the OpenVINO graph's graph_id); the features cache's key."""
    h = hashlib.sha256(computed_by.encode())
    if model.encoder.trainable:
        for name, tensor in sorted(model.encoder.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().cpu().numpy().tobytes())
    else:  # CLIP's own weights, not its path: swapped weights must not be served stale features
        h.update(frozen_encoder_digest(model).encode())
    return h.hexdigest()[:12]


def reference_features(model: ArmModel, cache: TowerCache, images: np.ndarray) -> np.ndarray:
    """Torch fp32 features of `images` (the model's own encoder, still in fp32), cached per frame set."""
    path = cache.reference(hashlib.sha256(images.tobytes()).hexdigest()[:12])
    if path.is_file():
        return np.load(path)
    with torch.no_grad():
        feats = np.concatenate([model.encode_steps(torch.from_numpy(images[k:k + 8])).float().numpy()
                                for k in range(0, len(images), 8)])
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.save(f, feats)
    return feats


@torch.no_grad()
def interval_argmax(model: ArmModel, feats: np.ndarray, states: np.ndarray, task_index: int) -> np.ndarray:
    """The tri-state of every interval of windows (B, T, D), (B, T, 14) by the model's own aggregator in fp32."""
    device = model_device(model)
    f = torch.from_numpy(np.ascontiguousarray(feats, dtype=np.float32)).to(device)
    s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)).to(device)
    interval, _ = model(f, s, torch.full((len(f),), task_index, dtype=torch.long, device=device))
    return torch.softmax(interval.float(), -1).cpu().numpy().argmax(-1)


def run_gate(model: ArmModel, precision: str, images: np.ndarray, feats: np.ndarray, states: np.ndarray,
             reference: np.ndarray, task_index: int = 0) -> GateResult:
    """Compare the features `feats` of `images` with their torch fp32 `reference` on the gate's frames and
    windows (scored for the task `task_index`)."""
    n = images.shape[0] * images.shape[1]
    a, b = feats.reshape(n, -1), reference.reshape(n, -1)
    cosine = np.sum(a * b, 1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    idx = np.random.default_rng(0).integers(0, len(images), (GATE_WINDOWS, model.cfg.window))
    differs = (interval_argmax(model, reference[idx], states[idx], task_index)
               != interval_argmax(model, feats[idx], states[idx], task_index))
    return GateResult(precision, float(cosine.min()), float(differs.mean()), n, differs.size)


class TorchEncoder:
    """The model's own encoder in torch: the fp32 reference and the training path, or bf16/fp16.

    A frozen encoder is cast to the reduced precision (it runs fastest cast, not autocast). torch.compile
    specialises on shapes: batches are padded to ENCODE_BATCH so it compiles for that shape and for
    single steps only.
    """

    backend = "torch"

    def __init__(self, model: ArmModel, precision: str = "fp32", *, compile: bool = False,
                 notes: Sequence[str] = ()) -> None:
        self.model, self.precision, self.notes = model, precision, list(notes)
        self.device = model_device(model)
        self.amp = AMP.get(precision)
        self.id = features_id(model, precision)  # of the weights as loaded, before the cast below
        self.image_size, self.feature_dim = tuple(model.cfg.image_size), model.encoder.feature_dim
        self.batch_steps = ENCODE_BATCH if compile else None
        if self.amp is not None and not model.encoder.trainable:
            model.encoder.to(self.amp)
        if compile:
            import torch._inductor.config as inductor  # torch's compiler, loaded only when asked for

            inductor.freezing = True  # constant weights: lets inductor pre-pack them for oneDNN (inference only)
        self._encode = torch.compile(model.encode_steps, dynamic=False) if compile else model.encode_steps

    def encoding(self) -> StepEncoding:
        return StepEncoding(TorchRun(self), self.feature_dim)

    @torch.no_grad()
    def encode_chunk(self, chunk: np.ndarray) -> np.ndarray:
        """uint8 steps (N, cameras, H, W, 3), N <= ENCODE_BATCH -> float32 features (N, feature_dim)."""
        n = len(chunk)
        if self.batch_steps and 1 < n < ENCODE_BATCH:  # one step (the live node) has a shape of its own
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], ENCODE_BATCH - n, axis=0)])
        x = torch.from_numpy(chunk).to(self.device)
        with torch.autocast(self.device.type, dtype=self.amp or torch.bfloat16, enabled=self.amp is not None):
            return self._encode(x).float().cpu()[:n].numpy()


class TorchRun:
    """TowerRun's interface over a TorchEncoder: each chunk is encoded as it is added."""

    def __init__(self, encoder: TorchEncoder) -> None:
        self.encoder, self.parts, self.steps = encoder, [], 0

    def add(self, steps: np.ndarray) -> None:
        self.parts.append(self.encoder.encode_chunk(steps))
        self.steps += len(steps)

    def result(self) -> np.ndarray:
        return np.concatenate(self.parts)


class OpenVinoEncoder:
    """CLIP's frozen tower on OpenVINO, once it passed the equivalence gate: all cameras of a chunk of
    steps queued on the tower's streams at once."""

    backend = "openvino"
    device = torch.device("cpu")
    batch_steps = None

    def __init__(self, tower: OpenVinoTower, gate: GateResult, model: ArmModel, notes: Sequence[str]) -> None:
        self.tower, self.gate, self.precision, self.notes = tower, gate, tower.precision, list(notes)
        self.id = features_id(model, graph_id(tower))
        self.image_size, self.feature_dim = tuple(model.cfg.image_size), model.encoder.feature_dim

    def encoding(self) -> StepEncoding:
        return StepEncoding(TowerRun(self.tower), self.feature_dim)


def graph_id(tower: OpenVinoTower) -> str:
    """Names a compiled tower: its precision, OpenVINO's version and, for int8, its calibration."""
    info = tower.ir.parent / "info.json"  # an int8 graph's features depend on its calibration
    digest = hashlib.sha256(info.read_bytes() if info.is_file() else b"").hexdigest()[:8]
    return f"openvino-{tower.precision}-{ov_version()}-{digest}"


def _clip_cache(cfg: ModelConfig, checkpoint: Path) -> TowerCache:
    if cfg.encoder != "clip":
        raise ArmError(f"{checkpoint}: the openvino backend runs CLIP's frozen vision tower; this checkpoint's "
                       f"encoder is {cfg.encoder!r} (use --encoder-backend torch)")
    return TowerCache.for_checkpoint(checkpoint, cfg.clip_path, tuple(cfg.image_size))


def calibrate(model: ArmModel, checkpoint: str | Path, user: UserSteps) -> Path:
    """Quantise the model's CLIP tower on the user's steps (less the held-out ones, kept as the gate's
    frames for later loads) and cache it beside the checkpoint, replacing an earlier calibration."""
    cfg = model.cfg
    cache = _clip_cache(cfg, Path(checkpoint))
    _check_not_blank(user)
    held = user.held_out
    used = user.images[~held]
    ir = calibrate_int8(cache, model.encoder, tuple(cfg.image_size), used.reshape(-1, *used.shape[2:]),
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


def try_precision(model: ArmModel, checkpoint: str | Path, precision: str, *, user: UserSteps | None = None,
                  threads: int | None = None, task_index: int = 0) -> tuple[OpenVinoTower, GateResult]:
    """The tower at `precision` (exported, or calibrated on `user`, first if not cached) and its gate
    result. Raises ArmError for int8 when nothing is cached and there are no user steps."""
    checkpoint = Path(checkpoint)
    cache = _clip_cache(model.cfg, checkpoint)
    if precision == "int8" and not cache.ir("int8").is_file():
        if user is None:
            raise ArmError(f"no int8 calibration cached in {cache.root} for this CLIP and OpenVINO "
                           f"{ov_version()} (run `arm calibrate BAGS --model {checkpoint}`)")
        calibrate(model, checkpoint, user)
    ir = cache.ir("int8") if precision == "int8" else \
        ensure_fp32_ir(cache, model.encoder, tuple(model.cfg.image_size))
    tower = OpenVinoTower(ir, precision, cache.blobs, threads)
    images, states = gate_steps(cache, model.cfg, user)
    reference = reference_features(model, cache, images)
    run = TowerRun(tower)
    run.add(images)
    return tower, run_gate(model, precision, images, run.result(), states, reference, task_index)


def load_openvino(model: ArmModel, checkpoint: str | Path, precision: str, *,
                  calibration: Calibration | None = None, threads: int | None = None,
                  task_index: int = 0) -> tuple[tuple[OpenVinoTower, GateResult] | None, list[str]]:
    """The tower at the first precision from `precision` down that passes the gate, with its result
    (None: none did, use torch fp32), and notes saying what was refused and why."""
    _clip_cache(model.cfg, Path(checkpoint))  # a cnn checkpoint fails here, before any bag is read
    notes: list[str] = []
    try:
        user = calibration(model.cfg) if calibration else None
    except ArmError as exc:  # no valid step in the bags: each bag's own error is reported when it is annotated
        notes.append(f"no frames of yours for calibration and the gate ({exc})")
        user = None
    chain = fallbacks(precision, cpu_info()[1])
    for p, after in itertools.pairwise(chain):
        next_label = "torch fp32" if after == "torch" else f"openvino {after}"
        try:
            tower, result = try_precision(model, checkpoint, p, user=user, threads=threads, task_index=task_index)
        except ArmError as exc:  # no calibration, blank frames, a graph OpenVINO cannot convert or compile
            notes.append(f"{exc}; using {next_label}")
            log.warning("%s", notes[-1])
            continue
        if result.passed:
            notes.append(f"openvino {p} passed the equivalence gate: {result}")
            log.info("%s", notes[-1])
            return (tower, result), notes
        notes.append(f"{checkpoint}: openvino {p} refused by the equivalence gate: {result}; using {next_label}")
        log.warning("%s", notes[-1])
    return None, notes


def select_encoder(model: ArmModel, checkpoint: str | Path, *, device: str = "cpu", precision: str = "fp32",
                   backend: str = "torch", threads: int | None = None, calibration: Calibration | None = None,
                   compile: bool = False, task_index: int = 0) -> StepEncoder:
    """The encoder of `model` (loaded from `checkpoint`, beside which OpenVINO's cache lives) on `backend`
    at `precision`: torch, or CLIP's tower on OpenVINO at the best precision from `precision` down that
    passes the equivalence gate (scored for the task `task_index`), else torch fp32, the reference.

    It prepares the model for that encoder: puts it on `device`, casts a frozen encoder to torch's
    reduced precision, frees torch's CLIP vision tower once OpenVINO runs it (about 350 MB for ViT-B/32)."""
    precision, note = resolve_precision(precision, backend, torch.device(device).type)
    if compile and backend != "torch":
        raise ArmError("compile is for the torch backend (OpenVINO compiles its graph itself)")
    model.to(device)
    notes = [note] if note else []
    if backend == "openvino":
        passed, tried = load_openvino(model, checkpoint, precision, calibration=calibration, threads=threads,
                                      task_index=task_index)
        notes += tried
        if passed is not None:
            tower, gate = passed
            encoder = OpenVinoEncoder(tower, gate, model, notes)
            # the torch vision tower is not used again; the text tower stays to embed a new instruction
            model.encoder.clip.vision_model = model.encoder.clip.visual_projection = None
            return encoder
        precision = "fp32"
    return TorchEncoder(model, precision, compile=compile, notes=notes)


def calibration_steps(paths: Sequence[str | Path], preset: Preset, image_size: tuple[int, int], sampling: Sampling,
                      cache_dir: str | Path | None, n: int = CALIBRATION_STEPS + HELD_OUT_STEPS) -> UserSteps:
    """The first `n` valid steps of the bags under `paths`, in the order they are annotated (read
    through the decoded-step cache, so annotating them afterwards decodes nothing twice)."""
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

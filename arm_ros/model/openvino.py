"""CLIP's frozen vision tower on OpenVINO: export, int8 calibration (NNCF) and the on-disk cache.

Torch stays the reference and the training path; this module only makes the frozen tower fast at
inference. The exported graph takes what the engine holds, uint8 frames (B, H, W, 3) at the
encoder's size, and returns CLIP's L2-normalised image embeddings (B, dim): pixel normalisation,
the ViT, the projection and the final norm all run inside OpenVINO, so no float copy of the
frames is made in Python.

Precisions: `fp32` and `bf16` compile the same exported graph (bf16 through OpenVINO's
INFERENCE_PRECISION_HINT); `int8` is the graph after NNCF post-training quantisation on the
user's own frames (the operations NNCF leaves unquantised run in fp32).

The cache lives beside the checkpoint, in `<checkpoint>/openvino/` (or, when the checkpoint's
folder is read-only, `<user cache dir>/openvino/<checkpoint>-<path digest>/`, core.resources), so
retraining a checkpoint (which replaces its folder) drops it:

    <encoder>-fp32-<openvino version>/model.xml|bin   the exported tower (compiled as fp32 or bf16)
    <encoder>-int8-<openvino version>/model.xml|bin   the quantised tower + calibration.json
    <encoder>-frames.npz                              user steps held out of the calibration (gate frames)
    <encoder>-reference-<digest>.npy                  torch fp32 features of a gate frame set
    blobs/                                            OpenVINO CACHE_DIR: compiled blobs, for fast restarts

`<encoder>` fingerprints the CLIP weights (resolved path, file names, sizes and mtimes) and the
image size: a changed CLIP is never served a stale graph.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.core.resources import user_cache_dir
from arm_ros.model.encoders import ClipEncoder

log = logging.getLogger("arm_ros.openvino")

HINTS = {"fp32": "f32", "bf16": "bf16", "int8": "f32"}  # INFERENCE_PRECISION_HINT per precision


def ov_version() -> str:
    """OpenVINO's release (e.g. 2026.4.1): part of every cache key, since graphs and blobs are per version."""
    import openvino

    return openvino.__version__.split("-")[0]


class VisionTower(nn.Module):
    """uint8 frames (B, H, W, 3) -> normalised CLIP image embeddings (B, dim), by ClipEncoder's own code."""

    def __init__(self, encoder: ClipEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder.encode(frames[:, None])


def encoder_fingerprint(clip_path: str, image_size: tuple[int, int]) -> str:
    """12 hex digits naming the CLIP weights and the frame size (cheap: file stats, not contents)."""
    p = Path(clip_path).expanduser().resolve()
    files = [p] if p.is_file() else sorted(f for f in p.iterdir() if f.is_file())
    stats = [(f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files]
    blob = json.dumps([str(p), stats, list(image_size)])
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def cache_root(checkpoint: str | Path) -> Path:
    """`<checkpoint>/openvino`, or a per-checkpoint user cache folder when the checkpoint is read-only."""
    checkpoint = Path(checkpoint).resolve()
    if os.access(checkpoint, os.W_OK):
        return checkpoint / "openvino"
    digest = hashlib.sha256(str(checkpoint).encode()).hexdigest()[:8]
    return user_cache_dir() / "openvino" / f"{checkpoint.name}-{digest}"


@dataclass(frozen=True)
class TowerCache:
    """The file names of one encoder's cache (see the module docstring)."""

    root: Path
    encoder: str  # encoder_fingerprint

    @classmethod
    def for_checkpoint(cls, checkpoint: str | Path, clip_path: str, image_size: tuple[int, int]) -> TowerCache:
        return cls(cache_root(checkpoint), encoder_fingerprint(clip_path, image_size))

    def ir_dir(self, precision: str) -> Path:
        stored = "int8" if precision == "int8" else "fp32"
        return self.root / f"{self.encoder}-{stored}-{ov_version()}"

    def ir(self, precision: str) -> Path:
        return self.ir_dir(precision) / "model.xml"

    @property
    def frames(self) -> Path:
        return self.root / f"{self.encoder}-frames.npz"

    def reference(self, digest: str) -> Path:
        return self.root / f"{self.encoder}-reference-{digest}.npy"

    @property
    def blobs(self) -> Path:
        return self.root / "blobs"


def export_tower(encoder: ClipEncoder, image_size: tuple[int, int]):
    """The torch tower converted to an OpenVINO model with a dynamic batch dimension."""
    import openvino as ov

    w, h = image_size
    tower = VisionTower(encoder).eval()
    with torch.no_grad(), warnings.catch_warnings(), _root_logger_kept():
        warnings.simplefilter("ignore")  # tracing warns about Python control flow in transformers' CLIP
        try:
            return ov.convert_model(tower, example_input=torch.zeros((1, h, w, 3), dtype=torch.uint8),
                                    input=[(-1, h, w, 3)])
        except Exception as exc:  # the converter raises many types
            raise ArmError(f"OpenVINO cannot convert the CLIP vision tower ({str(exc).splitlines()[0]})") from None


@contextlib.contextmanager
def _root_logger_kept() -> Iterator[None]:
    """OpenVINO's converter sets the root logger to ERROR while it runs and leaves it so when it fails."""
    root = logging.getLogger()
    level, handlers, filters = root.level, list(root.handlers), list(root.filters)
    try:
        yield
    finally:
        root.setLevel(level)
        root.handlers, root.filters = handlers, filters


def quantize_tower(model, frames: np.ndarray, frames_per_item: int):
    """NNCF post-training int8 quantisation of `model`, its activation ranges measured on `frames`
    (uint8 (N, H, W, 3)), fed `frames_per_item` at a time (one step's cameras).

    The overflow fix is on for every layer (7-bit weights): without VNNI (AVX-512 or AVX2 alone)
    the CPU's u8 x s8 multiply-adds saturate in int16 otherwise, and the lowest cosine against torch
    fp32 falls below the gate (0.994 against 0.9994 with the fix, docs/performance.md). With the fix
    the same graph is exact enough on every CPU class, so a calibration moved between machines holds."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, OverflowFix

    nncf.set_log_level(logging.ERROR)
    items = [frames[k:k + frames_per_item] for k in range(0, len(frames), frames_per_item)]
    with contextlib.redirect_stdout(io.StringIO()):  # NNCF draws progress bars on stdout, which is the user's
        return nncf.quantize(model, nncf.Dataset(items), model_type=nncf.ModelType.TRANSFORMER,
                             subset_size=len(items),
                             advanced_parameters=AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE))


def save_ir(model, dest: Path, info: dict) -> Path:
    """Write model.xml/.bin (+ info.json) into `dest`, atomically: a reader sees all of it or nothing."""
    import openvino as ov

    with atomic_path(dest, directory=True) as tmp:
        tmp.mkdir()
        ov.save_model(model, tmp / "model.xml", compress_to_fp16=False)
        (tmp / "info.json").write_text(json.dumps({**info, "openvino": ov_version()}, indent=2))
    return dest / "model.xml"


def ensure_fp32_ir(cache: TowerCache, encoder: ClipEncoder, image_size: tuple[int, int]) -> Path:
    """The exported fp32 graph, converted once per encoder and OpenVINO version."""
    path = cache.ir("fp32")
    if not path.is_file():
        t0 = time.perf_counter()
        save_ir(export_tower(encoder, image_size), path.parent, {"precision": "fp32"})
        log.info("exported the CLIP vision tower to %s in %.1f s", path, time.perf_counter() - t0)
    return path


def calibrate_int8(cache: TowerCache, encoder: ClipEncoder, image_size: tuple[int, int], frames: np.ndarray,
                   frames_per_item: int, source: list[str]) -> Path:
    """Quantise the tower on `frames` and store it (replacing an earlier calibration)."""
    import nncf
    import openvino as ov

    if len(frames) == 0:
        raise ArmError("int8 calibration needs frames, got none")
    t0 = time.perf_counter()
    model = ov.Core().read_model(ensure_fp32_ir(cache, encoder, image_size))
    quantized = quantize_tower(model, frames, frames_per_item)
    path = save_ir(quantized, cache.ir_dir("int8"), {
        "precision": "int8", "nncf": nncf.__version__, "overflow_fix": "enable", "calibration_frames": len(frames),
        "source": source,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    log.info("int8 tower calibrated on %d frames in %.1f s: %s", len(frames), time.perf_counter() - t0, path)
    return path


class OpenVinoTower:
    """A compiled tower: uint8 frames (B, H, W, 3) -> float32 embeddings (B, dim), run through TowerRun.

    OpenVINO's throughput streams (on a few cores, one single-threaded stream per thread), each
    given its share of a batch, rather than one stream whose threads meet at every layer: when
    another thread takes a core for a while (the decode thread feeding `arm annotate`, a camera
    driver beside the node), only the stream on that core waits, where a multi-threaded stream's
    other threads would wait with it (measured on 2 cores: 113 vs 85 images/s beside a busy decode
    thread, the same 170 alone). Compiled blobs go to the cache's CACHE_DIR, so a second start
    loads them instead of compiling.
    """

    def __init__(self, ir: Path, precision: str, blobs: Path, threads: int | None = None) -> None:
        import openvino as ov

        core = ov.Core()
        blobs.mkdir(parents=True, exist_ok=True)
        core.set_property({"CACHE_DIR": str(blobs)})
        config = {"INFERENCE_PRECISION_HINT": HINTS[precision], "PERFORMANCE_HINT": "THROUGHPUT",
                  "INFERENCE_NUM_THREADS": int(threads or len(os.sched_getaffinity(0)))}
        try:
            self.compiled = core.compile_model(str(ir), "CPU", config)
        except RuntimeError as exc:
            raise ArmError(f"{ir}: OpenVINO cannot compile the cached tower ({str(exc).splitlines()[0]}); "
                           f"delete {ir.parent} to rebuild it") from None
        self.streams = int(self.compiled.get_property("NUM_STREAMS"))
        self.requests = int(self.compiled.get_property("OPTIMAL_NUMBER_OF_INFER_REQUESTS"))  # one per stream
        self.queue = ov.AsyncInferQueue(self.compiled, self.requests)
        self.queue.set_callback(TowerRun.done)
        self.precision = precision
        self.ir = ir



class TowerRun:
    """Steps handed to a tower a chunk at a time, their embeddings gathered in order.

    Each chunk's frames are cut into one part per infer request (OpenVINO's optimal number: one per
    stream) and queued; whichever stream is free takes the next part. So no stream waits for another
    between chunks, and the caller goes on (decoding the next chunk) while they run.
    """

    def __init__(self, tower: OpenVinoTower) -> None:
        self.tower = tower
        self.parts = 0
        self.steps = 0
        self.out: dict[int, np.ndarray] = {}

    def add(self, steps: np.ndarray) -> None:
        """Queue uint8 steps (N, cameras, H, W, 3); returns once every part has a stream (each waits, if
        need be, for a stream to finish an earlier part)."""
        frames = np.ascontiguousarray(steps, dtype=np.uint8).reshape(-1, *steps.shape[2:])
        self.steps += len(steps)
        for part in np.array_split(frames, min(self.tower.requests, len(frames))) if len(frames) else ():
            self.tower.queue.start_async({0: part}, (self, self.parts))
            self.parts += 1

    @staticmethod
    def done(request: object, userdata: tuple[TowerRun, int]) -> None:
        """The queue's callback (on OpenVINO's thread): keeps a part's embeddings."""
        run, index = userdata
        run.out[index] = request.get_output_tensor(0).data.copy()

    def result(self) -> np.ndarray:
        """The features (N, cameras * dim) of every step added (at least one), in order, once the
        tower's queue is empty."""
        self.tower.queue.wait_all()
        return np.concatenate([self.out.pop(i) for i in range(self.parts)]).reshape(self.steps, -1)

"""Model throughput, judged against this machine's own peak (issue 11).

First the machine: the CPU model, the flags that decide `--precision auto` (amx_bf16, amx_int8,
avx512_bf16, avx512_vnni) and the bf16 and fp32 matmul TFLOP/s measured in this run (torch,
4096x4096), which give the bf16 roofline of CLIP ViT-B/32: bf16 TFLOP/s / 4.4 GFLOP per image.
(4.4 G is ViT-B/32's usual figure, which counts multiply-accumulates, while a matmul's TFLOP/s
counts two operations per multiply-accumulate: the fractions printed are the issue's definition,
comparable across machines, and understate the true fraction of peak by up to 2x.)

Then, per encoder x backend x precision:
- encoder only: Engine.encode on decoded frames, in the chunks `arm annotate` hands it (8 steps;
  64 for torch.compile, which pads every batch to 64): images/s, samples/s (one
  sample = one 1 Hz step = 3 camera images) and the fraction of the bf16 roofline;
- end to end: `arm annotate`'s per-bag path (pipeline.cache.read_encoded: seek, JPEG decode and
  resize in a decode thread overlapping the encoder) plus the MIMO aggregator, on 3 x 65 s bags
  (3 cameras 640x480 JPEG at 30 Hz), in samples/s and as a fraction of encoder-only.
cnn is the bundled checkpoint; clip is ViT-B/32 with random weights (throughput does not depend on
them) and a paper-size aggregator (d 512, 8 layers). The baseline is the project's torch path
before the OpenVINO backend (clip bf16 + torch.compile + freezing); the issue's targets are
checked at the end, from this run's figures. On a shared machine the absolute figures are noisy;
the ratios within one run are what counts.

    .venv/bin/python bench/model_bench.py [--bags 3] [--threads 2] [--no-compile] [--device cuda]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from io_bench import CACHE, ensure_bag  # noqa: E402

from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.resources import resolve_model  # noqa: E402
from arm_ros.core.sampling import Sampling  # noqa: E402
from arm_ros.model.checkpoint import save_checkpoint  # noqa: E402
from arm_ros.model.config import ModelConfig  # noqa: E402
from arm_ros.model.network import ArmModel  # noqa: E402
from arm_ros.pipeline.backends import FLAGS, calibration_steps, cpu_info  # noqa: E402
from arm_ros.pipeline.cache import STREAM_CHUNK, EpisodeSteps, read_encoded, read_steps  # noqa: E402
from arm_ros.pipeline.engine import Engine, load_engine  # noqa: E402
from arm_ros.testing.clip_random import save_random_clip  # noqa: E402

VIT_B32_GFLOP = 4.4  # per 224 px image, as the issue counts it
PRESET = "trossen_aloha"


@dataclass(frozen=True)
class Row:
    encoder: str
    backend: str
    precision: str
    compile: bool = False

    @property
    def label(self) -> str:
        return self.precision + (" + compile" if self.compile else "")

    @property
    def key(self) -> str:
        return f"{self.encoder}:{self.backend}:{self.precision}" + ("+compile" if self.compile else "")


def bag_set(n: int) -> list[Path]:
    """n copies (hard links) of the 30 Hz bench bag under distinct names."""
    src = ensure_bag(60.0)
    out = []
    for i in range(n):
        dst = CACHE / "annotate_set" / f"episode_{i}"
        if not dst.exists():
            dst.mkdir(parents=True)
            for f in src.iterdir():
                os.link(f, dst / f.name) if f.is_file() else shutil.copytree(f, dst / f.name)
        out.append(dst)
    return out


def clip_checkpoint() -> Path:
    path = CACHE / "arm_clip_random"
    if not path.exists():
        clip_dir = save_random_clip(CACHE / "clip-vit-b-32-random", "vit-b-32")
        save_checkpoint(ArmModel(ModelConfig(encoder="clip", clip_path=str(clip_dir), image_size=(224, 224))), path)
    return path


def matmul_tflops(dtype: torch.dtype, device: str, n: int = 4096, reps: int = 3) -> float:
    """Best of `reps` n x n matmuls, in TFLOP/s (2 n^3 operations each)."""
    a, b = (torch.randn(n, n, device=device).to(dtype) for _ in range(2))
    best = float("inf")
    for _ in range(reps + 1):  # the first is a warm-up
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e12


def print_machine(device: str) -> float:
    """Print the CPU (or GPU) and its measured peaks; returns the bf16 TFLOP/s."""
    name, flags = cpu_info()
    print(f"CPU: {name}, {os.cpu_count()} cores visible, torch threads {torch.get_num_threads()}")
    print("flags: " + ", ".join(f"{f} {'yes' if f in flags else 'no'}" for f in FLAGS))
    if device == "cuda":
        print(f"GPU: {torch.cuda.get_device_name()}")
    bf16, fp32 = matmul_tflops(torch.bfloat16, device), matmul_tflops(torch.float32, device)
    print(f"matmul 4096x4096 on {device}, this run: bf16 {bf16:.2f} TFLOP/s, fp32 {fp32:.2f} TFLOP/s -> bf16 roofline "
          f"of ViT-B/32 ({VIT_B32_GFLOP} GFLOP/image): {bf16 * 1e3 / VIT_B32_GFLOP:.0f} images/s")
    return bf16


def make_engine(row: Row, device: str, bags: list[Path]) -> Engine:
    ckpt = clip_checkpoint() if row.encoder == "clip" else resolve_model(None)
    preset = load_preset(PRESET)
    calibration = (lambda cfg: calibration_steps(bags, preset, tuple(cfg.image_size), Sampling(), None))  # noqa: E731
    engine = load_engine(ckpt, device=device, precision=row.precision, compile=row.compile,
                         encoder_backend=row.backend, calibration=calibration)
    for note in engine.encoder.notes:
        print(f"  [{row.encoder} {row.backend} {row.precision}] {note}")
    return engine


def time_encoder(engine: Engine, images: np.ndarray) -> float:
    """Seconds to encode `images` as read_encoded does, chunk by chunk into one Engine.encoding (batch
    size matters: on a CPU, small batches keep the activations in cache), without the decoding."""
    chunk = engine.encoder.batch_steps or STREAM_CHUNK
    t0 = time.perf_counter()
    encoding = engine.encoding()
    for k in range(0, len(images), chunk):
        encoding.add(images[k:k + chunk])
    encoding.features()
    return time.perf_counter() - t0


def time_end_to_end(engine: Engine, bags: list[Path]) -> float:
    """Seconds for read_encoded (decode overlapping encode) over the bags, then the MIMO aggregator."""
    preset = load_preset(PRESET)
    t0 = time.perf_counter()
    done = [read_encoded(b, preset, engine.encoder, Sampling()) for b in bags]
    engine.mimo([(feats, steps.state, steps.valid) for steps, feats in done])
    return time.perf_counter() - t0


def decoded(bags: list[Path], size: tuple[int, int]) -> np.ndarray:
    steps: list[EpisodeSteps] = [read_steps(b, load_preset(PRESET), size) for b in bags]
    return np.concatenate([s.images for s in steps])


def rows_for(device: str, compile_rows: bool) -> list[Row]:
    if device == "cuda":
        return [Row("cnn", "torch", "fp32"), Row("clip", "torch", "fp16"), Row("clip", "torch", "bf16")]
    rows = [Row("cnn", "torch", "fp32"), Row("clip", "torch", "fp32"), Row("clip", "torch", "bf16")]
    rows += [Row("clip", "torch", "bf16", True)] if compile_rows else []
    return rows + [Row("clip", "openvino", p) for p in ("fp32", "bf16", "int8", "auto")]


def measure(rows: list[Row], device: str, bags: list[Path], repeats: int) -> dict[Row, dict]:
    """Every row's engine is built first; then `repeats` rounds time each row in turn (encoder only, then
    end to end), and each row keeps its best pass: on a shared machine, the passes least disturbed by
    others, spread over the whole run rather than bunched in one stretch of it."""
    engines = {row: make_engine(row, device, bags) for row in rows}
    images = {size: decoded(bags, size) for size in {tuple(e.cfg.image_size) for e in engines.values()}}
    best: dict[Row, list[float]] = {row: [float("inf"), float("inf")] for row in rows}
    for engine in engines.values():
        engine.encode(images[tuple(engine.cfg.image_size)][:64])  # warm-up (and torch.compile's compilation)
    for _ in range(repeats):
        for row, engine in engines.items():
            frames = images[tuple(engine.cfg.image_size)]
            best[row] = [min(best[row][0], time_encoder(engine, frames)),
                         min(best[row][1], time_end_to_end(engine, bags))]
    results = {}
    for row, engine in engines.items():
        n = len(images[tuple(engine.cfg.image_size)])
        results[row] = {"precision": engine.encoder.precision, "images_s": 3 * n / best[row][0],
                        "samples_s": n / best[row][0], "e2e": n / best[row][1]}
    return results


def print_table(results: dict[Row, dict], bf16_tflops: float) -> None:
    print(f"{'encoder':7} {'backend':8} {'precision':14} {'images/s':>9} {'samples/s':>10} {'roofline':>9} "
          f"{'e2e samples/s':>14} {'e2e/encoder':>12}")
    for row, r in results.items():
        roofline = f"{r['images_s'] * VIT_B32_GFLOP / (bf16_tflops * 1e3):.2f}" if row.encoder == "clip" else "-"
        label = row.label if row.precision != "auto" else f"auto -> {r['precision']}"
        print(f"{row.encoder:7} {row.backend:8} {label:14} {r['images_s']:9.1f} {r['samples_s']:10.1f} "
              f"{roofline:>9} {r['e2e']:14.1f} {r['e2e'] / r['samples_s']:12.2f}")


def print_targets(results: dict[Row, dict], bf16_tflops: float) -> None:
    flags = cpu_info()[1]
    auto = results.get(Row("clip", "openvino", "auto"))
    base = results.get(Row("clip", "torch", "bf16", True)) or results.get(Row("clip", "torch", "bf16"))
    if auto is None or base is None:
        return
    e2e_images = 3 * auto["e2e"]
    print("targets (issue 11), from this run:")
    speedup = auto["samples_s"] / base["samples_s"]
    amx = "amx_bf16" in flags
    print(f"  openvino auto ({auto['precision']}) encoder vs torch bf16 + compile: {speedup:.2f}x (>= 1.8x on a "
          f"CPU without AMX: {'n/a, this CPU has AMX' if amx else 'met' if speedup >= 1.8 else 'MISSED'})")
    ratio = auto["e2e"] / auto["samples_s"]
    print(f"  end to end / encoder only: {ratio:.2f} (>= 0.85: {'met' if ratio >= 0.85 else 'MISSED'})")
    frac = e2e_images * VIT_B32_GFLOP / (bf16_tflops * 1e3)
    print(f"  end to end, fraction of the bf16 roofline: {frac:.2f} (>= 0.40 where AMX is present: "
          f"{('met' if frac >= 0.40 else 'MISSED') if amx else 'n/a, no AMX here'})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--repeats", type=int, default=3, help="rounds over the rows; each keeps its best (default: 3)")
    parser.add_argument("--only", nargs="+", default=None, metavar="ENCODER:BACKEND:PRECISION",
                        help="rows to run, e.g. clip:openvino:auto clip:torch:bf16+compile (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bags = bag_set(args.bags)
    bf16 = print_machine(args.device)
    rows = rows_for(args.device, not args.no_compile)
    if args.only:
        rows = [r for r in rows if r.key in args.only]
    print(f"{len(bags)} bags x 66 steps x 3 cameras (640x480 JPEG); {args.threads} threads; best of {args.repeats} "
          f"rounds; load average {os.getloadavg()[0]:.1f} at the start")
    results = measure(rows, args.device, bags, args.repeats)
    again = matmul_tflops(torch.bfloat16, args.device)  # the peak, too, is measured when least disturbed
    print(f"bf16 matmul again after the rows: {again:.2f} TFLOP/s; the roofline uses the higher, "
          f"{max(bf16, again):.2f} ({max(bf16, again) * 1e3 / VIT_B32_GFLOP:.0f} images/s)")
    print_table(results, max(bf16, again))
    print_targets(results, max(bf16, again))


if __name__ == "__main__":
    main()

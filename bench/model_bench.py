"""Model throughput, judged against this machine's own peak (issues 11 and 27).

First the machine: the CPU model, its class (core.cpu: amx, avx512-bf16, avx512-vnni, avx512,
avx2), the flags that decide `--precision auto`, and the peak of the fastest precision its matrix
units run natively, measured in this run: bf16 with AMX or avx512_bf16, int8 with VNNI (an
OpenVINO int8 MatMul), fp32 FMA otherwise, each on 2048x2048 matrices (well under a minute on
any CPU). That peak over 4.4 GFLOP per image is the roofline of CLIP ViT-B/32. (4.4 G is ViT-B/32's
usual figure, which counts multiply-accumulates, while a matmul's TFLOP/s counts two operations
per multiply-accumulate: the fractions printed are the issue's definition, comparable across
machines, and understate the true fraction of peak by up to 2x.)

Then, per encoder x backend x precision:
- encoder only: Engine.encode on decoded frames, in the chunks `arm annotate` hands it (8 steps;
  64 for torch.compile, which pads every batch to 64): images/s, samples/s (one
  sample = one 1 Hz step = 3 camera images) and the fraction of the roofline;
- end to end: `arm annotate`'s per-bag path (pipeline.cache.read_encoded: seek, JPEG decode and
  resize in a decode thread overlapping the encoder) plus the MIMO aggregator, on 2 x 65 s bags
  (3 cameras 640x480 JPEG at 30 Hz), in samples/s and as a fraction of encoder-only.
Each row keeps the best of up to 3 rounds, and a row that has taken a minute is not timed again,
so the slow rows (torch fp32 on a small CPU) do not stretch the run. Rows in a precision this CPU
only emulates (bf16 without AMX-BF16 or AVX512-BF16: tens of times slower than fp32) are skipped
with a one-line reason, so the bench finishes in bounded time on every CPU. `ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2` runs it as an AVX2-only CPU
(OpenVINO's kernels, torch's fp32 ones through MKL, and the flags read here all follow the caps).
cnn is the bundled checkpoint; clip is ViT-B/32 with random weights (throughput does not depend on
them) and a paper-size aggregator (d 512, 8 layers). The baseline is the project's best torch
path (clip bf16 + torch.compile + freezing where bf16 is native, else fp32); the issue's targets
are checked at the end, from this run's figures. On a shared machine the absolute figures are
noisy; the ratios within one run are what counts. `--markdown` prints the table for docs/.

    .venv/bin/python bench/model_bench.py [--bags 2] [--threads 2] [--no-compile] [--device cuda] [--markdown]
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
from arm_ros.core.cpu import NATIVE_BF16, cpu_class, cpu_info, flags_line, native_precision  # noqa: E402
from arm_ros.pipeline.backends import calibration_steps  # noqa: E402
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


def matmul_tflops(dtype: torch.dtype, device: str, n: int = 2048, reps: int = 5) -> float:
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


def int8_matmul_tops(n: int = 2048, reps: int = 5) -> float:
    """Best of `reps` n x n int8 matmuls on OpenVINO (u8 activations x i8 weights, as NNCF's graphs run
    them: VNNI or AMX-INT8 kernels where the CPU has them), in TOP/s."""
    import openvino as ov
    import openvino.opset13 as ops

    x = ops.parameter([n, n], np.float32)
    w = ops.constant(np.random.default_rng(0).standard_normal((n, n)).astype(np.float32))
    lo, hi, wlo, whi = (ops.constant(np.float32(v)) for v in (0, 4, -4, 4))
    xq = ops.fake_quantize(x, lo, hi, lo, hi, 256)
    wq = ops.fake_quantize(w, wlo, whi, wlo, whi, 255)
    model = ov.Model([ops.matmul(xq, wq, False, False)], [x])
    compiled = ov.Core().compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": torch.get_num_threads()})
    data = np.random.default_rng(1).uniform(0, 4, (n, n)).astype(np.float32)
    best = float("inf")
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        compiled({0: data})
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e12


@dataclass(frozen=True)
class Peak:
    precision: str  # the fastest precision this CPU (or GPU) runs natively
    tera_ops: float  # its measured peak, TFLOP/s (TOP/s for int8)

    @property
    def images_s(self) -> float:
        """The roofline of CLIP ViT-B/32 at this peak."""
        return self.tera_ops * 1e3 / VIT_B32_GFLOP


def measure_peak(device: str) -> Peak:
    """The peak of the fastest native precision (bf16 on a GPU)."""
    precision = "bf16" if device == "cuda" else native_precision(cpu_info()[1])
    if precision == "int8":
        return Peak("int8", int8_matmul_tops())
    return Peak(precision, matmul_tflops(torch.bfloat16 if precision == "bf16" else torch.float32, device))


def print_machine(device: str) -> Peak:
    """Print the CPU (or GPU), its class and its measured peak; returns the peak."""
    name, flags = cpu_info()
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA")
    print(f"CPU: {name}, {os.cpu_count()} cores visible, torch threads {torch.get_num_threads()}, class "
          f"{cpu_class(flags)}" + (f" (capped by ONEDNN_MAX_CPU_ISA={cap})" if cap else ""))
    print("flags: " + flags_line(flags))
    if device == "cuda":
        print(f"GPU: {torch.cuda.get_device_name()}")
    peak = measure_peak(device)
    unit = "TOP/s" if peak.precision == "int8" else "TFLOP/s"
    print(f"roofline precision {peak.precision} (the fastest this {'GPU' if device == 'cuda' else 'CPU'} runs "
          f"natively): matmul 2048x2048 on {device}, this run: {peak.tera_ops:.3f} {unit} -> roofline of ViT-B/32 "
          f"({VIT_B32_GFLOP} GFLOP/image): {peak.images_s:.0f} images/s")
    return peak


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


def emulated(rows: list[Row], device: str) -> tuple[list[Row], list[str]]:
    """The rows this CPU runs natively, and a line for each one skipped because it would run emulated."""
    flags = cpu_info()[1]
    if device == "cuda" or flags & NATIVE_BF16:
        return rows, []
    kept = [r for r in rows if r.precision != "bf16"]
    skipped = [f"skipped {r.key}: this {cpu_class(flags)} CPU has no native bf16 (AMX-BF16 or AVX512-BF16); "
               "emulated bf16 runs tens of times slower than fp32" for r in rows if r.precision == "bf16"]
    return kept, skipped


def measure(rows: list[Row], device: str, bags: list[Path], repeats: int, row_budget_s: float
            ) -> dict[Row, dict]:
    """Every row's engine is built first; then up to `repeats` rounds time each row in turn (encoder only,
    then end to end), and each row keeps its best pass: on a shared machine, the passes least disturbed
    by others, spread over the whole run rather than bunched in one stretch of it. A row that has
    already taken `row_budget_s` is not timed again (a slow row's noise matters least), so the bench
    ends in bounded time on a slow CPU."""
    engines = {row: make_engine(row, device, bags) for row in rows}
    images = {size: decoded(bags, size) for size in {tuple(e.cfg.image_size) for e in engines.values()}}
    best: dict[Row, list[float]] = {row: [float("inf"), float("inf")] for row in rows}
    spent, rounds = dict.fromkeys(rows, 0.0), dict.fromkeys(rows, 0)
    for engine in engines.values():
        engine.encode(images[tuple(engine.cfg.image_size)][:64])  # warm-up (and torch.compile's compilation)
    for _ in range(repeats):
        for row, engine in engines.items():
            if spent[row] >= row_budget_s:
                continue
            frames = images[tuple(engine.cfg.image_size)]
            encoder_s, e2e_s = time_encoder(engine, frames), time_end_to_end(engine, bags)
            best[row] = [min(best[row][0], encoder_s), min(best[row][1], e2e_s)]
            spent[row] += encoder_s + e2e_s
            rounds[row] += 1
            print(f"  {row.key}: round {rounds[row]}, encoder {encoder_s:.1f} s, end to end {e2e_s:.1f} s", flush=True)
    results = {}
    for row, engine in engines.items():
        n = len(images[tuple(engine.cfg.image_size)])
        results[row] = {"precision": engine.encoder.precision, "images_s": 3 * n / best[row][0],
                        "samples_s": n / best[row][0], "e2e": n / best[row][1], "rounds": rounds[row]}
    return results


def table_rows(results: dict[Row, dict], peak: Peak) -> list[list[str]]:
    rows = []
    for row, r in results.items():
        roofline = f"{r['images_s'] / peak.images_s:.2f}" if row.encoder == "clip" else "-"
        label = row.label if row.precision != "auto" else f"auto -> {r['precision']}"
        rows.append([row.encoder, row.backend, label, f"{r['images_s']:.1f}", f"{r['samples_s']:.1f}", roofline,
                     f"{r['e2e']:.1f}", f"{r['e2e'] / r['samples_s']:.2f}", str(r["rounds"])])
    return rows


HEADER = ["encoder", "backend", "precision", "images/s", "samples/s", "roofline", "e2e samples/s", "e2e/encoder",
          "rounds"]


def print_table(results: dict[Row, dict], peak: Peak, markdown: bool) -> None:
    rows = table_rows(results, peak)
    if markdown:
        print("| " + " | ".join(HEADER) + " |\n|" + "---|" * len(HEADER))
        for r in rows:
            print("| " + " | ".join(r) + " |")
        return
    widths = [7, 8, 14, 9, 10, 9, 14, 12, 7]
    print(" ".join(h.ljust(w) if i < 3 else h.rjust(w) for i, (h, w) in enumerate(zip(HEADER, widths))))
    for r in rows:
        print(" ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))


def print_targets(results: dict[Row, dict], peak: Peak) -> None:
    flags = cpu_info()[1]
    auto = results.get(Row("clip", "openvino", "auto"))
    base = next((results[r] for r in (Row("clip", "torch", "bf16", True), Row("clip", "torch", "bf16"),
                                      Row("clip", "torch", "fp32")) if r in results), None)
    clip = [r for row, r in results.items() if row.encoder == "clip"]
    if clip:
        best = max(r["images_s"] for r in clip) / peak.images_s
        print(f"best clip row: {best:.2f} of this CPU's own roofline ({peak.precision}; >= 0.25: "
              f"{'met' if best >= 0.25 else 'MISSED'})")
    if auto is None or base is None:
        return
    print("targets (issue 11), from this run:")
    speedup = auto["samples_s"] / base["samples_s"]
    amx = "amx_bf16" in flags
    print(f"  openvino auto ({auto['precision']}) encoder vs the best torch row: {speedup:.2f}x (>= 1.8x on a "
          f"CPU without AMX: {'n/a, this CPU has AMX' if amx else 'met' if speedup >= 1.8 else 'MISSED'})")
    ratio = auto["e2e"] / auto["samples_s"]
    print(f"  end to end / encoder only: {ratio:.2f} (>= 0.85: {'met' if ratio >= 0.85 else 'MISSED'})")
    frac = 3 * auto["e2e"] / peak.images_s
    print(f"  end to end, fraction of the roofline: {frac:.2f} (>= 0.40 where AMX is present: "
          f"{('met' if frac >= 0.40 else 'MISSED') if amx else 'n/a, no AMX here'})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=2, help="65 s bags timed end to end (default: 2)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile row")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--repeats", type=int, default=3, help="rounds over the rows; each keeps its best (default: 3)")
    parser.add_argument("--row-budget", type=float, default=60.0, metavar="S",
                        help="a row that has taken S seconds is not timed again (default: 60)")
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown (for docs/)")
    parser.add_argument("--only", nargs="+", default=None, metavar="ENCODER:BACKEND:PRECISION",
                        help="rows to run, e.g. clip:openvino:auto clip:torch:bf16+compile (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bags = bag_set(args.bags)
    peak = print_machine(args.device)
    rows, skipped = emulated(rows_for(args.device, not args.no_compile), args.device)
    if args.only:
        rows = [r for r in rows if r.key in args.only]
    for line in skipped:
        print(line)
    print(f"{len(bags)} bags x 66 steps x 3 cameras (640x480 JPEG); {args.threads} threads; best of up to "
          f"{args.repeats} rounds ({args.row_budget:g} s per row); load average {os.getloadavg()[0]:.1f} at the start")
    results = measure(rows, args.device, bags, args.repeats, args.row_budget)
    again = measure_peak(args.device)  # the peak, too, is measured when least disturbed
    peak = max(peak, again, key=lambda p: p.tera_ops)
    print(f"peak again after the rows: {again.tera_ops:.3f}; the roofline uses the higher, {peak.tera_ops:.3f} "
          f"({peak.images_s:.0f} images/s)")
    print_table(results, peak, args.markdown)
    print_targets(results, peak)


if __name__ == "__main__":
    main()

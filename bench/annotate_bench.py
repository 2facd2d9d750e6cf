"""Annotation throughput: samples/s end to end (one sample = one 1 Hz step with 3 images) on a set
of 30 Hz, 3-camera 640x480 JPEG bags, for MIMO vs causal mode and several encoder paths, with the
share of wall time per stage.

Runs the functions `arm annotate` runs: pipeline.cache.read_encoded (seek, JPEG decode and resize
in a decode thread, overlapping the encoder chunk by chunk), then the MIMO or causal predictions.
Decode overlaps encode, so its share is what it adds to the wall time: the read_encoded time less
the time the same frames take to encode alone, in the same chunks (measured in the same run);
encode's share is that encoder-only time. On a shared machine the absolute figures are noisy; shares and ratios within a
run are what counts.

    .venv/bin/python bench/annotate_bench.py [--bags 3] [--threads 2] [--device cuda]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from model_bench import PRESET, Row, bag_set, make_engine, print_machine, time_encoder  # noqa: E402

from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.sampling import Sampling  # noqa: E402
from arm_ros.pipeline.annotate import AnnotateOptions, causal_predictions, mimo_predictions  # noqa: E402
from arm_ros.pipeline.cache import read_encoded  # noqa: E402
from arm_ros.pipeline.engine import Engine  # noqa: E402


def run(engine: Engine, bags: list[Path], mode: str) -> dict[str, float]:
    preset = load_preset(PRESET)
    opts = AnnotateOptions(mode=mode)
    t0 = time.perf_counter()
    done = [read_encoded(b, preset, engine.encoder, Sampling()) for b in bags]
    t1 = time.perf_counter()
    if mode == "mimo":
        mimo_predictions(engine, [(feats, steps) for steps, feats in done], opts)
    else:
        for steps, feats in done:
            causal_predictions(engine, feats, steps, opts)
    t2 = time.perf_counter()
    t_enc = time_encoder(engine, np.concatenate([steps.images for steps, _ in done]))  # the same frames, alone
    total = t2 - t0
    return {"n": sum(len(steps) for steps, _ in done), "total": total, "decode": max(0.0, (t1 - t0) - t_enc) / total,
            "encode": min(t_enc, t1 - t0) / total, "aggregate": (t2 - t1) / total}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bags = bag_set(args.bags)
    print_machine(args.device)
    print(f"{len(bags)} bags of 65 s, 3 cameras 640x480 JPEG at 30 Hz + 50 Hz joints; {args.threads} threads")
    rows = [Row("cnn", "torch", "fp32"), Row("clip", "torch", "bf16")]
    rows += [Row("clip", "torch", "auto")] if args.device == "cuda" else [Row("clip", "openvino", "auto")]
    print(f"{'encoder':8} {'backend':9} {'precision':10} {'mode':7} {'steps':>6} {'samples/s':>10} {'decode':>8} "
          f"{'encode':>8} {'aggregate':>10}")
    for row in rows:
        engine = make_engine(row, args.device, bags)
        run(engine, bags[:1], "mimo")  # warm-up: one-time allocations and type registration
        for mode in ("mimo", "causal"):
            r = run(engine, bags, mode)
            print(f"{row.encoder:8} {row.backend:9} {engine.encoder.precision:10} {mode:7} {r['n']:6d} "
                  f"{r['n'] / r['total']:10.1f} {100 * r['decode']:7.0f}% {100 * r['encode']:7.0f}% "
                  f"{100 * r['aggregate']:9.0f}%")


if __name__ == "__main__":
    main()

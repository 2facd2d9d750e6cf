"""Annotation throughput: samples/s end to end (one sample = one 1 Hz step with 3 images) on a set
of 30 Hz, 3-camera 640x480 JPEG bags, for MIMO vs causal mode and the cnn vs clip encoders, with
the share of time spent in decode (seek + JPEG decode + resize), encode and aggregation.

Runs the functions `arm annotate` runs (read_steps, Engine.encode, mimo/causal predictions).

    .venv/bin/python bench/annotate_bench.py [--bags 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from io_bench import CACHE, ensure_bag  # noqa: E402
from model_bench import clip_checkpoint  # noqa: E402

from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.resources import resolve_model  # noqa: E402
from arm_ros.pipeline.annotate import (  # noqa: E402
    AnnotateOptions,
    causal_predictions,
    mimo_predictions,
)
from arm_ros.pipeline.cache import read_steps  # noqa: E402
from arm_ros.pipeline.engine import Engine  # noqa: E402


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


def run(engine: Engine, bags: list[Path], mode: str) -> dict[str, float]:
    preset = load_preset("trossen_aloha")
    opts = AnnotateOptions(mode=mode)
    t0 = time.perf_counter()
    steps = [read_steps(b, preset, tuple(engine.cfg.image_size)) for b in bags]
    t1 = time.perf_counter()
    feats = [engine.encode(s.images) for s in steps]
    t2 = time.perf_counter()
    if mode == "mimo":
        mimo_predictions(engine, list(zip(feats, steps)), opts)
    else:
        for f, s in zip(feats, steps):
            causal_predictions(engine, f, s, opts)
    t3 = time.perf_counter()
    n = sum(len(s) for s in steps)
    return {"n": n, "decode": t1 - t0, "encode": t2 - t1, "aggregate": t3 - t2, "total": t3 - t0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bags = bag_set(args.bags)
    print(f"{len(bags)} bags of 65 s, 3 cameras 640x480 JPEG at 30 Hz + 50 Hz joints; {args.threads} torch threads")
    print(f"{'encoder':8} {'mode':7} {'steps':>6} {'samples/s':>10} {'decode':>8} {'encode':>8} {'aggregate':>10}")
    for name, ckpt, precision in (("cnn", resolve_model(None), "fp32"), ("clip", clip_checkpoint(), "bf16")):
        engine = Engine(ckpt, precision=precision)
        run(engine, bags[:1], "mimo")  # warm-up: one-time allocations and type registration
        for mode in ("mimo", "causal"):
            r = run(engine, bags, mode)
            share = {k: 100 * r[k] / r["total"] for k in ("decode", "encode", "aggregate")}
            print(f"{name:8} {mode:7} {r['n']:6d} {r['n'] / r['total']:10.1f} {share['decode']:7.0f}% "
                  f"{share['encode']:7.0f}% {share['aggregate']:9.0f}%")


if __name__ == "__main__":
    main()

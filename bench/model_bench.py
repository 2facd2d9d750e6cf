"""Model throughput: samples/s (one sample = one 1 Hz step with 3 camera images), end to end.

For each encoder and precision: JPEG decode + resize of three 640x480 frames, step encoding
(batches of 64 steps), and the MIMO aggregator, on this machine's CPU, against the paper's
auto-labelling rate of 13.9 samples/s on an A100.
- cnn:  the bundled checkpoint (models/arm_sim_cnn)
- clip: CLIP ViT-B/32 with random weights (throughput does not depend on the weights) and a
        paper-size aggregator (d 512, 8 layers), loaded through the same HF-directory code path

    .venv/bin/python bench/model_bench.py [--steps 128] [--threads 2] [--no-compile]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from rosbags.rosbag2 import Reader

sys.path.insert(0, str(Path(__file__).parent))
from io_bench import CACHE, ensure_bag  # noqa: E402

from arm_ros.core.resources import resolve_model  # noqa: E402
from arm_ros.io.images import decode_image  # noqa: E402
from arm_ros.io.typestore import COMPRESSED_IMAGE, typestore  # noqa: E402
from arm_ros.model.checkpoint import save_checkpoint  # noqa: E402
from arm_ros.model.config import ModelConfig  # noqa: E402
from arm_ros.model.network import ArmModel  # noqa: E402
from arm_ros.pipeline.engine import Engine  # noqa: E402
from arm_ros.testing.clip_random import save_random_clip  # noqa: E402

PAPER_A100 = 13.9


def jpeg_steps(n_steps: int) -> list[list[object]]:
    """n_steps x 3 CompressedImage messages (640x480 JPEG) from the io bench bag."""
    store = typestore()
    by_topic: dict[str, list[object]] = {}
    with Reader(ensure_bag(60.0)) as r:
        conns = [c for c in r.connections if c.msgtype == COMPRESSED_IMAGE]
        for c, _, raw in r.messages(conns):
            if len(by_topic.setdefault(c.topic, [])) < n_steps:
                by_topic[c.topic].append(store.deserialize_cdr(raw, c.msgtype))
    cams = sorted(by_topic)
    return [[by_topic[c][i] for c in cams] for i in range(n_steps)]


def clip_checkpoint() -> Path:
    path = CACHE / "arm_clip_random"
    if not path.exists():
        clip_dir = save_random_clip(CACHE / "clip-vit-b-32-random", "vit-b-32")
        save_checkpoint(ArmModel(ModelConfig(encoder="clip", clip_path=str(clip_dir), image_size=(224, 224))), path)
    return path


def run(engine: Engine, steps: list[list[object]]) -> dict[str, float]:
    size = tuple(engine.cfg.image_size)
    t0 = time.perf_counter()
    images = np.stack([np.stack([decode_image(m, size) for m in step]) for step in steps])
    t1 = time.perf_counter()
    feats = engine.encode(images)
    t2 = time.perf_counter()
    n = len(steps)
    engine.mimo([(feats, np.zeros((n, 14), np.float32), np.ones(n, bool))])
    t3 = time.perf_counter()
    return {"decode": (t1 - t0) / n, "encode": (t2 - t1) / n, "aggregate": (t3 - t2) / n, "total": (t3 - t0) / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    steps = jpeg_steps(args.steps)
    rows = [("cnn", resolve_model(None), "fp32", False), ("cnn", resolve_model(None), "bf16", False),
            ("clip", clip_checkpoint(), "fp32", False), ("clip", clip_checkpoint(), "bf16", False)]
    if not args.no_compile:
        rows.append(("clip", clip_checkpoint(), "bf16", True))
    print(f"{args.steps} steps x 3 cameras (640x480 JPEG), {args.threads} torch threads; ms per sample")
    print(f"{'encoder':8} {'precision':14} {'decode':>7} {'encode':>7} {'aggregate':>9} {'samples/s':>10} {'vs A100 13.9':>13}")
    for name, ckpt, precision, compiled in rows:
        engine = Engine(ckpt, precision=precision, compile=compiled)
        if compiled:
            run(engine, steps[:64])  # compile outside the timing
        r = run(engine, steps)
        label = precision + (" + compile" if compiled else "")
        print(f"{name:8} {label:14} {1e3 * r['decode']:7.1f} {1e3 * r['encode']:7.1f} {1e3 * r['aggregate']:9.2f} "
              f"{1 / r['total']:10.1f} {1 / r['total'] / PAPER_A100:12.2f}x")


if __name__ == "__main__":
    main()

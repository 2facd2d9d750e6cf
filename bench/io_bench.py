"""Bag I/O benchmark: extracting the causal 1 Hz ticks vs reading and decoding every message.

Records (once, cached in bench/.cache/) a >= 60 s sim episode with three 640x480 JPEG cameras at
30 Hz and 50 Hz joints, copies it to sqlite3 storage, then times on each storage:
  ticks  - EpisodeReader.ticks(): seeks to each tick, decodes one frame per camera
  full   - every message deserialised and every image decoded (what a naive annotator does)

    .venv/bin/python bench/io_bench.py            # prints the table
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from arm_ros.core.images import decode_image
from arm_ros.core.presets import load_preset
from arm_ros.io import EpisodeReader
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE, typestore
from arm_ros.sim.record import EpisodeSpec, record_episode

CACHE = Path(__file__).parent / ".cache"


def ensure_bag(duration_min_s: float) -> Path:
    spec = EpisodeSpec(name="io_bench_30hz", seed=7, variant="regrasp", slowdown=3.6, camera_hz=30.0,
                       width=640, height=480, image_format="jpeg")
    bag = CACHE / spec.name
    if not bag.exists():
        print(f"recording {spec.name} (once) ...", file=sys.stderr)
        summary = record_episode(spec, CACHE)
        assert summary["sim"]["duration_s"] >= duration_min_s, summary["sim"]["duration_s"]
    return bag


def ensure_sqlite3(bag: Path) -> Path:
    out = bag.with_name(bag.name + "_sqlite3")
    if out.exists():
        return out
    with Reader(bag) as src, Writer(out, version=9, storage_plugin=StoragePlugin.SQLITE3) as dst:
        conns = {c.id: dst.add_connection(c.topic, c.msgtype, typestore=typestore()) for c in src.connections}
        for conn, t, raw in src.messages():
            dst.write(conns[conn.id], t, raw)
    return out


def run_ticks(bag: Path) -> tuple[float, int, int]:
    preset = load_preset("trossen_aloha")
    typestore()  # built once per process; not part of either method's time
    start = time.perf_counter()
    with EpisodeReader(bag, preset) as reader:
        ticks = list(reader.ticks())
    return time.perf_counter() - start, len(ticks), 3 * sum(t.valid for t in ticks)


def run_full(bag: Path) -> tuple[float, int, int]:
    store = typestore()
    start = time.perf_counter()
    n = images = 0
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            n += 1
            if conn.msgtype in (IMAGE, COMPRESSED_IMAGE):
                decode_image(msg)
                images += 1
    return time.perf_counter() - start, n, images


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--min-duration", type=float, default=60.0)
    args = parser.parse_args()
    mcap = ensure_bag(args.min_duration)
    bags = {"mcap": mcap, "sqlite3": ensure_sqlite3(mcap)}
    with Reader(mcap) as r:
        duration = r.duration / 1e9
        counts = {c.topic: c.msgcount for c in r.connections}
    print(f"bag: {duration:.1f} s, 3 cameras 640x480 JPEG at 30 Hz, joints at 50 Hz, "
          f"{sum(counts.values())} messages")
    print(f"{'storage':8} {'method':6} {'output':>18} {'decoded images':>15} {'seconds':>8} {'full/ticks':>10}")
    for storage, bag in bags.items():
        t_ticks, n_ticks, img_ticks = run_ticks(bag)
        t_full, n_msgs, img_full = run_full(bag)
        print(f"{storage:8} {'ticks':6} {f'{n_ticks} ticks':>18} {img_ticks:>15} {t_ticks:8.2f} {'':>10}")
        print(f"{storage:8} {'full':6} {f'{n_msgs} messages':>18} {img_full:>15} {t_full:8.2f} "
              f"{t_full / t_ticks:9.1f}x")


if __name__ == "__main__":
    main()

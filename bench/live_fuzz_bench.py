"""Live fuzz bench: reward_node beside a CPU hog, fed a sample bag (its high camera as raw rgb8 Images, the
wrist cameras JPEG; by default at a real ALOHA camera's 30 Hz and 640x480, the sample's frames enlarged
and repeated at new stamps, its 50 Hz joint states as recorded) over DDS with /clock, played over and over
for `--duration` seconds, with malformed messages of every kind mixed into every topic they apply to
(bench/live_fuzz_publisher.py). Each play restarts the bag's clock, so the node starts a new episode, and
every play's ticks must equal `arm annotate --mode causal` of the clean bag. test/nodes/test_live_fuzz.py
is the one-play version (the same code: arm_ros.testing.fuzz), on the sample as recorded (--camera-hz 0).

Prints, per kind: messages sent, counted by the node (/diagnostics dropped_<kind>) and its log lines
about them (one per topic and kind); then the run: good messages sent, crashes, stalls (gaps between
two rewards of a play longer than 2 periods), ticks published / expected / equal to offline, the worst
tick latency (/diagnostics) and the node's RSS 10 % and 50 % into the run and at its end. Exits 1 if any of it
is wrong.

    .venv/bin/python bench/live_fuzz_bench.py --duration 600
    .venv/bin/python bench/live_fuzz_bench.py --duration 60 --camera-hz 0   # the sample's own 5 Hz x 320x240
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path

from arm_ros.testing.dds import claim_domain

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(claim_domain()))  # not a test session's

from arm_ros.core.messages import KINDS  # noqa: E402
from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.time import NS  # noqa: E402
from arm_ros.testing.fuzz import (  # noqa: E402
    Verdict,
    at_camera_rate,
    judge,
    offline_annotation,
    run_live_fuzz,
    with_raw_camera,
)
from arm_ros.testing.load import cpu_hog  # noqa: E402

HERE = Path(__file__).resolve().parent
HIGH = "/cam_high/camera/color/image_rect_raw"
PLAY_EXTRA_S = 2.5  # the publisher holds the clock at each play's start and end this long in all


def kind_rows(v: Verdict) -> list[str]:
    sent, counted, logged, topics = Counter(), Counter(), Counter(), Counter()
    for (topic, kind), n in v.sent.items():
        sent[kind] += n
        topics[kind] += 1
    for (topic, kind), n in v.counted.items():
        counted[kind] += n
    for (topic, kind), n in v.logged.items():
        logged[kind] += n
    rows = ["| kind | topics | sent | counted by the node | log lines |", "|---|---:|---:|---:|---:|"]
    rows += [f"| {k} | {topics[k]} | {sent[k]} | {counted[k]} | {logged[k]} |" for k in KINDS if sent[k] or counted[k]]
    return rows


def run_rows(v: Verdict, wall_s: float, alive: bool, rss: list[float], good: int, bad: int) -> list[str]:
    at = [rss[min(len(rss) - 1, len(rss) * q // 10)] if rss else float("nan") for q in (1, 5, 10)]
    return ["| measure | value |", "|---|---|",
            f"| duration | {wall_s:.0f} s wall, {v.plays} plays of the bag |",
            f"| messages sent | {good} good, {bad} bad |",
            f"| crashes | {0 if alive else 1} |",
            f"| stalls (gaps > 2 periods) | {v.stalls} (worst gap {v.worst_gap_s:.2f} s) |",
            f"| ticks published / expected | {v.ticks_published} / {v.ticks_expected} |",
            f"| ticks equal to offline | {v.ticks_equal} |",
            f"| worst tick latency | {v.worst_latency_s:.3f} s |",
            f"| node RSS at 10 % / 50 % / the end of the run | {at[0]:.0f} / {at[1]:.0f} / {at[2]:.0f} MB |"]


def failures(v: Verdict, alive: bool) -> list[str]:
    wrong = [] if alive else ["the node died"]
    wrong += [] if v.ticks_published == v.ticks_expected == v.ticks_equal else [f"ticks: {v.unequal}"]
    wrong += [] if v.stalls == 0 else [f"{v.stalls} stalls"]
    wrong += [] if v.counted == v.sent else ["counts differ: " + str({k: (v.sent.get(k), v.counted.get(k))
                                                                     for k in v.sent | v.counted
                                                                     if v.sent.get(k) != v.counted.get(k)})]
    wrong += [] if set(v.logged.values()) == {1} else ["log lines: " + str({k: n for k, n in v.logged.items() if n != 1})]
    return wrong


def frame_size(text: str) -> tuple[int, int]:
    width, _, height = text.partition("x")
    try:
        return int(width), int(height)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size is WIDTHxHEIGHT, like 640x480, not {text!r}") from None


def clean_bag(bag: Path, work: Path, camera_hz: float, size: tuple[int, int]) -> Path:
    """The bag the node is fed and the offline annotation reads: at `camera_hz` and `size` (0 Hz: as recorded),
    its high camera raw."""
    if camera_hz:
        bag = at_camera_rate(bag, work / f"at_{camera_hz:g}hz", camera_hz, size)
    return with_raw_camera(bag, work / "clean", HIGH)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=600.0, help="s of playing (default: 600)")
    parser.add_argument("--bag", type=Path, default=HERE.parent / "bags" / "episode_0901_drop")
    parser.add_argument("--camera-hz", type=float, default=30.0,
                        help="camera rate the bag's frames are repeated at (default: 30; 0: the bag's own frames)")
    parser.add_argument("--size", type=frame_size, default=(640, 480),
                        help="camera frame size with --camera-hz, WIDTHxHEIGHT (default: 640x480)")
    parser.add_argument("--per-kind", type=int, default=3, help="bad messages of each kind per topic and play")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="without the CPU hog beside the node")
    parser.add_argument("--keep", action="store_true", help="keep the work folder (bags, node log; ~400 MB at 30 Hz)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="live_fuzz_"))
    try:
        return fuzz(args, work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


def fuzz(args: argparse.Namespace, work: Path) -> int:
    """One bench run in `work`: the clean bag, its offline annotation, the plays, the verdict (exit code)."""
    clean = clean_bag(args.bag, work, args.camera_hz, args.size)
    offline = offline_annotation(clean, work, load_preset("trossen_aloha"))
    play_s = (offline.tick_ns[-1] - offline.tick_ns[0]) / NS + 1 + PLAY_EXTRA_S
    plays = max(1, round(args.duration / play_s))
    streams = (f"cameras at {args.camera_hz:g} Hz x {args.size[0]}x{args.size[1]}" if args.camera_hz
               else "cameras as recorded")
    print(f"{plays} plays of {args.bag.name}, {streams} ({play_s:.1f} s each), {args.per_kind} bad messages per "
          f"kind, topic and play; work in {work}" + (" (kept)" if args.keep else ""), flush=True)
    with contextlib.nullcontext() if args.no_hog else cpu_hog(bound_s=args.duration + 600):
        run = run_live_fuzz(clean, work, HERE / "live_fuzz_publisher.py", plays=plays, per_kind=args.per_kind,
                            seed=args.seed, timeout_s=args.duration * 1.5 + 180)
    v = judge(run, offline)
    print("\n".join(kind_rows(v)) + "\n")
    print("\n".join(run_rows(v, run.wall_s, run.alive, run.rss_mb, sum(v.good_sent.values()), sum(v.sent.values()))))
    wrong = failures(v, run.alive)
    for line in wrong:
        print(f"FAILED: {line}", file=sys.stderr)
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())

"""`arm`: the user's command line. Subcommands: `sim record`, `inspect`.

Every error a user can cause (a bad path, a missing topic, a malformed preset) ends in one line
on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from arm_ros.errors import ArmError
from arm_ros.presets import DEFAULT_PRESET

EXAMPLES = {
    "sim record": """examples:
  arm sim record --out data/sim --episodes 25
  arm sim record --out data/eval --episodes 10 --seed-start 500 --variants drop,regrasp
  arm sim record --out bags --episodes 1 --variants regrasp --width 320 --height 240 --camera-hz 5""",
    "inspect": """examples:
  arm inspect bags/
  arm inspect run1.mcap --preset agilex --max-age 0.3
  arm inspect my_bags/ --preset ./my_robot.yaml --stamp-source receive""",
}


def _add_sampling_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=DEFAULT_PRESET,
                   help=f"topic preset name or YAML path (default: {DEFAULT_PRESET})")
    p.add_argument("--rate-hz", type=float, default=1.0, help="tick rate (default: 1.0, the paper's)")
    p.add_argument("--max-age", type=float, default=0.5, metavar="S",
                   help="a tick is skipped when a stream's latest message is older than this (default: 0.5 s)")
    p.add_argument("--stamp-source", choices=("header", "receive"), default="header",
                   help="judge message times by header stamp or receive (bag log) time (default: header)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="arm", description="ARM reward modelling for bimanual ALOHA robots.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every warning as it happens")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("sim", help="ALOHA MuJoCo sim: record scripted episodes with ground truth")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    rec = sim_sub.add_parser("record", help="record transfer-cube episodes as rosbag2 MCAP + truth sidecars",
                             epilog=EXAMPLES["sim record"], formatter_class=argparse.RawDescriptionHelpFormatter)
    rec.add_argument("--out", required=True, type=Path, help="output folder")
    rec.add_argument("--episodes", type=int, default=25, help="number of episodes (default: 25)")
    rec.add_argument("--seed-start", type=int, default=0, help="first seed; seeds below 1000 are for the "
                     "project's own data (default: 0)")
    rec.add_argument("--eval-seeds", action="store_true", help="allow seeds >= 1000 (kept for external evaluation)")
    rec.add_argument("--variants", default="success,drop,regrasp,stall,miss",
                     help="comma-separated variants, cycled in order (default: all five)")
    rec.add_argument("--slowdown", type=float, nargs=2, default=(1.0, 2.0), metavar=("MIN", "MAX"),
                     help="motion slowdown drawn per episode; 1 = script speed (default: 1.0 2.0)")
    rec.add_argument("--camera-hz", type=float, default=10.0, help="camera rate (default: 10; joints are 50 Hz)")
    rec.add_argument("--width", type=int, default=640)
    rec.add_argument("--height", type=int, default=480)
    rec.add_argument("--format", choices=("jpeg", "raw"), default="jpeg",
                     help="CompressedImage JPEG or raw rgb8 Image (default: jpeg)")
    rec.add_argument("--workers", type=int, default=2, help="parallel sim processes (default: 2)")

    ins = sub.add_parser("inspect", help="show how a bag maps to the preset and its causal 1 Hz ticks",
                         epilog=EXAMPLES["inspect"], formatter_class=argparse.RawDescriptionHelpFormatter)
    ins.add_argument("paths", nargs="+", metavar="PATH", help="bag directories, .mcap files, or folders of them")
    _add_sampling_args(ins)
    return parser


def cmd_sim_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from arm_ros.sim.record import EVAL_SEED_START, plan, record_all
    from arm_ros.sim.script import VARIANTS

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        raise ArmError(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    if args.seed_start + args.episodes > EVAL_SEED_START and not args.eval_seeds:
        raise ArmError(f"seeds {args.seed_start}..{args.seed_start + args.episodes - 1} reach {EVAL_SEED_START}+, "
                       "which are kept for external evaluation; pass --eval-seeds to use them")
    specs = plan(args.episodes, args.seed_start, variants, tuple(args.slowdown), camera_hz=args.camera_hz,
                 width=args.width, height=args.height, image_format=args.format)
    rows = []
    for summary in tqdm(record_all(specs, args.out, args.workers), total=len(specs), unit="episode",
                        desc="recording", file=sys.stderr):
        rows.append(summary)
    print(f"{'episode':32} {'variant':8} {'slowdown':>8} {'length':>8} {'success':>8}")
    for s in rows:
        print(f"{s['name']:32} {s['variant']:8} {s['slowdown']:8.2f} {s['duration_s']:7.1f}s {str(s['success']):>8}")
    print(f"{len(rows)} episodes in {args.out} ({sum(s['success'] for s in rows)} successful)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from arm_ros.bagio import EpisodeReader, find_bags
    from arm_ros.episode import NS
    from arm_ros.presets import load_preset

    preset = load_preset(args.preset)
    bags = find_bags(args.paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(args.paths)}")
    failed = 0
    for bag in bags:
        try:
            with EpisodeReader(bag, preset, rate_hz=args.rate_hz, max_age_s=args.max_age,
                               stamp_source=args.stamp_source) as reader:
                print(f"{bag}  ({(reader.end_ns - reader.start_ns) / NS:.1f} s, preset {preset.name})")
                for key, (topic, msgtype, conns) in reader.streams.items():
                    print(f"  {key:28} {topic}  [{msgtype.split('/')[-1]}, {sum(c.msgcount for c in conns)} msgs]")
                ticks = list(reader.ticks())
                valid = [t for t in ticks if t.valid]
                print(f"  ticks at {args.rate_hz:g} Hz: {len(ticks)} ({len(valid)} valid)")
                for w in reader.warnings:
                    print(f"  warning: {w}")
        except ArmError as exc:
            failed += 1
            print(f"{bag}: error: {exc}", file=sys.stderr)
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR, format="%(levelname)s %(message)s")
    handlers = {("sim", "record"): cmd_sim_record, ("inspect", None): cmd_inspect}
    try:
        return handlers[(args.command, getattr(args, "sim_command", None))](args)
    except ArmError as exc:
        print(f"arm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("arm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

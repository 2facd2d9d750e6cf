"""`arm inspect`, `arm play`, `arm cut` and `arm reindex`: looking at bags, replaying them over DDS, cutting
fragments, writing the metadata a recording lacks."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from arm_ros.cli.common import add_sampling_args, command, naming, sampling_from
from arm_ros.core.errors import ArmError


def register(sub: argparse._SubParsersAction) -> None:
    ins = command(sub, "inspect", "show how a bag maps to the preset and its causal 1 Hz ticks", """\
  arm inspect bags/
  arm inspect run1.mcap --preset agilex --max-age 0.3
  arm inspect my_bags/ --preset ./my_robot.yaml --stamp-source receive""")
    ins.add_argument("paths", nargs="+", metavar="PATH",
                     help="bag directories, .mcap files, LeRobot v3 dataset roots, or folders of them")
    add_sampling_args(ins, rate_default=1.0)
    ins.set_defaults(handler=cmd_inspect)

    pl = command(sub, "play", "publish a bag's messages with their original timing (rclpy)", """\
  arm play bags/episode_0900_regrasp --clock          # with use_sim_time on the nodes
  arm play run1.mcap --rate 4 --topics /follower_left/joint_states""")
    pl.add_argument("bag", type=Path, help="a rosbag2 directory or .mcap file")
    pl.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default: 1.0)")
    pl.add_argument("--clock", action="store_true", help="publish bag time on /clock")
    pl.add_argument("--topics", nargs="*", default=None, help="only these topics")
    pl.add_argument("--wait", type=float, default=5.0, metavar="S",
                    help="wait up to S seconds for a subscriber before starting (default: 5)")
    pl.set_defaults(handler=cmd_play)

    cu = command(sub, "cut", "cut the takeover segments of an intervention log out of a bag as fragments "
                 "(each with a .fragment.json sidecar: source, times, progress before and after)", """\
  arm cut rollout_07 --log interventions_log.parquet --out fragments/
  arm annotate fragments/ --fragment --out out/fragments    # progress starts at each progress_before""")
    cu.add_argument("bag", type=Path)
    cu.add_argument("--log", type=Path, required=True, help="intervention_monitor's log (Parquet)")
    cu.add_argument("--out", type=Path, required=True)
    cu.add_argument("--episode", default=None, help="only takeovers logged for this episode name")
    cu.add_argument("--margin", type=float, default=0.0, metavar="S", help="seconds added before and after")
    cu.set_defaults(handler=cmd_cut)

    ri = command(sub, "reindex", "write the metadata.yaml a recording lacks, beside a copy of its files", """\
  arm reindex rec_killed/ --out rec_fixed/       # split files rec_0.mcap, rec_1.mcap ... without metadata
  arm reindex compressed/ --out readable/        # .db3.zstd / .mcap.zstd files without metadata
  arm reindex paused/ --out one/ --files a.mcap b.mcap    # files with a gap between them, as one recording
  arm annotate readable/ --out out/readable""")
    ri.add_argument("bag", type=Path, help="the directory that holds the recording's .mcap/.db3(.zstd) files")
    ri.add_argument("--out", type=Path, required=True, help="a new directory for the copy (the input is not changed)")
    ri.add_argument("--files", nargs="+", default=None, metavar="FILE",
                    help="the recording's files in order, when they do not chain in time by themselves")
    ri.set_defaults(handler=cmd_reindex)


def cmd_inspect(args: argparse.Namespace) -> int:
    from arm_ros.core.presets import load_preset
    from arm_ros.core.time import NS
    from arm_ros.io import find_bags
    from arm_ros.io.episodes import open_episode
    from arm_ros.io.reader import notice_log

    preset = load_preset(args.preset)
    bags = find_bags(args.paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(args.paths)}")
    if not args.verbose:  # every warning, notices included, is listed under its bag below
        notice_log.setLevel(logging.ERROR)
    failed = 0
    for bag in bags:
        try:
            with open_episode(bag, preset, sampling_from(args, 1.0)) as reader:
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
            print(f"arm: error: {naming(bag, exc)}", file=sys.stderr)
    return 1 if failed else 0


def cmd_play(args: argparse.Namespace) -> int:
    from arm_ros.core.time import NS
    from arm_ros.nodes.player import play

    sent, late = play(args.bag, args.rate, args.clock, args.topics, args.wait)
    print(f"published {sent} messages from {args.bag}")
    for span in late:  # a node on this clock saw these messages late, as they were
        print(f"arm play: warning: fell behind the recording by up to {span.worst_s:.2f} s over bag time "
              f"{span.start_ns / NS:.3f}-{span.end_ns / NS:.3f} s (the CPU was busy)", file=sys.stderr)
    return 0


def cmd_cut(args: argparse.Namespace) -> int:
    from arm_ros.io.fragments import cut_fragments, takeovers

    segments = takeovers(args.log, args.episode)
    if not segments:
        raise ArmError(f"{args.log}: no completed takeover{' for ' + args.episode if args.episode else ''}")
    for path in cut_fragments(args.bag, segments, args.out, args.margin):
        print(path)
    return 0


def cmd_reindex(args: argparse.Namespace) -> int:
    from arm_ros.io.reindex import reindex

    done = reindex(args.bag, args.out, args.files)
    for note in done.damage:
        print(f"warning: {note}", file=sys.stderr)
    print(f"{done.path}: {len(done.files)} file{'s' if len(done.files) > 1 else ''} "
          f"({', '.join(done.files)}), {done.message_count} messages on {done.topics} topics, metadata.yaml written")
    return 0

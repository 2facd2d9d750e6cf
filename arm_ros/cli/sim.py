"""`arm sim record`: scripted ALOHA episodes (transfer cube, the long-horizon task, the insertion) as rosbag2 MCAP with
ground truth beside them (docs/sim.md)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arm_ros.cli.common import command
from arm_ros.core.errors import ArmError
from arm_ros.sim.scene import RIGS
from arm_ros.sim.tasks import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="ALOHA MuJoCo sim: record scripted episodes with ground truth")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    rec = command(sim_sub, "record", "record scripted episodes (transfer, long) as rosbag2 MCAP + truth sidecars", """\
  arm sim record --out data/sim --episodes 25
  arm sim record --out data/eval --episodes 10 --seed-start 500 --variants drop,regrasp
  arm sim record --out bags --episodes 1 --variants regrasp --width 320 --height 240 --camera-hz 5
  arm sim record --out data/moved --episodes 40 --rig moved --slowdown 2.7 3.3 --width 224 --height 224
  arm sim record --out data/warped --episodes 40 --rig moved --slowdown 2.7 3.3 --warp 3 --width 224 --height 224
  arm sim record --out data/long --task long --episodes 13 --slowdown 2.7 3.3 --warp 3 --width 224 --height 224""")
    rec.add_argument("--out", required=True, type=Path, help="output folder")
    rec.add_argument("--episodes", type=int, default=25, help="number of episodes (default: 25)")
    rec.add_argument("--seed-start", type=int, default=0, help="first seed; seeds below 1000 are for the "
                     "project's own data (default: 0)")
    rec.add_argument("--eval-seeds", action="store_true", help="allow seeds >= 1000 (kept for external evaluation)")
    rec.add_argument("--task", choices=tuple(TASKS), default="transfer",
                     help="transfer (the cube, right to left), long (three transfers with set-downs between, "
                          "about 125-150 s at slowdown 3) or insertion (the peg into the socket, both arms) "
                          "(default: transfer)")
    rec.add_argument("--variants", default=None,
                     help="comma-separated variants, cycled in order (default: all of the task's: transfer "
                          "success,drop,regrasp,stall,miss, and letgo when named; long success and "
                          "drop/regrasp/stall/miss in stage 1, 2 or 3, e.g. drop2)")
    rec.add_argument("--slowdown", type=float, nargs=2, default=(1.0, 2.0), metavar=("MIN", "MAX"),
                     help="motion slowdown drawn per episode; 1 = script speed (default: 1.0 2.0)")
    rec.add_argument("--warp", type=float, default=1.0, metavar="W",
                     help="uneven pace: the script's rate redrawn every sim second, log-uniform in [1/W, W], "
                          "with the episode's mean slowdown kept (1 = even; docs/sim.md) (default: 1)")
    rec.add_argument("--camera-hz", type=float, default=10.0, help="camera rate (default: 10; joints are 50 Hz)")
    rec.add_argument("--width", type=int, default=640)
    rec.add_argument("--height", type=int, default=480)
    rec.add_argument("--format", choices=("jpeg", "raw"), default="jpeg",
                     help="CompressedImage JPEG or raw rgb8 Image (default: jpeg)")
    rec.add_argument("--rig", choices=tuple(RIGS), default="default",
                     help="camera placement: default (the sample bags' and the bundled model's), or moved "
                          "(every camera elsewhere, for cold-start checks) (default: default)")
    rec.add_argument("--workers", type=int, default=2, help="parallel sim processes (default: 2)")
    rec.add_argument("--policy-data", action="store_true",
                     help="also write <episode>.policy.npz: joint state, cube pose and action per control step, "
                          "for policy training (docs/awbc_experiment.md)")
    rec.set_defaults(handler=cmd_sim_record)


def cmd_sim_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from arm_ros.sim.record import EVAL_SEED_START, plan, record_all

    task = TASKS[args.task]
    variants = ([v.strip() for v in args.variants.split(",") if v.strip()] if args.variants is not None
                else list(task.variants))
    unknown = [v for v in variants if v not in task.all_variants]
    if unknown or not variants:
        raise ArmError(f"unknown variants {unknown} of task {task.name}; choose from {', '.join(task.all_variants)}")
    if args.seed_start + args.episodes > EVAL_SEED_START and not args.eval_seeds:
        raise ArmError(f"seeds {args.seed_start}..{args.seed_start + args.episodes - 1} reach {EVAL_SEED_START}+, "
                       "which are kept for external evaluation; pass --eval-seeds to use them")
    if args.warp < 1:
        raise ArmError(f"--warp must be >= 1 (1 = even pace), got {args.warp}")
    specs = plan(args.episodes, args.seed_start, variants, tuple(args.slowdown), task=args.task, warp=args.warp,
                 camera_hz=args.camera_hz, width=args.width, height=args.height, image_format=args.format, rig=args.rig,
                 policy_data=args.policy_data)
    rows = []
    for summary in tqdm(record_all(specs, args.out, args.workers), total=len(specs), unit="episode",
                        desc="recording", file=sys.stderr):
        rows.append(summary)
    print(f"{'episode':32} {'variant':8} {'slowdown':>8} {'length':>8} {'success':>8}")
    for s in rows:
        sim = s["sim"]
        print(f"{s['episode']:32} {sim['variant']:8} {sim['slowdown']:8.2f} {sim['duration_s']:7.1f}s "
              f"{str(s['success']):>8}")
    print(f"{len(rows)} episodes in {args.out} ({sum(s['success'] for s in rows)} successful)")
    return 0

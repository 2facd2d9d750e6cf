"""`arm calibrate`: int8 calibration of a clip checkpoint's OpenVINO vision tower on the user's own bags.

`arm annotate --encoder-backend openvino --precision int8` (or `auto` where it picks int8)
calibrates by itself on the first steps of the bags it annotates when nothing is cached; this
command does it ahead of time, for the live node (which has no bags to calibrate on) or to
recalibrate on other frames. The graph is cached beside the checkpoint (pipeline.backends).
"""
from __future__ import annotations

import argparse

from arm_ros.cli.common import add_cache_args, add_sampling_args, command, sampling_from


def register(sub: argparse._SubParsersAction) -> None:
    cal = command(sub, "calibrate", "calibrate the int8 OpenVINO CLIP tower on your bags (cached by the checkpoint)",
                  """\
  arm calibrate demos/ --model models/my_clip_arm --preset trossen_aloha
  arm calibrate demos/ep_01 demos/ep_02 --model models/my_clip_arm --steps 80""")
    cal.add_argument("paths", nargs="+", metavar="BAG", help="bag directories, .mcap files, or folders of them")
    cal.add_argument("--model", required=True, help="a checkpoint with the clip encoder")
    cal.add_argument("--clip-path", default=None, help="override the checkpoint's CLIP path")
    cal.add_argument("--steps", type=_positive, default=40,
                     help="valid steps to read, from the first bags (default: 40; every fifth, up to 8, is held out "
                          "for the equivalence gate)")
    add_sampling_args(cal)
    add_cache_args(cal)
    cal.set_defaults(handler=cmd_calibrate)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def cmd_calibrate(args: argparse.Namespace) -> int:
    from arm_ros.core.presets import load_preset
    from arm_ros.core.resources import resolve_model
    from arm_ros.pipeline.backends import calibrate, calibration_steps, try_precision
    from arm_ros.pipeline.engine import load_engine

    checkpoint = resolve_model(args.model)
    engine = load_engine(checkpoint, threads=args.threads, clip_path=args.clip_path)  # the torch fp32 reference
    preset = load_preset(args.preset)
    user = calibration_steps(args.paths, preset, tuple(engine.cfg.image_size), sampling_from(args, engine.cfg.rate_hz),
                             args.cache, n=args.steps)
    ir = calibrate(engine.model, checkpoint, user)
    _, result = try_precision(engine.model, checkpoint, "int8", user=user, threads=args.threads)
    print(f"int8 tower calibrated on {int((~user.held_out).sum())} of {len(user.images)} steps from "
          f"{len(user.sources)} bag(s): {ir.parent}")
    print(f"equivalence gate {'passed' if result.passed else 'REFUSED'}: {result}")
    if not result.passed:
        print("the openvino backend will fall back to the next precision; calibrate on more, and more varied, frames")
    return 0 if result.passed else 1

"""`arm export lerobot`: bags -> a LeRobot v3.0 dataset, with sarm_progress.parquet for lerobot-train when a
model is given (pipeline.export)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from arm_ros.cli.common import add_runtime_args, add_sampling_args, add_task_args, command, sampling_from, task_choice
from arm_ros.core.errors import ArmError
from arm_ros.core.presets import CAMERAS
from arm_ros.io.lerobot_write import VIDEO_CHOICES
from arm_ros.pipeline.weights import WeightOptions


def register(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("export", help="write bags as a dataset another trainer reads")
    kinds = ex.add_subparsers(dest="kind", required=True, metavar="KIND")
    lr = command(kinds, "lerobot", "a LeRobot v3.0 dataset, frame for frame what `arm annotate --fps F` weighs", """\
  arm export lerobot bags/ --preset trossen_aloha --fps 30 --task "transfer the cube" --out datasets/cube
  arm export lerobot bags/ --fps 30 --size 64x48 --video h264 --cameras high --out datasets/small
  arm export lerobot bags/ --fps 30 --model models/my_arm --horizon 100 --out datasets/rabc  # + sarm_progress""")
    lr.add_argument("paths", nargs="+", metavar="BAG", help="bag directories, .mcap files, or folders of them")
    lr.add_argument("--out", type=Path, required=True, metavar="ROOT", help="the dataset's root (new or empty)")
    lr.add_argument("--fps", type=float, required=True, help="frame rate: frames t0 + k / fps, as arm annotate --fps")
    lr.add_argument("--size", type=_size, default=None, metavar="WxH", help="resize images (default: the bag's own)")
    lr.add_argument("--video", choices=VIDEO_CHOICES, default="av1",
                    help="video codec, or none: PNG images in the data parquet (default: av1, as LeRobot)")
    lr.add_argument("--cameras", nargs="+", choices=CAMERAS, default=list(CAMERAS), help="cameras to export")
    lr.add_argument("--robot-type", default=None, help="info.json robot_type (default: the preset's name)")
    lr.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    lr.add_argument("--horizon", type=int, default=WeightOptions.horizon,
                    help="with --model: RA-BC's horizon, the policy's chunk_size in LeRobot "
                         f"(default: {WeightOptions.horizon})")
    lr.add_argument("--kappa", type=float, default=WeightOptions.kappa, help="with --model: RA-BC's kappa")
    add_task_args(lr)
    add_sampling_args(lr)
    add_runtime_args(lr)
    next(a for a in lr._actions if a.dest == "model").help = (
        "also annotate with this checkpoint: sarm_progress.parquet in ROOT (default: no model, no annotation)")
    lr.set_defaults(handler=cmd_export_lerobot)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 64x48, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h


def cmd_export_lerobot(args: argparse.Namespace) -> int:
    from arm_ros.core.presets import load_preset
    from arm_ros.pipeline.export import ANNOTATION_DIR, ExportOptions, export_lerobot

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's banner and notes on every stream: errors only
    opts = ExportOptions(fps=args.fps, size=args.size, video=args.video, cameras=tuple(args.cameras),
                         tasks=task_choice(args), overwrite=args.overwrite, robot_type=args.robot_type)
    preset, engine, annotate_into = load_preset(args.preset), None, None
    sampling = sampling_from(args, 1.0)
    if args.model is not None:
        from arm_ros.cli.common import setup_inference

        engine, preset, sampling = setup_inference(args)
        if args.task is not None:
            engine.task_of(args.task)  # a cnn model refuses an instruction it does not know: before any bag is read
        annotate_into = _annotator(args, engine, preset, sampling, opts)
    result = export_lerobot(args.paths, args.out, preset, opts, sampling,
                            known_tasks=engine.cfg.tasks if engine else (), annotate_into=annotate_into)
    print(f"{'episode':32} {'frames':>7} {'index':>13}  task")
    for e in result.episodes:
        print(f"{e.name:32} {e.frames:>7} {f'{e.index_from}..{e.index_from + e.frames}':>13}  {e.task}")
    action = {"leader": "the leader arms", "next_state": "the next frame's follower state (no leader topics)"}
    print(f"{len(result.episodes)} episodes, {sum(e.frames for e in result.episodes)} frames at {args.fps:g} fps, "
          f"action from {action[result.action]}, video {args.video}, in {args.out}/")
    if engine is not None:
        print(f"sarm_progress.parquet (model {engine.model_id}) in {args.out}/, the annotation in "
              f"{args.out / ANNOTATION_DIR}/")
    return 0


def _annotator(args: argparse.Namespace, engine, preset, sampling, opts):
    """annotate_into(root): the bags annotated for RA-BC at the dataset's fps, checked against the dataset
    just written in root (pipeline.annotate, its --dataset-episodes check), in root/arm_annotation."""
    from arm_ros.pipeline.annotate import AnnotateOptions, annotate
    from arm_ros.pipeline.export import ANNOTATION_DIR

    def annotate_into(root: Path) -> Path:
        weights = WeightOptions(horizon=args.horizon, rule="rabc", kappa=args.kappa, fps=args.fps,
                                dataset_episodes=root)
        out = root / ANNOTATION_DIR
        _, failures = annotate(args.paths, out, engine, preset,
                               AnnotateOptions(weights=weights, plots=False, mcap=False, tasks=opts.tasks),
                               sampling=sampling, cache_dir=args.cache)
        if failures:
            bag, error = next(iter(failures.items()))
            raise ArmError(f"{bag}: cannot be annotated, so the dataset would have no progress for it ({error})")
        return out

    return annotate_into

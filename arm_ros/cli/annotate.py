"""`arm annotate`: recorded bags -> progress, AW-BC weights, ArmReward MCAP and plots (pipeline.annotate)."""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

from arm_ros.cli.common import (
    add_runtime_args,
    add_sampling_args,
    add_task_args,
    command,
    naming,
    setup_inference,
    task_choice,
)
from arm_ros.core import awbc, progress
from arm_ros.pipeline import annotation
from arm_ros.pipeline.weights import WeightOptions


def register(sub: argparse._SubParsersAction) -> None:
    an = command(sub, "annotate", "progress, AW-BC weights and ArmReward streams for recorded bags", """\
  arm annotate bags/ --preset trossen_aloha --out out/demo
  arm annotate demos/*.mcap --model models/my_arm --out out/demos --horizon 50
  arm annotate demos/ --rule rabc --horizon 50 --fps 30 --dataset-episodes my_dataset/ --out out/rabc
  arm annotate fragments/ --fragment --stats-from out/demos --out out/fragments   # on the demos' scale
  arm annotate demos/ --mode causal --out out/causal        # exactly what the live node would publish
  arm annotate mixed/ --task-map tasks.yaml --out out/mixed  # each bag scored as its own task
  arm annotate my_lerobot_dataset/ --preset lerobot_aloha --into-dataset --out out/ds  # RA-BC's input in it
  arm annotate unlabelled/ --emit-labels --label-confidence 0.9 --out out/pseudo
  arm annotate /shared/fleet/ --ray auto --out /shared/annotations   # on a Ray cluster (arm_ros[ray])""")
    an.add_argument("paths", nargs="+", metavar="PATH",
                    help="bag directories, .mcap files, LeRobot v3 dataset roots (their episodes), or folders of them")
    an.add_argument("--out", type=Path, default=Path("annotations"), help="output folder (default: annotations)")
    an.add_argument("--mode", choices=annotation.MODES, default=annotation.MODES[0],
                    help="paper's parallel MIMO windows, or the live node's causal sliding window (default: mimo)")
    an.add_argument("--progress-mode", choices=progress.MODES, default=progress.ScorerSettings.progress_mode)
    an.add_argument("--fragment", action="store_true",
                    help="bags are DAgger fragments that start mid-task, at their .fragment.json's progress_before")
    an.add_argument("--horizon", type=int, default=WeightOptions.horizon,
                    help="action horizon in frames; for rabc, the policy's chunk_size in LeRobot "
                         f"(default: {WeightOptions.horizon})")
    an.add_argument("--rule", choices=awbc.RULES, default=WeightOptions.rule,
                    help="weights: the paper's length-adaptive AW-BC, its statistical clamp alone, or LeRobot's "
                         f"RA-BC exactly (default: {WeightOptions.rule})")
    an.add_argument("--kappa", type=float, default=WeightOptions.kappa,
                    help=f"RA-BC's kappa (LeRobot's rabc_kappa; default: {WeightOptions.kappa:g})")
    an.add_argument("--fps", type=float, default=None,
                    help="resample frames at this rate, as the LeRobot dataset has them (frame_index = "
                         "round((t - t0) * fps)); default: one frame per message of the first state topic")
    an.add_argument("--dataset-episodes", type=Path, default=None, metavar="FILE",
                    help="a LeRobot dataset, its meta/episodes parquet (or episodes.jsonl), or a CSV with a length "
                         "column: refuse unless its fps (meta/info.json) is --fps and every episode has the "
                         "annotation's frame count and index range (dataset_from_index/dataset_to_index)")
    an.add_argument("--into-dataset", action="store_true",
                    help="the PATHs being one LeRobot dataset: also write sarm_progress.parquet into its root, on its "
                         "frames and global index, where lerobot-train looks for it (the one write into an input)")
    an.add_argument("--stats-from", type=Path, default=None, metavar="DIR",
                    help="weigh on the statistics (L_mean, mu, sigma) of an earlier annotation's awbc_stats.json")
    an.add_argument("--emit-labels", action="store_true",
                    help="also write pseudo-labels to OUT/labels/, for retraining with arm train --labels OUT/labels")
    an.add_argument("--label-confidence", type=float, default=0.9,
                    help="pseudo-labels only where the interval's class probability reaches this; null elsewhere "
                         "(default: 0.9)")
    an.add_argument("--no-plots", action="store_true")
    an.add_argument("--no-mcap", action="store_true")
    an.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS|auto|local",
                    help="annotate on Ray: a cluster address, auto (the cluster `ray start` made here), local "
                         "(start one on this machine); bare --ray does what ray.init() does. The bags and the "
                         "model must be at paths every node reaches (docs/scaling.md)")
    an.add_argument("--ray-workers", type=int, default=None, metavar="N",
                    help="Ray actors, each holding the model (default: one per GPU, else one per --threads CPUs)")
    add_task_args(an)
    add_sampling_args(an)
    add_runtime_args(an)
    an.set_defaults(handler=cmd_annotate)


def cmd_annotate(args: argparse.Namespace) -> int:
    import numpy as np
    import pyarrow.parquet as pq

    from arm_ros.pipeline.annotate import AnnotateOptions, annotate

    choice = task_choice(args)
    engine, preset, sampling = setup_inference(args)
    weights = WeightOptions(horizon=args.horizon, rule=args.rule, kappa=args.kappa, fps=args.fps,
                            stats_from=args.stats_from, dataset_episodes=args.dataset_episodes)
    opts = AnnotateOptions(mode=args.mode, scoring=progress.ScorerSettings(args.progress_mode), weights=weights,
                           fragment=args.fragment,
                           emit_labels=args.label_confidence if args.emit_labels else None,
                           plots=not args.no_plots, mcap=not args.no_mcap, tasks=choice,
                           into_dataset=args.into_dataset)
    annotations, failures = annotate(args.paths, args.out, engine, preset, opts, sampling=sampling,
                                     cache_dir=args.cache, runner=_ray_runner(args))
    if annotations:
        weights = pq.read_table(args.out / "awbc_weights.parquet", columns=["episode", "weight"]).to_pydict()
        by_ep: dict[str, list[float]] = {}
        for ep, w in zip(weights["episode"], weights["weight"]):
            by_ep.setdefault(ep, []).append(w)
        print(f"{'episode':32} {'ticks':>7} {'success':>8} {'final progress':>15} {'mean progress':>14} {'mean weight':>12}")
        for a in annotations:
            print(f"{a.episode:32} {int(a.valid.sum()):>3}/{len(a.valid):<3} {('yes' if a.success else 'no'):>8} "
                  f"{a.progress[-1]:15.2f} {a.progress.mean():14.2f} {np.mean(by_ep[a.episode]):12.2f}")
        every = np.asarray(weights["weight"])
        print(f"weights (--rule {args.rule} --horizon {args.horizon}): {len(every)} frames, mean {every.mean():.3f}, "
              f"{np.mean(every == 0):.1%} at 0, {np.mean(every == 1):.1%} at 1")
        tasks = Counter(a.task for a in annotations)
        for task, n in tasks.items() if len(tasks) > 1 else ():  # a mixed folder: how many of each
            print(f"task {task!r}: {n} episode{'s' if n > 1 else ''}")
        print(f"{len(annotations)} episodes, {sum(a.success for a in annotations)} predicted successful, "
              f"model {engine.model_id}, outputs in {args.out}/")
    for bag, error in failures.items():
        print(f"skipped {naming(bag, error)}", file=sys.stderr)
    return 1 if failures else 0


def _ray_runner(args: argparse.Namespace):
    """The Ray runner `--ray` asks for, else None (annotate in this process). Its workers build the
    driver's engine (checkpoint, precision, backend) on their own device."""
    if args.ray is None:
        return None
    from arm_ros.pipeline.distributed import RayRunner

    return RayRunner(args.ray, threads=args.threads or 1, workers=args.ray_workers)

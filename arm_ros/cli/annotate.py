"""`arm annotate`: recorded bags -> progress, AW-BC weights, ArmReward MCAP and plots (pipeline.annotate)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arm_ros.cli.common import (
    add_runtime_args,
    add_sampling_args,
    command,
    setup_inference,
)


def register(sub: argparse._SubParsersAction) -> None:
    an = command(sub, "annotate", "progress, AW-BC weights and ArmReward streams for recorded bags", """\
  arm annotate bags/ --preset trossen_aloha --out out/demo
  arm annotate demos/*.mcap --model models/my_arm --out out/demos --horizon 50
  arm annotate demos/ --mode causal --out out/causal        # exactly what the live node would publish
  arm annotate unlabelled/ --emit-labels --label-confidence 0.9 --out out/pseudo""")
    an.add_argument("paths", nargs="+", metavar="PATH", help="bag directories, .mcap files, or folders of them")
    an.add_argument("--out", type=Path, default=Path("annotations"), help="output folder (default: annotations)")
    an.add_argument("--mode", choices=("mimo", "causal"), default="mimo",
                    help="paper's parallel MIMO windows, or the live node's causal sliding window (default: mimo)")
    an.add_argument("--progress-mode", choices=("expected", "argmax"), default="expected")
    an.add_argument("--fragment", action="store_true", help="bags are DAgger fragments that start mid-task")
    an.add_argument("--horizon", type=int, default=32, help="AW-BC action horizon in control frames (default: 32)")
    an.add_argument("--rule", choices=("awbc", "clamp", "rabc"), default="awbc",
                    help="weights: paper's AW-BC table, the plain statistical clamp, or SARM's RA-BC (default: awbc)")
    an.add_argument("--emit-labels", action="store_true", help="also write pseudo-labels (OUT/labels/) for retraining")
    an.add_argument("--label-confidence", type=float, default=0.9, help="pseudo-label threshold (default: 0.9)")
    an.add_argument("--no-plots", action="store_true")
    an.add_argument("--no-mcap", action="store_true")
    add_sampling_args(an)
    add_runtime_args(an)
    an.set_defaults(handler=cmd_annotate)


def cmd_annotate(args: argparse.Namespace) -> int:
    import numpy as np
    import pyarrow.parquet as pq

    from arm_ros.pipeline.annotate import AnnotateOptions, annotate

    engine, preset, sampling = setup_inference(args)
    opts = AnnotateOptions(mode=args.mode, progress_mode=args.progress_mode, horizon=args.horizon, rule=args.rule,
                           fragment=args.fragment, emit_labels=args.label_confidence if args.emit_labels else None,
                           plots=not args.no_plots, mcap=not args.no_mcap)
    annotations, failures = annotate(args.paths, args.out, engine, preset, opts, sampling=sampling,
                                     cache_dir=args.cache)
    if annotations:
        weights = pq.read_table(args.out / "awbc_weights.parquet", columns=["episode", "weight"]).to_pydict()
        by_ep: dict[str, list[float]] = {}
        for ep, w in zip(weights["episode"], weights["weight"]):
            by_ep.setdefault(ep, []).append(w)
        print(f"{'episode':32} {'ticks':>7} {'success':>8} {'final progress':>15} {'mean progress':>14} {'mean weight':>12}")
        for a in annotations:
            print(f"{a.episode:32} {int(a.valid.sum()):>3}/{len(a.valid):<3} {('yes' if a.success else 'no'):>8} "
                  f"{a.progress[-1]:15.2f} {a.progress.mean():14.2f} {np.mean(by_ep[a.episode]):12.2f}")
        print(f"{len(annotations)} episodes, {sum(a.success for a in annotations)} predicted successful, "
              f"model {engine.model_id}, outputs in {args.out}/")
    for bag, error in failures.items():
        print(f"skipped {bag}: {error}", file=sys.stderr)
    return 1 if failures else 0

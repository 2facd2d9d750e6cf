"""How well the documented progress reconstruction follows the task, not the clock: the labels' own
reconstruction (tri-state labels + success, as a person gives them, through `core.progress`) against
the sim's physical progress on held-out sim episodes, for each `arm train --step-size`:

- `seconds`: every progressive second adds one step (the paper's count).
- `motion`: a progressive second adds its motion (`core.progress.StepSizes`): how far the 14-D state
  moved in it, in units of the training set's per-joint spread, over the mean motion of a
  progressive training second. A teleoperator who slows down moves less per second.

The statistics are what `arm train` would store (`training.dataset.dataset_statistics` on TRAIN's
episodes, their labels stripped to tri-state + success), applied to EVAL. Rows: overall, per task, by
episode length (< 60 s, 60-120 s, > 120 s), successful and failed, by the stage in which a flaw
happened (long-horizon episodes), and the drift of the causal running progress (the live node's)
before the completion anchor: its mean signed error against the physical progress.

    .venv/bin/python bench/reconstruction_bench.py --train /tmp/rec/train --eval /tmp/rec/eval
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import completion_from_labels
from arm_ros.core.presets import load_preset
from arm_ros.core.progress import RunningProgress, StepSizes, label_progress
from arm_ros.model.config import ModelConfig
from arm_ros.training.config import STEP_SIZES
from arm_ros.training.dataset import Episode, dataset_statistics, load_episodes

IMAGE_SIZE = (32, 24)  # the bench reads states and labels; frames are decoded small


def as_person_labelled(e: Episode) -> Episode:
    """The episode with what a person gives: tri-state + success, no progress."""
    labels = dataclasses.replace(e.labels, progress=None, source="human")
    return dataclasses.replace(e, labels=labels)


def truth_extras(e: Episode) -> dict:
    """The sim block of the episode's truth sidecar (flaw stage, stage starts)."""
    path = e.bag.parent / f"{e.bag.name}.truth.json"
    return json.loads(path.read_text()).get("sim", {}) if path.is_file() else {}


def flaw_stage(e: Episode) -> int | None:
    """The stage (1-based) of a long-horizon episode's flaw: the digit its variant ends with."""
    variant = str(truth_extras(e).get("variant", ""))
    return int(variant[-1]) if variant[-1:].isdigit() and variant != "success" else None


def score(e: Episode, cfg: ModelConfig) -> tuple[float, float | None]:
    """(MSE of the labels' offline reconstruction, mean signed causal error before the anchor)."""
    index = cfg.tasks.index(e.task)
    ref, rho = cfg.task_statistics(index)
    steps: StepSizes = cfg.step_sizes(index)
    sizes = steps.of(e.steps.state, e.steps.valid)
    labels, truth = e.labels.labels, e.labels.progress
    completion = completion_from_labels(labels, e.labels.success)
    offline = label_progress(labels, completion, ref, rho, sizes)
    running = RunningProgress(ref, rho, "argmax", hold=1)
    causal = [running.update(None, completion[0])]
    for k, lab in enumerate(labels):
        causal.append(running.update(np.eye(3)[lab + 1], completion[k + 1], 1.0 if sizes is None else sizes[k]))
    before = completion < 0.5
    drift = float(np.mean(np.asarray(causal)[before] - truth[before])) if before.any() else None
    return float(np.mean((offline - truth) ** 2)), drift


def groups(e: Episode) -> list[str]:
    n = len(e.labels.progress)
    out = ["all", f"task: {e.task}", "length " + ("< 60 s" if n < 60 else "60-120 s" if n <= 120 else "> 120 s"),
           "successful" if e.labels.success else "failed"]
    stage = flaw_stage(e)
    return out + ([f"flaw in stage {stage}"] if stage else [])


def table(eval_eps: Sequence[Episode], cfgs: dict[str, ModelConfig]) -> list[str]:
    rows: dict[str, dict[str, list[tuple[float, float | None]]]] = {}
    for e in eval_eps:
        for mode, cfg in cfgs.items():
            result = score(e, cfg)
            for g in groups(e):
                rows.setdefault(g, {}).setdefault(mode, []).append(result)
    out = ["| episodes | n | " + " | ".join(f"MSE {m} | drift {m}" for m in cfgs) + " |",
           "| --- | ---: | " + " | ".join("---: | ---:" for _ in cfgs) + " |"]
    for g in sorted(rows, key=lambda g: (g != "all", g)):
        cells = []
        for mode in cfgs:
            mses = [m for m, _ in rows[g][mode]]
            drifts = [d for _, d in rows[g][mode] if d is not None]
            cells += [f"{np.mean(mses):.4f}", f"{np.mean(drifts):+.3f}" if drifts else "-"]
        out.append(f"| {g} | {len(rows[g][next(iter(cfgs))])} | " + " | ".join(cells) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", type=Path, nargs="+", required=True, help="sim folders the statistics come from")
    p.add_argument("--eval", type=Path, nargs="+", required=True, help="held-out sim folders (truth beside the bags)")
    p.add_argument("--preset", default="trossen_aloha")
    p.add_argument("--cache", type=Path, default=None, help="decoded-step cache (default: none)")
    args = p.parse_args(argv)
    preset = load_preset(args.preset)
    try:
        train = [as_person_labelled(e) for e in load_episodes(args.train, preset, IMAGE_SIZE, args.cache)]
        tasks = tuple(sorted({e.task for e in train}))
        eval_eps = load_episodes(args.eval, preset, IMAGE_SIZE, args.cache, known=tasks)
    except ArmError as exc:
        print(f"reconstruction_bench: {exc}", file=sys.stderr)
        return 2
    if any(e.labels.progress is None for e in eval_eps):
        print("reconstruction_bench: every held-out bag needs its sim truth (progress) beside it", file=sys.stderr)
        return 2
    cfgs = {mode: ModelConfig(**dataset_statistics(train, step_size=mode)) for mode in STEP_SIZES}
    print(f"{len(train)} training episodes, {len(eval_eps)} held out; " + "; ".join(
        f"{mode}: reference {cfg.ref_progress_steps:.1f}, regress fraction {cfg.regress_fraction:.2f}"
        for mode, cfg in cfgs.items()))
    print("\n".join(table(eval_eps, cfgs)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

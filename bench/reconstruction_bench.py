"""How well the documented progress reconstruction follows the task, not the clock: the labels' own
reconstruction (tri-state labels + success, as a person gives them, through `core.progress`) against
the sim's physical progress on held-out sim episodes, for each `arm train --step-size`:

- `seconds`: every progressive second adds one step (the paper's count).
- `motion`: a progressive second adds its motion (`core.progress.StepSizes`): how far the 14-D state
  moved in it, in units of the training set's per-joint spread, over the mean motion of a
  progressive training second. A teleoperator who slows down moves less per second.

The statistics are what `arm train` would store (`training.dataset.dataset_statistics` on TRAIN's
episodes, their labels stripped to tri-state + success), applied to EVAL. Rows: overall, per task, by
episode length (< 60 s, 60-120 s, > 120 s, and >= 90 ticks), successful and failed, by the stage in which a flaw
happened (long-horizon episodes), and the drift of the causal running progress (the live node's)
before the completion anchor: its mean signed error against the physical progress.

`--model NAME=CKPT` adds, per trained model and in the same rows, the model's own MIMO progress (what
`arm annotate` and `arm eval` give) against the physical progress and against the labels' own
reconstruction (with the model's stored statistics), and the drift of its causal running progress (the
live node's, `arm annotate --mode causal`) before the anchor.

    .venv/bin/python bench/reconstruction_bench.py --train /tmp/rec/train --eval /tmp/rec/eval
    .venv/bin/python bench/reconstruction_bench.py --train /tmp/r22/*/train --eval /tmp/r22/*/eval \
        --model all=/tmp/r22/m_all long=/tmp/r22/m_long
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
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes
from arm_ros.pipeline.cache import encode_cached
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.training.config import STEP_SIZES
from arm_ros.training.dataset import Episode, dataset_statistics, load_episodes
from arm_ros.training.evaluate import labels_own_progress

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
    out += [">= 90 ticks"] if n >= 90 else []  # issue 22's long-horizon bar
    stage = flaw_stage(e)
    return out + ([f"flaw in stage {stage}"] if stage else [])


def model_scores(engine: Engine, eval_eps: Sequence[Episode], preset, cache: Path | None
                 ) -> list[tuple[float, float, float | None]]:
    """Per held-out episode: (MSE of the model's MIMO progress vs physical, vs the labels' own progress,
    mean signed error of its causal running progress before the labels' completion anchor)."""
    eps = load_episodes([e.bag for e in eval_eps], preset, tuple(engine.cfg.image_size), cache, known=engine.cfg.tasks)
    encoded = [EncodedEpisode(e.steps.name, e.steps, encode_cached(engine.encoder, e.steps.images, e.steps.key, cache),
                              task=e.task) for e in eps]
    mimo = annotate_episodes(engine, encoded, AnnotateOptions(mode="mimo"))
    causal = annotate_episodes(engine, encoded, AnnotateOptions(mode="causal"))
    out = []
    for e, m, c in zip(eps, mimo, causal):
        own = labels_own_progress(e, engine.cfg)
        before = completion_from_labels(e.labels.labels, e.labels.success) < 0.5
        drift = float(np.mean(c.progress[before] - e.labels.progress[before])) if before.any() else None
        out.append((float(np.mean((m.progress - e.labels.progress) ** 2)), float(np.mean((m.progress - own) ** 2)),
                    drift))
    return out


def _mean(values: Sequence[float | None], fmt: str) -> str:
    kept = [v for v in values if v is not None]
    return format(float(np.mean(kept)), fmt) if kept else "-"


def table(eval_eps: Sequence[Episode], cfgs: dict[str, ModelConfig],
          models: dict[str, list[tuple[float, float, float | None]]] | None = None) -> list[str]:
    models = models or {}
    rows: dict[str, list[int]] = {}
    for k, e in enumerate(eval_eps):
        for g in groups(e):
            rows.setdefault(g, []).append(k)
    labels = {mode: [score(e, cfg) for e in eval_eps] for mode, cfg in cfgs.items()}
    head = [c for m in cfgs for c in (f"labels ({m}) MSE", "drift")]
    head += [c for n in models for c in (f"{n} MSE", f"{n} vs labels", f"{n} drift")]
    out = ["| episodes | n | " + " | ".join(head) + " |", "| --- | ---: |" + " ---: |" * len(head)]
    for g in sorted(rows, key=lambda g: (g != "all", g)):
        idx = rows[g]
        cells = []
        for mode in cfgs:
            cells += [_mean([labels[mode][k][0] for k in idx], ".4f"), _mean([labels[mode][k][1] for k in idx], "+.3f")]
        for scores in models.values():
            cells += [_mean([scores[k][0] for k in idx], ".4f"), _mean([scores[k][1] for k in idx], ".4f"),
                      _mean([scores[k][2] for k in idx], "+.3f")]
        out.append(f"| {g} | {len(idx)} | " + " | ".join(cells) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", type=Path, nargs="+", required=True, help="sim folders the statistics come from")
    p.add_argument("--eval", type=Path, nargs="+", required=True, help="held-out sim folders (truth beside the bags)")
    p.add_argument("--preset", default="trossen_aloha")
    p.add_argument("--cache", type=Path, default=None, help="decoded-step cache (default: none)")
    p.add_argument("--model", nargs="+", default=[], metavar="NAME=CKPT", help="trained models to add rows for")
    p.add_argument("--threads", type=int, default=None, help="torch threads for --model (default: torch's)")
    args = p.parse_args(argv)
    named = [m.partition("=") for m in args.model]
    if any(not sep or not name for name, sep, _ in named):
        print("reconstruction_bench: --model takes NAME=CKPT", file=sys.stderr)
        return 2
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
    try:
        models = {name: model_scores(load_engine(path, threads=args.threads), eval_eps, preset, args.cache)
                  for name, _, path in named}
    except ArmError as exc:
        print(f"reconstruction_bench: {exc}", file=sys.stderr)
        return 2
    print("\n".join(table(eval_eps, cfgs, models)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

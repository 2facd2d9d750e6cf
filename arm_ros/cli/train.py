"""`arm train` and `arm eval`: fit ARM (or the stage baseline) on labelled bags, and score it on held-out ones."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from arm_ros.cli.common import (
    add_cache_args,
    add_runtime_args,
    add_sampling_args,
    add_task_args,
    command,
    sampling_from,
    setup_inference,
    task_choice,
)
from arm_ros.core import progress
from arm_ros.core.errors import ArmError
from arm_ros.model.config import ENCODERS, ModelConfig
from arm_ros.training.config import DEFAULT_RECIPE, RECIPES, STEP_SIZES, LabelOptions, TrainConfig

RECIPE_FLAGS = {"d_model": "--d-model", "n_layers": "--layers", "n_heads": "--heads", "epochs": "--epochs",
                "max_steps": "--max-steps", "batch_size": "--batch-size", "lr": "--lr", "warmup_steps": "--warmup"}


def add_label_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", nargs="+", default=[], type=Path, metavar="DIR",
                   help="folders of <bag>.labels.json files (e.g. arm annotate --emit-labels' OUT/labels), "
                        "searched before the bags' own folders; human labels win over pseudo-labels")


def register(sub: argparse._SubParsersAction) -> None:
    tr = command(sub, "train", "train ARM on labelled bags (labels beside each bag or in --labels folders)", """\
  arm train data/my_robot --out models/my_arm --preset trossen_aloha          # cold-start defaults
  arm train data/my_robot --labels out/pseudo/labels --out models/my_arm2    # + pseudo-labels
  arm train demos/ --recipe paper --encoder clip --clip-path ~/weights/clip-vit-base-patch32 --out models/arm_clip
  arm train data/sim_train --val data/sim_eval --out /tmp/m --epochs 2 --device cuda
  arm train data/transfer data/insertion --task-map tasks.yaml --out models/two_tasks   # one model, two tasks""")
    tr.add_argument("paths", nargs="+", metavar="PATH", help="training bags, LeRobot v3 dataset roots, or folders of them")
    add_label_args(tr)
    tr.add_argument("--pseudo-weight", type=float, default=LabelOptions.pseudo_weight,
                    help=f"loss weight of pseudo-labelled episodes against a person's (default: "
                         f"{LabelOptions.pseudo_weight})")
    tr.add_argument("--pseudo-confidence", type=float, default=LabelOptions.pseudo_confidence, metavar="P",
                    help="also drop pseudo-labels whose stored probability is below P (default: keep what "
                         "arm annotate --label-confidence kept)")
    tr.add_argument("--pseudo-regress-confidence", type=float, default=LabelOptions.pseudo_regress_confidence,
                    metavar="P",
                    help="keep regressive pseudo-labels from this probability on, a lower bar than "
                         "--pseudo-confidence for the rare class (annotate with --label-confidence <= P; "
                         "default: --pseudo-confidence)")
    tr.add_argument("--val", nargs="*", default=[], metavar="PATH", help="held-out bags for per-epoch metrics")
    tr.add_argument("--val-split", type=float, default=0.0, metavar="FRACTION",
                    help="hold out the last FRACTION of the training bags (by name) when --val is not given")
    add_task_args(tr)
    tr.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    tr.add_argument("--resume", action="store_true",
                    help="continue an interrupted run from OUT.resume/ (its state after the last finished epoch; "
                         "without one, start afresh): the checkpoint equals an uninterrupted run's")
    add_sampling_args(tr, rate_default=1.0)
    tr.add_argument("--recipe", choices=tuple(RECIPES), default=DEFAULT_RECIPE,
                    help="defaults for the flags below marked (recipe): cold-start (tens of episodes; d 128, "
                         "4 layers, 4 heads, 30 epochs within 2200 steps, batch 32, lr 3e-4, 100 warm-up steps) or paper (d 512, "
                         f"8 layers, 8 heads, 2 epochs, batch 64, lr 5e-5, 1000 warm-up) (default: {DEFAULT_RECIPE})")
    tr.add_argument("--encoder", choices=ENCODERS, default=ModelConfig.encoder)
    tr.add_argument("--clip-path", default="", help="local CLIP ViT-B/32 (Hugging Face directory) for --encoder clip")
    tr.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="encoder input size (default: 96 72 for cnn, 224 224 for clip)")
    tr.add_argument("--d-model", type=int, default=None, help="(recipe)")
    tr.add_argument("--layers", type=int, default=None, help="(recipe)")
    tr.add_argument("--heads", type=int, default=None, help="(recipe)")
    tr.add_argument("--window", type=int, default=ModelConfig.window,
                    help=f"causal window in ticks (paper and default: {ModelConfig.window})")
    add_progress_args(tr)
    tr.add_argument("--class-balance", action="store_true",
                    help="weigh each class of the interval loss by the inverse of its share of the labelled "
                         "intervals (a person's), so the rare regressions count as much as progress")
    add_cache_args(tr)
    add_optimiser_args(tr)
    tr.add_argument("--stage-baseline", action="store_true",
                    help="train the SARM-style stage baseline instead (needs ground-truth progress)")
    tr.set_defaults(handler=cmd_train)
    register_eval(sub)


def add_progress_args(tr: argparse.ArgumentParser) -> None:
    """How the progress curve is made from the intervals, and whether the network sees it."""
    tr.add_argument("--anchor-hold", type=int, default=ModelConfig.anchor_hold, metavar="K",
                    help=f"completion must hold K ticks to anchor progress at 1; offline, a run that it then leaves for K "
                         f"ticks does not anchor (default: {ModelConfig.anchor_hold})")
    tr.add_argument("--regress-fraction", type=float, default=None, metavar="RHO",
                    help="progress lost per regressive second (default: measured on labels with progress, else 0.5)")
    tr.add_argument("--step-size", choices=STEP_SIZES, default=TrainConfig.step_size,
                    help="how much a progressive second counts in the progress curve: one step each (seconds) or "
                         "its motion, so a slow second counts less (docs/training.md) "
                         f"(default: {TrainConfig.step_size})")
    tr.add_argument("--progress-input", action="store_true",
                    help="the network also sees how far the task had got before each window (the progress its "
                         "own intervals accumulate; from the labels in training), so the end of a long task and "
                         "the end of its first stage, alike in 5 s, can differ")


def add_optimiser_args(tr: argparse.ArgumentParser) -> None:
    tr.add_argument("--epochs", type=int, default=None, help="(recipe)")
    tr.add_argument("--max-steps", type=int, default=None, metavar="N",
                    help="train fewer whole epochs when --epochs would pass N optimizer steps; 0: no budget (recipe)")
    tr.add_argument("--batch-size", type=int, default=None, help="windows per optimizer step (recipe)")
    tr.add_argument("--lr", type=float, default=None, help="AdamW learning rate (recipe)")
    tr.add_argument("--weight-decay", type=float, default=TrainConfig.weight_decay, help="(paper: 1e-3)")
    tr.add_argument("--warmup", type=int, default=None, help="warm-up steps, capped at 10%% of training (recipe)")
    tr.add_argument("--chunk", type=int, default=TrainConfig.chunk,
                    help=f"ticks encoded together per chunk of windows (default: {TrainConfig.chunk})")
    tr.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    tr.add_argument("--bf16", action="store_true", help="bf16 autocast (faster on CPUs with AMX and on GPUs)")
    tr.add_argument("--no-augment", action="store_true", help="no image (or frozen-feature) augmentation")
    tr.add_argument("--feature-noise", type=float, default=TrainConfig.feature_noise,
                    help=f"frozen features: Gaussian noise (default: {TrainConfig.feature_noise})")
    tr.add_argument("--camera-dropout", type=float, default=TrainConfig.camera_dropout,
                    help=f"frozen features: probability of zeroing a camera's feature per step (default: "
                         f"{TrainConfig.camera_dropout})")
    tr.add_argument("--seed", type=int, default=TrainConfig.seed)


def register_eval(sub: argparse._SubParsersAction) -> None:
    ev = command(sub, "eval", "progress MSE, tri-state accuracy/F1 and success identification on held-out bags", """\
  arm eval data/sim_eval --preset trossen_aloha
  arm eval data/sim_eval --model models/my_arm --baseline models/my_stage --json eval.json
  arm eval held_out/ --model models/two_tasks --task-map tasks.yaml     # per task and overall""")
    ev.add_argument("paths", nargs="+", metavar="PATH", help="held-out bags (or LeRobot dataset roots) with ground truth beside them")
    add_label_args(ev)
    ev.add_argument("--baseline", default=None, help="a stage-baseline checkpoint to evaluate side by side")
    ev.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    ev.add_argument("--mode", choices=progress.MODES, default=progress.ScorerSettings.progress_mode,
                    help=f"accumulate expected increments or argmax classes (default: "
                         f"{progress.ScorerSettings.progress_mode})")
    ev.add_argument("--completion-threshold", type=float, default=progress.ScorerSettings.completion_threshold,
                    help=f"completion probability that counts as complete (default: "
                         f"{progress.ScorerSettings.completion_threshold})")
    add_task_args(ev)
    add_sampling_args(ev)
    add_runtime_args(ev)
    ev.set_defaults(handler=cmd_eval)


def recipe_values(args: argparse.Namespace) -> dict:
    """The recipe's values, overridden by any of its flags given on the command line."""
    values = dict(RECIPES[args.recipe])
    for key in values:
        given = getattr(args, RECIPE_FLAGS[key].lstrip("-").replace("-", "_"))
        if given is not None:
            values[key] = given
    return values


def model_config(args: argparse.Namespace, preset, recipe: dict):
    """The ModelConfig the flags ask for (a bad value fails with the field's name)."""
    size = tuple(args.image_size or ((96, 72) if args.encoder == "cnn" else (224, 224)))
    return ModelConfig(encoder=args.encoder, clip_path=args.clip_path, image_size=size, window=args.window,
                       rate_hz=args.rate_hz, d_model=recipe["d_model"], n_layers=recipe["n_layers"],
                       n_heads=recipe["n_heads"], anchor_hold=args.anchor_hold, progress_input=args.progress_input,
                       state_order=tuple(f"{s.topic}:{n}" for s in preset.state for n in (s.names or s.indices)))


def train_config(args: argparse.Namespace, recipe: dict):
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ArmError(f"--device {args.device}: no CUDA device here (torch.cuda.is_available() is False)")
    return TrainConfig(epochs=recipe["epochs"], max_steps=recipe["max_steps"], batch_size=recipe["batch_size"], lr=recipe["lr"],
                       weight_decay=args.weight_decay, warmup_steps=recipe["warmup_steps"], bf16=args.bf16,
                       augment=not args.no_augment, feature_noise=args.feature_noise,
                       camera_dropout=args.camera_dropout, chunk=args.chunk,
                       regress_fraction=args.regress_fraction, step_size=args.step_size, device=args.device,
                       seed=args.seed)


def log(line: str) -> None:
    """Training progress goes to stderr; stdout carries only the checkpoint line."""
    print(line, file=sys.stderr)


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from arm_ros.core.presets import load_preset
    from arm_ros.training.dataset import class_weights, label_summary, load_episodes
    from arm_ros.training.resume import check_start
    from arm_ros.training.train import train

    if args.stage_baseline and args.resume:
        raise ArmError("--resume continues ARM training; the stage baseline (--stage-baseline) starts afresh")
    check_start(args.out, args.resume)  # before the bags are read: a refusal costs nothing
    if args.threads:
        torch.set_num_threads(args.threads)
    preset, recipe = load_preset(args.preset), recipe_values(args)
    cfg, tc = model_config(args, preset, recipe), train_config(args, recipe)
    sampling = sampling_from(args, 1.0)
    labels = LabelOptions(args.labels, args.pseudo_weight, args.pseudo_confidence, args.pseudo_regress_confidence)
    tasks = task_choice(args)
    train_eps = load_episodes(args.paths, preset, cfg.image_size, args.cache, sampling=sampling, labels=labels,
                              tasks=tasks)
    val_eps = load_episodes(args.val, preset, cfg.image_size, args.cache, sampling=sampling,
                            labels=labels, tasks=tasks) if args.val else []
    if not args.val and args.val_split > 0:
        n_val = max(1, round(len(train_eps) * args.val_split))
        train_eps, val_eps = train_eps[:-n_val], train_eps[-n_val:]
    log(f"training on {len(train_eps)} episodes ({sum(len(e.steps) for e in train_eps)} ticks; labels: "
        f"{label_summary(train_eps)}), {len(val_eps)} held out")
    if args.class_balance:
        tc.class_weights = class_weights(train_eps)
        log("interval loss weights (regress, stagnant, progress): " + ", ".join(f"{w:.2f}" for w in tc.class_weights))
    if args.stage_baseline:
        from arm_ros.training.stage_baseline import train_stage

        train_stage(train_eps, cfg, tc, args.out, log=log, cache_dir=args.cache)
    else:
        result = train(train_eps, val_eps, cfg, tc, args.out, log=log, cache_dir=args.cache, resume=args.resume)
        steps = max(1, result.optimizer_steps)
        log(f"{result.optimizer_steps} optimizer steps in {result.seconds:.1f} s wall, {result.cpu_seconds:.1f} s CPU "
            f"({1000 * result.seconds / steps:.0f} ms wall, {1000 * result.cpu_seconds / steps:.0f} ms CPU per step)")
        if not result.saved:
            print(f"arm: error: no checkpoint written to {args.out}: no epoch gave a finite held-out loss",
                  file=sys.stderr)
            return 1
    for line in task_lines(args.out, train_eps):
        log(line)
    print(f"checkpoint: {args.out}")
    return 0


def task_lines(checkpoint: Path, episodes: list) -> list[str]:
    """The tasks the written checkpoint lists, one line each: the instruction, its training episodes and
    the reconstruction statistics stored for it."""
    from arm_ros.model.checkpoint import load_config

    cfg, _ = load_config(checkpoint)
    return [f"task {task!r}: {sum(e.task == task for e in episodes)} episodes, reference "
            f"{cfg.task_statistics(k)[0]:.1f} steps, regress fraction {cfg.task_statistics(k)[1]:.2f}"
            + (f", motion scale {cfg.step_sizes(k).scale:.3g}" if cfg.step_sizes(k).scale else "")
            for k, task in enumerate(cfg.tasks)]


def cmd_eval(args: argparse.Namespace) -> int:
    from arm_ros.training.dataset import load_episodes
    from arm_ros.training.evaluate import metrics, predict

    choice = task_choice(args)
    engine, preset, sampling = setup_inference(args)
    episodes = load_episodes(args.paths, preset, engine.cfg.image_size, args.cache, sampling=sampling,
                             labels=LabelOptions(args.labels), tasks=choice, known=engine.cfg.tasks)
    preds, rate = predict(engine, episodes, progress.ScorerSettings(args.mode, args.completion_threshold), args.cache)
    results = {"ARM": {**metrics(episodes, preds, engine.cfg), "steps_per_s": rate, "model": engine.model_id}}
    if args.baseline:
        from arm_ros.training.stage_baseline import load_stage_engine, predict_stage

        stage = load_stage_engine(args.baseline, device=args.device, threads=args.threads)
        sp, srate = predict_stage(stage, episodes)
        results["stage baseline"] = {**metrics(episodes, sp, stage.cfg), "steps_per_s": srate,
                                     "model": stage.model_id}
    print(format_table(results))
    per_task = results["ARM"]["per_task"]
    if len(per_task) > 1:
        names = {f"ARM, task {k + 1}": task for k, task in enumerate(per_task)}
        print("\n" + "\n".join(f"task {k + 1}: {task}" for k, task in enumerate(per_task)))
        print(format_table({name: per_task[task] for name, task in names.items()}))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


def format_table(results: dict) -> str:
    names = list(results)
    rows = [("episodes (successful / failed)", lambda r: f"{r['episodes']} ({r['n_successful']} / {r['n_failed']})"),
            ("progress MSE vs ground truth", lambda r: f"{r['progress_mse']:.4f}"),
            ("progress MSE vs labels' own", lambda r: f"{r['progress_mse_labels']:.4f}"),
            ("tri-state accuracy", lambda r: f"{r['tri_state_accuracy']:.3f}"),
            ("F1 regress / stagnant / progress",
             lambda r: " / ".join(f"{r['f1'][k]:.2f}" for k in ("regress", "stagnant", "progress"))),
            ("success id. SE (successful)", lambda r: f"{100 * r['success_id_SE']:.1f} %"),
            ("success id. FE (failed)", lambda r: f"{100 * r['success_id_FE']:.1f} %"),
            ("throughput (steps/s)", lambda r: f"{r['steps_per_s']:.1f}")]
    rows = [row for row in rows if row[0] != "throughput (steps/s)" or all("steps_per_s" in results[n] for n in names)]
    width = max(len(r[0]) for r in rows)
    lines = [f"{'':{width}}  " + "  ".join(f"{n:>22}" for n in names)]
    for label, fn in rows:
        lines.append(f"{label:{width}}  " + "  ".join(f"{fn(results[n]):>22}" for n in names))
    return "\n".join(lines)

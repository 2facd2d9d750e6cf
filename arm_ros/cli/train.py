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
    command,
    sampling_from,
    setup_inference,
)


def register(sub: argparse._SubParsersAction) -> None:
    tr = command(sub, "train", "train ARM on labelled bags (.truth.json / .labels.json beside each bag)", """\
  arm train data/sim_train --val data/sim_eval --out models/my_arm --preset trossen_aloha
  arm train demos/ --encoder clip --clip-path ~/weights/clip-vit-base-patch32 --out models/arm_clip
  arm train data/sim_train --out /tmp/m --epochs 2 --d-model 128 --layers 8 --heads 4 --lr 3e-4""")
    tr.add_argument("paths", nargs="+", metavar="PATH", help="training bags or folders of them")
    tr.add_argument("--val", nargs="*", default=[], metavar="PATH", help="held-out bags for per-epoch metrics")
    tr.add_argument("--val-split", type=float, default=0.0, metavar="FRACTION",
                    help="hold out the last FRACTION of the training bags (by name) when --val is not given")
    tr.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    add_sampling_args(tr, rate_default=1.0)
    tr.add_argument("--encoder", choices=("cnn", "clip"), default="cnn")
    tr.add_argument("--clip-path", default="", help="local CLIP ViT-B/32 (Hugging Face directory) for --encoder clip")
    tr.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="encoder input size (default: 96 72 for cnn, 224 224 for clip)")
    tr.add_argument("--d-model", type=int, default=512)
    tr.add_argument("--layers", type=int, default=8)
    tr.add_argument("--heads", type=int, default=8)
    tr.add_argument("--window", type=int, default=5, help="causal window in ticks (paper: 5)")
    add_cache_args(tr)
    tr.add_argument("--epochs", type=int, default=2, help="(paper: 2)")
    tr.add_argument("--batch-size", type=int, default=64, help="windows per batch (paper: 64)")
    tr.add_argument("--lr", type=float, default=5e-5, help="AdamW learning rate (paper: 5e-5)")
    tr.add_argument("--weight-decay", type=float, default=1e-3, help="(paper: 1e-3)")
    tr.add_argument("--warmup", type=int, default=1000, help="warm-up steps, capped at 10%% of training (paper: 1000)")
    tr.add_argument("--bf16", action="store_true", help="bf16 autocast (faster on CPUs with AMX)")
    tr.add_argument("--no-augment", action="store_true", help="no image shift/brightness augmentation")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--stage-baseline", action="store_true",
                    help="train the SARM-style stage baseline instead (needs ground-truth progress)")
    tr.set_defaults(handler=cmd_train)

    ev = command(sub, "eval", "progress MSE, tri-state accuracy/F1 and success identification on held-out bags", """\
  arm eval data/sim_eval --preset trossen_aloha
  arm eval data/sim_eval --model models/my_arm --baseline models/my_stage --json eval.json""")
    ev.add_argument("paths", nargs="+", metavar="PATH", help="held-out bags with ground truth beside them")
    ev.add_argument("--baseline", default=None, help="a stage-baseline checkpoint to evaluate side by side")
    ev.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    ev.add_argument("--mode", choices=("expected", "argmax"), default="expected",
                    help="accumulate expected increments or argmax classes (default: expected)")
    add_sampling_args(ev)
    add_runtime_args(ev)
    ev.set_defaults(handler=cmd_eval)


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from arm_ros.core.presets import load_preset
    from arm_ros.model.config import ModelConfig
    from arm_ros.training.dataset import load_episodes
    from arm_ros.training.train import TrainConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    preset = load_preset(args.preset)
    size = tuple(args.image_size or ((96, 72) if args.encoder == "cnn" else (224, 224)))
    cfg = ModelConfig(encoder=args.encoder, clip_path=args.clip_path, image_size=size, window=args.window,
                      rate_hz=args.rate_hz, d_model=args.d_model, n_layers=args.layers, n_heads=args.heads,
                      state_order=tuple(f"{s.topic}:{n}" for s in preset.state for n in (s.names or s.indices)))
    sampling = sampling_from(args, 1.0)
    train_eps = load_episodes(args.paths, preset, size, args.cache, sampling=sampling)
    val_eps = load_episodes(args.val, preset, size, args.cache, sampling=sampling) if args.val else []
    if not args.val and args.val_split > 0:
        n_val = max(1, round(len(train_eps) * args.val_split))
        train_eps, val_eps = train_eps[:-n_val], train_eps[-n_val:]
    tc = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                     warmup_steps=args.warmup, bf16=args.bf16, augment=not args.no_augment, seed=args.seed)
    print(f"training on {len(train_eps)} episodes ({sum(len(e.steps) for e in train_eps)} ticks), "
          f"{len(val_eps)} held out", file=sys.stderr)
    log = lambda line: print(line, file=sys.stderr)  # noqa: E731
    if args.stage_baseline:
        from arm_ros.training.stage_baseline import train_stage

        train_stage(train_eps, cfg, tc, args.out, log=log)
    else:
        train(train_eps, val_eps, cfg, tc, args.out, log=log)
    print(f"checkpoint: {args.out}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from arm_ros.pipeline.evaluate import metrics, predict
    from arm_ros.training.dataset import load_episodes

    engine, preset, sampling = setup_inference(args)
    episodes = load_episodes(args.paths, preset, engine.cfg.image_size, args.cache, sampling=sampling)
    preds, rate = predict(engine, episodes, args.mode)
    results = {"ARM": {**metrics(episodes, preds), "steps_per_s": rate, "model": engine.model_id}}
    if args.baseline:
        from arm_ros.training.stage_baseline import StageEngine, predict_stage

        stage = StageEngine(args.baseline, device=args.device, threads=args.threads)
        sp, srate = predict_stage(stage, episodes)
        results["stage baseline"] = {**metrics(episodes, sp), "steps_per_s": srate, "model": stage.model_id}
    print(format_table(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


def format_table(results: dict) -> str:
    names = list(results)
    rows = [("episodes (successful / failed)", lambda r: f"{r['episodes']} ({r['n_successful']} / {r['n_failed']})"),
            ("progress MSE", lambda r: f"{r['progress_mse']:.4f}"),
            ("tri-state accuracy", lambda r: f"{r['tri_state_accuracy']:.3f}"),
            ("F1 regress / stagnant / progress",
             lambda r: " / ".join(f"{r['f1'][k]:.2f}" for k in ("regress", "stagnant", "progress"))),
            ("success id. SE (successful)", lambda r: f"{100 * r['success_id_SE']:.1f} %"),
            ("success id. FE (failed)", lambda r: f"{100 * r['success_id_FE']:.1f} %"),
            ("throughput (steps/s)", lambda r: f"{r['steps_per_s']:.1f}")]
    width = max(len(r[0]) for r in rows)
    lines = [f"{'':{width}}  " + "  ".join(f"{n:>22}" for n in names)]
    for label, fn in rows:
        lines.append(f"{label:{width}}  " + "  ".join(f"{fn(results[n]):>22}" for n in names))
    return "\n".join(lines)

"""`arm`: the user's command line. Subcommands: `sim record`, `inspect`, `train`, `eval`, `annotate`, `play`,
`monitor`, `cut`.

Every error a user can cause (a bad path, a missing topic, a malformed preset) ends in one line
on stderr and exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from arm_ros.errors import ArmError
from arm_ros.presets import DEFAULT_PRESET

EXAMPLES = {
    "sim record": """examples:
  arm sim record --out data/sim --episodes 25
  arm sim record --out data/eval --episodes 10 --seed-start 500 --variants drop,regrasp
  arm sim record --out bags --episodes 1 --variants regrasp --width 320 --height 240 --camera-hz 5""",
    "inspect": """examples:
  arm inspect bags/
  arm inspect run1.mcap --preset agilex --max-age 0.3
  arm inspect my_bags/ --preset ./my_robot.yaml --stamp-source receive""",
    "train": """examples:
  arm train data/sim_train --val data/sim_eval --out models/my_arm --preset trossen_aloha
  arm train demos/ --encoder clip --clip-path ~/weights/clip-vit-base-patch32 --out models/arm_clip
  arm train data/sim_train --out /tmp/m --epochs 2 --d-model 128 --layers 8 --heads 4 --lr 3e-4""",
    "annotate": """examples:
  arm annotate bags/ --preset trossen_aloha --out out/demo
  arm annotate demos/*.mcap --model models/my_arm --out out/demos --horizon 50
  arm annotate demos/ --mode causal --out out/causal        # exactly what the live node would publish
  arm annotate unlabelled/ --emit-labels --label-confidence 0.9 --out out/pseudo""",
    "play": """examples:
  arm play bags/episode_0900_regrasp --clock          # with use_sim_time on the nodes
  arm play run1.mcap --rate 4 --topics /follower_left/joint_states""",
    "monitor": """examples:
  arm annotate data/sim_eval --preset trossen_aloha --out out/eval --mode causal
  arm monitor data/sim_eval --annotations out/eval --out out/monitor
  arm monitor data/sim_eval --annotations out/eval --out out/m2 --regress-k 3 --drop-delta 0.3""",
    "eval": """examples:
  arm eval data/sim_eval --preset trossen_aloha
  arm eval data/sim_eval --model models/my_arm --baseline models/my_stage --json eval.json""",
}


def _add_sampling_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=DEFAULT_PRESET,
                   help=f"topic preset name or YAML path (default: {DEFAULT_PRESET})")
    p.add_argument("--rate-hz", type=float, default=1.0, help="tick rate (default: 1.0, the paper's)")
    p.add_argument("--max-age", type=float, default=0.5, metavar="S",
                   help="a tick is skipped when a stream's latest message is older than this (default: 0.5 s)")
    p.add_argument("--stamp-source", choices=("header", "receive"), default="header",
                   help="judge message times by header stamp or receive (bag log) time (default: header)")
    p.add_argument("--latency", type=float, default=0.05, metavar="S",
                   help="a message counts at tick t if received by t + S, as for the live node (default: 0.05 s)")


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--encoder", choices=("cnn", "clip"), default="cnn")
    p.add_argument("--clip-path", default="", help="local CLIP ViT-B/32 (Hugging Face directory) for --encoder clip")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="encoder input size (default: 96 72 for cnn, 224 224 for clip)")
    p.add_argument("--d-model", type=int, default=512)
    p.add_argument("--layers", type=int, default=8)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--window", type=int, default=5, help="causal window in ticks (paper: 5)")
    p.add_argument("--cache", type=Path, default=Path(".cache/arm_steps"), help="decoded-step cache directory")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")


def _add_runtime_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--cache", type=Path, default=Path(".cache/arm_steps"), help="decoded-step cache directory")
    p.add_argument("--clip-path", default=None, help="override the checkpoint's CLIP path")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="arm", description="ARM reward modelling for bimanual ALOHA robots.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every warning as it happens")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("sim", help="ALOHA MuJoCo sim: record scripted episodes with ground truth")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    rec = sim_sub.add_parser("record", help="record transfer-cube episodes as rosbag2 MCAP + truth sidecars",
                             epilog=EXAMPLES["sim record"], formatter_class=argparse.RawDescriptionHelpFormatter)
    rec.add_argument("--out", required=True, type=Path, help="output folder")
    rec.add_argument("--episodes", type=int, default=25, help="number of episodes (default: 25)")
    rec.add_argument("--seed-start", type=int, default=0, help="first seed; seeds below 1000 are for the "
                     "project's own data (default: 0)")
    rec.add_argument("--eval-seeds", action="store_true", help="allow seeds >= 1000 (kept for external evaluation)")
    rec.add_argument("--variants", default="success,drop,regrasp,stall,miss",
                     help="comma-separated variants, cycled in order (default: all five)")
    rec.add_argument("--slowdown", type=float, nargs=2, default=(1.0, 2.0), metavar=("MIN", "MAX"),
                     help="motion slowdown drawn per episode; 1 = script speed (default: 1.0 2.0)")
    rec.add_argument("--camera-hz", type=float, default=10.0, help="camera rate (default: 10; joints are 50 Hz)")
    rec.add_argument("--width", type=int, default=640)
    rec.add_argument("--height", type=int, default=480)
    rec.add_argument("--format", choices=("jpeg", "raw"), default="jpeg",
                     help="CompressedImage JPEG or raw rgb8 Image (default: jpeg)")
    rec.add_argument("--workers", type=int, default=2, help="parallel sim processes (default: 2)")

    tr = sub.add_parser("train", help="train ARM on labelled bags (.truth.json / .labels.json beside each bag)",
                        epilog=EXAMPLES["train"], formatter_class=argparse.RawDescriptionHelpFormatter)
    tr.add_argument("paths", nargs="+", metavar="PATH", help="training bags or folders of them")
    tr.add_argument("--val", nargs="*", default=[], metavar="PATH", help="held-out bags for per-epoch metrics")
    tr.add_argument("--val-split", type=float, default=0.0, metavar="FRACTION",
                    help="hold out the last FRACTION of the training bags (by name) when --val is not given")
    tr.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    _add_sampling_args(tr)
    _add_model_args(tr)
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

    ev = sub.add_parser("eval", help="progress MSE, tri-state accuracy/F1 and success identification on held-out bags",
                        epilog=EXAMPLES["eval"], formatter_class=argparse.RawDescriptionHelpFormatter)
    ev.add_argument("paths", nargs="+", metavar="PATH", help="held-out bags with ground truth beside them")
    ev.add_argument("--model", default=None, help="checkpoint (default: the bundled model)")
    ev.add_argument("--baseline", default=None, help="a stage-baseline checkpoint to evaluate side by side")
    ev.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    ev.add_argument("--mode", choices=("expected", "argmax"), default="expected",
                    help="accumulate expected increments or argmax classes (default: expected)")
    _add_sampling_args(ev)
    _add_runtime_args(ev)

    an = sub.add_parser("annotate", help="progress, AW-BC weights and ArmReward streams for recorded bags",
                        epilog=EXAMPLES["annotate"], formatter_class=argparse.RawDescriptionHelpFormatter)
    an.add_argument("paths", nargs="+", metavar="PATH", help="bag directories, .mcap files, or folders of them")
    an.add_argument("--out", type=Path, default=Path("annotations"), help="output folder (default: annotations)")
    an.add_argument("--model", default=None, help="checkpoint (default: the bundled model)")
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
    _add_sampling_args(an)
    _add_runtime_args(an)

    pl = sub.add_parser("play", help="publish a bag's messages with their original timing (rclpy)",
                        epilog=EXAMPLES["play"], formatter_class=argparse.RawDescriptionHelpFormatter)
    pl.add_argument("bag", type=Path, help="a rosbag2 directory or .mcap file")
    pl.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default: 1.0)")
    pl.add_argument("--clock", action="store_true", help="publish bag time on /clock")
    pl.add_argument("--topics", nargs="*", default=None, help="only these topics")
    pl.add_argument("--wait", type=float, default=5.0, metavar="S",
                    help="wait up to S seconds for a subscriber before starting (default: 5)")

    mo = sub.add_parser("monitor", help="replay the DAgger intervention rules over annotated bags",
                        epilog=EXAMPLES["monitor"], formatter_class=argparse.RawDescriptionHelpFormatter)
    mo.add_argument("paths", nargs="+", metavar="PATH", help="the bags that were annotated")
    mo.add_argument("--annotations", type=Path, required=True, help="the `arm annotate` output folder")
    mo.add_argument("--out", type=Path, required=True, help="where interventions.parquet goes")
    from arm_ros.monitor import MonitorConfig

    defaults = MonitorConfig()
    for name in ("regress_k", "regress_n", "raise_ticks", "clear_ticks"):
        mo.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name))
    for name in ("drop_delta", "stagnant_s", "completion_threshold"):
        mo.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(defaults, name))

    cu = sub.add_parser("cut", help="cut the takeover segments of an intervention log out of a bag as fragments",
                        epilog="examples:\n  arm cut rollout_07 --log interventions_log.parquet --out fragments/\n"
                               "  arm annotate fragments/ --fragment --out out/fragments",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    cu.add_argument("bag", type=Path)
    cu.add_argument("--log", type=Path, required=True, help="intervention_monitor's log (Parquet)")
    cu.add_argument("--out", type=Path, required=True)
    cu.add_argument("--episode", default=None, help="only takeovers logged for this episode name")
    cu.add_argument("--margin", type=float, default=0.0, metavar="S", help="seconds added before and after")

    ins = sub.add_parser("inspect", help="show how a bag maps to the preset and its causal 1 Hz ticks",
                         epilog=EXAMPLES["inspect"], formatter_class=argparse.RawDescriptionHelpFormatter)
    ins.add_argument("paths", nargs="+", metavar="PATH", help="bag directories, .mcap files, or folders of them")
    _add_sampling_args(ins)
    return parser


def cmd_sim_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from arm_ros.sim.record import EVAL_SEED_START, plan, record_all
    from arm_ros.sim.script import VARIANTS

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        raise ArmError(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    if args.seed_start + args.episodes > EVAL_SEED_START and not args.eval_seeds:
        raise ArmError(f"seeds {args.seed_start}..{args.seed_start + args.episodes - 1} reach {EVAL_SEED_START}+, "
                       "which are kept for external evaluation; pass --eval-seeds to use them")
    specs = plan(args.episodes, args.seed_start, variants, tuple(args.slowdown), camera_hz=args.camera_hz,
                 width=args.width, height=args.height, image_format=args.format)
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


def cmd_inspect(args: argparse.Namespace) -> int:
    from arm_ros.bagio import EpisodeReader, find_bags
    from arm_ros.episode import NS
    from arm_ros.presets import load_preset

    preset = load_preset(args.preset)
    bags = find_bags(args.paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(args.paths)}")
    failed = 0
    for bag in bags:
        try:
            with EpisodeReader(bag, preset, rate_hz=args.rate_hz, max_age_s=args.max_age,
                               stamp_source=args.stamp_source, latency_s=args.latency) as reader:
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
            print(f"{bag}: error: {exc}", file=sys.stderr)
    return 1 if failed else 0


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    from arm_ros.dataset import load_episodes
    from arm_ros.model.config import ModelConfig
    from arm_ros.presets import load_preset
    from arm_ros.train import TrainConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    preset = load_preset(args.preset)
    size = tuple(args.image_size or ((96, 72) if args.encoder == "cnn" else (224, 224)))
    cfg = ModelConfig(encoder=args.encoder, clip_path=args.clip_path, image_size=size, window=args.window,
                      rate_hz=args.rate_hz, d_model=args.d_model, n_layers=args.layers, n_heads=args.heads,
                      state_order=tuple(f"{s.topic}:{n}" for s in preset.state for n in (s.names or s.indices)))
    sampling = {"rate_hz": args.rate_hz, "max_age_s": args.max_age, "stamp_source": args.stamp_source,
                "latency_s": args.latency}
    train_eps = load_episodes(args.paths, preset, size, args.cache, **sampling)
    val_eps = load_episodes(args.val, preset, size, args.cache, **sampling) if args.val else []
    if not args.val and args.val_split > 0:
        n_val = max(1, round(len(train_eps) * args.val_split))
        train_eps, val_eps = train_eps[:-n_val], train_eps[-n_val:]
    tc = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                     warmup_steps=args.warmup, bf16=args.bf16, augment=not args.no_augment, seed=args.seed)
    print(f"training on {len(train_eps)} episodes ({sum(len(e.steps) for e in train_eps)} ticks), "
          f"{len(val_eps)} held out", file=sys.stderr)
    log = lambda line: print(line, file=sys.stderr)  # noqa: E731
    if args.stage_baseline:
        from arm_ros.baseline import train_stage

        train_stage(train_eps, cfg, tc, args.out, log=log)
    else:
        train(train_eps, val_eps, cfg, tc, args.out, log=log)
    print(f"checkpoint: {args.out}")
    return 0


def cmd_annotate(args: argparse.Namespace) -> int:
    import numpy as np
    import pyarrow.parquet as pq

    from arm_ros.annotate import AnnotateOptions, annotate
    from arm_ros.engine import Engine
    from arm_ros.models import resolve_model
    from arm_ros.presets import load_preset

    preset = load_preset(args.preset)
    engine = Engine(resolve_model(args.model), device=args.device, threads=args.threads, precision=args.precision,
                    clip_path=args.clip_path)
    opts = AnnotateOptions(mode=args.mode, progress_mode=args.progress_mode, horizon=args.horizon, rule=args.rule,
                           fragment=args.fragment, emit_labels=args.label_confidence if args.emit_labels else None,
                           plots=not args.no_plots, mcap=not args.no_mcap)
    sampling = {"rate_hz": args.rate_hz, "max_age_s": args.max_age, "stamp_source": args.stamp_source,
                "latency_s": args.latency}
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


def cmd_play(args: argparse.Namespace) -> int:
    from arm_ros.nodes.player import play

    sent = play(args.bag, args.rate, args.clock, args.topics, args.wait)
    print(f"published {sent} messages from {args.bag}")
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from arm_ros.monitor import MonitorConfig
    from arm_ros.monitor_offline import replay, score, write_interventions

    cfg = MonitorConfig(**{f.name: getattr(args, f.name) for f in fields(MonitorConfig)})
    results = replay(args.paths, args.annotations, cfg)
    path = write_interventions(args.out / "interventions.parquet", results)
    print(f"{'episode':32} {'labelled':>9} {'requests':>9} {'first request':>14}")
    for r in results:
        first = f"{(r.requests[0].t_ns - r.failure_ns) / 1e9:+.0f} s" if r.requests and r.failure_ns else (
            r.requests[0].reason if r.requests else "-")
        label = "-" if r.failed is None else ("regress" if r.failed else "clean")
        print(f"{r.episode:32} {label:>9} {len(r.requests):>9} {first:>14}")
    s = score(results)
    print(f"recall {s['recall']:.2f}, precision {s['precision']:.2f}, false alarms per clean episode "
          f"{s['false_alarms_per_clean_episode']:.2f}, detection delay median {s['delay_s_median']:.1f} s "
          f"(max {s['delay_s_max']:.1f} s) after the first regressive second; written {path}")
    return 0


def cmd_cut(args: argparse.Namespace) -> int:
    from arm_ros.fragments import cut_fragments, takeovers

    segments = takeovers(args.log, args.episode)
    if not segments:
        raise ArmError(f"{args.log}: no completed takeover{' for ' + args.episode if args.episode else ''}")
    for path in cut_fragments(args.bag, segments, args.out, args.margin):
        print(path)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import json

    from arm_ros.dataset import load_episodes
    from arm_ros.engine import Engine
    from arm_ros.evaluate import metrics, predict
    from arm_ros.models import resolve_model
    from arm_ros.presets import load_preset

    preset = load_preset(args.preset)
    engine = Engine(resolve_model(args.model), device=args.device, threads=args.threads, precision=args.precision,
                    clip_path=args.clip_path)
    episodes = load_episodes(args.paths, preset, engine.cfg.image_size, args.cache, rate_hz=args.rate_hz,
                             max_age_s=args.max_age, stamp_source=args.stamp_source, latency_s=args.latency)
    preds, rate = predict(engine, episodes, args.mode)
    results = {"ARM": {**metrics(episodes, preds), "steps_per_s": rate, "model": engine.model_id}}
    if args.baseline:
        from arm_ros.baseline import StageEngine, predict_stage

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


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR, format="%(levelname)s %(message)s")
    handlers = {("sim", "record"): cmd_sim_record, ("inspect", None): cmd_inspect, ("train", None): cmd_train,
                ("eval", None): cmd_eval, ("annotate", None): cmd_annotate,
                ("play", None): cmd_play, ("monitor", None): cmd_monitor,
                ("cut", None): cmd_cut}
    try:
        return handlers[(args.command, getattr(args, "sim_command", None))](args)
    except ArmError as exc:
        print(f"arm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("arm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

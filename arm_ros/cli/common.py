"""What several `arm` commands share: the sampling, model and runtime options, and turning them into
the core's objects (Sampling, Engine, Preset) in one place."""
from __future__ import annotations

import argparse
from pathlib import Path

from arm_ros.core.presets import DEFAULT_PRESET, Preset, load_preset
from arm_ros.core.sampling import Sampling

DEFAULT_CACHE = Path(".cache/arm_steps")


def command(sub: argparse._SubParsersAction, name: str, help: str, examples: str) -> argparse.ArgumentParser:
    """A subcommand whose --help ends with its examples."""
    return sub.add_parser(name, help=help, epilog="examples:\n" + examples,
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def add_sampling_args(p: argparse.ArgumentParser, rate_default: float | None = None) -> None:
    p.add_argument("--preset", default=DEFAULT_PRESET,
                   help=f"topic preset name or YAML path (default: {DEFAULT_PRESET})")
    p.add_argument("--rate-hz", type=float, default=rate_default,
                   help="tick rate (default: " + (f"{rate_default:g}" if rate_default else "the checkpoint's") + ")")
    p.add_argument("--max-age", type=float, default=0.5, metavar="S",
                   help="a tick is skipped when a stream's latest message is older than this (default: 0.5 s)")
    p.add_argument("--stamp-source", choices=("header", "receive"), default="header",
                   help="judge message times by header stamp or receive (bag log) time (default: header)")
    p.add_argument("--latency", type=float, default=0.05, metavar="S",
                   help="a message counts at tick t if received by t + S, as for the live node (default: 0.05 s)")


def add_cache_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="decoded-step cache directory")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")


def add_runtime_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="checkpoint (default: the bundled model)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--clip-path", default=None, help="override the checkpoint's CLIP path")
    add_cache_args(p)


def sampling_from(args: argparse.Namespace, rate_hz: float) -> Sampling:
    """The sampling options; the tick rate is the user's, else `rate_hz` (the checkpoint's)."""
    return Sampling(rate_hz=args.rate_hz or rate_hz, max_age_s=args.max_age, stamp_source=args.stamp_source,
                    latency_s=args.latency)


def setup_inference(args: argparse.Namespace) -> tuple:
    """(engine, preset, sampling) for the commands that run a trained model over bags."""
    from arm_ros.core.resources import resolve_model
    from arm_ros.pipeline.engine import Engine

    preset: Preset = load_preset(args.preset)
    engine = Engine(resolve_model(args.model), device=args.device, threads=args.threads, precision=args.precision,
                    clip_path=args.clip_path)
    return engine, preset, sampling_from(args, engine.cfg.rate_hz)

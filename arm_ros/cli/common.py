"""What several `arm` commands share: the sampling, model and runtime options, and turning them into
the core's objects (Sampling, Engine, Preset) in one place."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arm_ros.core.presets import DEFAULT_PRESET, Preset, load_preset
from arm_ros.core.resources import user_cache_dir
from arm_ros.core.sampling import STAMP_SOURCES, Sampling
from arm_ros.pipeline.encoding import BACKENDS, PRECISIONS


def naming(path: str | Path, error: object) -> str:
    """An error's text, naming `path` once: prefixed only when the error does not already name it."""
    text = " ".join(str(error).split())
    return text if str(path) in text else f"{path}: {text}"


def command(sub: argparse._SubParsersAction, name: str, help: str, examples: str) -> argparse.ArgumentParser:
    """A subcommand whose --help ends with its examples."""
    return sub.add_parser(name, help=help, epilog="examples:\n" + examples,
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def add_sampling_args(p: argparse.ArgumentParser, rate_default: float | None = None) -> None:
    """The causal rule's options; defaults and choices come from `Sampling`, the one place they are set."""
    p.add_argument("--preset", default=DEFAULT_PRESET,
                   help=f"topic preset name or YAML path (default: {DEFAULT_PRESET})")
    p.add_argument("--rate-hz", type=float, default=rate_default,
                   help="tick rate (default: " + (f"{rate_default:g}" if rate_default else "the checkpoint's") + ")")
    p.add_argument("--max-age", type=float, default=Sampling.max_age_s, metavar="S",
                   help="a tick is skipped when a stream's latest message is older than this "
                        f"(default: {Sampling.max_age_s:g} s)")
    p.add_argument("--stamp-source", choices=STAMP_SOURCES, default=Sampling.stamp_source,
                   help="judge message times by header stamp or receive (bag log) time "
                        f"(default: {Sampling.stamp_source})")
    p.add_argument("--latency", type=float, default=Sampling.latency_s, metavar="S",
                   help="a message counts at tick t if received by t + S, as for the live node "
                        f"(default: {Sampling.latency_s:g} s)")


def add_task_args(p: argparse.ArgumentParser) -> None:
    """--task and --task-map: which instruction each bag shows, above its labels' and metadata.yaml's
    (core.tasks has the whole order)."""
    p.add_argument("--task", default=None, metavar="TEXT",
                   help="the task instruction of every bag given (wins over --task-map, the labels file's task "
                        "and the bag's metadata.yaml custom_data.task)")
    p.add_argument("--task-map", type=Path, default=None, metavar="FILE",
                   help="YAML or JSON mapping of bag name (or glob over the name or path) to instruction")


def task_choice(args: argparse.Namespace):
    """The TaskChoice of --task and --task-map (a bad map file fails here, before any bag is read)."""
    from arm_ros.core.tasks import TaskChoice

    return TaskChoice.of(args.task, args.task_map)


def add_cache_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, default=user_cache_dir(),
                   help="decoded-step and feature cache (default: $XDG_CACHE_HOME/arm_ros if absolute, else "
                        "~/.cache/arm_ros)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")


def add_runtime_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="checkpoint (default: the bundled model)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="fp32 (the reference), bf16, fp16 (cuda), int8 (openvino), or auto: the fastest this "
                        "machine runs exactly enough, logged and recorded in model_id (default: fp32)")
    p.add_argument("--encoder-backend", choices=BACKENDS, default="torch",
                   help="run a clip encoder's vision tower on torch or on OpenVINO (CPU; checked against torch "
                        "fp32 on load, falling back precision by precision; default: torch)")
    p.add_argument("--clip-path", default=None, help="override the checkpoint's CLIP path")
    add_cache_args(p)


def sampling_from(args: argparse.Namespace, rate_hz: float) -> Sampling:
    """The sampling options; the tick rate is the user's, else `rate_hz` (the checkpoint's)."""
    return Sampling(rate_hz=args.rate_hz or rate_hz, max_age_s=args.max_age, stamp_source=args.stamp_source,
                    latency_s=args.latency)


def setup_inference(args: argparse.Namespace) -> tuple:
    """(engine, preset, sampling) for the commands that run a trained model over bags."""
    from arm_ros.core.resources import resolve_model
    from arm_ros.pipeline.engine import load_engine

    preset: Preset = load_preset(args.preset)
    engine = load_engine(resolve_model(args.model), device=args.device, threads=args.threads, precision=args.precision,
                         clip_path=args.clip_path, encoder_backend=getattr(args, "encoder_backend", "torch"),
                         calibration=_calibration(args, preset))
    for note in engine.encoder.notes:  # what auto picked and what the equivalence gate refused
        print(f"arm: {note}", file=sys.stderr)
    return engine, preset, sampling_from(args, engine.cfg.rate_hz)


def _calibration(args: argparse.Namespace, preset: Preset):
    """int8 calibration frames, read only if needed: the first steps of the bags the command runs on."""
    from arm_ros.pipeline.backends import calibration_steps

    paths = getattr(args, "paths", None)
    if not paths:
        return None
    return lambda cfg: calibration_steps(paths, preset, tuple(cfg.image_size), sampling_from(args, cfg.rate_hz),
                                         args.cache)

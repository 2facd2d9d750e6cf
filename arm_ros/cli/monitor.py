"""`arm monitor`: replay the DAgger intervention rules over annotated bags, to tune thresholds on recordings."""
from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from arm_ros.cli.common import command
from arm_ros.core.intervention import MonitorConfig


def register(sub: argparse._SubParsersAction) -> None:
    mo = command(sub, "monitor", "replay the DAgger intervention rules over annotated bags", """\
  arm annotate data/sim_eval --preset trossen_aloha --out out/eval --mode causal
  arm monitor data/sim_eval --annotations out/eval --out out/monitor
  arm monitor data/sim_eval --annotations out/eval --out out/m2 --regress-k 3 --drop-delta 0.3""")
    mo.add_argument("paths", nargs="+", metavar="PATH", help="the bags that were annotated")
    mo.add_argument("--annotations", type=Path, required=True, help="the `arm annotate` output folder")
    mo.add_argument("--out", type=Path, required=True, help="where interventions.parquet goes")
    defaults = MonitorConfig()
    for f in fields(MonitorConfig):
        mo.add_argument(f"--{f.name.replace('_', '-')}", type=type(getattr(defaults, f.name)),
                        default=getattr(defaults, f.name))
    mo.set_defaults(handler=cmd_monitor)


def cmd_monitor(args: argparse.Namespace) -> int:
    from arm_ros.pipeline.replay import replay, score, write_interventions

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

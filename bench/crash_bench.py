"""Crash bench (issue 25): `arm annotate` on every sample bag and a small `arm train --resume`, each
SIGKILLed 20 times, then run to the end, against a run that was never killed.

Each command runs as a user runs it (`python -m arm_ros.cli`, the import included). The moments:
inside chosen atomic writes (annotate: the steps and features caches, a part file, progress.parquet,
an MCAP; train: the first checkpoint, a per-epoch state, the final checkpoint), the rest drawn uniformly
over a clean run's length (seeded); kills run as sequences (arm_ros.testing.crash: kill, restart, ...,
a final run to the end, then every output and the cache compared: ints exact, floats within 1e-6).
Prints one row per command: kills, sequences equal to the clean run, stray files, wall time.

    .venv/bin/python bench/crash_bench.py                 # both, 20 kills each (about 10 min on 2 cores)
    .venv/bin/python bench/crash_bench.py --only train --kills 5
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from arm_ros.testing import crash
from arm_ros.training.resume import STATE

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
TRAIN = ["--preset", "trossen_aloha", "--epochs", "8", "--threads", "2"]  # the cold-start model, 8 epochs


Argv = Callable[[str], list[str]]


def annotate_case(work: Path) -> tuple[Argv, list[str]]:
    """(the argv of a run into work/TAG, fresh --out and --cache, the writes to kill inside, by name)."""
    def argv(tag: str) -> list[str]:
        return ["annotate", str(BAGS), "--preset", "trossen_aloha", "--out", str(work / tag / "out"),
                "--cache", str(work / tag / "cache")]
    return argv, ["/cache/episode_", "/features/", "/.parts/", "/progress.parquet", ".mcap"]


def train_case(work: Path) -> tuple[Argv, None]:
    """(the argv of a run into work/TAG/out/model, the steps cache shared; None: checkpoint writes)."""
    def argv(tag: str) -> list[str]:
        return ["train", str(BAGS), "--out", str(work / tag / "out" / "model"), "--cache", str(work / "cache"),
                "--resume", *TRAIN]
    return argv, None


def inside_writes(writes: list[str], keys: list[str] | None) -> list[int]:
    """The writes to kill inside: by name, or the first checkpoint, a middle state and the final checkpoint."""
    if keys is not None:
        return [crash.write_index(writes, k) for k in keys]
    checkpoints = [i for i, w in enumerate(writes) if w.endswith("/model")]
    states = [i for i, w in enumerate(writes) if w.endswith(f"/model.resume/{STATE}")]
    return [checkpoints[0], states[len(states) // 2], checkpoints[-1]]


def bench(name: str, work: Path, kills: int, seed: int) -> dict:
    argv, keys = annotate_case(work) if name == "annotate" else train_case(work)
    launch, log = crash.subprocess_launcher, work / f"{name}.log"
    writes, _ = crash.record_writes(launch, argv("warm"), log, work / "writes.txt")  # fills the OS file cache
    shutil.rmtree(work / "ref", ignore_errors=True)
    writes, seconds = crash.record_writes(launch, argv("ref"), log, work / "writes.txt")
    writes = [w.replace(str(work / "ref"), str(work / "run")) for w in writes]

    def reset() -> None:
        shutil.rmtree(work / "run", ignore_errors=True)

    def check() -> list[str]:
        return crash.compare_trees(work / "ref", work / "run")

    moments = crash.plan(writes, inside_writes(writes, keys), kills, seconds, seed)
    report = crash.kill_sequences(launch, argv("run"), reset, check, moments, log, seconds, seed)
    stray = [d for d in report.differences if ": stray " in d]
    return {"command": f"arm {name}", "kills": report.kills, "sequences": report.sequences,
            "equal": f"{report.kills_equal}/{report.kills}", "stray": len(stray), "clean_s": seconds,
            "wall_s": report.wall_s, "runs": report.runs, "differences": report.differences}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--only", choices=("annotate", "train"), default=None)
    p.add_argument("--seed", type=int, default=25)
    args = p.parse_args(argv)
    rows = []
    for name in [args.only] if args.only else ["annotate", "train"]:
        with tempfile.TemporaryDirectory(prefix=f"crash_{name}_") as tmp:
            t0 = time.monotonic()
            rows.append(bench(name, Path(tmp), args.kills, args.seed))
            print(f"{name}: done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    print(f"| {'command':14} | kills | runs | resumed equal | stray files | clean run | wall time |")
    print(f"|{'-' * 16}|------:|-----:|--------------:|------------:|----------:|----------:|")
    for r in rows:
        print(f"| {r['command']:14} | {r['kills']:5} | {r['runs']:4} | {r['equal']:>13} | {r['stray']:11} | "
              f"{r['clean_s']:7.1f} s | {r['wall_s']:7.0f} s |")
    for r in rows:
        for d in r["differences"][:20]:
            print(f"{r['command']}: {d}", file=sys.stderr)
    return 0 if all(not r["differences"] and r["kills"] == args.kills for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

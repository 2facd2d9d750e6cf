"""Does ARM make a better policy? AW-BC in the sim, end to end (docs/awbc_experiment.md).

From scratch into --out: record mixed-quality transfer-cube demos (`arm sim record --policy-data`),
label a small subset as a person would (`bench/truth_to_labels.py`: tri-state + success only), train
ARM on it with `arm train`'s defaults (the cold-start recipe), annotate every demo with it (`arm
annotate --rule awbc` and `--rule rabc`, --horizon H --fps 50), train one chunk policy per weighting
(plain BC, AW-BC with ARM's weights, RA-BC with ARM's progress, the oracle that keeps only the clean
successes) and training seed, through `awbc.weighted_bc_loss`, and evaluate every policy in gym-aloha
on the same held-out seeds (>= 1000). Prints the table weighting | success % (95 % Wilson CI) | final
progress | drops per rollout, writes OUT/results.json and the figure (--figure).

    .venv/bin/python bench/policy_bench.py --out /tmp/awbc          # the full run (about an hour on 2 cores)
    .venv/bin/python bench/policy_bench.py --out /tmp/awbc_small --small   # every step, tiny (test/sim/test_policy_experiment.py)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parent.parent
WEIGHTINGS = ("bc", "awbc", "rabc", "oracle")
TRUTH_AWBC = "truth_awbc"  # --truth-awbc: AW-BC on the sim's own progress, to tell the rule from ARM's accuracy
LABELS = {"bc": "plain BC (all 1)", "awbc": "AW-BC, ARM weights", "rabc": "RA-BC, ARM progress",
          "oracle": "oracle (clean successes only)", TRUTH_AWBC: "AW-BC, true progress"}
# half clean successes, half the flaws teleoperators make, cycled in this order by `arm sim record`
VARIANTS = "success,drop,success,regrasp,success,stall,success,miss"
SMALL = dict(episodes=2, labelled=2, eval_seeds=2, train_seeds=1, steps=10, size=32, camera_hz=2.0, max_s=1.0,
             variants="success,drop", slowdown=(1.0, 1.0),
             arm_args="--epochs 1 --d-model 32 --layers 1 --heads 2 --warmup 1 --batch-size 4")


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="work folder (created; reused phases are redone)")
    p.add_argument("--episodes", type=int, default=48, help="training demos (default: 48)")
    p.add_argument("--labelled", type=int, default=16, help="of them labelled for ARM's training (default: 16)")
    p.add_argument("--eval-seeds", type=int, default=50, help="held-out initial states, seeds 1000.. (default: 50)")
    p.add_argument("--train-seeds", type=int, default=3, help="policy training seeds (default: 3)")
    p.add_argument("--steps", type=int, default=5000, help="policy optimizer steps (default: 5000)")
    p.add_argument("--horizon", type=int, default=25, help="chunk length = AW-BC gain horizon, 50 Hz steps (default: 25)")
    p.add_argument("--size", type=int, default=224, help="camera width and height for ARM (default: 224)")
    p.add_argument("--camera-hz", type=float, default=10.0)
    p.add_argument("--slowdown", type=float, nargs=2, default=(1.0, 2.0))
    p.add_argument("--variants", default=VARIANTS, help=f"cycled in order (default: {VARIANTS})")
    p.add_argument("--max-s", type=float, default=20.0, help="rollout time limit (default: 20 s)")
    p.add_argument("--workers", type=int, default=2, help="processes for recording, training, rollouts")
    p.add_argument("--arm-args", default="", help="extra `arm train` flags (default: none, the cold-start recipe)")
    p.add_argument("--truth-awbc", action="store_true",
                   help="also AW-BC on the sim's true progress (an extra reference, not what a user has)")
    p.add_argument("--figure", type=Path, default=None, help="success-rate figure (default: OUT/awbc_policy.png)")
    args = parse_small(p, argv, SMALL)
    args.figure = args.figure or args.out / "awbc_policy.png"
    args.weightings = WEIGHTINGS + ((TRUTH_AWBC,) if args.truth_awbc else ())
    return args


def parse_small(p: argparse.ArgumentParser, argv: list[str] | None, small: dict) -> argparse.Namespace:
    """`p`'s arguments, with `--small` (added here) setting every value in `small`: the bench's every
    step at the smallest scale, for its test."""
    p.add_argument("--small", action="store_true", help="every step at the smallest scale: " + ", ".join(
        f"{k} {v}" for k, v in small.items()))
    args = p.parse_args(argv)
    if args.small:
        for k, v in small.items():
            setattr(args, k, v)
    return args


def arm(*argv: str) -> str:
    """Run an `arm` command (as a user would) or a bench script; its output goes to OUT/logs."""
    cmd = [sys.executable, "-m", "arm_ros.cli", *argv] if not argv[0].endswith(".py") else [sys.executable, *argv]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return proc.stdout


def prepare(args: argparse.Namespace) -> dict[str, float]:
    """Demos, labels, ARM model and both annotations; returns each phase's wall time."""
    out, timings = args.out, {}
    demos, truth, human, model = out / "demos", out / "truth", out / "human", out / "arm_model"
    cache = ["--cache", str(out / "cache")]
    phases = [
        ("record", ("sim", "record", "--out", str(demos), "--episodes", str(args.episodes), "--variants", args.variants,
                    "--slowdown", *map(str, args.slowdown), "--width", str(args.size), "--height", str(args.size),
                    "--camera-hz", str(args.camera_hz), "--workers", str(args.workers), "--policy-data")),
        ("label", (str(ROOT / "bench/truth_to_labels.py"), str(demos), "--out", str(human), "--first",
                   str(args.labelled), "--move-truth", str(truth))),
        ("arm train", ("train", str(demos), "--labels", str(human), "--preset", "trossen_aloha", "--out", str(model),
                       *cache, *args.arm_args.split())),
    ]
    for rule in ("awbc", "rabc"):
        phases.append((f"annotate {rule}", ("annotate", str(demos), "--model", str(model), "--preset", "trossen_aloha",
                                            "--rule", rule, "--horizon", str(args.horizon), "--fps", "50", "--out",
                                            str(out / f"ann_{rule}"), "--no-plots", "--no-mcap", *cache)))
    for name, argv in phases:
        t0 = time.perf_counter()
        stdout = arm(*argv)
        timings[name] = time.perf_counter() - t0
        (out / "logs").mkdir(parents=True, exist_ok=True)
        (out / "logs" / f"{name.replace(' ', '_')}.txt").write_text(stdout)
        print(f"[{name}] {timings[name]:.0f} s: {stdout.strip().splitlines()[-1] if stdout.strip() else ''}", flush=True)
    return timings


def weighting(name: str, demos: list, out: Path, horizon: int) -> list[np.ndarray]:
    """Per-step weights of every demo for one weighting; ARM's come from its annotation, unchanged."""
    from arm_ros.core import awbc
    from arm_ros.sim.policy import annotation_weights, oracle_weights

    if name == "bc":
        return [np.ones(len(d), np.float32) for d in demos]
    if name == "oracle":
        return oracle_weights(demos)
    if name == TRUTH_AWBC:  # the same rule (eq. 4-5, dataset statistics) on the sim's 50 Hz progress
        l_mean = float(np.mean([len(d) for d in demos]))
        g = [awbc.rule_gains(d.progress, "awbc", horizon, l_mean) for d in demos]
        stats = awbc.statistics(g, "awbc", horizon, l_mean, fps=50.0)
        return [awbc.weights(x, "awbc", stats) for x in g]
    return annotation_weights(out / f"ann_{name}", demos)


def train_one(out: str, name: str, seed: int, steps: int, horizon: int) -> tuple[str, float]:
    """Train and save one policy (run in a worker process); returns its path and wall time."""
    import torch

    from arm_ros.sim.policy import (
        PolicyConfig,
        chunk_dataset,
        load_demos,
        save_policy,
        train_policy,
    )

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    demos = load_demos(Path(out) / "demos")
    config = PolicyConfig(horizon=horizon, steps=steps, seed=seed)
    data = chunk_dataset(demos, weighting(name, demos, Path(out), horizon), horizon)
    path = save_policy(train_policy(data, config), Path(out) / "policies" / f"{name}_seed{seed}.pt")
    return str(path), time.perf_counter() - t0


def train_all(args: argparse.Namespace) -> dict[tuple[str, int], str]:
    from arm_ros.sim.rollout import map_processes

    jobs = [(name, seed) for seed in range(args.train_seeds) for name in args.weightings]
    argv = [(str(args.out), n, s, args.steps, args.horizon) for n, s in jobs]
    done = list(map_processes(train_one, *zip(*argv), workers=args.workers))
    for (n, s), (_, wall) in zip(jobs, done):
        print(f"  policy {n} seed {s}: {wall:.0f} s", flush=True)
    return {job: path for job, (path, _) in zip(jobs, done)}


def evaluate_all(args: argparse.Namespace, policies: dict[tuple[str, int], str]) -> dict:
    """Every policy on the same held-out seeds 1000.., with a progress line every 50 rollouts."""
    from arm_ros.sim.rollout import evaluate

    t0 = time.perf_counter()

    def tick(i: int, n: int) -> None:
        if i % 50 == 0 or i == n:
            print(f"  rollouts {i}/{n}, {time.perf_counter() - t0:.0f} s", flush=True)

    seeds = list(range(1000, 1000 + args.eval_seeds))
    return evaluate(list(policies.values()), seeds, workers=args.workers, done=tick, max_s=args.max_s,
                    ensemble=True)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k / n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def weight_report(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """Mean weight per variant under each weighting (what each keeps of which demos), and per variant
    the MSE of ARM's per-frame progress against the sim's (how well ARM read the demos)."""
    import pyarrow.parquet as pq

    from arm_ros.sim.policy import load_demos

    demos = load_demos(args.out / "demos")
    variants = sorted({d.variant for d in demos})
    report = {}
    for name in args.weightings:
        w = weighting(name, demos, args.out, args.horizon)
        report[name] = {v: float(np.concatenate([x for x, d in zip(w, demos) if d.variant == v]).mean())
                        for v in variants}
    table = pq.read_table(args.out / "ann_awbc" / "awbc_weights.parquet", columns=["episode", "progress"]).to_pydict()
    arm_p = {}
    for ep, p in zip(table["episode"], table["progress"]):
        arm_p.setdefault(ep, []).append(p)
    report["arm_progress_mse"] = {v: float(np.mean(np.concatenate(
        [(np.array(arm_p[d.name]) - d.progress) ** 2 for d in demos if d.variant == v]))) for v in variants}
    return report


def summarise(results: dict, policies: dict[tuple[str, int], str]) -> dict[str, dict]:
    """Pooled over training seeds: successes, Wilson CI, mean final progress, drops per rollout; and per seed."""
    rows = {}
    for name in dict.fromkeys(n for n, _ in policies):
        per_seed = {s: results[p] for (n, s), p in policies.items() if n == name}
        pooled = [r for rs in per_seed.values() for r in rs]
        k, n = sum(r.success for r in pooled), len(pooled)
        rows[name] = {"successes": k, "rollouts": n, "success": k / n, "ci95": wilson(k, n),
                      "final_progress": float(np.mean([r.final_progress for r in pooled])),
                      "drops_per_rollout": float(np.mean([r.drops for r in pooled])),
                      "per_seed_success": {s: float(np.mean([r.success for r in rs])) for s, rs in per_seed.items()}}
    return rows


def table(rows: dict[str, dict]) -> str:
    lines = ["| weighting | success % (95 % CI) | final progress | drops per rollout | success % per seed |",
             "| --- | ---: | ---: | ---: | ---: |"]
    for name, r in rows.items():
        lo, hi = r["ci95"]
        seeds = " / ".join(f"{100 * v:.0f}" for v in r["per_seed_success"].values())
        lines.append(f"| {LABELS[name]} | {100 * r['success']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) | "
                     f"{r['final_progress']:.3f} | {r['drops_per_rollout']:.2f} | {seeds} |")
    return "\n".join(lines)


def figure(rows: dict[str, dict], path: Path, subtitle: str) -> None:
    """Success rate per weighting, pooled, with the Wilson 95 % CI as error bars and each seed as a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    x = np.arange(len(rows))
    rates = np.array([100 * r["success"] for r in rows.values()])
    err = np.array([[100 * (r["success"] - r["ci95"][0]), 100 * (r["ci95"][1] - r["success"])] for r in rows.values()]).T
    ax.bar(x, rates, yerr=err, capsize=6, color=["#999999", "#2ca02c", "#1f77b4", "#ff7f0e", "#9467bd"][:len(rows)])
    for i, r in enumerate(rows.values()):
        seeds = [100 * v for v in r["per_seed_success"].values()]
        ax.plot([i] * len(seeds), seeds, "k.", ms=6)
    ax.set_xticks(x, [LABELS[n].replace(", ", ",\n").replace(" (", "\n(") for n in rows], fontsize=8)
    ax.set_ylabel("success % (dots: training seeds)")
    ax.set_ylim(0, 100)
    ax.set_title(subtitle, fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    """Write a matplotlib figure as PNG, atomically, and close it."""
    import matplotlib.pyplot as plt

    from arm_ros.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def machine() -> str:
    from arm_ros.core.cpu import FLAGS, cpu_info

    name, flags = cpu_info()
    shown = " ".join(f for f in FLAGS if f in flags) or "none of " + ", ".join(FLAGS)
    return f"CPU: {name}, {os.cpu_count()} cores visible, flags {shown}, load average {os.getloadavg()[0]:.1f}"


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(machine(), flush=True)
    t_start = time.perf_counter()
    timings = prepare(args)
    t0 = time.perf_counter()
    policies = train_all(args)
    timings["train policies"] = time.perf_counter() - t0
    print(f"[train policies] {timings['train policies']:.0f} s: {len(policies)} policies", flush=True)
    t0 = time.perf_counter()
    results = evaluate_all(args, policies)
    timings["rollouts"] = time.perf_counter() - t0
    print(f"[rollouts] {timings['rollouts']:.0f} s: {len(policies)} policies x {args.eval_seeds} seeds", flush=True)
    rows = summarise(results, policies)
    timings["total"] = time.perf_counter() - t_start
    report = weight_report(args)
    with open(args.out / "results.json", "w") as f:
        json.dump({"args": {k: str(v) for k, v in vars(args).items()}, "timings_s": timings, "rows": rows,
                   "mean_weight_per_variant": report,
                   "rollouts": {p: [asdict(r) for r in rs] for p, rs in results.items()}}, f, indent=1)
    cycle = args.variants.split(",")
    clean = sum(cycle[i % len(cycle)] == "success" for i in range(args.episodes))
    figure(rows, args.figure, f"{args.episodes} demos ({clean} clean successes), {args.eval_seeds} held-out "
           f"seeds x {args.train_seeds} training seeds, 95 % Wilson CI")
    print("\nmean weight per variant (last line: MSE of ARM's progress against the sim's, per variant):")
    for name, per in report.items():
        print(f"  {name:16} " + "  ".join(f"{v} {w:.3f}" for v, w in per.items()))
    print("\n" + table(rows))
    print(f"\ntotal {timings['total'] / 60:.1f} min; figure {args.figure}; results {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

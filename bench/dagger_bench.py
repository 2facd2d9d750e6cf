"""Does ARM ask for help at the right moments? DAgger rounds in the sim, live (docs/dagger_experiment.md).

From scratch into --out: record mixed-quality transfer-cube demos (`arm sim record --policy-data`) and
train the plain-BC chunk policy of the AW-BC experiment on them (round 0). Then, per round and per
trigger, roll the trigger's current policy out in gym-aloha over DDS (`sim_rollout` publishing the
three cameras and the arms to the real `reward_node` and `intervention_monitor`, the expert on the
leader arms when the trigger asks, `takeover_s` per takeover, at most `budget_s` expert seconds per
round), cut the takeovers out of the rollout bags with the monitor's log (`arm cut`), weigh them
(`arm annotate --fragment --rule awbc`), and retrain on the demos plus every fragment so far. Triggers:

- arm:    ARM's monitor with its default thresholds;
- random: as many takeovers as ARM's in that round (or --random-takeovers), at moments drawn uniformly
          over the rollouts' time;
- truth:  the sim's truth: a takeover when the true progress fell over the last second (the oracle);
- none:   no interventions: as many seconds of clean scripted demos as ARM's expert seconds, instead.

Every policy is evaluated on the same held-out seeds (1000..). Prints per round and trigger: success %
with a 95 % Wilson CI, expert seconds, takeovers, the latency of the first request after the first
truly regressive second, the share of requests that came where the truth regressed or stalled; then
ARM's closed-loop request figures over every live rollout (recall of regressive rollouts, median
latency, false requests on clean ones). Writes OUT/results.json and the figure (success against
expert seconds).

    .venv/bin/python bench/dagger_bench.py --out /tmp/dagger                # the full run
    .venv/bin/python bench/dagger_bench.py --out /tmp/dagger_small --small  # every step, tiny (test/sim/test_dagger_experiment.py)
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from policy_bench import arm, machine, parse_small, save_figure, wilson  # noqa: E402  (the AW-BC experiment's helpers)

from arm_ros.testing.processes import stop  # noqa: E402

TRIGGERS = ("arm", "random", "truth", "none")
LIVE = ("arm", "random", "truth")  # the triggers whose rounds roll out live
LABELS = {"arm": "ARM's monitor", "random": "random moments", "truth": "truth (oracle)", "none": "no interventions"}
VARIANTS = "success,drop,success,regrasp,success,stall,success,miss"  # the AW-BC experiment's demos
ROLLOUT_SEED0, CLEAN_SEED0 = 500, 800  # DAgger rollouts and the extra clean demos (the demos use 0..)
STALL_S = 3  # this many stagnant seconds before completion make a rollout "stalled", not clean
PREEMPT_S = 3  # a fall another trigger's takeover followed within this long is not counted as missed
SMALL = dict(episodes=2, variants="success,drop", rounds=1, rollouts=1, eval_seeds=2, steps=10, max_s=4.0, live_max_s=4.0,
             budget_s=2.0, takeover_s=1.5, width=64, height=48, camera_hz=2.0, hidden=32, random_takeovers=1)


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="work folder (created; its demos and round-0 policy "
                   "are reused when there, everything after is redone)")
    p.add_argument("--episodes", type=int, default=24, help="demos for round 0 (default: 24)")
    p.add_argument("--variants", default=VARIANTS, help=f"the demos' variants, cycled (default: {VARIANTS})")
    p.add_argument("--rounds", type=int, default=2, help="DAgger rounds (default: 2)")
    p.add_argument("--rollouts", type=int, default=8, help="live rollouts per round and trigger (default: 8)")
    p.add_argument("--budget-s", type=float, default=24.0, help="expert seconds per round and trigger (default: 24)")
    p.add_argument("--takeover-s", type=float, default=4.0, help="s the expert drives per takeover (default: 4)")
    p.add_argument("--random-takeovers", type=int, default=None, metavar="N",
                   help="the random trigger's takeovers per round (default: as many as ARM's in that round)")
    p.add_argument("--random-from-s", type=float, default=0.0, metavar="S", help="the random moments fall at S s "
                   "or later into a rollout (default: 0, anywhere)")
    p.add_argument("--max-s", type=float, default=20.0, help="held-out rollouts' time limit (default: 20, as the "
                   "AW-BC experiment's)")
    p.add_argument("--live-max-s", type=float, default=30.0, help="live rollouts' time limit (default: 30: a request "
                   "on a stall comes after the monitor's stagnant_s, 10 s, and the expert needs time to finish)")
    p.add_argument("--eval-seeds", type=int, default=30, help="held-out initial states, seeds 1000.. (default: 30)")
    p.add_argument("--steps", type=int, default=3000, help="policy optimizer steps (default: 3000)")
    p.add_argument("--train-seeds", type=int, default=1, help="policy training seeds per round and trigger, all "
                   "evaluated; seed 0's policy is the one rolled out live (default: 1)")
    p.add_argument("--reuse-live", action="store_true", help="reuse the live rollouts, fragments and clean demos "
                   "already in --out (a run with the same flags): only retrain and evaluate")
    p.add_argument("--hidden", type=int, default=256, help="policy MLP width (default: 256)")
    p.add_argument("--horizon", type=int, default=25, help="chunk length = AW-BC gain horizon, 50 Hz steps (default: 25)")
    p.add_argument("--width", type=int, default=128, help="camera width, demos and rollouts (default: 128)")
    p.add_argument("--height", type=int, default=96, help="camera height (default: 96; 4:3 as the bundled "
                   "model's frames, which it sees at 96x72)")
    p.add_argument("--camera-hz", type=float, default=2.0, help="camera rate, demos and rollouts (default: 2)")
    p.add_argument("--triggers", default=",".join(TRIGGERS), help="the rows to run, a subset of "
                   f"{','.join(TRIGGERS)} with arm in it (random takes as many takeovers as ARM, none as many "
                   "seconds; default: all)")
    p.add_argument("--monitor", nargs="*", default=[], metavar="NAME:=VALUE", help="intervention_monitor "
                   "parameters for every live rollout, e.g. stagnant_s:=4 (default: the monitor's own)")
    p.add_argument("--model", default=None, help="ARM checkpoint for reward_node and the annotation (default: bundled)")
    p.add_argument("--workers", type=int, default=2, help="processes for recording, training, held-out rollouts")
    p.add_argument("--figure", type=Path, default=None, help="figure (default: OUT/dagger.png)")
    args = parse_small(p, argv, SMALL)
    args.figure = args.figure or args.out / "dagger.png"
    asked = args.triggers.split(",")
    if unknown := [t for t in asked if t not in TRIGGERS]:
        p.error(f"--triggers: unknown {unknown}; the triggers are {', '.join(TRIGGERS)}")
    if "arm" not in asked:
        p.error(f"--triggers needs arm (the others follow its takeovers and seconds): got {args.triggers}")
    args.triggers = [t for t in TRIGGERS if t in asked]
    if not 0 <= args.random_from_s < args.live_max_s:
        p.error(f"--random-from-s must be in [0, --live-max-s {args.live_max_s:g}), got {args.random_from_s:g}")
    if bad := [m for m in args.monitor if ":=" not in m]:
        p.error(f"--monitor takes NAME:=VALUE, got {bad}")
    return args


# -- data ---------------------------------------------------------------------------------------
def record(out: Path, episodes: int, variants: str, seed_start: int, args: argparse.Namespace) -> None:
    arm("sim", "record", "--out", str(out), "--episodes", str(episodes), "--variants", variants, "--seed-start",
        str(seed_start), "--width", str(args.width), "--height", str(args.height), "--camera-hz", str(args.camera_hz),
        "--workers", str(args.workers), "--policy-data")


def fragment_demos(rollout_dir: Path, episode: str, annotation: Path | None, out: Path) -> list[Path]:
    """Each expert run of a rollout (its policy sidecar's `expert` steps) as a demo of its own, in the
    sidecar format plus `weight`: ARM's AW-BC weight of the fragment frame at that control step (`arm
    annotate --fragment`, frames at 50 Hz), 0 where no fragment covers it (the monitor's takeover
    starts at the leader's first motion, a step or two after the expert's)."""
    import pyarrow.parquet as pq

    from arm_ros.core.atomic import atomic_path
    from arm_ros.core.time import NS
    from arm_ros.sim.record import START_NS

    with np.load(rollout_dir / f"{episode}.policy.npz") as d:
        data = {k: d[k] for k in d.files}
    dt = float(data["t_s"][1] - data["t_s"][0])
    weight_at: dict[int, float] = {}
    if annotation is not None:
        t = pq.read_table(annotation / "awbc_weights.parquet", columns=["episode", "t_ns", "weight"]).to_pydict()
        for ep, t_ns, w in zip(t["episode"], t["t_ns"], t["weight"]):
            if ep.startswith(f"{episode}_takeover_"):
                weight_at[round((t_ns - START_NS) / (dt * NS))] = float(w)
    mask = np.r_[0, data["expert"] > 0, 0].astype(int)
    edges = np.flatnonzero(np.diff(mask))
    paths = []
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        part = {key: v[a:b] for key, v in data.items() if v.ndim and len(v) == len(data["expert"])}
        part["weight"] = np.array([weight_at.get(int(s), 0.0) for s in range(a, b)], np.float32)
        path = out / f"{episode}_expert_{k}.policy.npz"
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, variant=np.array("fragment"), seed=data["seed"], **part)
        paths.append(path)
    return paths


def train_one(out: str, trigger: str, round_: int, args: dict, seed: int = 0) -> str:
    """Train and save one round's policy of a trigger (in a worker process): the demos (weight 1), the
    trigger's fragments of every round so far (ARM's AW-BC weights) or, for `none`, its extra clean demos."""
    import torch

    from arm_ros.sim.policy import PolicyConfig, chunk_dataset, load_demos, save_policy, train_policy

    torch.set_num_threads(1)
    base = Path(out)
    demos = load_demos(base / "demos")
    weights = [np.ones(len(d), np.float32) for d in demos]
    for r in range(1, round_ + 1):
        folder = base / trigger / f"round{r}" / ("clean" if trigger == "none" else "fragments")
        if not any(folder.glob("*.policy.npz")):
            continue
        extra = load_demos(folder)
        demos += extra
        for d in extra:
            with np.load(folder / f"{d.name}.policy.npz") as f:
                weights.append(f["weight"].astype(np.float32) if "weight" in f.files else np.ones(len(d), np.float32))
    config = PolicyConfig(horizon=args["horizon"], steps=args["steps"], hidden=args["hidden"], seed=seed)
    path = base / "policies" / f"{trigger}_round{round_}_seed{seed}.pt"
    save_policy(train_policy(chunk_dataset(demos, weights, args["horizon"]), config), path)
    return str(path)


# -- live rollouts --------------------------------------------------------------------------------
class Nodes:
    """reward_node and intervention_monitor for one rollout, each in its own process (output to a file)."""

    def __init__(self, folder: Path, episode: str, model: str | None, monitor_params: list[str]) -> None:
        self.log = folder / f"{episode}.interventions.parquet"
        reward = ["use_sim_time:=true", "preset:=trossen_aloha", "transport:=compressed", "threads:=1"]
        if model:
            reward.append(f"model_path:={model}")
        monitor = ["use_sim_time:=true", "preset:=trossen_aloha", "takeover_source:=leader", f"log_path:={self.log}",
                   f"episode:={episode}", *monitor_params]
        self.outs = [folder / f"{episode}.reward_node.txt", folder / f"{episode}.monitor.txt"]
        self.procs = [self._start("reward_node", self.outs[0], reward),
                      self._start("intervention_monitor", self.outs[1], monitor)]

    @staticmethod
    def _start(node: str, out: Path, params: list[str]) -> subprocess.Popen:
        args = [sys.executable, "-m", f"arm_ros.nodes.{node}", "--ros-args"]
        for p in params:
            args += ["-p", p]
        with open(out, "w") as f:
            return subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, text=True, cwd=ROOT)

    def stop(self) -> None:
        for proc in self.procs:
            stop(proc)

    def died(self) -> str:
        """The last line of each node that exited before it was stopped (a bad parameter, say)."""
        lasts = [out.read_text().strip().splitlines()[-1:] for proc, out in zip(self.procs, self.outs)
                 if proc.poll() is not None]
        return "; ".join(line for last in lasts for line in last)


def live_rollout(folder: Path, episode: str, policy: str, seed: int, trigger: str, budget_s: float,
                 args: argparse.Namespace) -> dict:
    """One rollout over DDS with fresh nodes; its summary (sim_rollout's rollout.json)."""
    nodes = Nodes(folder, episode, args.model, args.monitor)
    try:
        params = [f"policy:={policy}", f"seed:={seed}", f"max_s:={args.live_max_s}", f"takeover_s:={args.takeover_s}",
                  f"trigger:={trigger}", f"budget_s:={max(budget_s, 0.0)}", "policy_data:=true", "ensemble:=true",
                  f"camera_hz:={args.camera_hz}", f"width:={args.width}", f"height:={args.height}",
                  f"out_dir:={folder}", f"episode:={episode}"]
        cmd = [sys.executable, "-m", "arm_ros.nodes.sim_rollout", "--ros-args"]
        for p in params:
            cmd += ["-p", p]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=args.live_max_s * 20 + 300)
        died = nodes.died()
    finally:
        nodes.stop()
    if done.returncode != 0:
        raise RuntimeError(f"sim_rollout {episode} failed ({done.returncode}): {done.stderr[-2000:]}"
                           + (f"\nnodes that exited: {died}" if died else ""))
    return json.loads((folder / f"{episode}.rollout.json").read_text())


def random_moments(rng: np.random.Generator, k: int, rollouts: int, max_s: float, from_s: float = 0.0
                   ) -> list[list[float]]:
    """k moments uniformly over the [from_s, max_s) of `rollouts` rollouts, as each rollout's sorted list."""
    span = max_s - from_s
    moments: list[list[float]] = [[] for _ in range(rollouts)]
    for t in rng.uniform(0, rollouts * span, size=k):
        moments[min(int(t // span), rollouts - 1)].append(round(float(from_s + t % span), 2))
    return [sorted(m) for m in moments]


def run_round(args: argparse.Namespace, trigger: str, round_: int, policy: str, moments: list[list[float]] | None
              ) -> list[dict]:
    """A trigger's live rollouts of one round, then their fragments cut, annotated and turned into demos
    (with --reuse-live, those already there are read back instead)."""
    folder = args.out / trigger / f"round{round_}"
    fragments = folder / "fragments"
    fragments.mkdir(parents=True, exist_ok=True)
    summaries, used = [], 0.0
    for i in range(args.rollouts):
        seed = ROLLOUT_SEED0 + (round_ - 1) * args.rollouts + i
        when = {"arm": "monitor", "truth": "truth"}.get(trigger) or (
            "at:" + ",".join(f"{t:g}" for t in moments[i]) if moments[i] else "none")
        episode = f"rollout_{seed:04d}"
        t0 = time.perf_counter()
        done = folder / f"{episode}.rollout.json"
        if args.reuse_live and done.exists():
            s = json.loads(done.read_text())
            used += s["expert_s"]
            summaries.append(s)
            continue
        s = live_rollout(folder, episode, policy, seed, when, args.budget_s - used, args)
        used += s["expert_s"]
        summaries.append(s)
        print(f"  {trigger} round {round_} {episode}: {'success' if s['success'] else 'failure'}, "
              f"{len(s['takeovers'])} takeovers, expert {s['expert_s']:g} s, {len(s['requests'])} ARM requests, "
              f"{len(s['skipped_ticks'])} ticks skipped, {time.perf_counter() - t0:.0f} s", flush=True)
        annotation = None
        if s["takeovers"] and takeovers_logged(folder / f"{episode}.interventions.parquet"):
            cut = folder / "cut" / episode
            arm("cut", str(folder / episode), "--log", str(folder / f"{episode}.interventions.parquet"),
                "--out", str(cut))
            annotation = folder / "ann" / episode
            arm("annotate", str(cut), "--fragment", "--rule", "awbc", "--horizon", str(args.horizon), "--fps", "50",
                "--preset", "trossen_aloha", "--out", str(annotation), "--no-plots", "--no-mcap",
                *(["--model", args.model] if args.model else []))
        fragment_demos(folder, episode, annotation, fragments)
    return summaries


def takeovers_logged(log: Path) -> bool:
    """Whether the monitor's log holds a completed takeover (else `arm cut` has nothing to cut)."""
    import pyarrow.parquet as pq

    if not log.exists():
        return False
    rows = pq.read_table(log).to_pylist()
    return any(r["t_takeover_start_ns"] is not None and r["t_takeover_end_ns"] is not None for r in rows)


def clean_demos(args: argparse.Namespace, round_: int, seconds: float) -> float:
    """`none`'s round: scripted clean successes adding up to at least `seconds` (none if 0); their seconds."""
    folder = args.out / "none" / f"round{round_}" / "clean"
    total, seed = 0.0, CLEAN_SEED0 + 50 * (round_ - 1)
    while total < seconds - 1e-9:
        if not (folder / f"episode_{seed:04d}_success.policy.npz").exists():
            record(folder, 1, "success", seed, args)
        with np.load(folder / f"episode_{seed:04d}_success.policy.npz") as d:
            total += float(d["t_s"][-1])
        seed += 1
    return total


# -- what the rollouts say ----------------------------------------------------------------------
def prefix_labels(summary: dict) -> np.ndarray:
    """The truth's tri-state labels of the seconds the policy drove before the first takeover."""
    from arm_ros.core.labels import labels_from_progress

    progress = np.array(summary["progress"])
    end = int(summary["takeovers"][0]["start_s"]) if summary["takeovers"] else len(progress) - 1
    return labels_from_progress(progress[: end + 1])


def stalled(labels: np.ndarray) -> bool:
    run = 0
    for label in labels:
        run = run + 1 if label == 0 else 0
        if run >= STALL_S:
            return True
    return False


def trigger_moments(summary: dict, trigger: str) -> list[float]:
    """When the trigger asked: ARM's requests, or (random, truth) its takeovers' starts."""
    return [r["t_s"] for r in summary["requests"]] if trigger == "arm" else [t["start_s"] for t in summary["takeovers"]]


def request_figures(summaries: list[dict], moments) -> dict:
    """Latency after the first truly regressive second (the policy's part, before the first takeover),
    recall of regressive rollouts (one whose fall another trigger's takeover followed within PREEMPT_S
    is `preempted`, not missed), false requests on clean ones, and the share of requests that came
    where the truth regressed or stalled (a -1 in the 3 s before, or 3 stagnant seconds)."""
    from arm_ros.core.labels import labels_from_progress

    latencies, regressive, caught, preempted, clean, false, hits, asked = [], 0, 0, 0, 0, 0, 0, 0
    for s in summaries:
        labels, when = prefix_labels(s), moments(s)
        prefix_end = s["takeovers"][0]["start_s"] if s["takeovers"] else float("inf")
        early = [t for t in when if t <= prefix_end + 1e-6]
        falls = np.flatnonzero(labels == -1)
        if len(falls):
            after = [t - (falls[0] + 1) for t in early if t >= falls[0]]
            if after:
                regressive, caught = regressive + 1, caught + 1
                latencies.append(min(after))
            elif prefix_end < falls[0] + 1 + PREEMPT_S:
                preempted += 1  # another trigger took over before these moments could have come
            else:
                regressive += 1
        elif not stalled(labels[: next((i for i, p in enumerate(s["progress"]) if p >= 1.0), len(labels))]):
            clean += 1
            false += bool(early)
        full = labels_from_progress(np.array(s["progress"]))
        for t in when:
            k = int(np.floor(t + 1e-6))
            window = full[max(0, k - 3): k]
            asked += 1
            hits += bool(len(window) and ((window == -1).any() or (window == 0).all()))
    return {"regressive": regressive, "caught": caught, "preempted": preempted,
            "recall": caught / regressive if regressive else None,
            "median_latency_s": float(np.median(latencies)) if latencies else None, "clean": clean,
            "false_on_clean": false, "false_rate": false / clean if clean else None,
            "requests": asked, "where_truth_failed": hits / asked if asked else None}


def summarise(results: dict, live: dict, seconds: dict) -> dict:
    """Per round and trigger, pooled over training seeds: success (Wilson CI, and per seed), expert seconds
    (this round, so far), takeovers, requests."""
    rows = {}
    for (trigger, r), paths in results["policies"].items():
        rs = [x for p in paths for x in results["eval"][p]]
        k, n = sum(x.success for x in rs), len(rs)
        row = {"round": r, "trigger": trigger, "successes": k, "rollouts": n, "success": k / n if n else 0.0,
               "ci95": wilson(k, n), "per_seed_success": [float(np.mean([x.success for x in results["eval"][p]]))
                                                         for p in paths],
               "expert_s": seconds.get((trigger, r), 0.0),
               "expert_s_total": sum(v for (t, q), v in seconds.items() if t == trigger and q <= r)}
        if (trigger, r) in live:
            sums = live[(trigger, r)]
            row["takeovers"] = sum(len(s["takeovers"]) for s in sums)
            row.update(request_figures(sums, lambda s, t=trigger: trigger_moments(s, t)))
        rows[f"{trigger}_round{r}"] = row
    return rows


def fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def table(rows: dict) -> str:
    lines = ["| round | trigger | success % (95 % CI) | per training seed | expert s (total) | takeovers | "
             "latency s | asked where truth failed |", "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for row in rows.values():
        lo, hi = row["ci95"]
        lines.append(f"| {row['round']} | {LABELS[row['trigger']] if row['round'] else 'plain BC (start)'} | "
                     f"{100 * row['success']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) | "
                     f"{' / '.join(f'{100 * v:.0f}' for v in row['per_seed_success'])} | {row['expert_s']:.1f} "
                     f"({row['expert_s_total']:.1f}) | {row.get('takeovers', '-')} | "
                     f"{fmt(row.get('median_latency_s'), '.1f')} | {fmt(row.get('where_truth_failed'))} |")
    return "\n".join(lines)


def figure(rows: dict, path: Path, subtitle: str) -> None:
    """Success against the expert seconds spent so far, one line per trigger, with the Wilson CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = next(r for r in rows.values() if r["round"] == 0)
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    for trigger, colour in zip(TRIGGERS, ("#2ca02c", "#999999", "#ff7f0e", "#1f77b4")):
        pts = [start] + sorted((r for r in rows.values() if r["trigger"] == trigger and r["round"]), key=lambda r: r["round"])
        if len(pts) == 1:
            continue  # a row not run (--triggers)
        x = [p["expert_s_total"] if p["round"] else 0.0 for p in pts]
        y = np.array([100 * p["success"] for p in pts])
        err = np.array([[100 * (p["success"] - p["ci95"][0]), 100 * (p["ci95"][1] - p["success"])] for p in pts]).T
        ax.errorbar(x, y, yerr=err, marker="o", capsize=4, color=colour, label=LABELS[trigger], alpha=0.85)
    ax.set_xlabel("expert seconds so far (none: seconds of extra clean demos)")
    ax.set_ylabel("held-out success %")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title(textwrap.fill(subtitle, 95), fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


# -- the run ---------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    from arm_ros.core.atomic import write_json
    from arm_ros.sim.rollout import evaluate, map_processes

    args = parse(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(machine(), flush=True)
    t_start, timings = time.perf_counter(), {}
    train_args = {"horizon": args.horizon, "steps": args.steps, "hidden": args.hidden}
    made = {"episodes": args.episodes, "variants": args.variants, "width": args.width, "height": args.height,
            "camera_hz": args.camera_hz, **train_args}  # what the demos and round 0 were made with
    stamp = args.out / "round0.json"
    if not stamp.exists() or json.loads(stamp.read_text()) != made:
        shutil.rmtree(args.out / "demos", ignore_errors=True)
        record(args.out / "demos", args.episodes, args.variants, 0, args)
        train_one(str(args.out), "bc", 0, train_args)
        write_json(stamp, made)
    timings["record and round 0"] = time.perf_counter() - t_start
    start = [str(args.out / "policies" / "bc_round0_seed0.pt")]
    jobs = [(str(args.out), "bc", 0, train_args, s) for s in range(1, args.train_seeds)]
    policies = {("bc", 0): start + (list(map_processes(train_one, *zip(*jobs), workers=args.workers)) if jobs else [])}
    if not args.reuse_live:
        for trigger in TRIGGERS:  # what a run before left of the rounds
            shutil.rmtree(args.out / trigger, ignore_errors=True)
    current = {t: policies[("bc", 0)][0] for t in TRIGGERS}
    print(f"[round 0] {len(os.listdir(args.out / 'demos'))} demo files, plain BC trained", flush=True)
    live: dict[tuple[str, int], list[dict]] = {}
    seconds: dict[tuple[str, int], float] = {}
    timings["live"] = 0.0
    for r in range(1, args.rounds + 1):
        t0 = time.perf_counter()
        live[("arm", r)] = run_round(args, "arm", r, current["arm"], None)
        used = [sum(len(s["takeovers"]) for s in live[("arm", r)]), sum(s["expert_s"] for s in live[("arm", r)])]
        k = used[0] if args.random_takeovers is None else args.random_takeovers
        moments = random_moments(np.random.default_rng(r), k, args.rollouts, args.live_max_s, args.random_from_s)
        for t in [t for t in ("random", "truth") if t in args.triggers]:
            live[(t, r)] = run_round(args, t, r, current[t], moments if t == "random" else None)
        timings["live"] += time.perf_counter() - t0
        for t in [t for t in LIVE if t in args.triggers]:
            seconds[(t, r)] = sum(s["expert_s"] for s in live[(t, r)])
        if "none" in args.triggers:
            seconds[("none", r)] = clean_demos(args, r, used[1])
        jobs = [(str(args.out), t, r, train_args, s) for t in args.triggers for s in range(args.train_seeds)]
        for (_, t, _, _, s), path in zip(jobs, map_processes(train_one, *zip(*jobs), workers=args.workers)):
            policies.setdefault((t, r), []).append(path)
        current = {t: policies[(t, r)][0] for t in args.triggers}
        print(f"[round {r}] expert s: " + ", ".join(f"{t} {seconds[(t, r)]:.1f}" for t in args.triggers), flush=True)
    t0 = time.perf_counter()
    seeds = list(range(1000, 1000 + args.eval_seeds))
    evaluated = evaluate(sorted({p for paths in policies.values() for p in paths}), seeds, workers=args.workers,
                         max_s=args.max_s, ensemble=True)
    timings["held-out rollouts"] = time.perf_counter() - t0
    rows = summarise({"policies": policies, "eval": evaluated}, live, seconds)
    arm_live = request_figures([s for (t, _), sums in live.items() for s in sums],
                               lambda s: [q["t_s"] for q in s["requests"]])
    timings["total"] = time.perf_counter() - t_start
    write_json(args.out / "results.json", {"args": {k: str(v) for k, v in vars(args).items()}, "timings_s": timings,
                                           "rows": rows, "arm_requests_all_live": arm_live,
                                           "live": {f"{t}_round{r}": sums for (t, r), sums in live.items()}})
    figure(rows, args.figure, f"{args.episodes} demos, {args.rounds} rounds x {args.rollouts} live rollouts per "
           f"trigger, budget {args.budget_s:g} expert s per round, {args.eval_seeds} held-out seeds, 95 % Wilson CI")
    print("\n" + table(rows))
    print(f"\nARM's requests over all {sum(len(v) for v in live.values())} live rollouts (before the first takeover): "
          f"recall {fmt(arm_live['recall'])} of {arm_live['regressive']} regressive ({arm_live['preempted']} more preempted "
          f"by another trigger's takeover), median latency "
          f"{fmt(arm_live['median_latency_s'], '.1f')} s, false requests on {fmt(arm_live['false_rate'])} of "
          f"{arm_live['clean']} clean")
    print(f"\ntotal {timings['total'] / 60:.1f} min (live {timings['live'] / 60:.1f}); figure {args.figure}; "
          f"results {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

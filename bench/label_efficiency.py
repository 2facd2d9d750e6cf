"""What a label costs: held-out quality against a person's labelling seconds, `arm queue`'s order against random.

A simulated annotator labels the episodes each round asks for: it opens the episode in `arm label
--model` (the previous round's model), presses `a` to accept every interval the model is sure of,
and types the sim's truth (the labelling rule applied to the sim's progress, what the truth file
holds) on every other interval, with the success flag. Accepted intervals keep the model's label,
right or wrong, as with the real key. It charges COSTS seconds (below) per episode opened, per
accepted range and per typed interval. Each round then runs the product's own loop, as a user
would, on symlinks to the training bags with the labels beside them (the input folders are only
read):

    arm train   (the labelled episodes)          -> model r
    arm queue   (model r, --json)                -> next round's order, and the `a` key's sure intervals
    arm annotate --emit-labels (model r)         -> pseudo-labels for the rest
    arm train   (labels + pseudo-labels)         -> model r + pseudo
    arm eval    (both models, held-out bags)

Round 1 labels the first --per-round episodes by name (seed order) for both orders; from round 2 the
"queue" order labels the top of `arm queue`, the "random" order as many episodes drawn at random
from the unlabelled ones. Prints, per round and order, the labelling seconds so far and the
held-out progress MSE (against the sim's dense progress), tri-state accuracy, regress F1 and
SE / FE, for model r and model r + pseudo; and what the pseudo-labels held (how many regressions,
and how many of them right: the training episodes' truth, a diagnostic, not a held-out figure).
Writes OUT/results.json and OUT/label_efficiency.png.

The data: --data DIR with train/ (bags, their .truth.json beside them or in train_truth/) and eval/
(held-out bags with their truth beside); recorded into OUT/data with the moved-rig cold-start
commands of docs/training.md when --data is not given.

    .venv/bin/python bench/label_efficiency.py --data /tmp/train/moved --out /tmp/label_eff
    .venv/bin/python bench/label_efficiency.py --out /tmp/le_small --small   # every step, tiny (its test)
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from policy_bench import arm, machine, parse_small, save_figure  # noqa: E402  (the AW-BC experiment's helpers)

from arm_ros.core.atomic import write_json  # noqa: E402
from arm_ros.core.labels import EpisodeLabels, load_labels, write_labels  # noqa: E402

ORDERS = ("queue", "random")
PRESET = ["--preset", "trossen_aloha"]
# the moved rig of docs/training.md's cold-start check: 40 training episodes, 30 held out
RECORD = {"train": (40, 700), "eval": (30, 800)}
RIG = ["--rig", "moved", "--slowdown", "2.7", "3.3", "--width", "224", "--height", "224", "--camera-hz", "10"]
SMALL = dict(train_episodes=6, eval_episodes=2, rounds=2, per_round=2, record_args=[
    "--rig", "moved", "--slowdown", "1", "1", "--width", "64", "--height", "48", "--camera-hz", "2"],
    train_args=["--epochs", "1", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24"])


@dataclass(frozen=True)
class Costs:
    """Seconds a person spends in `arm label`, from the keystroke-level model (KLM: Card, Moran and Newell,
    The Psychology of Human-Computer Interaction, 1983: K 0.28 s a keystroke of an average typist, P 1.1 s
    pointing with the mouse, M 1.35 s a mental preparation) plus READ, our assumed 1.0 s to take in one
    interval's frame pair (three cameras at both ends) and the state plot."""

    open_s: float = round(1.1 + 1.35 + 1.0 + 1.35 + 0.28, 2)  # P click the episode, M, READ its last frames, M, K the success flag
    typed_s: float = round(1.0 + 1.35 + 0.28, 2)  # READ the pair, M decide, K the label key (which moves to the next)
    range_s: float = round(1.35 + 0.28 + 1.0, 2)  # M, K (`a` or a jump) and READ the range's ends: per accepted range
    skim_s: float = 0.25  # per accepted interval: a glance along the strip while checking the range

    def label(self, truth: EpisodeLabels, sure: list[bool] | None, suggested: list[int | None] | None
              ) -> tuple[list[int | None], dict]:
        """One episode labelled: the labels (accepted where sure, typed truth elsewhere) and the bill."""
        labels: list[int | None] = []
        typed = accepted = wrong = ranges = 0
        previous_sure = False
        for i, t in enumerate(truth.labels.tolist()):
            take = bool(sure and sure[i] and suggested and suggested[i] is not None)
            if t == EpisodeLabels.UNLABELLED and not take:
                labels.append(None)  # an interval touching a skipped tick: locked in the page
            elif take:
                labels.append(suggested[i])
                accepted += 1
                wrong += suggested[i] != t
                ranges += not previous_sure
            else:
                labels.append(int(t))
                typed += 1
            previous_sure = take
        seconds = self.open_s + typed * self.typed_s + ranges * self.range_s + accepted * self.skim_s
        return labels, {"seconds": seconds, "typed": typed, "accepted": accepted, "accepted_wrong": wrong,
                        "ranges": ranges}


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="work folder (created)")
    p.add_argument("--data", type=Path, default=None,
                   help="a folder with train/ and eval/ (default: record them into OUT/data)")
    p.add_argument("--rounds", type=int, default=3, help="label -> train -> queue -> pseudo-label rounds (default: 3)")
    p.add_argument("--per-round", type=int, default=5, help="episodes labelled per round (default: 5)")
    p.add_argument("--seed", type=int, default=0, help="the random order's draw and every training seed")
    p.add_argument("--threads", type=int, default=1, help="torch threads per command; the two orders run side by side")
    p.add_argument("--train-flag", action="append", default=[], metavar="FLAG",
                   help="one more `arm train` flag for every training, e.g. --train-flag=--progress-input")
    p.add_argument("--teacher-flag", action="append", default=[], metavar="FLAG",
                   help="one more flag for the labelled-only training (the model that ranks the queue and gives the "
                        "pseudo-labels), e.g. --teacher-flag=--class-balance; the retraining keeps the defaults")
    p.set_defaults(train_episodes=RECORD["train"][0], eval_episodes=RECORD["eval"][0], record_args=RIG, train_args=[])
    return parse_small(p, argv, SMALL)


# -- data ------------------------------------------------------------------------------------------
def data_folders(args: argparse.Namespace) -> tuple[list[Path], Path, Path]:
    """The training bags, the folder of their truth files and the held-out folder (recorded when missing)."""
    data = args.data or args.out / "data"
    for part, n in (("train", args.train_episodes), ("eval", args.eval_episodes)):
        if not (data / part).is_dir():
            if args.data:
                raise SystemExit(f"{data / part}: no such folder (--data needs train/ and eval/)")
            arm("sim", "record", "--out", str(data / part), "--episodes", str(n), "--seed-start",
                str(RECORD[part][1]), "--workers", "1", *args.record_args)
    bags = sorted(p for p in (data / "train").iterdir() if (p / "metadata.yaml").is_file())
    truth = data / "train_truth" if (data / "train_truth").is_dir() else data / "train"
    missing = [b.name for b in bags if not (truth / f"{b.name}.truth.json").is_file()]
    if not bags or missing:
        raise SystemExit(f"{data / 'train'}: no bags" if not bags else f"{truth}: no truth for {', '.join(missing)}")
    return bags, truth, data / "eval"


def linked(bags: list[Path], folder: Path) -> Path:
    """A folder of symlinks to the training bags: the labels are written beside them, the bags stay as they are."""
    folder.mkdir(parents=True, exist_ok=True)
    for bag in bags:
        if not (folder / bag.name).exists():
            (folder / bag.name).symlink_to(bag.resolve(), target_is_directory=True)
    return folder


# -- one round -------------------------------------------------------------------------------------
def label(folder: Path, names: list[str], truth_dir: Path, queue: dict | None, costs: Costs) -> dict[str, dict]:
    """The simulated annotator on `names`, with the `a` key's sure intervals from `queue` (the previous
    round's `arm queue --json`; none in round 1): writes `<bag>.labels.json` beside each, returns the bills."""
    views = {e["episode"]: e for e in (queue or {}).get("episodes", [])}
    bills = {}
    for name in names:
        truth = load_labels(truth_dir / f"{name}.truth.json")
        view = views.get(name, {})
        sure, suggested = view.get("sure"), view.get("suggested")
        if sure is not None and len(sure) != len(truth.labels):
            raise SystemExit(f"{name}: the queue has {len(sure)} intervals, its truth {len(truth.labels)}")
        labels, bill = costs.label(truth, sure, suggested)
        write_labels(folder / f"{name}.labels.json", name, truth.tick_ns, labels, truth.success, "human")
        bills[name] = bill
    return bills


def pseudo_report(labels_dir: Path, truth_dir: Path, human: set[str]) -> dict:
    """What the pseudo-labels of the unlabelled episodes hold at `arm annotate`'s bar (0.9): episodes,
    labelled intervals, how many right, and the regressions among them (against the training
    episodes' truth: a diagnostic of the loop, not a held-out figure)."""
    episodes = n = right = regress = regress_right = true_regress = 0
    for path in sorted(labels_dir.glob("*.labels.json")):
        lab = load_labels(path)
        if lab.episode in human:
            continue
        episodes += 1
        truth = load_labels(truth_dir / f"{lab.episode}.truth.json").labels
        known = lab.labels != EpisodeLabels.UNLABELLED
        n += int(known.sum())
        right += int((lab.labels[known] == truth[known]).sum())
        regress += int((lab.labels == -1).sum())
        regress_right += int(((lab.labels == -1) & (truth == -1)).sum())
        true_regress += int((truth == -1).sum())
    return {"episodes": episodes, "intervals": n, "right": right, "regress": regress, "regress_right": regress_right,
            "true_regress": true_regress}


def evaluate(model: Path, eval_dir: Path, cache: Path, args: argparse.Namespace) -> dict:
    out = model / "eval.json"
    arm("eval", str(eval_dir), "--model", str(model), *PRESET, "--json", str(out), "--cache", str(cache),
        "--threads", str(args.threads))
    m = json.loads(out.read_text())["ARM"]
    return {"mse": m["progress_mse"], "tri_state": m["tri_state_accuracy"], "f1_regress": m["f1"]["regress"],
            "SE": m["success_id_SE"], "FE": m["success_id_FE"]}


def models(folder: Path, work: Path, truth_dir: Path, eval_dir: Path, human: set[str], last: bool,
           args: argparse.Namespace) -> dict:
    """The round's commands on `folder` (labels beside its bags) into `work`: see the module docstring."""
    cache, common = args.out / "cache", ["--cache", str(args.out / "cache"), "--threads", str(args.threads)]
    train = [*PRESET, *common, "--seed", str(args.seed), *args.train_args, *args.train_flag]
    arm("train", str(folder), "--out", str(work / "model"), *train, *args.teacher_flag)
    queue = None
    if not last:
        arm("queue", str(folder), "--model", str(work / "model"), *PRESET, *common, "-n", "1",
            "--json", str(work / "queue.json"))
        queue = json.loads((work / "queue.json").read_text())
    arm("annotate", str(folder), "--model", str(work / "model"), *PRESET, *common, "--emit-labels",
        "--out", str(work / "pseudo"), "--no-plots", "--no-mcap")
    arm("train", str(folder), "--labels", str(work / "pseudo" / "labels"), "--out", str(work / "model_pseudo"), *train)
    return {"queue": queue, "pseudo": pseudo_report(work / "pseudo" / "labels", truth_dir, human),
            "labelled_only": evaluate(work / "model", eval_dir, cache, args),
            "with_pseudo": evaluate(work / "model_pseudo", eval_dir, cache, args)}


def picks(order: str, queue: dict, done: set[str], n: int, rng: np.random.Generator) -> list[str]:
    """The next `n` episodes: the top of the queue, or drawn at random from the unlabelled ones."""
    todo = [e["episode"] for e in queue["episodes"] if e["episode"] not in done]
    if order == "queue":
        return todo[:n]
    return sorted(rng.choice(sorted(todo), size=min(n, len(todo)), replace=False).tolist())


# -- report ----------------------------------------------------------------------------------------
def table(rows: list[dict]) -> str:
    head = ("| labelled | order | labelling s | model | MSE | tri-state | F1 regress | SE % | FE % | pseudo regressions (right) |\n"
            "| ---: | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    lines = [head]
    for r in rows:
        for kind, name in (("labelled_only", "labelled"), ("with_pseudo", "+ pseudo")):
            m = r[kind]
            pseudo = f"{r['pseudo']['regress']} ({r['pseudo']['regress_right']})" if kind == "with_pseudo" else ""
            lines.append(f"| {r['labelled']} | {r['order']} | {r['seconds']:.0f} | {name} | {m['mse']:.4f} | "
                         f"{m['tri_state']:.3f} | {m['f1_regress']:.2f} | {100 * m['SE']:.0f} | {100 * m['FE']:.0f} | {pseudo} |")
    return "\n".join(lines)


def figure(rows: list[dict], path: Path, subtitle: str) -> None:
    """Each held-out metric against the labelling seconds so far, per order (solid: + pseudo-labels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("mse", "progress MSE (lower is better)"), ("tri_state", "tri-state accuracy"),
              ("f1_regress", "regress F1"), ("SE", "success identification SE / FE"))
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4), dpi=100)
    for order, colour in zip(ORDERS, ("#2ca02c", "#999999")):
        pts = sorted((r for r in rows if r["order"] == order), key=lambda r: r["seconds"])
        x = [r["seconds"] / 60 for r in pts]
        for ax, (key, title) in zip(axes, panels):
            for kind, style in (("with_pseudo", "-"), ("labelled_only", ":")):
                y = [r[kind][key] if key != "SE" else min(r[kind]["SE"], r[kind]["FE"]) for r in pts]
                ax.plot(x, y, style, marker="o", color=colour, label=f"{order}{' + pseudo' if kind == 'with_pseudo' else ''}")
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("labelling minutes (simulated annotator)", fontsize=8)
    axes[0].legend(fontsize=7)
    fig.suptitle(subtitle, fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


# -- the run ---------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(machine(), flush=True)
    t_start, costs = time.perf_counter(), Costs()
    bags, truth_dir, eval_dir = data_folders(args)
    names = [b.name for b in bags]
    folders = {o: linked(bags, args.out / o / "bags") for o in ORDERS}
    rng = np.random.default_rng(args.seed)
    state = {o: {"done": set(), "seconds": 0.0, "queue": None, "bills": {}} for o in ORDERS}
    rows: list[dict] = []

    def run(order: str, round_: int) -> dict:
        s = state[order]
        first = names[:args.per_round]
        chosen = first if round_ == 1 else picks(order, s["queue"], s["done"], args.per_round, rng)
        bills = label(folders[order], chosen, truth_dir, s["queue"], costs)
        s["done"] |= set(chosen)
        s["bills"].update(bills)
        s["seconds"] += sum(b["seconds"] for b in bills.values())
        t0 = time.perf_counter()
        result = models(folders[order], args.out / order / f"round{round_}", truth_dir, eval_dir, s["done"],
                        round_ == args.rounds, args)
        s["queue"] = result.pop("queue")
        row = {"order": order, "round": round_, "labelled": len(s["done"]), "seconds": s["seconds"],
               "episodes": chosen, "bills": bills, **result, "wall_s": time.perf_counter() - t0}
        print(f"round {round_} {order}: labelled {', '.join(chosen)} ({sum(b['seconds'] for b in bills.values()):.0f} s); "
              f"held out + pseudo: MSE {row['with_pseudo']['mse']:.4f}, regress F1 {row['with_pseudo']['f1_regress']:.2f} "
              f"({row['wall_s'] / 60:.1f} min)", flush=True)
        return row

    for round_ in range(1, args.rounds + 1):
        if round_ == 1:  # the same episodes for both orders: run once, share the labels and the models
            row = run("queue", 1)
            for name in names[:args.per_round]:
                shutil.copy(folders["queue"] / f"{name}.labels.json", folders["random"])
            state["random"].update(done=set(state["queue"]["done"]), seconds=state["queue"]["seconds"],
                                   queue=state["queue"]["queue"], bills=dict(state["queue"]["bills"]))
            rows += [row, {**row, "order": "random"}]
            continue
        with ThreadPoolExecutor(len(ORDERS)) as pool:
            rows += list(pool.map(lambda o: run(o, round_), ORDERS))
    subtitle = (f"{len(names)} training episodes, {args.per_round} labelled per round, {args.rounds} rounds; held out: "
                f"{eval_dir}; costs {json.dumps(asdict(costs))}")
    print("\n" + table(rows))
    print(f"\nsimulated annotator, costs {json.dumps(asdict(costs))}:")
    for order, s in state.items():
        b = list(s["bills"].values())
        print(f"  {order}: {len(b)} episodes, {s['seconds']:.0f} s; {sum(x['typed'] for x in b)} intervals typed, "
              f"{sum(x['accepted'] for x in b)} accepted with `a` in {sum(x['ranges'] for x in b)} ranges "
              f"({sum(x['accepted_wrong'] for x in b)} of them wrong)")
    print(f"total {(time.perf_counter() - t_start) / 60:.1f} min")
    results = {"machine": machine(), "costs": asdict(costs), "rows": rows,
               "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    write_json(args.out / "results.json", results)
    figure(rows, args.out / "label_efficiency.png", subtitle)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'label_efficiency.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

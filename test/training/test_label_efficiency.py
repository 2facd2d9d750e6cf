"""The label-efficiency bench (bench/label_efficiency.py, docs/training.md): the simulated annotator's bill,
and every step of its rounds at the smallest scale on freshly recorded sim bags: labels beside symlinks
(the recorded folder untouched), round 2 of the queue order labels the top of round 1's `arm queue`,
the product's commands train, pseudo-label and evaluate, the table and the figure."""
import json
import sys
from pathlib import Path

import pytest

from arm_ros.core.labels import EpisodeLabels, load_labels, write_labels

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import label_efficiency  # noqa: E402


def _truth(tmp_path: Path, labels: list[int]) -> EpisodeLabels:
    path = write_labels(tmp_path / "ep.truth.json", "ep", [i * 10**9 for i in range(len(labels) + 1)], labels, True, "sim")
    return load_labels(path)


def test_the_bill_counts_opened_typed_and_accepted(tmp_path):
    costs = label_efficiency.Costs(open_s=5.0, typed_s=2.0, range_s=3.0, skim_s=0.5)
    truth = _truth(tmp_path, [1, 1, 1, 0, -1, 1])
    labels, bill = costs.label(truth, None, None)
    assert labels == [1, 1, 1, 0, -1, 1] and bill == {"seconds": 5.0 + 6 * 2.0, "typed": 6, "accepted": 0,
                                                       "accepted_wrong": 0, "ranges": 0}
    sure = [True, True, False, False, True, True]
    suggested = [1, 1, 1, 0, 0, 1]  # the model is sure of interval 4 and wrong: `a` takes it as it is
    labels, bill = costs.label(truth, sure, suggested)
    assert labels == [1, 1, 1, 0, 0, 1]
    assert bill == {"seconds": 5.0 + 2 * 2.0 + 2 * 3.0 + 4 * 0.5, "typed": 2, "accepted": 4, "accepted_wrong": 1,
                    "ranges": 2}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("label_eff")
    assert label_efficiency.main(["--out", str(out), "--small", "--teacher-flag=--class-balance"]) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_rounds_label_what_each_order_asks_for(small_run):
    out, results = small_run
    rows = {(r["order"], r["round"]): r for r in results["rows"]}
    assert set(rows) == {(o, r) for o in ("queue", "random") for r in (1, 2)}
    first = rows["queue", 1]
    assert first["episodes"] == ["episode_0700_success", "episode_0701_drop"] == rows["random", 1]["episodes"]
    queue = json.loads((out / "queue" / "round1" / "queue.json").read_text())
    ranked = [e["episode"] for e in queue["episodes"] if e["episode"] not in first["episodes"]]
    assert rows["queue", 2]["episodes"] == ranked[:2], "round 2 labels the top of round 1's queue"
    for order in ("queue", "random"):
        r2 = rows[order, 2]
        assert r2["labelled"] == 4 and r2["seconds"] > first["seconds"]
        assert r2["seconds"] == pytest.approx(first["seconds"] + sum(b["seconds"] for b in r2["bills"].values()))
        for kind in ("labelled_only", "with_pseudo"):
            assert 0 <= r2[kind]["mse"] <= 1 and 0 <= r2[kind]["tri_state"] <= 1
        assert r2["pseudo"]["episodes"] == 2, "the unlabelled episodes got pseudo-labels"
        assert 0 <= r2["pseudo"]["right"] <= r2["pseudo"]["intervals"]  # none, when the tiny model is never sure
    assert (out / "label_efficiency.png").read_bytes()[:4] == b"\x89PNG"
    for order in ("queue", "random"):  # --teacher-flag reaches the labelled-only training alone
        train = {m: json.loads((out / order / "round2" / m / "config.json").read_text())["train"]
                 for m in ("model", "model_pseudo")}
        assert train["model"]["class_weights"] is not None and train["model_pseudo"]["class_weights"] is None


@pytest.mark.slow
def test_labels_are_the_truth_where_typed_and_the_recording_is_untouched(small_run):
    out, results = small_run
    data = out / "data" / "train"
    assert not list(data.glob("*.labels.json")), "labels go beside the symlinks, not into the recorded folder"
    (row,) = [r for r in results["rows"] if (r["order"], r["round"]) == ("random", 2)]
    queue = json.loads((out / "queue" / "round1" / "queue.json").read_text())  # round 1 runs once, for both
    views = {e["episode"]: e for e in queue["episodes"]}
    for name in row["episodes"]:
        bag = out / "random" / "bags" / name
        assert bag.is_symlink() and bag.resolve() == (data / name).resolve()
        labels = load_labels(bag.parent / f"{name}.labels.json")
        truth = load_labels(data / f"{name}.truth.json")
        assert labels.source == "human" and labels.success == truth.success
        typed = [i for i, s in enumerate(views[name]["sure"]) if not s]
        assert all(labels.labels[i] == truth.labels[i] for i in typed)
        assert row["bills"][name]["typed"] == len(typed)

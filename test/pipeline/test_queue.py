"""`arm queue` and pipeline.queue on real bags and the bundled model: the sample drop (a planted regression)
ranks above two clean successes freshly recorded in the sim; inside the drop the intervals the model gets
wrong come first; a person's success flag that the completion head contradicts is the reason; episodes a
person labelled completely are left out (listed last); the CLI prints N lines in order, bad input one line."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import load_labels, write_labels
from arm_ros.core.sampling import Sampling
from arm_ros.pipeline.engine import load_engine
from arm_ros.pipeline.queue import WEIGHTS, rank_bags
from arm_ros.sim.record import EpisodeSpec, record_all

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "arm_sim_cnn"
DROP = ROOT / "bags" / "episode_0901_drop"
STALL = ROOT / "bags" / "episode_0902_stall"
SUCCESSES = ("success_0011", "success_0012")


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """Two clean successes recorded now (seeds 11, 12; 96x72 frames, the model's input; in two processes)
    beside copies of the sample drop and stall, with their truth."""
    out = tmp_path_factory.mktemp("queue") / "bags"
    specs = [EpisodeSpec(name=name, seed=int(name[-2:]), variant="success", slowdown=1.0, width=96, height=72,
                         camera_hz=2) for name in SUCCESSES]
    assert all(summary["success"] for summary in record_all(specs, out, workers=2))
    for bag in (DROP, STALL):
        shutil.copytree(bag, out / bag.name)
        shutil.copy(bag.parent / f"{bag.name}.truth.json", out)
    return out


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """One step and feature cache for the module: each bag is decoded and encoded once."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def engine():
    return load_engine(MODEL, threads=1)


@pytest.fixture(scope="module")
def ranked(folder, engine, trossen, cache):
    return _rank(folder, engine, trossen, cache)


def _rank(folder: Path, engine, trossen, cache: Path):
    bags = sorted(p for p in folder.iterdir() if p.is_dir())
    ranks, failures = rank_bags(bags, engine, trossen, Sampling(rate_hz=1.0), cache_dir=cache)
    assert not failures
    return {r.name: r for r in ranks}, [r.name for r in ranks]


def test_a_planted_drop_ranks_above_clean_successes(ranked):
    ranks, order = ranked
    assert order[0] == DROP.name
    drop = ranks[DROP.name]
    assert drop.reason.startswith("falls at 7 s (p regress 1.00")  # the truth's first -1 is interval 7
    assert drop.score == pytest.approx(sum(drop.terms.values()))
    for name in SUCCESSES:
        clean = ranks[name]
        model_terms = clean.score - clean.terms["novel"]  # what the model's outputs say, before the batch's spread
        assert model_terms < drop.score / 3 and clean.terms["fall"] < 0.1 * WEIGHTS["fall"]
        assert clean.intervals.sure.mean() > 0.8  # a clean success is mostly accepted with one key
    assert order.index(DROP.name) < min(order.index(n) for n in SUCCESSES)


def test_a_batch_spans_what_the_robot_did(folder, engine, trossen, cache, tmp_path):
    """A copy of a clean success is worth nothing once the original is queued, or once a person labelled part
    of it: its novel term is 0 and it comes last, though the model scores the two alike. Scores come out
    non-increasing, and the first pick (nothing labelled yet) is as novel as can be."""
    bags = tmp_path / "bags"
    shutil.copytree(folder, bags)
    twin = f"{SUCCESSES[0]}_copy"
    shutil.copytree(bags / SUCCESSES[0], bags / twin)
    ranks, order = _rank(bags, engine, trossen, cache)
    assert ranks[order[0]].terms["novel"] == WEIGHTS["novel"]
    assert ranks[twin].score == pytest.approx(ranks[SUCCESSES[0]].score - ranks[SUCCESSES[0]].terms["novel"], abs=1e-6)
    assert ranks[twin].terms["novel"] == 0 and ranks[SUCCESSES[0]].terms["novel"] > 0
    assert order[-1] == twin
    scores = [ranks[n].score for n in order]
    assert scores == sorted(scores, reverse=True)
    ticks = load_labels(bags / f"{SUCCESSES[0]}.truth.json").tick_ns
    partial = [1] + [None] * (len(ticks) - 2)  # a person labelled one second of the original
    write_labels(bags / f"{SUCCESSES[0]}.labels.json", SUCCESSES[0], ticks, partial, True, "human")
    ranks, order = _rank(bags, engine, trossen, cache)
    assert ranks[twin].terms["novel"] == 0 and order.index(twin) > order.index(SUCCESSES[1])


def test_the_intervals_the_model_gets_wrong_come_first(ranked):
    ranks, _ = ranked
    drop = ranks[DROP.name]
    truth = load_labels(DROP.parent / f"{DROP.name}.truth.json").labels
    wrong = set(np.flatnonzero(drop.annotation.advantage[1:] != truth).tolist())
    assert wrong  # the model calls the second fall stagnant
    first = drop.uncertain_first()
    assert set(first[:len(wrong)]) == wrong
    assert not drop.intervals.sure[sorted(wrong)].any()  # and they are not accepted with one key
    labelled = [None] * len(truth)
    labelled[first[0]] = -1
    assert drop.uncertain_first(labelled) == first[1:]  # a labelled interval drops out of the order


def test_a_person_s_flags_and_labels(folder, engine, trossen, cache, tmp_path):
    bags = tmp_path / "bags"
    shutil.copytree(folder, bags)
    truth = load_labels(bags / f"{DROP.name}.truth.json")
    write_labels(bags / f"{DROP.name}.labels.json", DROP.name, truth.tick_ns, truth.labels.tolist(), False, "human")
    clean = SUCCESSES[0]
    ticks = load_labels(bags / f"{clean}.truth.json").tick_ns  # the sim's ticks are the sampler's
    write_labels(bags / f"{clean}.labels.json", clean, ticks, [1] + [None] * (len(ticks) - 2), False, "human")
    ranks, order = _rank(bags, engine, trossen, cache)
    assert order[-1] == DROP.name and ranks[DROP.name].done and ranks[DROP.name].score == 0
    assert order[0] == clean  # a person says it failed; the completion head says it ends complete
    assert ranks[clean].reason.startswith("labelled failed but final completion 0.9")


def _queue(capsys, *args: str) -> tuple[int, list[str], str]:
    rc = main(["queue", *args, "--preset", "trossen_aloha", "--model", str(MODEL), "--threads", "1"])
    out, err = capsys.readouterr()
    return rc, out.splitlines(), err


def test_cli_prints_n_lines_in_order_and_leaves_out_what_a_person_labelled(folder, cache, tmp_path, capsys):
    report = tmp_path / "queue.json"
    rc, lines, err = _queue(capsys, str(folder), "-n", "2", "--cache", str(cache), "--json", str(report))
    assert rc == 0 and len(lines) == 2, err
    assert lines[0].split()[0] == str(folder / DROP.name)
    scores = [float(line.split()[1]) for line in lines]
    assert scores == sorted(scores, reverse=True)
    assert "falls at 7 s" in lines[0] and "2 of 4 episodes to label" in err
    body = json.loads(report.read_text())
    assert [e["episode"] for e in body["episodes"]][0] == DROP.name and len(body["episodes"]) == 4
    drop = body["episodes"][0]
    assert len(drop["uncertainty"]) == len(drop["suggested"]) == 13
    truth = load_labels(folder / f"{DROP.name}.truth.json").labels
    assert drop["suggested"][7] == -1 == truth[7], "the MIMO head's label: the fall it sees"
    assert all(drop["suggested"][i] == truth[i] for i in range(13) if drop["sure"][i])

    bags = tmp_path / "bags"
    shutil.copytree(folder, bags)
    truth = load_labels(bags / f"{DROP.name}.truth.json")
    write_labels(bags / f"{DROP.name}.labels.json", DROP.name, truth.tick_ns, truth.labels.tolist(), False, "human")
    rc, lines, err = _queue(capsys, str(bags), "-n", "10", "--cache", str(cache))
    assert rc == 0 and len(lines) == 3 and DROP.name not in {Path(line.split()[0]).name for line in lines}
    assert "3 of 3 episodes to label; 1 labelled by a person left out" in err


def test_cli_bad_input_is_one_line(folder, cache, tmp_path, capsys):
    rc, lines, err = _queue(capsys, str(tmp_path / "nowhere"), "--cache", str(tmp_path / "cache"))
    assert rc == 2 and not lines and len(err.strip().splitlines()) == 1 and "nowhere" in err
    rc, _, err = _queue(capsys, str(folder), "-n", "0")
    assert rc == 2 and err.strip() == "arm: error: -n: at least one episode, got 0"
    bags = tmp_path / "bags"
    shutil.copytree(folder / DROP.name, bags / DROP.name)
    shutil.copytree(folder / STALL.name, bags / STALL.name)
    write_labels(bags / f"{DROP.name}.labels.json", DROP.name, [0, 1, 2], [1, 1], False, "human")
    rc, lines, err = _queue(capsys, str(bags), "--cache", str(cache))
    assert rc == 1 and len(lines) == 1 and STALL.name in lines[0]
    skipped = [line for line in err.splitlines() if line.startswith("skipped")]
    assert len(skipped) == 1 and f"{DROP.name}.labels.json: 2 labelled intervals, the bag has 13" in skipped[0]


def test_the_success_signal_reads_the_final_completion_against_the_task_threshold():
    """A long task's success ends at completion 0.25 where its threshold is 0.14: the model calls it
    successful, so a person's "successful" is no contradiction (under 0.5 after rescaling), and a
    person's "failed" is; without a task threshold 0.5 decides."""
    from arm_ros.pipeline.annotation import EpisodeAnnotation
    from arm_ros.pipeline.queue import _final_completion

    n = 4
    a = EpisodeAnnotation("long", np.arange(n), np.ones(n, bool), np.full((n, 3), 1 / 3), np.array([0, 0.1, 0.2, 0.25]),
                          np.zeros(n), np.zeros(n, int), np.arange(n), np.arange(n), success_threshold=0.14)
    assert a.success and abs(1 - _final_completion(a)) < 0.5 < abs(0 - _final_completion(a))
    plain = EpisodeAnnotation(**{**a.__dict__, "success_threshold": None})
    assert not plain.success and _final_completion(plain) == pytest.approx(0.25)

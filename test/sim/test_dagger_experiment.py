"""The DAgger experiment (bench/dagger_bench.py, docs/dagger_experiment.md) at the smallest scale, live:
round 0's plain BC, one round of each trigger rolled out over DDS to the real reward_node and
intervention_monitor, the random trigger's takeover cut from the rollout bag with the monitor's log,
weighed by `arm annotate --fragment` and trained on, the clean-demo row, the held-out table and the
figure; and the request figures on rollouts whose truth is known."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from arm_ros.sim.policy import load_demos, load_policy

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import dagger_bench


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dagger")
    assert dagger_bench.main(["--out", str(out), "--small", "--workers", "1"]) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.ros
@pytest.mark.lockstep
def test_every_trigger_has_its_round_and_the_table_its_rows(small_run):
    out, results = small_run
    assert set(results["rows"]) == {"bc_round0", "arm_round1", "random_round1", "truth_round1", "none_round1"}
    assert all(row["rollouts"] == 2 for row in results["rows"].values()), "each policy on the 2 held-out seeds"
    for key in ("arm_round1", "random_round1", "truth_round1"):
        (summary,) = results["live"][key]
        assert len(summary["ticks"]) >= summary["steps"] * 0.02 - 1, "every tick judged in lockstep"
    assert (out / "dagger.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.ros
@pytest.mark.lockstep
def test_the_random_takeover_is_cut_weighed_and_trained_on(small_run):
    out, results = small_run
    (summary,) = results["live"]["random_round1"]
    (takeover,) = summary["takeovers"]
    assert summary["expert_s"] == pytest.approx(1.5) and results["rows"]["random_round1"]["expert_s"] == pytest.approx(1.5)
    assert [e["kind"] for e in summary["monitor_events"]] == ["takeover_start", "takeover_end"], "seen from the leader arms"
    (demo,) = load_demos(out / "random" / "round1" / "fragments")
    with np.load(out / "random" / "round1" / "fragments" / f"{demo.name}.policy.npz") as f:
        weight, expert = f["weight"], f["expert"]
    assert len(demo) == round((takeover["end_s"] - takeover["start_s"]) / 0.02) == len(weight) and expert.all()
    assert demo.obs[0, -1] == pytest.approx(takeover["start_s"], abs=0.021), "the clock runs on from the rollout's"
    assert weight[-1] > 0 and weight[0] == 0, "ARM's weights from the fragment, 0 before the monitor saw the leader move"
    bc, after = (load_policy(out / "policies" / f"{n}.pt") for n in ("bc_round0_seed0", "random_round1_seed0"))
    assert not torch.equal(bc.obs_mean, after.obs_mean), "round 1 trained on the fragment as well"


def summary(progress, requests=(), takeovers=()):
    return {"progress": list(progress), "requests": [{"t_s": t} for t in requests],
            "takeovers": [{"start_s": t} for t in takeovers]}


def test_request_figures_count_latency_recall_and_false_requests():
    rising = np.linspace(0, 1, 11)
    dropped = np.r_[0.0, 0.1, 0.2, 0.3, 0.1, 0.1, 0.1, 0.1]  # falls over the second [3, 4]
    figures = dagger_bench.request_figures(
        [summary(dropped, requests=[6.0]), summary(dropped), summary(rising), summary(rising, requests=[2.0]),
         summary(dropped, takeovers=[5.5])],  # the last taken over 1.5 s after its fall: preempted
        lambda s: [r["t_s"] for r in s["requests"]])
    assert (figures["regressive"], figures["caught"], figures["median_latency_s"]) == (2, 1, 2.0)
    assert figures["preempted"] == 1
    assert (figures["clean"], figures["false_on_clean"]) == (2, 1)
    assert figures["where_truth_failed"] == pytest.approx(0.5), "the request after the drop, not the one on the clean rise"


def test_a_subset_of_triggers_needs_arm_and_monitor_parameters_their_form(tmp_path, capsys):
    args = dagger_bench.parse(["--out", str(tmp_path), "--triggers", "random,arm", "--monitor", "stagnant_s:=4"])
    assert args.triggers == ["arm", "random"] and args.monitor == ["stagnant_s:=4"]
    for bad, said in ((["--triggers", "random"], "needs arm"), (["--triggers", "arm,oracle"], "unknown ['oracle']"),
                      (["--monitor", "stagnant_s=4"], "NAME:=VALUE")):
        with pytest.raises(SystemExit):
            dagger_bench.parse(["--out", str(tmp_path), *bad])
        assert said in capsys.readouterr().err


def test_random_moments_fall_after_from_s_and_reproduce_the_unrestricted_draw():
    late = dagger_bench.random_moments(np.random.default_rng(2), 7, 8, 30.0, from_s=6.0)
    assert sum(map(len, late)) == 7 and all(6.0 <= t < 30.0 for m in late for t in m)
    anywhere = dagger_bench.random_moments(np.random.default_rng(2), 7, 8, 30.0)
    assert anywhere == dagger_bench.random_moments(np.random.default_rng(2), 7, 8, 30.0, from_s=0.0)

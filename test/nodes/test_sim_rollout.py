"""The closed loop, live (issue 26): a scripted drop rolled out in the sim over DDS to the real
reward_node (the bundled arm_sim_cnn) and intervention_monitor; the monitor asks for help after the
drop, the expert takes over on the leader arms, the monitor logs the takeover from leader motion, the
rollout ends successful, and `arm cut` + `arm annotate --fragment` make and weigh the fragment."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_from_progress
from arm_ros.io.fragments import sidecar_path
from arm_ros.io.recording import open_recording
from arm_ros.testing.processes import stop

pytestmark = [pytest.mark.ros, pytest.mark.lockstep]

EPISODE = "rollout_drop"
REACTION_S = 0.5
DT = 0.02


def start_node(module: str, out: Path, *params: str) -> tuple[subprocess.Popen, Path]:
    """A node in its own process, its output to a file (a pipe nobody reads could fill and block it)."""
    args = [sys.executable, "-m", module, "--ros-args"]
    for p in params:
        args += ["-p", p]
    with open(out, "w") as f:
        return subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, text=True), out


def stopped(proc: subprocess.Popen, out: Path) -> str:
    """The node stopped (SIGTERM first: the monitor's log is written in the callback it is in); its output."""
    stop(proc)
    return out.read_text()


@pytest.fixture(scope="module")
def rollout(tmp_path_factory):
    """One rollout of the script's drop (seed 3, slowdown 1), 160x120 frames at 2 Hz (on the ticks: what 10 Hz gives the ticks), the expert to the end."""
    tmp = tmp_path_factory.mktemp("rollout")
    log = tmp / "interventions.parquet"
    nodes = [start_node("arm_ros.nodes.reward_node", tmp / "reward_node.txt", "use_sim_time:=true",
                        "preset:=trossen_aloha", "transport:=compressed", "threads:=1"),
             start_node("arm_ros.nodes.intervention_monitor", tmp / "monitor.txt", "use_sim_time:=true",
                        "preset:=trossen_aloha", "takeover_source:=leader", f"log_path:={log}", f"episode:={EPISODE}")]
    try:
        args = [sys.executable, "-m", "arm_ros.nodes.sim_rollout", "--ros-args"]
        for p in ("policy:=scripted:drop", "seed:=3", "max_s:=40.0", "camera_hz:=2.0", "width:=160", "height:=120",
                  f"reaction_s:={REACTION_S}", f"out_dir:={tmp}", f"episode:={EPISODE}", "policy_data:=true"):
            args += ["-p", p]
        done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    finally:
        outputs = "\n".join(stopped(*n) for n in nodes)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{outputs}"
    return tmp, json.loads((tmp / f"{EPISODE}.rollout.json").read_text()), log


def test_the_monitor_asks_after_the_drop_and_the_expert_finishes(rollout):
    _, summary, _ = rollout
    labels = labels_from_progress(np.array(summary["progress"]))
    drop_s = int(np.flatnonzero(labels == -1)[0])  # the first regressive second by the sim's truth
    request = summary["requests"][0]
    assert drop_s <= request["t_s"] <= drop_s + 4, (drop_s, summary["requests"])
    assert request["reason"] in ("regress_k_of_n", "progress_drop")
    (takeover,) = summary["takeovers"]
    # the expert answers at the first control step after the request's tick was read, reaction_s past it
    assert request["t_s"] + REACTION_S + DT - 1e-6 <= takeover["start_s"] <= request["t_s"] + REACTION_S + 1 + DT + 1e-6
    assert takeover["outcome"] == "success" and "pick" in takeover["stages"], takeover
    assert summary["success"], summary["ended"]
    assert summary["expert_s"] == pytest.approx(takeover["end_s"] - takeover["start_s"])
    kinds = [e["kind"] for e in summary["monitor_events"]]
    assert kinds == ["request", "takeover_start", "takeover_end"], summary["monitor_events"]
    start = summary["monitor_events"][1]
    assert start["reason"] == "leader_motion" and takeover["start_s"] < start["t_s"] <= takeover["start_s"] + 1
    assert len(summary["ticks"]) >= summary["steps"] * DT - 1, "every tick in lockstep"
    with np.load(rollout[0] / f"{EPISODE}.policy.npz") as d:
        expert = d["expert"]
    (driven,) = np.flatnonzero(np.diff(np.r_[0, expert > 0, 0])).reshape(-1, 2)
    assert len(expert) == summary["steps"] and tuple(driven * DT) == pytest.approx((takeover["start_s"], takeover["end_s"]))


def test_the_takeover_is_logged_cut_and_annotated(rollout):
    tmp, summary, log = rollout
    (row,) = pq.read_table(log).to_pylist()
    t0 = 1_700_000_000 * 10**9
    assert row["t_request_ns"] == t0 + round(summary["requests"][0]["t_s"] * 1e9)
    assert row["t_takeover_start_ns"] < row["t_takeover_end_ns"] and row["progress_before"] is not None
    with open_recording(tmp / EPISODE) as reader:
        topics = {c.topic for c in reader.connections}
    assert {"/leader_left/joint_states", "/leader_right/joint_states", "/follower_right/joint_states",
            "/cam_high/camera/color/image_rect_raw/compressed"} <= topics
    out = tmp / "fragments"
    assert main(["cut", str(tmp / EPISODE), "--log", str(log), "--out", str(out)]) == 0
    fragment = out / f"{EPISODE}_takeover_0"
    assert json.loads(sidecar_path(fragment).read_text())["progress_before"] == pytest.approx(row["progress_before"])
    assert main(["annotate", str(fragment), "--fragment", "--preset", "trossen_aloha", "--out", str(tmp / "ann"),
                 "--no-plots"]) == 0
    progress = pq.read_table(tmp / "ann" / "progress.parquet").to_pydict()
    seconds = (row["t_takeover_end_ns"] - row["t_takeover_start_ns"]) / 1e9
    assert abs(len(progress["t_ns"]) - seconds) <= 1.5 and progress["t_ns"][0] >= row["t_takeover_start_ns"]
    weights = pq.read_table(tmp / "ann" / "awbc_weights.parquet").to_pydict()
    assert len(weights["weight"]) > 0


def test_a_tick_reward_node_skips_does_not_stop_the_lockstep(tmp_path):
    """Frames every 2 s, ticks every second, max_age 0.5 s: reward_node skips every odd tick (stale
    cameras) and publishes nothing for it; its /diagnostics say it evaluated the tick, so the sim goes on
    instead of waiting wait_s for a judgement that cannot come, and the summary lists the skipped ticks."""
    nodes = [start_node("arm_ros.nodes.reward_node", tmp_path / "reward_node.txt", "use_sim_time:=true",
                        "preset:=trossen_aloha", "transport:=compressed", "threads:=1"),
             start_node("arm_ros.nodes.intervention_monitor", tmp_path / "monitor.txt", "use_sim_time:=true",
                        "preset:=trossen_aloha", "takeover_source:=leader", f"log_path:={tmp_path / 'log.parquet'}")]
    try:
        args = [sys.executable, "-m", "arm_ros.nodes.sim_rollout", "--ros-args"]
        for p in ("policy:=scripted:success", "max_s:=6.0", "camera_hz:=0.5", "width:=64", "height:=48",
                  "trigger:=none", f"out_dir:={tmp_path}", "episode:=sparse"):
            args += ["-p", p]
        done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    finally:
        outputs = "\n".join(stopped(*n) for n in nodes)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{outputs}"
    summary = json.loads((tmp_path / "sparse.rollout.json").read_text())
    assert summary["skipped_ticks"] == [1.0, 3.0, 5.0] and summary["ticks"] == [0.0, 2.0, 4.0], summary
    assert "reward_node skipped its tick at sim time 1 s" in done.stderr + done.stdout


@pytest.mark.parametrize("param, starts, names", [
    ("policy:=scripted:fly", "sim_rollout: policy scripted:fly: the transfer task's variants are success, drop", ""),
    ("trigger:=sometimes", "sim_rollout: trigger 'sometimes': give monitor, truth, none or at:T1,T2", ""),
    ("wait_s:=1.0", "sim_rollout: after 1 s nobody on ", "/reward_node/reward")])
def test_a_bad_policy_or_no_nodes_is_one_line(tmp_path, param, starts, names):
    """Nothing to drive with, or nobody listening (no reward_node or monitor started): one line, exit 1,
    no bag left behind."""
    done = subprocess.run([sys.executable, "-m", "arm_ros.nodes.sim_rollout", "--ros-args", "-p", param,
                           "-p", f"out_dir:={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and done.stderr.startswith(starts) and done.stderr.count("\n") == 1, done.stderr
    assert names in done.stderr and not list(tmp_path.iterdir())

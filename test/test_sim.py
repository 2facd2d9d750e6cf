"""The ALOHA sim recorder: scripted variants succeed or fail as designed, bags read back through the
trossen_aloha preset, and the ground truth lines up with the reader's ticks."""
import json

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_from_progress
from arm_ros.io import EpisodeReader
from arm_ros.sim.record import EpisodeSpec, record_episode
from arm_ros.sim.scene import model_path

EXPECTED_SUCCESS = {"success": True, "drop": False, "regrasp": True, "stall": True, "miss": False}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    summaries = {v: record_episode(EpisodeSpec(name=v, seed=3, variant=v, slowdown=1.0, width=64, height=48,
                                               camera_hz=5), out) for v in EXPECTED_SUCCESS}
    return out, summaries


@pytest.mark.parametrize("variant", list(EXPECTED_SUCCESS))
def test_variant_outcome_and_labels(episodes, variant):
    _, s = episodes
    s = s[variant]
    assert s["success"] is EXPECTED_SUCCESS[variant]
    progress = np.array(s["sim"]["dense_progress"])
    assert progress.min() >= 0 and progress.max() <= 1
    labels = np.array(s["labels"])
    assert len(labels) == len(s["tick_ns"]) - 1
    assert labels.tolist() == labels_from_progress(np.array(s["progress"])).tolist()
    if variant in ("drop", "regrasp", "miss"):
        assert (labels == -1).any()  # the drop or the empty lift is a regression
    else:
        assert not (labels == -1).any()
    if variant == "stall":
        zeros = np.diff(np.flatnonzero(np.r_[1, labels != 0, 1])) - 1
        assert zeros.max() >= 2  # at least two stagnant seconds in a row while holding
    if variant == "regrasp":
        first_drop = int(np.argmax(labels == -1))
        assert (labels[first_drop:] == 1).sum() >= 3  # progress resumes after the drop


def test_bag_reads_back_and_truth_lines_up(episodes, trossen):
    out, _ = episodes
    truth = json.loads((out / "regrasp.truth.json").read_text())
    with EpisodeReader(out / "regrasp", trossen) as reader:
        ticks = list(reader.ticks())
    assert [t.t_ns for t in ticks] == truth["tick_ns"]
    assert all(t.valid for t in ticks)
    assert ticks[0].images["left_wrist"].shape == (48, 64, 3)
    assert ticks[0].state.shape == (14,)
    # the recorded gripper opens and closes: the right gripper (index 13) changes over the episode
    grippers = np.array([t.state[13] for t in ticks])
    assert grippers.max() - grippers.min() > 0.5


def test_cli_refuses_evaluation_seeds(tmp_path, capsys):
    assert main(["sim", "record", "--out", str(tmp_path), "--episodes", "2", "--seed-start", "999"]) == 2
    assert "kept for external evaluation" in capsys.readouterr().err
    assert main(["sim", "record", "--out", str(tmp_path), "--variants", "wobble"]) == 2
    assert "unknown variants ['wobble']" in capsys.readouterr().err


def test_cli_inspect_on_the_sample_bags(capsys):
    from pathlib import Path

    bags = Path(__file__).resolve().parent.parent / "bags"
    assert main(["inspect", str(bags), "--preset", "trossen_aloha"]) == 0
    out = capsys.readouterr().out
    assert "episode_0900_regrasp" in out and "ticks at 1 Hz: 26 (26 valid)" in out
    assert main(["inspect", str(bags)]) == 1  # default preset agilex: topics missing, said per bag
    err = capsys.readouterr().err
    assert "camera 'high' needs /camera_f/color/image_raw" in err


def test_camera_rate_that_does_not_divide_the_control_rate(tmp_path):
    """30 Hz cameras on the 50 Hz sim: frames at the first control step after each 1/30 s."""
    from rosbags.rosbag2 import Reader

    s = record_episode(EpisodeSpec(name="cam30", seed=4, variant="miss", slowdown=0.5, width=32, height=24,
                                   camera_hz=30), tmp_path)
    with Reader(tmp_path / "cam30") as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    expected = int(s["sim"]["duration_s"] * 30) + 1
    assert all(abs(n - expected) <= 1 for t, n in counts.items() if "cam_" in t), counts


def test_moved_rig_moves_every_camera_and_nothing_else(tmp_path, trossen):
    """The `moved` camera placement changes every camera's view, not the episode: same joints, same truth."""
    specs = {rig: EpisodeSpec(name=rig, seed=6, variant="miss", slowdown=0.5, width=32, height=24, camera_hz=2,
                              rig=rig) for rig in ("default", "moved")}
    truths = {rig: record_episode(spec, tmp_path) for rig, spec in specs.items()}
    same = ("tick_ns", "labels", "progress", "success")
    assert [truths["default"][k] for k in same] == [truths["moved"][k] for k in same]
    ticks = {}
    for rig in specs:
        with EpisodeReader(tmp_path / rig, trossen) as reader:
            ticks[rig] = list(reader.ticks())
    for a, b in zip(ticks["default"], ticks["moved"]):
        assert np.array_equal(a.state, b.state)
    for cam in ("high", "left_wrist", "right_wrist"):
        diff = np.abs(ticks["default"][2].images[cam].astype(int) - ticks["moved"][2].images[cam].astype(int))
        assert diff.mean() > 10, cam
    with pytest.raises(ValueError, match="unknown rig 'tilted'"):
        model_path("tilted")

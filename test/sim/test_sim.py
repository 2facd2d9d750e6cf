"""The ALOHA sim recorder: scripted variants succeed or fail as designed, bags read back through the
trossen_aloha preset, and the ground truth lines up with the reader's ticks."""
import json
import os

import numpy as np
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import labels_from_progress
from arm_ros.io import EpisodeReader
from arm_ros.sim.record import EpisodeSpec, plan, record_episode
from arm_ros.sim.scene import model_path

pytestmark = pytest.mark.slow

EXPECTED_SUCCESS = {"success": True, "drop": False, "regrasp": True, "stall": True, "miss": False, "letgo": False}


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
    if variant in ("drop", "regrasp", "miss", "letgo"):
        assert (labels == -1).any()  # the drop or the empty lift is a regression
    else:
        assert not (labels == -1).any()
    if variant == "stall":
        zeros = np.diff(np.flatnonzero(np.r_[1, labels != 0, 1])) - 1
        assert zeros.max() >= 2  # at least two stagnant seconds in a row while holding
    if variant == "regrasp":
        first_drop = int(np.argmax(labels == -1))
        assert (labels[first_drop:] == 1).sum() >= 3  # progress resumes after the drop
    if variant == "letgo":  # the task was complete (the left gripper held the cube up), then the cube fell
        ticks = np.array(s["progress"])
        first_full = int(np.argmax(ticks >= 1.0))
        assert ticks[first_full] == 1.0 and (labels[first_full:] == -1).any() and ticks[-1] < 0.2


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

    bags = Path(__file__).resolve().parents[2] / "bags"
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


def simulate_truth(spec: EpisodeSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode's physics without renders or a bag, as `record_episode` steps it: the dense
    progress, the contact flags (left, right, table) and the cube's position per control step."""
    from arm_ros.sim import script
    from arm_ros.sim.record import timeline_action, start_episode
    from arm_ros.sim.truth import contact_flags, dense_progress

    env, dt, ik, timelines, commands, n_steps = start_episode(spec)
    physics = env.physics
    flags, cube, grip = [], [], []
    for step in range(n_steps + 1):
        qpos = physics.data.qpos.copy()
        box = physics.named.data.qpos["red_box_joint"]
        state = {"cube": box[:3].copy(), "cube_yaw": script.cube_yaw(box[3:7])}
        flags.append(contact_flags(physics))
        cube.append(state["cube"])
        grip.append(ik.site_pose(qpos, 1)[0])
        if step == n_steps:
            break
        env.step(timeline_action(timelines, commands, ik, qpos, state, step * dt))
    flags, cube = np.array(flags), np.array(cube)
    return dense_progress(flags, cube, np.array(grip)), flags, cube


# Seeds whose earlier miss (grip site 4.5-7 cm from the cube) caught the cube by its edge and
# carried it: 804, 809 and 819 of docs/training.md's cold-start check (slowdown 2.7-3.3), 9 and 519 of the
# default-rig data (`arm sim record`'s default slowdown 1-2); and two others. ARM_SIM_WIDE=1 runs
# every seed of the cold-start check (700-739, 800-829), 0-29 and 900-909 at its slowdowns, and the
# default-rig data's seeds (0-99, 500-524) at 1-2, each as a miss.
COLD, DEFAULT = (2.7, 3.3), (1.0, 2.0)
MISS_CASES = [(3, COLD), (729, COLD), (804, COLD), (809, COLD), (819, COLD), (9, DEFAULT), (519, DEFAULT)]
if os.environ.get("ARM_SIM_WIDE"):
    MISS_CASES = ([(s, COLD) for s in [*range(700, 740), *range(800, 830), *range(30), *range(900, 910)]]
                  + [(s, DEFAULT) for s in [*range(100), *range(500, 525)]])


@pytest.mark.parametrize("seed, slowdown", MISS_CASES)
def test_miss_never_touches_the_cube(seed, slowdown):
    """The miss variant closes beside the cube and never grasps, pushes or lifts it: the right
    fingers never touch the cube, the cube stays where it settled, and the dense progress stays in
    the reach stage (below 0.35, a touch)."""
    spec = plan(1, seed, ["miss"], slowdown, rig="default")[0]
    progress, flags, cube = simulate_truth(spec)
    settled = cube[50:]  # the cube is spawned 3 cm above the table and falls in the first steps
    assert not flags[:, 1].any(), "the right gripper touched the cube"
    assert np.abs(settled - settled[0]).max() < 0.002
    assert progress.max() < 0.35
    assert progress[-1] < progress.max()  # the empty lift goes away from the cube: a regression

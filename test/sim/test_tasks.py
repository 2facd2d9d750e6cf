"""The sim's tasks: every bag carries its instruction in metadata.yaml, and the long task's variants do
what their names say in the stage their names give (physics only, no renders, but one tiny bag)."""
import json

import numpy as np
import pytest
import yaml

from arm_ros.cli import main
from arm_ros.sim import long_horizon, script
from arm_ros.sim.record import EpisodeSpec, plan, record_episode, simulate
from arm_ros.sim.tasks import TASKS, TRANSFER_EXTRA, VARIANTS

SEED = 4  # seed 3's third handover slips out of the left gripper (docs/sim.md)


def test_instruction_in_metadata_and_truth(tmp_path):
    s = record_episode(EpisodeSpec(name="tiny", seed=4, variant="miss", slowdown=0.3, width=16, height=12,
                                   camera_hz=1), tmp_path)
    meta = yaml.safe_load((tmp_path / "tiny" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    instruction = "transfer the cube from the right gripper to the left gripper"
    assert meta["custom_data"] == {"task": instruction}
    assert s["task"] == instruction
    assert json.loads((tmp_path / "tiny.truth.json").read_text())["task"] == instruction


def test_task_names_and_refusals(tmp_path, capsys):
    assert VARIANTS + TRANSFER_EXTRA == script.VARIANTS == TASKS["transfer"].all_variants
    assert [s.name for s in plan(2, 5, ["success"], (1, 1))] == ["episode_0005_success", "episode_0006_success"]
    assert plan(1, 7, ["drop2"], (1, 1), task="long")[0].name == "long_0007_drop2"
    assert main(["sim", "record", "--out", str(tmp_path), "--task", "long", "--variants", "drop4"]) == 2
    assert "unknown variants ['drop4'] of task long" in capsys.readouterr().err
    assert {"success", "drop2", "regrasp2", "stall2", "miss3"} <= set(TASKS["long"].variants)
    with pytest.raises(ValueError, match="unknown variant 'drop'"):
        long_horizon.parse("drop")


def test_face_yaw_whichever_face_is_up():
    """An upside-down cube turned 20 degrees has side faces at 20 (or -20 seen from below: folded the same)."""
    from scipy.spatial.transform import Rotation

    for flip in ("x", "y"):
        r = Rotation.from_euler("z", 20, degrees=True) * Rotation.from_euler(flip, 180, degrees=True)
        x, y, z, w = r.as_quat()
        assert abs(np.degrees(long_horizon.face_yaw(np.array([w, x, y, z])))) == pytest.approx(20, abs=1e-6)


@pytest.fixture(scope="module")
def long_runs():
    return {}


def _long(runs: dict, variant: str):
    if variant not in runs:
        runs[variant] = simulate(EpisodeSpec(name=variant, seed=SEED, variant=variant, slowdown=1.0, task="long"))
    return runs[variant]


def _stage_of(sim, step: int) -> int:
    return int(np.searchsorted(sim.extra["stage_start_steps"], step, side="right"))


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["success", "miss1", "drop2", "regrasp2", "stall3"])
def test_long_variant_does_what_its_name_says(long_runs, variant):
    sim = _long(long_runs, variant)
    p = sim.progress
    assert p.min() >= 0 and p.max() <= 1
    starts = sim.extra["stage_start_steps"]
    if variant in ("success", "regrasp2", "stall2"):
        assert p[-1] == 1.0 and len(starts) == 3
        assert sim.n_steps * sim.dt > 40  # at slowdown 1: 90+ s at 2.7-3.3
    for k, s in enumerate(starts[1:], 2):  # each stage starts where the last one ended
        assert p[s] == pytest.approx((k - 1) / 3, abs=0.01)
    ticks = p[::50]
    falls = np.flatnonzero(np.diff(ticks) < -0.1)  # a dropped cube: progress falls within a second
    if variant == "success":
        assert not len(falls)
    if variant.startswith(("drop", "regrasp")):
        stage = int(variant[-1])
        assert len(falls) and all(_stage_of(sim, 50 * (f + 1)) == stage for f in falls)
        if variant.startswith("drop"):
            assert p[-1] < stage / 3 and p[-1] < p.max() - 0.1  # fell in its stage and stayed down
            assert len(starts) == stage
    if variant.startswith("miss"):  # the gripper closed beside the cube: it never left its stage
        stage = int(variant[-1])
        assert len(starts) == stage and p[-1] < (stage - 1 + 0.5) / 3
    if variant.startswith("stall"):  # the hesitation lengthens its own stage only
        clean_sim = _long(long_runs, "success")
        lengths = lambda run: np.diff([*run.extra["stage_start_steps"], run.n_steps]) * run.dt  # noqa: E731
        stage, clean, stalled = int(variant[-1]), lengths(clean_sim), lengths(sim)
        others = [k for k in range(3) if k != stage - 1]
        assert np.all(np.abs(stalled[others] - clean[others]) < 0.5) and stalled[stage - 1] - clean[stage - 1] > 2.0


@pytest.mark.slow
def test_long_success_on_the_cold_start_rig():
    """Seed 700 on the cold-start rig (slowdown 3.09, warp 3): its cube lands 22 degrees askew after the
    first set-down, the way the right wrist could not turn from where the first pick left it; the
    second pick used to shove the cube away and the episode ended at 0.62 (long_horizon.reachable_yaw)."""
    spec = plan(1, 700, ["success"], (2.7, 3.3), warp=3.0, rig="moved", task="long")[0]
    sim = simulate(spec)
    assert sim.progress[-1] == 1.0 and len(sim.extra["stage_starts"]) == 3
    assert sim.n_steps * sim.dt > 90

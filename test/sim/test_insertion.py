"""The insertion task: each variant does what its name says in gym-aloha's physics (no renders), its
dense progress says so too, and gym-aloha's own reward agrees at the end; `arm sim record --task
insertion` writes bags carrying the instruction."""
import numpy as np
import pytest
import yaml

from arm_ros.cli import main
from arm_ros.sim import insertion
from arm_ros.sim.record import EpisodeSpec, plan, simulate

SEED = 700
STEPS_PER_S = 50  # gym-aloha's control rate


class Run:
    """One simulated episode with gym-aloha's reward at its last control step."""

    def __init__(self, spec: EpisodeSpec) -> None:
        last = {}

        def on_step(step, t_ns, env, qpos) -> None:
            last["reward"] = env.task.get_reward(env.physics)

        self.sim = simulate(spec, on_step)
        self.reward = last["reward"]
        self.p = self.sim.progress
        self.ticks = self.p[::STEPS_PER_S]


@pytest.fixture(scope="module")
def runs():
    cache = {}

    def get(variant: str, seed: int = SEED, **kw) -> Run:
        key = (variant, seed, tuple(sorted(kw.items())))
        if key not in cache:
            cache[key] = Run(EpisodeSpec(name=variant, seed=seed, variant=variant, task="insertion",
                                         slowdown=kw.pop("slowdown", 1.0), **kw))
        return cache[key]
    return get


def _falls(ticks: np.ndarray) -> np.ndarray:
    """Seconds in which progress fell by over 0.05: an object dropped (the peg's share lost)."""
    return np.flatnonzero(np.diff(ticks) < -0.05)


def _longest_flat_s(p: np.ndarray, tol: float = 0.01) -> float:
    """The longest stretch (seconds) over which progress stays within `tol`, before it reaches 1."""
    p = p[: int(np.argmax(p >= 1.0))] if (p >= 1.0).any() else p
    best, start = 0, 0
    for i in range(1, len(p) + 1):
        if i == len(p) or np.ptp(p[start:i + 1]) > tol:
            best, start = max(best, i - start), i
    return best / STEPS_PER_S


def test_success_inserts_the_peg(runs):
    r = runs("success")
    assert r.p.min() >= 0 and r.p.max() <= 1
    assert r.p[-1] == 1.0 and r.reward == 4  # gym-aloha's max: the peg touches the pin
    assert not len(_falls(r.ticks))
    assert np.all(np.diff(r.ticks) > -0.02)  # no tick goes back
    assert r.ticks[len(r.ticks) // 2] < 0.75  # dense: half way through, the peg is not in yet
    peg_z, socket_z = r.sim.truth["peg"][-1, 2], r.sim.truth["socket"][-1, 2]
    assert peg_z > 0.1 and socket_z > 0.1  # both in the air


def test_drop_falls_and_stays_down(runs):
    r = runs("drop")
    falls = _falls(r.ticks)
    assert len(falls) and r.ticks[falls[0] + 1:].max() < 0.35  # down to about one arm's share, and it stays
    assert r.p[-1] < r.p.max() - 0.05 and r.reward < 4
    assert r.sim.truth["peg"][-1, 2] < 0.02  # the peg lies on the table


def test_regrasp_falls_and_recovers(runs):
    r = runs("regrasp")
    falls = _falls(r.ticks)
    assert len(falls)
    assert r.ticks[falls[0] + 1:].min() < 0.35  # down to one arm's share
    assert r.p[-1] == 1.0 and r.reward == 4


def test_stall_holds_both_still(runs):
    stall, success = runs("stall"), runs("success")
    assert _longest_flat_s(stall.p) >= 2.0 > _longest_flat_s(success.p)  # the hesitation, not the script
    assert stall.p[-1] == 1.0 and stall.reward == 4
    assert stall.sim.n_steps - success.sim.n_steps >= 2 * STEPS_PER_S


def test_miss_never_lifts_the_peg(runs):
    r = runs("miss")
    peg_z = r.sim.truth["peg"][STEPS_PER_S:, 2]  # once settled: both objects are placed above the table
    assert peg_z.max() < peg_z[-1] + 0.005  # it never left the table
    assert r.sim.truth["socket"][-1, 2] > 0.1  # while the left arm brought the socket up
    assert r.p.max() < 0.5 and r.p[-1] < 1 and r.reward == 0
    left, right = r.sim.truth["flags"][:, 0], r.sim.truth["flags"][:, 1]
    assert left.any() and not right.any()  # the right gripper closed beside the peg, never on it


def test_variants_refused_and_named():
    with pytest.raises(ValueError, match="unknown variant 'drop2'"):
        insertion.build("drop2", np.random.RandomState(0), 1.0)
    assert plan(1, 7, ["stall"], (1, 1), task="insertion")[0].name == "insertion_0007_stall"


def test_record_writes_the_instruction(tmp_path, capsys):
    assert main(["sim", "record", "--out", str(tmp_path), "--task", "insertion", "--variants", "miss",
                 "--episodes", "1", "--seed-start", "4", "--slowdown", "0.3", "0.3", "--width", "16",
                 "--height", "12", "--camera-hz", "1", "--workers", "1"]) == 0
    meta = yaml.safe_load((tmp_path / "insertion_0004_miss" / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["custom_data"] == {"task": "insert the peg into the socket"}
    assert (tmp_path / "insertion_0004_miss.truth.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("variant,seed", [("success", 701), ("regrasp", 702), ("stall", 703)])
def test_cold_start_rig_succeeds(runs, variant, seed):
    """The cold-start rig of issue 22: moved cameras, 2.7-3.3x slower, the pace warped within the episode."""
    spec = plan(1, seed, [variant], (2.7, 3.3), task="insertion", warp=3.0, rig="moved")[0]
    r = runs(variant, seed, slowdown=spec.slowdown, warp=3.0, rig="moved")
    assert r.p[-1] == 1.0 and r.reward == 4

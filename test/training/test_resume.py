"""`arm train --resume`: a run killed with SIGKILL (in epochs, inside the per-epoch state write, inside
the final checkpoint write) and resumed to the end writes the checkpoint an uninterrupted run writes:
the weights within 1e-6, the config and history equal (the history's wall-clock fields aside), and
nothing else beside --out. Without --resume an interrupted run's state is refused in one line.

Kills run as sequences (arm_ros.testing.crash): from no checkpoint, kill, resume, kill, ..., a final
resume to the end, then the comparison. A tiny model on one sample bag, 6 epochs of 2 steps, in
processes forked from a server that imported torch once; bench/crash_bench.py does a realistic run.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from arm_ros.cli import main
from arm_ros.model.config import ModelConfig
from arm_ros.testing import crash
from arm_ros.training.config import TrainConfig
from arm_ros.training.dataset import load_episodes
from arm_ros.training.resume import STATE, resume_dir
from arm_ros.training.train import train

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAME = "episode_0901_drop"
EPOCHS = 6
KILLS = 10
TINY = ["--preset", "trossen_aloha", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24",
        "--epochs", str(EPOCHS), "--batch-size", "8", "--chunk", "8", "--threads", "2"]


def _argv(root: Path, run: str) -> list[str]:
    """Training into root/run/model with its labels beside the bag (the sim's truth file)."""
    return ["train", str(root / "bags"), "--out", str(root / run / "model"), "--cache", str(root / "cache"),
            "--resume", *TINY]


@pytest.fixture
def bag(tmp_path: Path) -> Path:
    shutil.copytree(BAGS / NAME, tmp_path / "bags" / NAME)
    shutil.copy(BAGS / f"{NAME}.truth.json", tmp_path / "bags")
    return tmp_path


def test_interrupted_state_is_refused_without_resume_or_with_other_settings(bag, capsys, trossen):
    out = bag / "model"
    cfg, tc = ModelConfig(d_model=32, n_layers=1, n_heads=2, image_size=(32, 24)), TrainConfig(epochs=3, chunk=8)
    episodes = load_episodes([bag / "bags"], trossen, cfg.image_size, bag / "cache")

    def interrupt_after_epoch_1(line: str) -> None:
        if line.startswith("epoch 2"):
            raise KeyboardInterrupt  # what Ctrl-C raises, after epoch 1's state was written

    with pytest.raises(KeyboardInterrupt):
        train(episodes, [], cfg, tc, out, log=interrupt_after_epoch_1, cache_dir=bag / "cache")
    assert sorted(p.name for p in resume_dir(out).iterdir()) == [STATE]
    capsys.readouterr()
    args = ["train", str(bag / "bags"), "--out", str(out), "--cache", str(bag / "cache"), *TINY]
    assert main(args) == 2
    assert capsys.readouterr().err.strip() == (
        f"arm: error: {resume_dir(out)} holds the state of an interrupted run: pass --resume to continue it, "
        "or delete it to start over")
    assert main([*args, "--resume"]) == 2  # TINY is not the run above: other settings
    assert (f"arm: error: {resume_dir(out) / STATE}: saved by a run with other bags, labels or settings"
            in capsys.readouterr().err)
    (resume_dir(out) / STATE).write_bytes(b"half a file")
    assert main([*args, "--resume"]) == 2
    assert f"{resume_dir(out) / STATE}: unreadable training state" in capsys.readouterr().err
    # the API resumes its own run from epoch 1 to the end, and removes the state
    logged: list[str] = []
    (resume_dir(out) / STATE).unlink()
    shutil.rmtree(out)
    train(episodes, [], cfg, tc, out, log=logged.append, cache_dir=bag / "cache", resume=True)
    assert not resume_dir(out).exists() and sum(line.startswith("epoch ") for line in logged) == tc.epochs
    assert logged[-1].startswith("task ") and "successful from" in logged[-1], "then the success threshold"


@pytest.mark.slow
def test_train_killed_and_resumed_equals_an_uninterrupted_run(bag):
    t0 = time.monotonic()
    launch, log = crash.fork_launcher(), bag / "log.txt"
    # the first run also starts the fork server and fills the steps cache: time the second
    writes, _ = crash.record_writes(launch, _argv(bag, "ref"), log, bag / "writes.txt")
    code, seconds = crash.run_to_end(launch, _argv(bag, "ref2"), log)
    assert code == 0 and crash.compare_trees(bag / "ref", bag / "ref2") == []
    assert crash.files(bag / "ref") == ["model/config.json", "model/model.safetensors"]  # no state left over
    checkpoints = [i for i, w in enumerate(writes) if w.endswith("/model")]
    states = [i for i, w in enumerate(writes) if w.endswith(f"/model.resume/{STATE}")]
    # no held-out bags: each epoch writes the checkpoint, then the success thresholds write it once more
    assert len(checkpoints) - 1 == len(states) == EPOCHS

    def reset() -> None:
        shutil.rmtree(bag / "out", ignore_errors=True)

    def check() -> list[str]:
        return crash.compare_trees(bag / "ref", bag / "out")

    inside = [checkpoints[0], states[EPOCHS // 2], checkpoints[-1]]  # the first, a state, the thresholds' write
    moments = crash.plan(writes, inside, KILLS, seconds, seed=25)
    report = crash.kill_sequences(launch, _argv(bag, "out"), reset, check, moments, log, seconds, seed=25)
    print("\n".join(report.log))
    print(f"train: {report.kills} kills in {report.sequences} sequences ({report.runs} runs), clean run "
          f"{seconds:.1f} s, {report.wall_s:.0f} s in all ({time.monotonic() - t0:.0f} s with the clean runs)")
    assert report.differences == []
    assert report.kills == KILLS and report.kills_equal == KILLS and report.equal == report.sequences
    assert "resuming after epoch" in log.read_text()  # some kill came after an epoch's state

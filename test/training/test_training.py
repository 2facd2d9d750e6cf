"""`arm train` on the sample bags: tri-state labels alone, pseudo-labels from `arm annotate
--emit-labels`, chunked windows, frozen CLIP features encoded once, and a run that writes no
checkpoint failing loudly."""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from arm_ros.cli import main
from arm_ros.core.labels import labels_path, load_labels, write_labels
from arm_ros.core.progress import accumulate
from arm_ros.model.checkpoint import load_config
from arm_ros.model.encoders import ClipEncoder
from arm_ros.pipeline.cache import EpisodeSteps
from arm_ros.testing.clip_random import save_random_clip
from arm_ros.training.config import LabelOptions, TrainConfig
from arm_ros.training.dataset import Episode, load_episodes
from arm_ros.training.train import chunk_tensors, chunks_of, chunks_per_batch, steps_per_epoch, unfold

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAMES = ("episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall")
TINY = ["--preset", "trossen_aloha", "--d-model", "32", "--layers", "1", "--heads", "2", "--image-size", "32", "24",
        "--epochs", "1", "--batch-size", "8", "--chunk", "8", "--threads", "2"]


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """The sample bags without their truth files, and a person's labels for them in a folder:
    the sim's tri-state and success, no progress."""
    root = tmp_path_factory.mktemp("train")
    for name in NAMES:
        shutil.copytree(BAGS / name, root / "bags" / name)
        truth = load_labels(labels_path(BAGS / name))
        write_labels(root / "human" / f"{name}.labels.json", name, truth.tick_ns, truth.labels.tolist(),
                     truth.success, "human")
    return root


def test_trains_on_tri_state_labels_alone(bags, tmp_path, capsys):
    out = tmp_path / "model"
    assert main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(out),
                 "--cache", str(tmp_path / "cache"), *TINY]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == f"checkpoint: {out}"
    assert "labels: 3 human" in captured.err and "optimizer steps in" in captured.err
    cfg, meta = load_config(out)
    labels = {n: load_labels(bags / "human" / f"{n}.labels.json").labels for n in NAMES}
    # the reference step count is the mean number of progressive seconds of the successful episodes
    assert cfg.ref_progress_steps == pytest.approx(np.mean([(labels[n] == 1).sum() for n in NAMES[::2]]))
    # no progress in the labels: the regress fraction that makes the regrasp end where the stall does
    rho = cfg.regress_fraction
    assert 0 < rho < 1 and cfg.anchor_hold == 2
    probs = np.eye(3)[labels["episode_0900_regrasp"] + 1]
    assert accumulate(probs, rho, "argmax")[-1] == pytest.approx((labels["episode_0902_stall"] == 1).sum(), abs=1e-4)
    assert meta["history"][0]["train_loss"] > 0


def test_pseudo_labels_from_annotate_train_and_count_less(bags, tmp_path, capsys):
    ann = tmp_path / "ann"
    assert main(["annotate", str(bags / "bags"), "--preset", "trossen_aloha", "--out", str(ann), "--emit-labels",
                 "--label-confidence", "0.8", "--no-plots", "--no-mcap", "--cache", str(tmp_path / "cache")]) == 0
    capsys.readouterr()
    pseudo = load_labels(ann / "labels" / "episode_0900_regrasp.labels.json")
    assert pseudo.source == "pseudo" and pseudo.confidence is not None
    assert pseudo.success and pseudo.completion[-1] == 1 and pseudo.completion[0] == 0
    confident = np.nan_to_num(pseudo.confidence) >= 0.8
    assert ((pseudo.labels != -2) == confident).all()  # below the threshold: unlabelled
    # human labels for one episode, pseudo-labels for the other two: the person's win for theirs
    shutil.copy(bags / "human" / "episode_0901_drop.labels.json", bags / "bags")
    try:
        episodes = load_episodes([bags / "bags"], _preset(), (32, 24), tmp_path / "cache",
                                 labels=LabelOptions([ann / "labels"], pseudo_weight=0.25))
        assert [(e.labels.source, e.weight) for e in episodes] == [("pseudo", 0.25), ("human", 1.0), ("pseudo", 0.25)]
        assert main(["train", str(bags / "bags"), "--labels", str(ann / "labels"), "--out", str(tmp_path / "m"),
                     "--pseudo-confidence", "0.9", "--pseudo-regress-confidence", "0.8",
                     "--cache", str(tmp_path / "cache"), *TINY]) == 0
        assert "labels: 1 human, 2 pseudo" in capsys.readouterr().err
    finally:
        (bags / "bags" / "episode_0901_drop.labels.json").unlink()


def _preset():
    from arm_ros.core.presets import load_preset

    return load_preset("trossen_aloha")


def _episode(valid: list[bool], tmp_path: Path, weight: float = 1.0) -> Episode:
    """An episode whose state at tick i is i, so a window tells where it starts."""
    n = len(valid)
    steps = EpisodeSteps("e", np.arange(n, dtype=np.int64), np.array(valid), np.zeros((n, 3, 1, 1, 3), np.uint8),
                         np.repeat(np.arange(n, dtype=np.float32)[:, None], 14, 1), np.arange(n), np.arange(n), [])
    labels = load_labels(write_labels(tmp_path / "e.labels.json", "e", range(n),
                                      [1 if i % 3 else 0 for i in range(n - 1)], True, "human"))
    return Episode(Path("e"), steps, labels, weight)


def test_the_schedule_spans_the_longest_epoch(tmp_path):
    """An epoch's random chunk offset changes its step count: the schedule counts the most, so the
    learning rate never reaches 0 while steps remain (and a step budget holds)."""
    eps = [_episode([True] * n, tmp_path) for n in (30, 17, 9)]
    tc = TrainConfig(chunk=8, batch_size=4)  # one chunk per step
    counts = [math.ceil(len(chunks_of(eps, 5, tc.chunk, offset)) / chunks_per_batch(tc, 5)) for offset in range(4)]
    assert len(set(counts)) > 1 and steps_per_epoch(eps, 5, tc) == max(counts)


@pytest.mark.parametrize("offset", [0, 1, 3, 5])
def test_chunks_hold_every_window_once(offset, tmp_path):
    valid = [True] * 9 + [False] + [True] * 3 + [False] + [True] * 20
    e = _episode(valid, tmp_path, 0.5)
    window, chunk = 4, 9
    batch = chunk_tensors([e], chunks_of([e], window, chunk, offset), chunk, window)
    real = batch["weight"].reshape(-1) > 0
    assert set(batch["weight"].reshape(-1).tolist()) <= {0.0, 0.5}
    starts = unfold(batch["state"], window)[real][:, 0, 0].long().tolist()
    assert sorted(starts) == [s for s in range(len(valid) - window + 1) if all(valid[s:s + window])]
    targets = zip(unfold(batch["interval"], window - 1)[real], unfold(batch["completion"], window)[real])
    for s, (y_int, y_comp) in zip(starts, targets):  # each window's targets are its own ticks'
        assert y_int.tolist() == e.interval_target[s:s + window - 1].tolist()
        assert y_comp.tolist() == e.labels.completion[s:s + window].tolist()


def test_frozen_clip_encodes_each_step_once(bags, tmp_path, monkeypatch, capsys):
    """One epoch over the sample bags calls the encoder once per step; a second run, none."""
    calls = []
    original = ClipEncoder.encode

    def counting(self, images):
        calls.append(len(images))
        return original(self, images)

    monkeypatch.setattr(ClipEncoder, "encode", counting)
    clip = save_random_clip(tmp_path / "clip")
    args = ["train", str(bags / "bags"), "--labels", str(bags / "human"), "--encoder", "clip", "--clip-path",
            str(clip), "--cache", str(tmp_path / "cache"), *TINY, "--image-size", "32", "32"]
    assert main([*args, "--out", str(tmp_path / "m1")]) == 0
    n_steps = sum(len(load_labels(bags / "human" / f"{n}.labels.json").tick_ns) for n in NAMES)
    assert sum(calls) == n_steps == 63
    assert len(list((tmp_path / "cache" / "features").glob("*.npy"))) == 3
    calls.clear()
    assert main([*args, "--out", str(tmp_path / "m2"), "--epochs", "2"]) == 0
    assert sum(calls) == 0  # features come from the engine's cache
    assert "checkpoint:" in capsys.readouterr().out


def test_feature_augmentation_drops_whole_cameras():
    from arm_ros.training.train import augment_features

    feats = torch.ones(2, 6, 3 * 4)
    tc = TrainConfig(feature_noise=0.0, camera_dropout=0.5)
    out = augment_features(feats, 3, tc, torch.Generator().manual_seed(0))
    blocks = out.reshape(2, 6, 3, 4)
    assert ((blocks == 0).all(-1) | (blocks == 1).all(-1)).all()  # a camera is kept or dropped as a whole
    assert 0 < (blocks == 0).all(-1).float().mean() < 1


def test_no_checkpoint_means_failure(bags, tmp_path, capsys):
    out = tmp_path / "m"
    # diverged training: no epoch has a finite held-out loss
    rc = main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--val", str(bags / "bags"),
               "--out", str(out), "--cache", str(tmp_path / "cache"), *TINY, "--lr", "1e30", "--warmup", "1"])
    captured = capsys.readouterr()
    assert rc == 1 and "checkpoint:" not in captured.out and "no checkpoint written" in captured.err
    assert not out.exists()
    # held-out bags too short for one window: said before training starts
    short = tmp_path / "short"
    shutil.copytree(BAGS / "episode_0901_drop", short / "episode_0901_drop")
    truth = load_labels(labels_path(BAGS / "episode_0901_drop"))
    write_labels(short / "episode_0901_drop.labels.json", truth.episode, truth.tick_ns, truth.labels.tolist(),
                 False, "human")
    rc = main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--val", str(short), "--out", str(out),
               "--cache", str(tmp_path / "cache"), *TINY, "--window", "20", "--chunk", "24"])
    assert rc == 2 and "no run of 20 valid ticks in the held-out bags" in capsys.readouterr().err


def test_step_budget_trains_fewer_whole_epochs(bags, tmp_path, capsys):
    """More data than the recipe's epochs suit: whole epochs within --max-steps, the schedule spanning them."""
    out = tmp_path / "m"
    at = TINY.index("--epochs")
    tiny = TINY[:at] + TINY[at + 2:]
    assert main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(out),
                 "--cache", str(tmp_path / "cache"), *tiny, "--epochs", "6", "--max-steps", "9"]) == 0
    err = capsys.readouterr().err
    found = re.search(r"6 epochs of up to (\d+) steps would pass the budget of 9 optimizer steps: training (\d+)", err)
    per_epoch, epochs = int(found.group(1)), int(found.group(2))
    assert per_epoch > 1 and epochs == 9 // per_epoch and 1 <= epochs < 6
    assert int(re.search(r"(\d+) optimizer steps in", err).group(1)) <= 9
    assert len(load_config(out)[1]["history"]) == epochs
    assert TrainConfig(epochs=6, max_steps=0).epochs_within(100) == 6  # 0: no budget
    assert TrainConfig(epochs=6, max_steps=5).epochs_within(100) == 1  # at least one epoch
    assert TrainConfig(epochs=30, max_steps=2200).epochs_within(72) == 30  # within the budget: untouched


@pytest.mark.parametrize("flags, match", [
    (["--window", "1"], "window must be an integer >= 2"),
    (["--d-model", "30", "--heads", "4"], "d_model \\(30\\) must be divisible by n_heads \\(4\\)"),
    (["--chunk", "3"], "chunk \\(3\\) must be at least the window \\(5\\)"),
])
def test_bad_settings_fail_in_one_line(bags, tmp_path, capsys, flags, match):
    rc = main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(tmp_path / "m"),
               "--cache", str(tmp_path / "cache"), *TINY, *flags])
    last = capsys.readouterr().err.rstrip("\n").split("\n")[-1]
    assert rc == 2 and last.startswith("arm: error:") and re.search(match, last)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_a_gpu_is_refused(bags, tmp_path, capsys):
    assert main(["train", str(bags / "bags"), "--out", str(tmp_path / "m"), "--device", "cuda"]) == 2
    assert "no CUDA device" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_trains_on_cuda(bags, tmp_path):
    assert main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(tmp_path / "m"),
                 "--cache", str(tmp_path / "cache"), *TINY, "--device", "cuda"]) == 0
    assert json.loads((tmp_path / "m" / "config.json").read_text())["train"]["device"] == "cuda"


def test_regress_fraction_implied_by_recovered_episodes(tmp_path):
    """Tri-state labels alone: a successful episode that regressed ends where clean ones do."""
    from arm_ros.training.dataset import dataset_statistics, recovery_regress_fraction

    def episode(labels, success=True):
        e = _episode([True] * (len(labels) + 1), tmp_path)
        e.labels.labels, e.labels.success = np.array(labels, np.int8), success
        return e

    clean = [episode([1, 1, 0, 1, 1, 0]), episode([0, 1, 1, 1, 1])]  # 4 progressive steps each
    recovered = episode([1, 1, 1, -1, 1, 1, 0])  # 3 (1 - rho) + 2 = 4: rho = 1/3
    assert recovery_regress_fraction(clean + [recovered]) == pytest.approx(1 / 3, abs=1e-6)
    assert recovery_regress_fraction(clean + [episode([1, -1, 1], success=False)]) is None  # failures tell nothing
    assert recovery_regress_fraction([recovered]) is None  # nothing clean to compare with
    assert dataset_statistics(clean + [recovered])["regress_fraction"] == pytest.approx(1 / 3, abs=1e-6)
    assert dataset_statistics(clean + [recovered], fraction=0.6)["regress_fraction"] == 0.6
    assert dataset_statistics(clean)["regress_fraction"] == 0.5  # nothing to go on
    # a recovery no longer than a clean run (the fall's loss hidden in the spread): 0 would fit, nothing is implied
    quick = episode([1, 1, -1, 1, 1, 0])
    assert recovery_regress_fraction(clean + [quick]) is None
    assert dataset_statistics(clean + [quick])["regress_fraction"] == 0.5


def test_eval_reports_both_progress_errors_per_episode(tmp_path, capsys):
    """`arm eval` with the bundled model on the sample bags: MSE against the sim's progress and
    against the labels' own, success by the final state, and the same per episode in the JSON."""
    out = tmp_path / "eval.json"
    assert main(["eval", str(BAGS), "--preset", "trossen_aloha", "--json", str(out), "--cache",
                 str(tmp_path / "cache")]) == 0
    table = capsys.readouterr().out
    assert "progress MSE vs labels' own" in table and "success id. FE (failed)" in table
    arm = json.loads(out.read_text())["ARM"]
    assert [e["episode"] for e in arm["per_episode"]] == list(NAMES)
    assert all(e["predicted_success"] == e["success"] for e in arm["per_episode"])
    assert arm["success_id_SE"] == arm["success_id_FE"] == 1.0
    assert 0 < arm["progress_mse_labels"] < 0.05 and 0 < arm["progress_mse"] < 0.05
    ticks = [len(load_labels(labels_path(BAGS / n)).tick_ns) for n in NAMES]
    weighted = sum(e["progress_mse"] * n for e, n in zip(arm["per_episode"], ticks)) / sum(ticks)
    assert weighted == pytest.approx(arm["progress_mse"], rel=1e-5)


def test_same_named_bags_sharing_a_labels_folder_are_refused(bags, tmp_path, capsys):
    """A --labels folder matches by bag name, so two same-named bags in different folders would both get
    one file's labels: refused in one line naming the file and both bags."""
    for rig in ("rig_a", "rig_b"):
        shutil.copytree(BAGS / NAMES[0], tmp_path / rig / NAMES[0])
    rc = main(["train", str(tmp_path / "rig_a"), str(tmp_path / "rig_b"), "--labels", str(bags / "human"),
               "--out", str(tmp_path / "m"), "--cache", str(tmp_path / "cache"), *TINY])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc != 0 and not (tmp_path / "m").exists()
    assert f"{bags / 'human' / NAMES[0]}.labels.json: found for two bags of one name" in err
    assert str(tmp_path / "rig_a" / NAMES[0]) in err and str(tmp_path / "rig_b" / NAMES[0]) in err


def test_class_balance_weighs_each_class_by_its_rarity(bags, tmp_path, capsys):
    """`--class-balance`: N / (3 N_c) per class over a person's labels, pseudo-labels left out; the loss
    of a batch then weighs each interval target by its class's weight, and the checkpoint records them."""
    from arm_ros.training.dataset import class_weights
    from arm_ros.training.train import batch_loss

    e = _episode([True] * 7, tmp_path)  # labels 0 1 1 0 1 1: 2 stagnant, 4 progressive, no regression
    assert class_weights([e]) == pytest.approx((1.0, 6 / (3 * 2), 6 / (3 * 4)))
    e.labels.labels = np.array([-1, 1, 1, 0, 1, 1], np.int8)
    pseudo = _episode([True] * 7, tmp_path)
    pseudo.labels.source, pseudo.labels.labels = "pseudo", np.full(6, -1, np.int8)
    assert class_weights([e, pseudo]) == pytest.approx((2.0, 2.0, 0.5))

    torch.manual_seed(0)
    from arm_ros.model.config import ModelConfig
    from arm_ros.model.network import ArmModel
    model = ArmModel(ModelConfig(d_model=32, n_layers=1, n_heads=2, image_size=(32, 24))).eval()
    batch = chunk_tensors([e], chunks_of([e], 5, 7), 7, 5)
    with torch.no_grad():
        _, plain = batch_loss(model, batch, TrainConfig(chunk=7, augment=False))
        _, weighted = batch_loss(model, batch, TrainConfig(chunk=7, augment=False, class_weights=(2.0, 2.0, 0.5)))
    y = plain["y_int"].reshape(-1)
    per = torch.nn.functional.cross_entropy(plain["interval"].reshape(-1, 3), y, reduction="none")
    w = torch.tensor([2.0, 2.0, 0.5])[y]
    assert plain["ce"] == pytest.approx(float(per.mean()), rel=1e-5)
    assert weighted["ce"] == pytest.approx(float((per * w).sum() / w.sum()), rel=1e-5) != plain["ce"]
    assert weighted["focal"] == plain["focal"], "the completion loss is not weighed by class"

    out_dir = tmp_path / "balanced"
    assert main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(out_dir), "--class-balance",
                 "--cache", str(tmp_path / "cache"), *TINY]) == 0
    err = capsys.readouterr().err
    weights = load_config(out_dir)[1]["train"]["class_weights"]
    assert len(weights) == 3 and weights[0] > 1 > weights[2], "regressions rare, progress common in the samples"
    assert "interval loss weights (regress, stagnant, progress): " + ", ".join(f"{w:.2f}" for w in weights) in err


def test_progress_input_trains_on_the_progress_its_labels_reach(bags, tmp_path, capsys):
    """`--progress-input`: each training window sees the progress its episode's labels had reached at its
    first tick (core.progress.progress_before of the labels, with the task's statistics), and the
    checkpoint is a progress-input model that `arm annotate` runs."""
    from arm_ros.model.config import ModelConfig
    from arm_ros.model.network import ArmModel
    from arm_ros.training.dataset import label_progress_before
    from arm_ros.training.train import window_progress

    e = _episode([True] * 7, tmp_path)  # labels 0 1 1 0 1 1
    cfg = ModelConfig(d_model=32, n_layers=1, n_heads=2, image_size=(32, 24), progress_input=True,
                      ref_progress_steps=4.0, regress_fraction=0.5)
    e.progress_in = label_progress_before(e, cfg)
    assert e.progress_in.tolist() == pytest.approx([0, 0, 0.25, 0.5, 0.5, 0.75, 1.0])
    batch = chunk_tensors([e], chunks_of([e], 5, 7), 7, 5)
    assert window_progress(ArmModel(cfg), batch).tolist() == pytest.approx([0, 0, 0.25]), "windows start at 0, 1, 2"
    assert window_progress(ArmModel(ModelConfig(d_model=32, n_layers=1, n_heads=2)), batch) is None

    out_dir = tmp_path / "progress_input"
    assert main(["train", str(bags / "bags"), "--labels", str(bags / "human"), "--out", str(out_dir), "--progress-input",
                 "--cache", str(tmp_path / "cache"), *TINY]) == 0
    assert load_config(out_dir)[0].progress_input is True
    assert main(["annotate", str(bags / "bags"), "--model", str(out_dir), "--preset", "trossen_aloha",
                 "--out", str(tmp_path / "ann"), "--cache", str(tmp_path / "cache")]) == 0

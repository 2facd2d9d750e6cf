"""`arm annotate` end to end on real bags: schemas, resume, a corrupt bag among good ones, modes."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import load_labels
from arm_ros.core.resources import resolve_model
from arm_ros.io.reader import Reader
from arm_ros.io.typestore import typestore
from arm_ros.pipeline.annotate import (
    PROGRESS_SCHEMA,
    AnnotateOptions,
    annotate,
)
from arm_ros.pipeline.engine import load_engine
from arm_ros.pipeline.weights import AWBC_SCHEMA, SARM_SCHEMA

BAGS = Path(__file__).resolve().parents[2] / "bags"


@pytest.fixture(scope="module")
def engine():
    return load_engine(resolve_model(None))


@pytest.fixture(scope="module")
def bags(tmp_path_factory, trossen):
    root = tmp_path_factory.mktemp("bags")
    for b in sorted(p for p in BAGS.iterdir() if p.is_dir()):
        shutil.copytree(b, root / b.name)
    return root


def test_outputs_and_schemas(tmp_path, engine, trossen, bags):
    out = tmp_path / "out"
    annotations, failures = annotate([bags], out, engine, trossen, AnnotateOptions(emit_labels=0.9))
    assert not failures
    assert [a.episode for a in annotations] == ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
    progress = pq.read_table(out / "progress.parquet")
    assert progress.schema.equals(PROGRESS_SCHEMA)
    assert progress.num_rows == sum(len(a.tick_ns) for a in annotations)
    p = progress.column("progress").to_numpy()
    assert p.min() >= 0 and p.max() <= 1
    weights = pq.read_table(out / "awbc_weights.parquet")
    assert weights.schema.equals(AWBC_SCHEMA)
    w = weights.to_pydict()
    # one row per control frame: the 50 Hz follower_left joint states
    with Reader(bags / "episode_0901_drop") as r:
        n_joint = next(c.msgcount for c in r.connections if c.topic == "/follower_left/joint_states")
    assert w["episode"].count("episode_0901_drop") == n_joint
    assert min(w["weight"]) >= 0 and max(w["weight"]) <= 1
    sarm = pq.read_table(out / "sarm_progress.parquet")
    assert sarm.schema.equals(SARM_SCHEMA)
    assert sarm.column("index").to_pylist() == list(range(weights.num_rows))
    for name in ("episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"):
        assert (out / f"{name}.png").stat().st_size > 10_000
        with Reader(out / f"{name}.mcap") as r:
            msgs = [typestore().deserialize_cdr(raw, c.msgtype) for c, _, raw in r.messages()]
        assert len(msgs) == len([a for a in annotations if a.episode == name][0].tick_ns)
        assert msgs[-1].model_id == engine.model_id and 1 <= len(msgs[-1].window_stamps) <= 5
        labels = load_labels(out / "labels" / f"{name}.labels.json")
        assert labels.source == "pseudo" and len(labels.labels) == len(msgs) - 1
    assert (out / "summary.png").is_file()


def test_corrupt_bag_is_reported_and_the_others_complete(tmp_path, engine, trossen, bags, capsys):
    mixed = tmp_path / "mixed"
    shutil.copytree(bags / "episode_0901_drop", mixed / "good")
    (mixed / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    rc = main(["annotate", str(mixed), "--preset", "trossen_aloha", "--out", str(tmp_path / "out"), "--no-plots"])
    assert rc == 1
    captured = capsys.readouterr()
    assert "skipped" in captured.err and "broken.mcap: cannot open bag" in captured.err
    assert "good" in captured.out and (tmp_path / "out" / "progress.parquet").is_file()


def interrupt_after(episode: str):
    """An on_episode callback that stops the run (as Ctrl-C would) once `episode` is done and saved."""
    def stop(a) -> None:
        if a.episode == episode:
            raise KeyboardInterrupt
    return stop


def test_resume_reuses_finished_bags(tmp_path, engine, trossen, bags):
    out = tmp_path / "out"
    seen = []
    with pytest.raises(KeyboardInterrupt):  # bags are done in order, one per batch: regrasp, then drop
        annotate([bags], out, engine, trossen, AnnotateOptions(plots=False, batch_bags=1),
                 on_episode=interrupt_after("episode_0901_drop"))
    annotate([bags], out, engine, trossen, AnnotateOptions(plots=False), on_episode=lambda a: seen.append(a.episode))
    assert seen == ["episode_0902_stall"]  # regrasp and drop came from the interrupted run's parts
    assert not (out / ".parts").exists()  # every bag done: nothing left to resume


def test_mimo_and_causal_agree_on_completion(tmp_path, engine, trossen, bags):
    opts = dict(plots=False, mcap=False)
    mimo, _ = annotate([bags], tmp_path / "m", engine, trossen, AnnotateOptions(mode="mimo", **opts))
    causal, _ = annotate([bags], tmp_path / "c", engine, trossen, AnnotateOptions(mode="causal", **opts))
    for a, b in zip(mimo, causal):
        assert a.success == b.success
        done_a, done_b = a.completion >= 0.5, b.completion >= 0.5
        assert np.mean(done_a == done_b) >= 0.9
        if a.success:
            assert abs(int(np.argmax(done_a)) - int(np.argmax(done_b))) <= 1


def test_inputs_are_never_modified(tmp_path, engine, trossen, bags):
    before = {p: p.read_bytes() for p in bags.rglob("*") if p.is_file()}
    annotate([bags], tmp_path / "out", engine, trossen, AnnotateOptions(plots=False, emit_labels=0.9))
    assert {p: p.read_bytes() for p in bags.rglob("*") if p.is_file()} == before


def test_features_are_cached_per_encoder_and_reused_by_a_new_head(tmp_path, trossen, bags):
    import torch

    from arm_ros.model.checkpoint import load_checkpoint, save_checkpoint

    cache = tmp_path / "cache"
    engine = load_engine(resolve_model(None))
    first, _ = annotate([bags / "episode_0901_drop"], tmp_path / "a", engine, trossen,
                        AnnotateOptions(plots=False, mcap=False), cache_dir=cache)
    (feature_file,) = (cache / "features").glob("*.npy")
    stamp = feature_file.stat().st_mtime_ns
    model = load_checkpoint(resolve_model(None))
    with torch.no_grad():  # a "retrained" head: same encoder, different aggregator
        model.aggregator.completion_head[-1].bias += 3.0
    save_checkpoint(model, tmp_path / "new_head")
    second, _ = annotate([bags / "episode_0901_drop"], tmp_path / "b", load_engine(tmp_path / "new_head"), trossen,
                         AnnotateOptions(plots=False, mcap=False), cache_dir=cache)
    assert list((cache / "features").glob("*.npy")) == [feature_file] and feature_file.stat().st_mtime_ns == stamp
    assert (second[0].completion > first[0].completion).all()

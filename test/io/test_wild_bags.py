"""Recordings from the wild (issue 13), each built by this project's writers in that shape: split MCAP and
sqlite3 recordings with and without metadata.yaml, QoS profiles that metadata.yaml and the files disagree
on, compressed files without metadata (and `arm reindex`), and what a user sees on a first run."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from arm_ros.cli import main
from arm_ros.cli.main import build_parser
from arm_ros.core.errors import ArmError, BagError
from arm_ros.core.resources import resolve_model
from arm_ros.io import EpisodeReader, find_bags
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic
from arm_ros.testing.wild import qos_mismatch_bag, rosbags_bag, split_bag

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def episode(tmp_path_factory, trossen) -> Path:
    """A 6 s rosbag2 MCAP episode with the trossen_aloha topics."""
    return write_synthetic(tmp_path_factory.mktemp("src") / "ep", trossen, SyntheticSpec(duration_s=6.0))


def read(bag: Path, preset) -> tuple[list[tuple[int, bool, list]], list[str]]:
    """(tick time, valid, state) per tick, and the reader's warnings."""
    with EpisodeReader(bag, preset) as reader:
        ticks = [(t.t_ns, t.valid, t.state.tolist() if t.valid else None) for t in reader.ticks()]
        return ticks, list(reader.warnings)


def hashes(root: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


# -- 1. split recordings are one episode ----------------------------------------------------------------
def test_split_mcap_with_metadata_is_one_episode(tmp_path, episode, trossen):
    bag = split_bag(episode, tmp_path / "rec", parts=3)
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "rec_0.mcap", "rec_1.mcap", "rec_2.mcap"]
    assert find_bags([tmp_path]) == [bag]
    ticks, warnings = read(bag, trossen)
    assert ticks == read(episode, trossen)[0] and len(ticks) == 6 and warnings == []
    with Reader(bag) as r:  # the metadata is what rosbag2 readers accept
        assert r.message_count == sum(1 for _ in r.messages()) == 780


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_split_recording_without_metadata_is_one_episode_with_a_warning(tmp_path, episode, trossen, storage):
    bag = split_bag(episode, tmp_path / "rec", parts=2, storage=storage, metadata=False)
    ext = ".mcap" if storage == "mcap" else ".db3"
    assert find_bags([tmp_path]) == [bag]  # one bag, not one per file
    ticks, warnings = read(bag, trossen)
    assert ticks == read(episode, trossen)[0]
    assert warnings == [f"{bag}: no metadata.yaml (a killed recorder?): reading 2 files as one recording: "
                        f"rec_0{ext}, rec_1{ext}"]


def test_files_that_chain_in_time_are_one_recording_whatever_their_names(tmp_path, episode, trossen):
    bag = split_bag(episode, tmp_path / "rec", parts=2, metadata=False)
    (bag / "rec_0.mcap").rename(bag / "morning.mcap")
    (bag / "rec_1.mcap").rename(bag / "afternoon.mcap")  # sorts first by name, second by time
    assert find_bags([bag]) == [bag]
    assert read(bag, trossen)[0] == read(episode, trossen)[0]


def test_episodes_that_overlap_in_time_stay_separate_bags(tmp_path, trossen):
    for name in ("a", "b"):  # both start at the same instant, as the sim's episodes do
        write_synthetic(tmp_path / "set" / f"{name}.mcap", trossen, standalone=True)
    assert [p.name for p in find_bags([tmp_path / "set"])] == ["a.mcap", "b.mcap"]


@pytest.mark.parametrize("shape, message", [
    ("split names, overlapping times", "rec_0.mcap, rec_1.mcap are named as rosbag2 split files but their time "
                                       "ranges do not chain"),
    ("one missing", "split files rec_0.mcap, rec_2.mcap without metadata.yaml: rec_1.mcap is missing"),
    ("chain in part", "a.mcap, c.mcap, b.mcap chain in time only in part"),  # listed in time order
])
def test_ambiguous_files_are_refused_listing_them(tmp_path, episode, trossen, shape, message):
    folder = tmp_path / "amb"
    if shape == "split names, overlapping times":
        for k in range(2):
            write_synthetic(folder / f"rec_{k}.mcap", trossen, standalone=True)
    elif shape == "one missing":
        split_bag(episode, folder, parts=3, metadata=False)
        for k in range(3):
            (folder / f"amb_{k}.mcap").rename(folder / f"rec_{k}.mcap")
        (folder / "rec_1.mcap").unlink()
    else:
        split_bag(episode, folder, parts=2, metadata=False)
        (folder / "amb_0.mcap").rename(folder / "a.mcap")
        (folder / "amb_1.mcap").rename(folder / "b.mcap")
        write_synthetic(folder / "c.mcap", trossen, standalone=True)  # overlaps a
    with pytest.raises(BagError) as info:
        find_bags([folder])
    assert str(info.value).startswith(f"{folder}: ") and message in str(info.value)
    with pytest.raises(BagError) as again:  # the reader refuses it too, never guesses
        EpisodeReader(folder, trossen)
    assert str(again.value) == str(info.value)
    if shape == "chain in part":  # the way out the message offers: name the files of one recording
        assert "`arm reindex " in str(info.value) and main(["reindex", str(folder), "--out", str(tmp_path / "ab"),
                                                           "--files", "a.mcap", "b.mcap"]) == 0
        assert read(tmp_path / "ab", trossen)[0] == read(episode, trossen)[0]


# -- 2. QoS profiles that metadata.yaml and the files disagree on -------------------------------------
def test_qos_mismatch_is_read_by_topic_and_type(tmp_path, episode, trossen, capsys):
    bag = qos_mismatch_bag(episode, tmp_path / "qos")
    with Reader(bag) as r:  # the shape of the issue: rosbags matches no connection, so yields nothing
        assert r.message_count == 780 and sum(1 for _ in r.messages()) == 0
    ticks, warnings = read(bag, trossen)
    assert ticks == read(episode, trossen)[0]
    assert warnings == [f"{bag / 'metadata.yaml'}: the offered QoS profiles of all 5 topics differ from the "
                        "files' channel records; read by topic and type"]
    assert main(["inspect", str(bag), "--preset", "trossen_aloha"]) == 0
    out = capsys.readouterr().out
    assert "[JointState, 300 msgs]" in out and "ticks at 1 Hz: 6 (6 valid)" in out and "no messages" not in out


def test_metadata_that_contradicts_the_files_warns_and_the_files_win(tmp_path, episode, trossen):
    bag = tmp_path / "counts"
    shutil.copytree(episode, bag)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    topics = meta["rosbag2_bagfile_information"]["topics_with_message_count"]
    topics[0]["message_count"] = 7
    topics.append({"topic_metadata": {**topics[0]["topic_metadata"], "name": "/gone"}, "message_count": 3})
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    ticks, warnings = read(bag, trossen)
    assert ticks == read(episode, trossen)[0]
    name = topics[0]["topic_metadata"]["name"]
    assert warnings == [f"{bag / 'metadata.yaml'}: lists /gone [sensor_msgs/msg/Image] with 3 messages; the files "
                        "have no such channel",
                        f"{bag / 'metadata.yaml'}: wrong message counts: {name} 7 (the files: 60); reading the files"]


# -- 4. compressed files, with and without metadata; arm reindex -----------------------------------------
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_compressed_files_without_metadata_say_so_and_reindex_writes_a_copy(tmp_path, episode, trossen, storage,
                                                                             capsys):
    bag = rosbags_bag(episode, tmp_path / "z", storage=storage, compression="file", metadata=False)
    packed = "z.db3.zstd" if storage == "sqlite3" else "z.mcap.zstd"
    assert [p.name for p in bag.iterdir()] == [packed]
    assert find_bags([tmp_path]) == [bag]  # not "no bags found"
    with pytest.raises(BagError) as info:
        EpisodeReader(bag, trossen)
    assert str(info.value) == (f"{bag}: metadata.yaml is missing, and the zstd-compressed files ({packed}) cannot "
                               f"be read without it; write one with `arm reindex {bag} --out NEW_DIR` (copies the "
                               "files; the input is not changed)")
    before = hashes(tmp_path)
    assert main(["reindex", str(bag), "--out", str(tmp_path / "fixed")]) == 0
    assert capsys.readouterr().out.startswith(f"{tmp_path / 'fixed'}: 1 file ({packed}), 780 messages on 5 topics")
    assert {k: v for k, v in hashes(tmp_path).items() if "fixed" not in k} == before  # the input is untouched
    assert read(tmp_path / "fixed", trossen) == (read(episode, trossen)[0], [])
    with Reader(tmp_path / "fixed") as r:
        assert r.compression_mode == "file" and sum(1 for _ in r.messages()) == 780
    assert main(["reindex", str(bag), "--out", str(tmp_path / "fixed")]) == 2  # never over an existing folder
    assert main(["reindex", str(bag), "--out", str(bag / "inside")]) == 2  # never into its input
    err = capsys.readouterr().err
    assert "fixed: already exists" in err and "inside the input" in err and not (bag / "inside").exists()


def test_zstd_per_file_and_per_message_are_read(tmp_path, episode, trossen):
    expected = read(episode, trossen)[0]
    for name, kwargs in {"file": {"compression": "file"}, "message": {"compression": "message"},
                         "message_no_meta": {"compression": "message", "metadata": False}}.items():
        bag = rosbags_bag(episode, tmp_path / name, **kwargs)
        ticks, warnings = read(bag, trossen)
        assert ticks == expected, name
        assert all("no metadata.yaml" in w for w in warnings), warnings


def test_reindex_of_a_split_recording_without_metadata(tmp_path, episode, trossen):
    bag = split_bag(episode, tmp_path / "rec", parts=3, metadata=False)
    assert main(["reindex", str(bag), "--out", str(tmp_path / "rec_fixed")]) == 0
    with Reader(tmp_path / "rec_fixed") as r:
        assert [Path(f["path"]).name for f in r.storage.files] == ["rec_0.mcap", "rec_1.mcap", "rec_2.mcap"]
        assert sum(1 for _ in r.messages()) == 780
    assert read(tmp_path / "rec_fixed", trossen) == (read(episode, trossen)[0], [])


# -- 5. what a user sees on a first run ------------------------------------------------------------------
def test_an_error_names_its_path_once(tmp_path, episode, capsys):
    assert main(["inspect", str(episode), "--preset", "agilex"]) == 1
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"arm: error: {episode}: camera 'high' needs") and line.count(str(episode)) == 1


def test_annotate_reports_damage_and_failures_once_and_leaves_no_debris(tmp_path, episode):
    """One `arm annotate` as a user runs it (no -v): a truncated bag's cut is shown, a broken bag is
    reported once on a line of its own after the progress bar; .parts/ stays only while a bag failed."""
    bags = tmp_path / "bags"
    shutil.copytree(episode, bags / "cut")
    data = bags / "cut" / "ep.mcap"
    data.write_bytes(data.read_bytes()[: int(data.stat().st_size * 0.6)])
    (bags / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    cmd = [sys.executable, "-m", "arm_ros.cli", "annotate", str(bags), "--preset", "trossen_aloha", "--out",
           str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), "--no-plots", "--threads", "1"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 1, run.stderr
    lines = [ln for chunk in run.stderr.splitlines() for ln in chunk.split("\r")]
    damage = [ln for ln in lines if "damaged" in ln]
    assert len(damage) == 1 and damage[0].lstrip().startswith(f"WARNING {data}: damaged")
    assert "the episode is cut to the" in damage[0]
    failure = [ln for ln in lines if "broken.mcap" in ln]
    assert failure == [f"skipped {bags / 'broken.mcap'}: cannot open bag: Unexpected record."]
    assert "Traceback" not in run.stderr and (tmp_path / "out" / ".parts").is_dir()  # kept to resume
    (bags / "broken.mcap").unlink()
    assert main(["annotate", str(bags), "--preset", "trossen_aloha", "--out", str(tmp_path / "out"),
                 "--cache", str(tmp_path / "cache"), "--no-plots"]) == 0
    assert (tmp_path / "out" / "progress.parquet").is_file() and not (tmp_path / "out" / ".parts").exists()


def test_a_failed_run_leaves_no_output_folder(tmp_path):
    (tmp_path / "bad.mcap").write_bytes(b"not a bag")
    out = tmp_path / "out"
    assert main(["annotate", str(tmp_path / "bad.mcap"), "--out", str(out), "--cache", str(tmp_path / "c")]) == 1
    assert not out.exists()


def test_the_default_cache_is_the_user_cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert build_parser().parse_args(["annotate", "b"]).cache == tmp_path / "xdg" / "arm_ros"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/dir")  # not absolute: ignored, as the XDG spec says
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert build_parser().parse_args(["annotate", "b"]).cache == tmp_path / "home" / ".cache" / "arm_ros"
    assert build_parser().parse_args(["annotate", "b", "--cache", "here"]).cache == Path("here")


# -- 6. cache keys and checkpoint kinds -------------------------------------------------------------------
def test_model_id_and_feature_key_cover_clip_weights(tmp_path):
    from arm_ros.model.checkpoint import save_checkpoint
    from arm_ros.model.config import ModelConfig
    from arm_ros.model.network import ArmModel
    from arm_ros.pipeline.engine import load_engine
    from arm_ros.testing.clip_random import save_random_clip

    clip = save_random_clip(tmp_path / "clip", seed=0)
    cfg = ModelConfig(encoder="clip", clip_path=str(clip), image_size=(32, 32), d_model=32, n_layers=1, n_heads=2)
    save_checkpoint(ArmModel(cfg), tmp_path / "ckpt")
    first = load_engine(tmp_path / "ckpt")
    shutil.rmtree(clip)
    save_random_clip(clip, seed=1)  # other CLIP weights behind the same clip_path
    second = load_engine(tmp_path / "ckpt")
    assert first.model_id != second.model_id and first.encoder.id != second.encoder.id


def test_model_id_covers_the_config(tmp_path):
    from arm_ros.model.checkpoint import model_id

    bundled = resolve_model(None)
    copy = tmp_path / bundled.name
    shutil.copytree(bundled, copy)
    assert model_id(copy) == model_id(bundled)  # the id names the contents, not the path
    meta = json.loads((copy / "config.json").read_text())
    meta["config"]["regress_fraction"] = 0.25  # changes progress reconstruction, not the weights
    (copy / "config.json").write_text(json.dumps(meta))
    assert model_id(copy) != model_id(bundled)


def test_part_key_covers_precision_preset_and_code_version(tmp_path, episode, monkeypatch):
    """A finished bag's part is reused only for the same precision, preset and annotation code."""
    from dataclasses import replace

    from arm_ros.core.presets import load_preset
    from arm_ros.core.sampling import Sampling
    from arm_ros.pipeline import annotate
    from arm_ros.pipeline.engine import load_engine

    preset = load_preset()
    engines = {p: load_engine(resolve_model(None), precision=p) for p in ("fp32", "bf16")}
    opts, sampling = annotate.AnnotateOptions(), Sampling()
    keys = {annotate._part_key(episode, engines[p], preset, opts, sampling) for p in engines}
    assert len(keys) == 2
    fp32 = annotate._part_key(episode, engines["fp32"], preset, opts, sampling)
    other = replace(preset, leader=("/elsewhere",), cameras={**preset.cameras, "high": "/other/high"})
    assert annotate._part_key(episode, engines["fp32"], other, opts, sampling) != fp32
    monkeypatch.setattr(annotate, "PART_VERSION", annotate.PART_VERSION + 1)
    assert annotate._part_key(episode, engines["fp32"], preset, opts, sampling) != fp32


def test_a_checkpoint_of_the_wrong_kind_is_refused(tmp_path):
    from arm_ros.pipeline.engine import load_engine
    from arm_ros.training.stage_baseline import load_stage_engine

    arm = resolve_model(None)
    with pytest.raises(ArmError, match="is an ARM model \\(--model\\), not a stage baseline"):
        load_stage_engine(arm)  # what `arm eval --baseline models/arm_sim_cnn` does
    stage = tmp_path / "stage"
    shutil.copytree(arm, stage)
    meta = json.loads((stage / "config.json").read_text())
    (stage / "config.json").write_text(json.dumps({**meta, "kind": "stage_baseline"}))
    with pytest.raises(ArmError, match="is a stage baseline from `arm train --stage-baseline` \\(--baseline\\), "
                                       "not an ARM model"):
        load_engine(stage)


def test_states_of_a_split_recording_match_the_source_exactly(tmp_path, episode, trossen):
    """Ticks at split boundaries use messages from both files (the causal window crosses the cut)."""
    bag = split_bag(episode, tmp_path / "rec", parts=6, metadata=False)
    split, _ = read(bag, trossen)
    whole, _ = read(episode, trossen)
    assert [t[0] for t in split] == [t[0] for t in whole]
    assert np.allclose([t[2] for t in split], [t[2] for t in whole])


# -- sidecars picked up by a shell glob (`arm label dir/*`) ----------------------------------------------
def test_sidecars_given_explicitly_are_skipped(tmp_path, episode):
    """`dir/*` expands to the bags and the project's sidecars beside them: the sidecars are not bags, and
    not errors either; any other file still is."""
    samples = sorted((ROOT / "bags").glob("*"))
    assert any(p.name.endswith(".truth.json") for p in samples)
    assert find_bags(samples) == [p for p in samples if p.is_dir()]
    shutil.copy(next(episode.glob("*.mcap")), tmp_path / "ep.mcap")
    sidecars = ["ep.labels.json", "ep.truth.json", "ep.fragment.json", "ep.policy.npz", ".arm-label.lock"]
    for name in sidecars:
        (tmp_path / name).write_text("{}")
    assert find_bags(sorted(tmp_path.iterdir())) == [tmp_path / "ep.mcap"]
    (tmp_path / "notes.json").write_text("{}")
    with pytest.raises(BagError, match="notes.json: not a bag"):
        find_bags(sorted(tmp_path.iterdir()))

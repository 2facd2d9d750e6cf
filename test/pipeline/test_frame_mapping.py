"""Frames a policy trainer can line up with its dataset: `--fps` resampling, mapping.json, the schema
metadata, `--dataset-episodes` length checks, and dataset-wide statistics reused with `--stats-from`."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from arm_ros.cli import main
from arm_ros.core.errors import ArmError
from arm_ros.core.resources import resolve_model
from arm_ros.core.time import stamp_ns
from arm_ros.io.lerobot import episode_lengths
from arm_ros.io.reader import Reader
from arm_ros.io.typestore import typestore
from arm_ros.model.checkpoint import model_id
from arm_ros.pipeline.weights import FrameWeights

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
CONTROL_TOPIC = "/follower_left/joint_states"  # trossen_aloha's first state topic


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    for name in NAMES:
        shutil.copytree(BAGS / name, root / name)
    return root


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def one(tmp_path_factory, bags, cache) -> Path:
    """The three sample bags annotated in one run (rule awbc, horizon 32)."""
    out = tmp_path_factory.mktemp("one")
    assert run([bags], out, cache) == 0
    return out


def run(paths, out, cache, *extra) -> int:
    return main(["annotate", *map(str, paths), "--preset", "trossen_aloha", "--out", str(out), "--no-plots",
                 "--no-mcap", "--cache", str(cache), *extra])


def control_stamps(bag: Path) -> np.ndarray:
    """Header stamps of every control message, read straight from the bag."""
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == CONTROL_TOPIC]
        return np.array([stamp_ns(typestore().deserialize_cdr(raw, c.msgtype).header.stamp)
                         for c, _, raw in r.messages(conns)], np.int64)


def weights_by_episode(out: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(out / "awbc_weights.parquet").to_pydict()
    eps = np.array(table["episode"])
    return {name: np.array(table["weight"])[eps == name] for name in dict.fromkeys(table["episode"])}


def test_fps_30_frames_match_a_30_fps_resampling(tmp_path, bags, cache):
    out = tmp_path / "out"
    assert run([bags], out, cache, "--fps", "30") == 0
    table = pq.read_table(out / "awbc_weights.parquet").to_pydict()
    mapping = json.loads((out / "mapping.json").read_text())
    assert mapping["fps"] == 30 and [e["episode"] for e in mapping["episodes"]] == NAMES
    for k, entry in enumerate(mapping["episodes"]):
        stamps = control_stamps(bags / entry["episode"])
        n = int((stamps.max() - stamps.min()) * 30 // 10**9) + 1  # every 1/30 s up to the last control message
        assert entry == {"episode_index": k, "episode": entry["episode"], "bag": str(bags / entry["episode"]),
                         "t0_ns": int(stamps.min()), "fps": 30.0, "frames": n, "topic": CONTROL_TOPIC,
                         "stamp_source": "header", "index_from": entry["index_from"],
                         "index_to": entry["index_from"] + n}
        rows = np.array(table["episode_index"]) == k
        t = np.array(table["t_ns"])[rows]
        frame_index = np.array(table["frame_index"])[rows]
        assert np.array_equal(frame_index, np.arange(n))
        assert np.array_equal(frame_index, np.round((t - entry["t0_ns"]) * 30 / 1e9).astype(int))
        assert np.abs(np.diff(t) - 1e9 / 30).max() <= 1  # a fixed rate, to the nanosecond
    assert table["index"] == list(range(mapping["frames"]))
    meta = pq.read_schema(out / "sarm_progress.parquet").metadata
    model = resolve_model(None)
    assert meta[b"reward_model_path"].decode() == str(model) and meta[b"model_id"].decode() == model_id(model)
    assert meta[b"fps"] == b"30"


def test_default_frames_are_the_control_messages(tmp_path, bags, cache):
    out = tmp_path / "out"
    assert run([bags / NAMES[1]], out, cache) == 0
    (entry,) = json.loads((out / "mapping.json").read_text())["episodes"]
    table = pq.read_table(out / "awbc_weights.parquet").to_pydict()
    assert entry["fps"] is None and np.array_equal(table["t_ns"], control_stamps(bags / NAMES[1]))
    assert pq.read_schema(out / "sarm_progress.parquet").metadata[b"fps"] == b""


def write_episodes_parquet(root: Path, lengths: list[int]) -> Path:
    """A LeRobot v3 dataset's meta/episodes table (the columns RA-BC training reads)."""
    ends = np.cumsum(lengths)
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": list(range(len(lengths))), "length": lengths,
                             "dataset_from_index": (ends - lengths).tolist(), "dataset_to_index": ends.tolist()}),
                   path)
    return root


def test_dataset_episode_lengths_are_checked(tmp_path, bags, cache, capsys):
    first = tmp_path / "first"
    assert run([bags], first, cache, "--fps", "30") == 0
    lengths = [e["frames"] for e in json.loads((first / "mapping.json").read_text())["episodes"]]
    dataset = write_episodes_parquet(tmp_path / "dataset", lengths)
    assert run([bags], tmp_path / "ok", cache, "--fps", "30", "--dataset-episodes", str(dataset)) == 0

    wrong = tmp_path / "lengths.csv"
    with wrong.open("w", newline="") as f:
        csv.writer(f).writerows([["episode_index", "length"], [0, lengths[0]], [1, lengths[1] + 3], [2, lengths[2]]])
    capsys.readouterr()
    refused = tmp_path / "refused"
    assert run([bags], refused, cache, "--fps", "30", "--dataset-episodes", str(wrong)) == 2
    err = capsys.readouterr().err
    assert f"episode 1 (episode_0901_drop) has {lengths[1] + 3} frames in the dataset but {lengths[1]} here" in err
    assert len([line for line in err.splitlines() if "error" in line]) == 1 and "Traceback" not in err
    assert not any(refused.glob("*.parquet")) and not (refused / "mapping.json").exists()  # nothing written
    # the same dataset at the control rate is refused too: its frames are not one per message
    assert run([bags], tmp_path / "rate", cache, "--dataset-episodes", str(dataset)) == 2


def test_stats_from_gives_the_weights_of_one_run(tmp_path, bags, cache, one, capsys):
    """The three bags in one run, or split over runs that share its statistics: the same weights."""
    whole = weights_by_episode(one)
    assert run([bags / NAMES[0], bags / NAMES[2]], tmp_path / "a", cache, "--stats-from", str(one)) == 0
    assert run([bags / NAMES[1]], tmp_path / "b", cache, "--stats-from", str(one)) == 0
    split = {**weights_by_episode(tmp_path / "a"), **weights_by_episode(tmp_path / "b")}
    for name in NAMES:
        assert np.max(np.abs(split[name] - whole[name])) <= 1e-6
    stats = json.loads((tmp_path / "b" / "awbc_stats.json").read_text())
    assert stats["episodes"] == NAMES and stats["source"] == str(one / "awbc_stats.json")
    assert stats == {**json.loads((one / "awbc_stats.json").read_text()), "source": stats["source"]}
    # without them, the drop alone is weighed on its own scale (L_mean = its length, its own mu and sigma)
    assert run([bags / NAMES[1]], tmp_path / "alone", cache) == 0
    assert np.max(np.abs(weights_by_episode(tmp_path / "alone")[NAMES[1]] - whole[NAMES[1]])) > 0.05
    capsys.readouterr()
    assert run([bags / NAMES[1]], tmp_path / "c", cache, "--stats-from", str(one), "--rule", "rabc") == 2
    assert "awbc_stats.json: statistics are for --rule awbc --horizon 32" in capsys.readouterr().err


def test_frame_weights_serve_a_training_batch_by_index(one):
    table = pq.read_table(one / "awbc_weights.parquet").to_pydict()
    weights = FrameWeights(one / "awbc_weights.parquet")
    index = [0, 700, 2000, 10**7]  # the last is no frame of the set: fallback weight
    w, stats = weights.compute_batch_weights({"index": torch.tensor(index)})
    raw = np.array([table["weight"][0], table["weight"][700], table["weight"][2000], 1.0], np.float32)
    assert np.allclose(w.numpy(), raw * 4 / raw.sum(), atol=1e-5)  # LeRobot's rescaling to the batch size
    assert stats["raw_mean_weight"] == pytest.approx(raw.mean()) and stats["num_full_weight"] == int((raw == 1).sum())


def test_episode_lengths_from_each_format(tmp_path):
    root = write_episodes_parquet(tmp_path / "v3", [5, 7, 3])
    assert episode_lengths(root) == episode_lengths(root / "meta" / "episodes") == [5, 7, 3]
    v2 = tmp_path / "v2" / "meta"
    v2.mkdir(parents=True)
    (v2 / "episodes.jsonl").write_text("".join(json.dumps({"episode_index": i, "tasks": ["t"], "length": n}) + "\n"
                                               for i, n in ((1, 4), (0, 9))))
    assert episode_lengths(tmp_path / "v2") == [9, 4]  # ordered by episode_index
    (tmp_path / "plain.csv").write_text("length\n10\n11\n")
    assert episode_lengths(tmp_path / "plain.csv") == [10, 11]
    (tmp_path / "bad.csv").write_text("frames\n10\n")
    with pytest.raises(ArmError, match="bad.csv: no 'length' column"):
        episode_lengths(tmp_path / "bad.csv")
    (tmp_path / "gap.csv").write_text("episode_index,length\n0,3\n2,4\n")
    with pytest.raises(ArmError, match="gap.csv: episode_index must run 0..1"):
        episode_lengths(tmp_path / "gap.csv")

"""`arm annotate DATASET --into-dataset` on test/data/lerobot_tiny (a LeRobot-written dataset, see
test/io/test_lerobot_dataset.py): sarm_progress.parquet lands in the dataset root on the dataset's own frames
and global `index`, atomically, and nothing else in the dataset is touched; the usual outputs go to --out."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pyarrow.parquet as pq
from arm_ros.cli import main

TINY = Path(__file__).resolve().parents[1] / "data" / "lerobot_tiny"
TASK = "transfer the cube from the right gripper to the left gripper"


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


def annotate(root: Path | str, out: Path, cache: Path, *extra: str) -> int:
    return main(["annotate", *str(root).split(), "--preset", "lerobot_aloha", "--out", str(out), "--cache", str(cache),
                 "--no-plots", "--no-mcap", "--task", TASK, *extra])


def test_into_dataset_writes_sarm_progress_by_the_dataset_index_and_nothing_else(tmp_path):
    root = shutil.copytree(TINY, tmp_path / "ds")
    before = hashes(root)
    assert annotate(root, tmp_path / "out", tmp_path / "cache", "--into-dataset") == 0
    after = hashes(root)
    assert set(after) - set(before) == {"sarm_progress.parquet"}  # no temporary left, no other file
    assert {k: after[k] for k in before} == before  # every input file as it was
    table = pq.read_table(root / "sarm_progress.parquet")
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet",
                         columns=["index", "episode_index", "frame_index"]).to_pydict()
    ours = table.to_pydict()
    assert {k: ours[k] for k in data} == data  # the dataset's own frames, episodes and global index
    assert table.schema.metadata[b"fps"] == b"10"
    out = pq.read_table(tmp_path / "out" / "sarm_progress.parquet").to_pydict()
    assert out["progress_sparse"] == ours["progress_sparse"]  # --out has the same table
    assert not (tmp_path / "ds.episodes").exists()  # no sidecar written without --emit-labels


def test_into_dataset_refuses_inputs_that_are_not_one_dataset(tmp_path, capsys):
    a, b = shutil.copytree(TINY, tmp_path / "a"), shutil.copytree(TINY, tmp_path / "b")
    assert annotate(f"{a} {b}", tmp_path / "out", tmp_path / "cache", "--into-dataset") == 2
    assert "--into-dataset writes into one LeRobot dataset, but the inputs are episodes of 2 datasets" in \
        capsys.readouterr().err
    assert not (a / "sarm_progress.parquet").exists() and not (b / "sarm_progress.parquet").exists()


def test_labels_of_dataset_episodes_go_beside_the_dataset_not_into_it(tmp_path):
    from arm_ros.core.labels import labels_task
    from arm_ros.io.discover import find_bags
    from arm_ros.labeler.episodes import labels_dest

    root = shutil.copytree(TINY, tmp_path / "ds")
    episode = find_bags([root])[2]
    dest = labels_dest(episode)
    assert dest == tmp_path / "ds.episodes" / "ds_episode_000002.labels.json"
    dest.parent.mkdir()
    dest.write_text('{"task": "labelled task"}')
    assert labels_task(episode) == "labelled task"  # found where arm label writes it, above the dataset's own
    assert find_bags([root])[2] == episode  # the sidecar folder is no dataset and no bag


def test_into_dataset_refuses_some_episodes_only(tmp_path, capsys):
    from arm_ros.io.discover import find_bags

    root = shutil.copytree(TINY, tmp_path / "ds")
    assert annotate(find_bags([root])[1], tmp_path / "out", tmp_path / "cache", "--into-dataset") == 2
    assert "--into-dataset writes the progress of all its 3 episodes; 2 are not among the inputs" in \
        capsys.readouterr().err
    assert not (root / "sarm_progress.parquet").exists()

"""`arm label` on a LeRobot dataset (test/data/lerobot_tiny), run as a user runs it: its episodes are
labelled like bags, and their labels are saved beside the dataset, in `<root>.episodes/`, never in it."""
from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "labeler"))
from labelkit import call, put_labels, LabelServer  # noqa: E402

TINY = Path(__file__).resolve().parents[1] / "data" / "lerobot_tiny"


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_label_saves_a_dataset_episode_beside_the_dataset(tmp_path):
    root = shutil.copytree(TINY, tmp_path / "ds")
    before = hashes(root)
    server = LabelServer([str(root), "--preset", "lerobot_aloha", "--cache", str(tmp_path / "cache"),
                          "--image-size", "32", "24"], tmp_path)
    try:
        base = server.url.split("?")[0].rstrip("/")
        token = server.url.split("token=")[1]
        episodes = call(f"{base}/api/episodes", token=token).json()
        names = [e["name"] for e in (episodes["episodes"] if isinstance(episodes, dict) else episodes)]
        assert names == [f"ds_episode_{k:06d}" for k in range(3)]
        detail = call(f"{base}/api/episodes/2", token=token).json()
        reply = put_labels(base, 2, [1, 0], True, detail["etag"], token=token)
        assert reply.status == 200, reply.body
    finally:
        server.stop()
    saved = json.loads((tmp_path / "ds.episodes" / "ds_episode_000002.labels.json").read_text())
    assert saved["labels"] == [1, 0] and saved["task"] == "stack the cubes"
    assert hashes(root) == before

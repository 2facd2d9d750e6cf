"""`arm label --task`: the labels file names the episode's instruction; without the flag the bag's own
(metadata.yaml) is written, and an existing file's task is kept unless the flag says otherwise."""
from __future__ import annotations

from arm_ros.core.labels import load_labels
from arm_ros.core.presets import load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.core.tasks import TaskChoice
from arm_ros.labeler.episodes import LabelSession
from arm_ros.testing.tasks import set_bag_task


def session(bag, cache, task=None):
    return LabelSession.open([bag], load_preset("trossen_aloha"), Sampling(), cache_dir=cache,
                             tasks=TaskChoice(task))


def save_all_stagnant(s: LabelSession) -> None:
    episode = s.episode(0)
    labels = [0 if ok else None for ok in episode.labelable]
    s.save(0, labels, True, s.current(0)[2])


def test_the_labels_file_names_the_task(bag, tmp_path):
    cache = tmp_path / "cache"
    set_bag_task(bag, "transfer the cube")
    s = session(bag, cache)
    save_all_stagnant(s)
    dest = s.episode(0).dest
    assert load_labels(dest).task == "transfer the cube"  # the bag's metadata.yaml
    set_bag_task(bag, "something else")
    save_all_stagnant(session(bag, cache))
    assert load_labels(dest).task == "transfer the cube"  # the file's own wins over the metadata
    save_all_stagnant(session(bag, cache, "insert the peg"))
    assert load_labels(dest).task == "insert the peg"  # --task wins over both

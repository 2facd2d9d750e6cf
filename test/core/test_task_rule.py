"""Where an episode's instruction comes from (core.tasks): each level wins over the next, the task map's
forms and the one-line refusals; the labels file's optional task field."""
from __future__ import annotations

import json

import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_task, load_labels, write_labels
from arm_ros.core.tasks import TaskChoice, resolve_task

KNOWN = ("fold the towel", "insert the peg")


def resolve(choice=TaskChoice(), labels=None, metadata=None, known=KNOWN, required=True):
    return resolve_task("ep_1", "/data/insertion/ep_1", choice, labels, lambda: metadata, known, required)


def test_each_level_wins_over_the_next():
    choice = TaskChoice("given", (("ep_1", "mapped"),))
    assert resolve(choice, "labels", "metadata") == "given"
    assert resolve(TaskChoice(None, choice.mapping), "labels", "metadata") == "mapped"
    assert resolve(TaskChoice(), "labels", "metadata") == "labels"
    assert resolve(TaskChoice(), None, "metadata") == "metadata"
    assert resolve(TaskChoice(), None, None, known=("only",)) == "only"


def test_metadata_is_read_only_when_the_levels_above_say_nothing():
    def boom():
        raise AssertionError("metadata.yaml read although the labels named the task")

    assert resolve_task("ep_1", "ep_1", TaskChoice(), "labels", boom, KNOWN) == "labels"


def test_several_known_tasks_and_none_found_is_one_line_naming_the_bag_and_the_tasks():
    with pytest.raises(ArmError) as err:
        resolve()
    text = str(err.value)
    assert "\n" not in text and text.startswith("/data/insertion/ep_1: no task instruction")
    assert all(t in text for t in KNOWN)
    assert resolve(required=False) is None
    with pytest.raises(ArmError, match="no checkpoint task to fall back on"):
        resolve(known=())


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_task_map_exact_name_beats_a_glob_and_globs_match_name_or_path(tmp_path, suffix):
    entries = {"ins*": "insert the peg", "*/towels/*": "fold the towel", "ins_7": "insert it twice"}
    path = tmp_path / f"tasks{suffix}"
    path.write_text(json.dumps(entries) if suffix == ".json" else
                    "".join(f"'{k}': {v}\n" for k, v in entries.items()))
    choice = TaskChoice.of(None, path)
    assert choice.mapped("ins_7", "/x/ins_7") == "insert it twice"  # exact, though a glob comes first
    assert choice.mapped("ins_8", "/x/ins_8") == "insert the peg"
    assert choice.mapped("ep_3", "/lab/towels/ep_3") == "fold the towel"
    assert choice.mapped("ep_3", "/lab/cubes/ep_3") is None


@pytest.mark.parametrize("text, match", [("[a, b]", "a mapping of bag name"), ("", "got nothing"),
                                         ("ep_1: ''", "entry 'ep_1'"), ("a: [1", "cannot read the task map")])
def test_a_bad_task_map_is_one_line_naming_the_file(tmp_path, text, match):
    path = tmp_path / "tasks.yaml"
    path.write_text(text)
    with pytest.raises(ArmError, match=match) as err:
        TaskChoice.of(None, path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)
    with pytest.raises(ArmError, match="empty"):
        TaskChoice.of("  ")


def test_labels_file_task_is_optional_and_round_trips(tmp_path):
    old = write_labels(tmp_path / "a.labels.json", "a", [0, 1, 2], [1, 0], True, "human")
    assert "task" not in json.loads(old.read_text()) and load_labels(old).task is None
    new = write_labels(tmp_path / "b.labels.json", "b", [0, 1, 2], [1, None], True, "human", task="insert the peg")
    assert load_labels(new).task == "insert the peg"
    np.testing.assert_array_equal(load_labels(new).labels, [1, -2])
    bag = tmp_path / "b"
    assert labels_task(bag) == "insert the peg" and labels_task(tmp_path / "a") is None
    bad = tmp_path / "c.labels.json"
    bad.write_text(json.dumps({**json.loads(new.read_text()), "task": 3}))
    with pytest.raises(ArmError, match="task must be a non-empty instruction"):
        load_labels(bad)

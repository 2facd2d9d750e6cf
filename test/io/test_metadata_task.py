"""A bag's instruction in its rosbag2 metadata.yaml (`custom_data: {task: ...}`), and the whole order
of core.tasks over real bag folders and labels files."""
from __future__ import annotations

import pytest

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_task, write_labels
from arm_ros.core.tasks import TaskChoice
from arm_ros.io.discover import bag_task, metadata_task
from arm_ros.io.reader import EpisodeReader
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic
from arm_ros.testing.tasks import set_bag_task


@pytest.fixture()
def bag(tmp_path, trossen):
    return write_synthetic(tmp_path / "ep_1", trossen, SyntheticSpec(duration_s=2.0))


def test_custom_data_task_is_read_and_the_bag_still_opens(bag, trossen):
    assert metadata_task(bag) is None  # custom_data: null
    set_bag_task(bag, "insert the peg into the socket")
    assert metadata_task(bag) == "insert the peg into the socket"
    with EpisodeReader(bag, trossen) as reader:  # rosbags reads the metadata with the entry
        assert len(list(reader.ticks())) >= 2
    assert metadata_task(bag / "ep_1.mcap") == "insert the peg into the socket"  # a file its metadata lists
    assert metadata_task(bag.parent / "other.mcap") is None


def test_a_bad_custom_data_task_is_one_line_naming_the_file(bag):
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("custom_data: null", "custom_data:\n    task: ''"))
    with pytest.raises(ArmError, match="custom_data.task must be a non-empty instruction") as err:
        metadata_task(bag)
    assert str(meta) in str(err.value)


def test_the_order_over_a_real_bag(bag, tmp_path):
    known = ("insert the peg", "transfer the cube")
    with pytest.raises(ArmError, match="no task instruction"):
        bag_task(bag, TaskChoice(), known)
    set_bag_task(bag, "from metadata")
    assert bag_task(bag, TaskChoice(), known) == "from metadata"
    write_labels(tmp_path / "ep_1.labels.json", "ep_1", [0, 1], [1], True, "human", task="from labels")
    assert bag_task(bag, TaskChoice(), known, labels_task(bag)) == "from labels"
    task_map = tmp_path / "tasks.yaml"
    task_map.write_text("'ep_*': from the map\n")
    assert bag_task(bag, TaskChoice.of(None, task_map), known, labels_task(bag)) == "from the map"
    assert bag_task(bag, TaskChoice.of("given", task_map), known, labels_task(bag)) == "given"

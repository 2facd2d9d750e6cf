"""The labels format: the completion target of a person's labels, files read back, bad files named,
and which labels a bag trains on (human over pseudo, --labels folders before the bag's own)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import (
    EpisodeLabels,
    candidate_paths,
    completion_from_labels,
    labels_from_progress,
    labels_path,
    load_labels,
    write_labels,
)
from arm_ros.training.config import LabelOptions
from arm_ros.training.dataset import choose_labels

U = EpisodeLabels.UNLABELLED
BAGS = Path(__file__).resolve().parents[2] / "bags"


@pytest.mark.parametrize("labels, success, expected", [
    ([1, 1, 0, 1, 0, 0], True, [0, 0, 0, 0, 1, 1, 1]),  # complete once nothing moves any more
    ([1, -1, 1, 1, 0], True, [0, 0, 0, 0, 1, 1]),  # a regression is movement too
    ([0, 1, 1, 1], True, [0, 0, 0, 0, 1]),  # progress up to the end: only the last tick
    ([1, 0, U, 0], True, [0, 0, 0, 1, 1]),  # an unlabelled interval may hide movement
    ([0, 0, 0], True, [1, 1, 1, 1]),  # nothing ever moves (the anchor rule ignores a run from tick 0)
    ([1, 1, 0, 0], False, [0, 0, 0, 0, 0]),  # failed episodes never complete
])
def test_completion_target_of_labels_without_progress(labels, success, expected):
    assert completion_from_labels(np.array(labels), success).tolist() == expected


def test_labelling_rule_from_progress():
    assert labels_from_progress(np.array([0, 0.1, 0.11, 0.05, 0.3, 0.3])).tolist() == [1, 0, -1, 1, 0]


def test_round_trip_and_which_completion_target(tmp_path):
    ticks = [0, 10, 20, 30, 40]
    path = write_labels(tmp_path / "a.labels.json", "a", ticks, [1, None, 1, 0], True, "pseudo",
                        confidence=[0.95, np.nan, 0.91, 0.99])
    lab = load_labels(path)
    assert lab.labels.tolist() == [1, U, 1, 0] and lab.source == "pseudo" and lab.path == path
    assert np.isnan(lab.confidence[1]) and lab.confidence[0] == pytest.approx(0.95)
    assert lab.completion.tolist() == [0, 0, 0, 1, 1]  # derived: the person gave no progress
    write_labels(path, "a", ticks, [1, 1, 1, 0], True, "human", completion=[0, 0, 0, 0, 1])
    assert load_labels(path).completion.tolist() == [0, 0, 0, 0, 1]  # explicit completion wins
    write_labels(path, "a", ticks, [1, 1, 1, 0], True, "sim", progress=[0, 0.3, 0.6, 1.0, 1.0])
    assert load_labels(path).completion.tolist() == [0, 0, 0, 1, 1]  # progress >= 1 - eps
    with pytest.raises(ValueError, match="source"):
        write_labels(path, "a", ticks, [1, 1, 1, 0], True, "robot")


@pytest.mark.parametrize("body, match", [
    ({"tick_ns": [0, 1, 2], "labels": [1], "success": True}, "1 labels for 3 ticks"),
    ({"tick_ns": [0, 1, 2], "labels": [1, 2], "success": True}, "must be -1, 0, \\+1 or null"),
    ({"tick_ns": [0, 1, 2], "labels": [1, "1"], "success": True}, "must be -1, 0, \\+1 or null"),
    ({"tick_ns": [0, 1, 2], "labels": [1, 0], "success": True, "source": "robot"}, "source must be one of"),
    ({"tick_ns": [0, 1, 2], "labels": [1, 0], "success": True, "progress": [0, 1]}, "2 progress values for 3"),
    ({"tick_ns": [0, 1, 2], "labels": [1, 0], "success": True, "confidence": ["x", 1]}, "confidence must be"),
    ({"tick_ns": [0, 1, 2], "labels": [1, 0]}, "not a labels file \\(KeyError"),
    ([1, 2], "not a labels file"),
])
def test_bad_files_are_named_in_one_line(tmp_path, body, match):
    path = tmp_path / "x.labels.json"
    path.write_text(json.dumps(body))
    with pytest.raises(ArmError, match=match) as err:
        load_labels(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def _labels(path: Path, source: str, labels: list) -> Path:
    truth = load_labels(labels_path(BAGS / "episode_0901_drop"))
    labels = labels + [0] * (len(truth.labels) - len(labels))
    return write_labels(path, truth.episode, truth.tick_ns, labels, truth.success, source,
                        confidence=[0.6] + [0.99] * (len(labels) - 1) if source == "pseudo" else None)


def test_human_labels_win_over_pseudo_labels_wherever_they_are(tmp_path):
    bag = tmp_path / "bags" / "episode_0901_drop"
    shutil.copytree(BAGS / "episode_0901_drop", bag)  # no truth beside it
    pseudo = _labels(tmp_path / "pseudo" / "episode_0901_drop.labels.json", "pseudo", [1, 1])
    assert choose_labels(bag, LabelOptions([pseudo.parent])).source == "pseudo"
    human = _labels(bag.parent / "episode_0901_drop.labels.json", "human", [-1])
    assert candidate_paths(bag, [pseudo.parent]) == [pseudo, human]  # folders first, then beside the bag
    assert choose_labels(bag, LabelOptions([pseudo.parent])).path == human  # ... but a person's labels win
    other = _labels(tmp_path / "other" / "episode_0901_drop.labels.json", "human", [0])
    assert choose_labels(bag, LabelOptions([other.parent, pseudo.parent])).path == other  # first folder
    human.unlink()
    kept = choose_labels(bag, LabelOptions([pseudo.parent], pseudo_confidence=0.9))
    assert kept.labels[0] == U and kept.labels[1] == 1  # below the confidence threshold: unlabelled
    assert choose_labels(tmp_path / "bags" / "nothing", LabelOptions([pseudo.parent])) is None


def test_regressive_pseudo_labels_can_pass_a_lower_bar(tmp_path):
    """--pseudo-regress-confidence: a regression at probability 0.6 is kept, a progressive or stagnant
    interval at 0.6 is not; without it every class meets --pseudo-confidence."""
    bag = tmp_path / "bags" / "episode_0901_drop"
    shutil.copytree(BAGS / "episode_0901_drop", bag)
    truth = load_labels(labels_path(BAGS / "episode_0901_drop"))
    n = len(truth.labels)
    labels = [-1, 1, 0, -1] + [0] * (n - 4)
    confidence = [0.6, 0.6, 0.6, 0.4] + [0.99] * (n - 4)
    write_labels(tmp_path / "pseudo" / "episode_0901_drop.labels.json", truth.episode, truth.tick_ns, labels,
                 False, "pseudo", confidence=confidence)
    kept = choose_labels(bag, LabelOptions([tmp_path / "pseudo"], pseudo_confidence=0.9)).labels
    assert kept[:4].tolist() == [U, U, U, U] and (kept[4:] == 0).all()
    kept = choose_labels(bag, LabelOptions([tmp_path / "pseudo"], pseudo_confidence=0.9,
                                           pseudo_regress_confidence=0.5)).labels
    assert kept[:4].tolist() == [-1, U, U, U] and (kept[4:] == 0).all()
    kept = choose_labels(bag, LabelOptions([tmp_path / "pseudo"])).labels  # no bar: what the file holds
    assert kept[:4].tolist() == [-1, 1, 0, -1]

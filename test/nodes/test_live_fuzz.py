"""Malformed messages mixed into good streams (issue 25): reward_node over real DDS, beside a CPU hog, fed
one play of a sample bag with bad messages of every kind on every topic they apply to, neither crashes nor
stalls, counts each in /diagnostics by topic and kind, logs each (topic, kind) once, and publishes every
tick as `arm annotate --mode causal` gives it on the clean bag; offline, the bag with those messages
written in annotates as the clean one. bench/live_fuzz_bench.py is the 10-minute version."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arm_ros.testing import load
from arm_ros.testing.fuzz import (
    bag_plan,
    judge,
    offline_annotation,
    run_live_fuzz,
    with_bad_messages,
    with_raw_camera,
)

ROOT = Path(__file__).resolve().parents[2]
PUBLISHER = ROOT / "bench" / "live_fuzz_publisher.py"
HIGH = "/cam_high/camera/color/image_rect_raw"  # raw Images in the clean bag; the wrist cameras stay compressed
PER_KIND = 3


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return with_raw_camera(ROOT / "bags" / "episode_0901_drop", tmp_path_factory.mktemp("fuzz") / "clean", HIGH)


@pytest.fixture(scope="module")
def offline(clean, tmp_path_factory, trossen):
    return offline_annotation(clean, tmp_path_factory.mktemp("offline"), trossen)


@pytest.fixture
def cpu_hog():
    """Another process keeping one core busy for the test's length, as camera drivers and a recorder do."""
    with load.cpu_hog(bound_s=300) as proc:
        yield proc


def test_a_bag_recorded_with_bad_messages_annotates_as_the_clean_one(clean, offline, tmp_path, trossen):
    events = bag_plan(clean, trossen, PER_KIND, seed=1)
    assert {e.kind for e in events} >= {"image_geometry", "compressed_truncated", "state_count", "stamp_future"}
    got = offline_annotation(with_bad_messages(clean, tmp_path / "bad", events), tmp_path, trossen)
    assert offline.valid.all() and len(offline.tick_ns) == 14
    for name in ("tick_ns", "valid", "newest_ns", "probs", "completion", "progress", "window_start", "frame_ns"):
        assert np.array_equal(getattr(got, name), getattr(offline, name), equal_nan=True), name
    planned = {(e.topic, e.kind) for e in events}
    warned = [(topic, kind) for w in got.warnings if "passed over" in w for topic, kind in planned
              if f" {topic} at " in w and f"({kind}); such" in w]
    assert warned and len(warned) == len(set(warned)) == len([w for w in got.warnings if "passed over" in w]), \
        got.warnings  # the latest messages of some ticks were bad: each (topic, kind) warned about once


@pytest.mark.ros
def test_reward_node_under_fuzz_drops_counts_and_logs_each_kind_and_equals_offline(clean, offline, tmp_path,
                                                                                      cpu_hog):
    run = run_live_fuzz(clean, tmp_path, PUBLISHER, plays=1, per_kind=PER_KIND, seed=0, timeout_s=150)
    verdict = judge(run, offline)
    assert run.alive, run.log[-3000:]
    assert verdict.ticks_published == verdict.ticks_expected == 14, (verdict, run.log[-3000:])
    assert verdict.ticks_equal == 14, (verdict.unequal, run.log[-3000:])
    assert verdict.stalls == 0 and verdict.worst_gap_s <= 2.0, verdict.worst_gap_s
    assert len(verdict.sent) == 22 and set(verdict.sent.values()) == {PER_KIND}  # 3 cameras x 4 + 2 arms x 5
    assert verdict.counted == verdict.sent, run.log[-3000:]  # reliable publishers, deep queues: none lost
    assert set(verdict.logged.values()) == {1}, {k: n for k, n in verdict.logged.items() if n != 1}
    assert "Traceback" not in run.log and "tick failed" not in run.log, run.log[-3000:]

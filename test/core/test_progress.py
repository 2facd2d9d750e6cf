"""Global progress reconstruction, the anchor rule and the success rule on hand-built cases."""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.core.progress import (
    RunningProgress,
    accumulate,
    anchor_tick,
    class_weights,
    final_state_success,
    label_progress,
    motion_sizes,
    reconstruct,
    reconstruct_predictions,
    success_threshold,
)

P, S, R = [0, 0, 1], [0, 1, 0], [1, 0, 0]


def probs(*rows):
    return np.array(rows, dtype=np.float64)


def test_completion_anchors_at_one_and_start_is_zero():
    p = probs(P, P, P, P, S)
    comp = np.array([0, 0, 0, 0, 0.9, 0.95])
    out = reconstruct(p, comp, ref_steps=10)
    assert out[0] == 0 and out[4] == 1 and out[5] == 1
    assert np.allclose(out[:5], [0, 0.25, 0.5, 0.75, 1.0])


def test_a_drop_makes_progress_dip_and_recover():
    p = probs(P, P, P, P, R, P, P, P, P)
    comp = np.zeros(10)
    comp[-1] = 0.9
    out = reconstruct(p, comp, ref_steps=6, regress_fraction=0.5)
    assert np.isclose(out[5], out[4] / 2)  # the regressive second loses half the progress
    assert out[4] > out[5]
    assert out[-1] == 1 and np.all(np.diff(out[5:]) > 0)


def test_a_stall_keeps_progress_flat():
    p = probs(P, P, S, S, S, P, P)
    comp = np.zeros(8)
    comp[-1] = 1
    out = reconstruct(p, comp, ref_steps=4)
    assert out[2] == out[3] == out[4] == out[5]
    assert out[-1] == 1


def test_failed_episode_is_scaled_by_reference_steps():
    p = probs(P, P, P, S, R)
    out = reconstruct(p, np.zeros(6), ref_steps=10, regress_fraction=0.5)
    assert np.allclose(out, [0, 0.1, 0.2, 0.3, 0.3, 0.15])


def test_progress_stays_in_unit_interval():
    out = reconstruct(probs(R, R, P, P, P, P), np.zeros(7), ref_steps=2)
    assert out.min() == 0 and out.max() == 1


def test_expected_vs_argmax_accumulation():
    p = probs([0, 0, 1], [0.2, 0.3, 0.5])
    assert np.allclose(class_weights(p, "expected")[1], [0.2, 0.5])
    assert np.allclose(class_weights(p, "argmax")[1], [0, 1])
    assert np.allclose(accumulate(p, 0.5, "expected"), [0, 1, 1 * (1 - 0.5 * 0.2) + 0.5])
    assert np.allclose(accumulate(probs([0, 0, 1], [0.6, 0.3, 0.1]), 0.5, "argmax"), [0, 1, 0.5])
    with pytest.raises(ValueError):
        class_weights(p, "median")


def test_fragment_counts_back_from_the_anchor():
    """A DAgger fragment picks up mid-task: its start is not 0."""
    p = probs(P, P, P)
    comp = np.array([0, 0, 0, 0.9])
    out = reconstruct(p, comp, ref_steps=10, fragment=True)
    assert np.allclose(out, [0.7, 0.8, 0.9, 1.0])
    # without an anchor, a fragment continues from a given start
    assert np.allclose(reconstruct(p, np.zeros(4), 10, fragment=True, start=0.5), [0.5, 0.6, 0.7, 0.8])


def test_after_completion_only_losses_count():
    p = probs(P, P, P, R)
    comp = np.array([0, 0, 0.9, 0.8, 0.1])
    out = reconstruct(p, comp, ref_steps=10, regress_fraction=0.5)
    assert out[2] == 1 and out[3] == 1 and out[4] == 0.25  # raw 3 -> 1.5 below the best, scale 2


def test_running_progress_snaps_clamps_and_resets():
    run = RunningProgress(ref_steps=4, regress_fraction=1.0, hold=1)
    assert run.update(None, 0.0) == 0.0
    assert run.update(np.array(P), 0.0) == 0.25
    assert run.update(np.array(R), 0.0) == 0.0  # everything lost
    assert run.update(np.array(R), 0.0) == 0.0  # never below 0
    assert run.update(np.array(S), 0.7) == 1.0  # confident completion
    assert run.update(np.array(P), 0.9) == 1.0  # never above 1
    run.reset()
    assert run.value == 0.0


def test_running_progress_withdraws_the_snap_when_completion_is_lost():
    """A long task's stage end held complete for two ticks reads 1, and the next tick under the
    threshold reads the progress accumulated so far again (the task went on), as the stages after add
    to it; the progress of a fragment starts where the policy left it."""
    run = RunningProgress(ref_steps=6, regress_fraction=0.5, mode="argmax")
    run.update(None, 0.0)
    assert [run.update(np.array(P), 0.0) for _ in range(2)] == pytest.approx([1 / 6, 2 / 6])
    assert [run.update(np.array(S), c) for c in (0.6, 0.6, 0.6)] == pytest.approx([2 / 6, 1, 1])  # the stage end
    assert run.update(np.array(P), 0.1) == pytest.approx(3 / 6), "the task went on: the stage after it counts"
    assert run.update(np.array(R), 0.1) == pytest.approx(1.5 / 6)  # a regression loses half the progress
    run.reset(start=0.5)
    assert run.update(None, 0.0) == 0.5 and run.update(np.array(P), 0.0) == pytest.approx(0.5 + 1 / 6)


def test_one_completion_spike_does_not_anchor():
    """A false positive mid-episode (one tick) no longer pins progress at 1 from then on."""
    p = probs(P, P, S, P, P, P, S, S)
    spike = np.array([0, 0, 0.9, 0, 0, 0, 0, 0, 0])
    assert anchor_tick(spike) is None
    assert np.allclose(reconstruct(p, spike, ref_steps=5), np.clip(accumulate(p, 0.5) / 5, 0, 1))
    held = np.array([0, 0, 0, 0, 0, 0.8, 0.9, 0.1, 0.9])
    assert anchor_tick(held) == 5  # two ticks in a row; one tick below does not lose it
    assert anchor_tick(held, hold=3) == 8  # configurable: then only the run at the end anchors
    out = reconstruct(p, held, ref_steps=50)
    assert np.allclose(out[:6], [0, 0.25, 0.5, 0.5, 0.75, 1])  # 4 steps up to the anchor


def test_anchor_at_the_first_tick_is_ignored():
    p = probs(P, P, P, P)
    early = np.array([0.9, 0.9, 0.2, 0.1, 0.0])
    assert anchor_tick(early) is None
    out = reconstruct(p, early, ref_steps=8)
    assert np.allclose(out, [0, 0.125, 0.25, 0.375, 0.5])  # scaled by the reference, not pinned at 1
    assert anchor_tick(np.array([0.9, 0.9, 0.1, 0.9, 0.9])) == 3  # a later run still anchors


def test_a_run_that_completion_leaves_does_not_anchor():
    """The long task's stages end alike (docs/training.md, "Three tasks, one checkpoint"): completion
    held at the end of stage 2, then the task went on and ended complete. The run it left is no end."""
    p = probs(P, P, S, S, P, P, S, S)
    stage_end = np.array([0, 0, 0.7, 0.6, 0.2, 0.1, 0.1, 0.8, 0.9])
    assert anchor_tick(stage_end) == 7
    assert np.allclose(reconstruct(p, stage_end, ref_steps=50), [0, 0.25, 0.5, 0.5, 0.5, 0.75, 1, 1, 1])
    undone = np.array([0, 0, 0.7, 0.8, 0.9, 0.2, 0.1])  # completed, then lost for the rest of the episode
    assert anchor_tick(undone) is None
    assert anchor_tick(undone, hold=3) == 2  # two ticks below: not lost at hold 3
    assert anchor_tick(np.array([0, 0, 0.8, 0.9, np.nan, np.nan])) == 2  # invalid ticks at the end lose nothing


def test_a_run_that_reaches_the_end_anchors_however_short():
    assert anchor_tick(np.array([0, 0, 0, 0.7])) == 3
    assert anchor_tick(np.array([0, 0, 0, 0.7]), threshold=0.8) is None  # the configured threshold
    assert anchor_tick(np.array([0, 0.9, np.nan, 0.9, 0])) is None  # an invalid tick breaks a run


def test_success_is_the_final_state_at_the_configured_threshold():
    assert final_state_success(np.array([0, 0.2, 0.9, 0.95]))
    assert not final_state_success(np.array([0, 0.9, 0.95, 0.3]))  # completed once, not at the end
    assert final_state_success(np.array([0, 0.9, 0.7, np.nan]))  # the last valid tick decides
    assert not final_state_success(np.array([0, 0.9, 0.7, np.nan]), threshold=0.8)
    assert not final_state_success(np.array([np.nan, np.nan]))


def test_success_threshold_cuts_between_the_final_states_only_where_the_default_fails():
    """A task whose stages end alike: its successes end at 0.22-0.45, its failures at 0.03-0.07, so 0.5
    calls no success right; the cut is at the logit midpoint of the gap. Where 0.5 already separates
    them, or one kind is missing, or nothing separates better, 0.5 stays."""
    cut = success_threshold([0.22, 0.28, 0.45], [0.03, 0.07])
    logit = lambda p: np.log(p / (1 - p))  # noqa: E731
    assert cut == pytest.approx(1 / (1 + np.exp(-(logit(0.07) + logit(0.22)) / 2)))
    assert 0.07 < cut < 0.22
    assert success_threshold([0.9, 0.95], [0.05, 0.3]) == 0.5
    assert success_threshold([0.3], []) == 0.5 and success_threshold([], [0.1]) == 0.5
    assert success_threshold([0.4, 0.6], [0.45, 0.1]) == 0.5  # no cut calls more right than 0.5
    assert success_threshold([0.3, 0.35], [0.1, 0.32]) == pytest.approx(
        1 / (1 + np.exp(-(logit(0.32) + logit(0.35)) / 2))), "the best cut, one failure above a success"


def test_reconstruct_predictions_counts_unknown_intervals_as_stagnant():
    raw = np.array([P, [np.nan] * 3, P, P], dtype=np.float32)
    comp = np.array([0, 0, np.nan, 0.9, 0.9])
    out = reconstruct_predictions(raw, comp, ref_steps=10, regress_fraction=0.5)
    clean = probs(P, S, P, P)
    assert np.allclose(out, reconstruct(clean, np.nan_to_num(comp), 10))
    assert np.allclose(out, [0, 0.5, 0.5, 1, 1])  # anchored at tick 3 (2 steps); after it only losses count


def test_label_progress_reconstructs_what_the_labels_say():
    labels = np.array([1, 1, -1, 1, 1, 0, -2])  # -2: unlabelled, counted as stagnant
    completion = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    out = label_progress(labels, completion, ref_steps=10, regress_fraction=0.5)
    # steps: 0 1 2 1 2 3 | anchor at tick 5 (raw 3): 1 - (3 - raw) / 3
    assert np.allclose(out, [0, 1 / 3, 2 / 3, 1 / 3, 2 / 3, 1, 1, 1])


def test_running_progress_needs_a_held_completion():
    run = RunningProgress(ref_steps=10)
    assert run.update(None, 0.0) == 0.0
    assert run.update(np.array(P), 0.9) == 0.1  # one confident tick: not yet
    assert run.update(np.array(P), 0.2) == pytest.approx(0.2)  # the spike is over
    assert run.update(np.array(S), 0.9) == pytest.approx(0.2)
    assert run.update(np.array(S), 0.9) == 1.0  # held for two ticks
    run.reset()
    assert run.update(None, 0.9) == 0.0 and run.update(np.array(S), 0.9) == 0.0  # a run from the first tick
    assert run.update(np.array(S), 0.9) == 0.0  # ... never anchors, however long
    assert run.update(np.array(S), 0.1) == 0.0
    assert run.update(np.array(S), 0.9) == 0.0 and run.update(np.array(S), 0.9) == 1.0


def test_motion_sizes_make_a_time_warp_leave_the_curve_alone():
    """The same path walked at an even pace and with a slow middle: counting seconds bends the curve
    with the clock; motion-sized steps give the same progress at the same place on the path."""
    path = np.linspace(0, 1, 11)[:, None] * np.ones((1, 14))  # ten equal moves along a line
    even = path[[0, 2, 4, 6, 8, 10]]  # 2 moves a second
    warped = path[[0, 2, 4, 5, 6, 8, 10]]  # a slow second in the middle: one move
    spread = np.ones(14)
    for states in (even, warped):
        n = len(states) - 1
        sizes = motion_sizes(states, spread, scale=np.linalg.norm(path[2] - path[0]))
        out = reconstruct(probs(*[P] * n), np.r_[np.zeros(n), 1.0], ref_steps=5, sizes=sizes)
        assert np.allclose(out, states[:, 0]), out  # progress = position along the path
    seconds = reconstruct(probs(*[P] * 6), np.r_[np.zeros(6), 1.0], ref_steps=5)
    assert not np.allclose(seconds, warped[:, 0])
    assert np.allclose(motion_sizes(warped, spread, 1.0)[2], np.linalg.norm(path[1] - path[0]))


def test_sizes_scale_only_progressive_steps_and_unknown_ticks_count_one():
    raw = accumulate(probs(P, R, S), regress_fraction=0.5, mode="argmax", sizes=np.array([2.0, 9.0, 9.0]))
    assert np.allclose(raw, [0, 2, 1, 1])  # a regression loses a fraction whatever its size
    assert np.allclose(accumulate(probs(P, P), 0.5, "argmax", sizes=np.array([np.nan, 3.0])), [0, 1, 4])
    running = RunningProgress(ref_steps=4, regress_fraction=0.5, mode="argmax")
    running.update(None, 0.0)
    assert running.update(np.array(P), 0.0, size=2.0) == 0.5
    with pytest.raises(ValueError, match="2 intervals but"):
        accumulate(probs(P, P), 0.5, sizes=np.ones(3))

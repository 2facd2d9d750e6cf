"""One causal rule for gaps, the same offline (MIMO and causal annotation) and live (CausalScorer),
and the live node's bookkeeping: tick schedule, clock jumps, stream buffers, dropped messages and the
stream status they give, transport choice."""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.core.sampling import Record
from arm_ros.core.time import NS
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.nodes.live import (
    ClockReceipts,
    ClockWatch,
    DropCounts,
    EarlyEncoding,
    StreamBuffers,
    TickSchedule,
    choose_transport,
)
from arm_ros.pipeline.annotate import AnnotateOptions, causal_predictions, mimo_predictions
from arm_ros.pipeline.annotation import EpisodeAnnotation, reward_messages
from arm_ros.pipeline.cache import EpisodeSteps
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.pipeline.scorer import CausalScorer
from arm_ros.testing.models import small_model

MS = NS // 1000
# valid (1) / invalid (0) ticks: no gap, single gaps, a 3 s gap, a lone valid tick, gaps at the ends;
# "1111110111" is the case (tick 7 after an invalid tick 6)
PATTERNS = ["111111111111", "1111110111", "1101111111", "1110001111111", "0101101", "1111100001",
            "0011111110111111"]


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "small"
    save_checkpoint(small_model(), path)
    return load_engine(path)


def episode(engine: Engine, valid: np.ndarray) -> tuple[np.ndarray, EpisodeSteps]:
    n = len(valid)
    rng = np.random.default_rng(n)
    w, h = engine.cfg.image_size
    feats = engine.encode(rng.integers(0, 256, (n, 3, h, w, 3), dtype=np.uint8))
    tick_ns = 1_700_000_000 * NS + np.arange(n, dtype=np.int64) * NS
    steps = EpisodeSteps("gaps", tick_ns, valid, np.zeros((n, 3, h, w, 3), np.uint8),
                         rng.normal(size=(n, 14)).astype(np.float32), tick_ns - 7 * MS, tick_ns, [])
    return feats, steps


def run_start(valid: np.ndarray, t: int) -> int:
    while t > 0 and valid[t - 1]:
        t -= 1
    return t


@pytest.mark.parametrize("pattern", PATTERNS)
def test_causal_and_mimo_follow_one_gap_rule(engine, pattern):
    valid = np.array([c == "1" for c in pattern])
    feats, steps = episode(engine, valid)
    c_probs, c_comp, _, c_start = causal_predictions(engine, feats, steps, AnnotateOptions(mode="causal"))
    (m_probs, m_comp, _, m_start), = mimo_predictions(engine, [(feats, steps)], AnnotateOptions())
    interval = np.r_[False, valid[1:] & valid[:-1]]  # an interval only between two adjacent valid ticks
    assert (~np.isnan(c_probs).any(1) == interval).all() and (~np.isnan(m_probs).any(1) == interval).all()
    assert (~np.isnan(c_comp) == valid).all() and (~np.isnan(m_comp) == valid).all()
    same = 0
    for t in np.flatnonzero(valid):
        first = run_start(valid, t)
        assert c_start[t] == max(first, t - (engine.cfg.window - 1)), "causal: the last <= 5 ticks of the run"
        assert first <= m_start[t] <= t and valid[m_start[t]:t + 1].all(), "MIMO: a window inside the run"
        if t == first:
            assert c_start[t] == m_start[t] == t, "the first valid tick after a gap starts a new window"
        if c_start[t] == m_start[t]:  # both saw the same frames: the same outputs
            same += 1
            assert np.allclose(c_probs[t], m_probs[t], atol=1e-5, equal_nan=True)
            assert np.isclose(c_comp[t], m_comp[t], atol=1e-5)
    assert same >= min(int(valid.sum()), 5)


@pytest.mark.parametrize("mode", ["causal", "mimo"])
def test_window_stamps_list_only_the_window_after_a_gap(engine, mode):
    valid = np.array([c == "1" for c in "1111110111"])
    feats, steps = episode(engine, valid)
    opts = AnnotateOptions(mode=mode)
    probs, comp, progress, start = (causal_predictions(engine, feats, steps, opts) if mode == "causal" else
                                    mimo_predictions(engine, [(feats, steps)], opts)[0])
    ann = EpisodeAnnotation("gaps", steps.tick_ns, valid, probs, comp, progress, start, steps.newest_ns,
                            steps.frame_ns)
    windows = {int(t_ns): [s.sec * NS + s.nanosec for s in msg.window_stamps] for t_ns, msg in
               reward_messages(ann, "m")}
    newest = steps.newest_ns.tolist()
    assert windows[int(steps.tick_ns[7])] == [newest[7]]  # its window was [7], not 4, 5, 7
    assert windows[int(steps.tick_ns[9])] == newest[7:10]
    assert windows[int(steps.tick_ns[4])] == newest[0:5]
    assert int(steps.tick_ns[6]) not in windows


def test_scorer_starts_a_new_window_when_ticks_are_skipped(engine):
    feats, steps = episode(engine, np.ones(6, bool))
    scorer = CausalScorer(engine)
    outs = [scorer.push(feats[t], steps.state[t], t, tick=t) for t in (0, 1, 2)]
    assert outs[0].probs is None and outs[2].probs is not None
    after = scorer.push(feats[5], steps.state[5], 5, tick=5)  # ticks 3, 4 never computed
    assert after.probs is None and after.window_stamps_ns == (5,) and after.window_start == 5


def test_schedule_takes_the_latest_due_tick():
    s = TickSchedule(period_ns=NS, latency_ns=50 * MS)
    assert s.due(5 * NS) is None  # no anchor yet
    s.start(10 * NS)
    assert s.due(10 * NS + 49 * MS) is None  # tick 0 is evaluated at t + latency
    assert s.due(10 * NS + 50 * MS) == (0, 10 * NS, 0)
    assert s.due(10 * NS + 60 * MS) is None  # once
    assert s.due(11 * NS + 70 * MS) == (1, 11 * NS, 0)
    assert s.due(14 * NS + 600 * MS) == (4, 14 * NS, 2)  # behind by two ticks: skip them, not queue them
    assert s.due(114 * NS + 50 * MS) == (104, 114 * NS, 99)  # the clock jumped 100 s forward
    assert s.wait_ns(114 * NS + 60 * MS, 10 * MS) == 10 * MS  # tick 105 is 990 ms away: look again in 10
    assert s.wait_ns(115 * NS + 47 * MS, 10 * MS) == 3 * MS and s.wait_ns(115 * NS + 80 * MS, 10 * MS) == 0
    s.reset()
    assert s.due(200 * NS) is None and s.wait_ns(200 * NS, 10 * MS) == 10 * MS


def test_schedule_offers_the_next_tick_early_halfway_through_the_allowance():
    s = TickSchedule(period_ns=NS, latency_ns=50 * MS)
    assert s.early(10 * NS) is None  # no anchor yet
    s.start(10 * NS)
    assert s.early(10 * NS + 24 * MS) is None and s.early(10 * NS + 25 * MS) == (0, 10 * NS)
    assert s.wait_ns(10 * NS + 20 * MS, 10 * MS, early=True) == 5 * MS
    assert s.wait_ns(10 * NS + 20 * MS, 100 * MS, early=False) == 30 * MS
    assert s.early(10 * NS + 50 * MS) is None  # due now: no longer early
    assert s.due(10 * NS + 50 * MS) == (0, 10 * NS, 0)
    assert s.early(10 * NS + 60 * MS) is None and s.early(11 * NS + 30 * MS) == (1, 11 * NS)


def test_early_encoding_is_reused_only_for_its_tick_and_the_same_frames():
    frames = np.zeros((1, 3, 4, 4, 3), np.uint8)
    early = EarlyEncoding(3, 10 * NS, frames, np.ones(8, np.float32))
    assert early.reusable(3, 10 * NS, frames.copy())
    assert not early.reusable(4, 10 * NS, frames) and not early.reusable(3, 11 * NS, frames)
    later = frames.copy()
    later[0, 1, 0, 0, 0] = 1  # a camera's frame arrived after the early encoding
    assert not early.reusable(3, 10 * NS, later)
    assert not EarlyEncoding(3, 10 * NS, None, None).reusable(3, 10 * NS, frames)  # the tick was not valid yet


def test_clock_watch_sees_jumps_not_jitter():
    w = ClockWatch(threshold_ns=NS // 2)
    assert w.observe(0, 0) == 0  # sim time without /clock yet reads 0
    assert w.observe(100 * NS, 10 * MS) == 0  # the first reading of the sim clock is not a jump
    assert w.observe(100 * NS + 10 * MS, 20 * MS) == 0
    assert w.observe(100 * NS + 4 * MS, 30 * MS) == 0  # a player's clock stepping back a few ms
    assert w.observe(100 * NS + 4 * MS, 10 * NS) == 0  # a paused clock
    assert w.observe(87 * NS, 11 * NS) == -(13 * NS + 4 * MS)  # the bag played again
    assert w.observe(97 * NS, 11 * NS + 10 * MS) == 10 * NS - 10 * MS  # 10 s forward in 10 ms


def test_buffers_after_a_backward_jump_ignore_messages_from_before_it():
    b = StreamBuffers(["cam", "arm"], "header", max_age_ns=NS // 2)
    for key in ("cam", "arm"):
        b.add(key, Record(stamp_ns=13 * NS, recv_ns=13 * NS), now_ns=13 * NS)
    assert b.anchor_ns() == 13 * NS and not b.missing()
    b.clear(rejoin=True)
    b.add("cam", Record(stamp_ns=13 * NS + 100 * MS, recv_ns=0), now_ns=0)  # in flight from the old clock
    assert b.missing() == ["cam", "arm"] and b.anchor_ns() is None
    b.add("cam", Record(stamp_ns=0, recv_ns=0), now_ns=0)
    b.add("arm", Record(stamp_ns=20 * MS, recv_ns=20 * MS), now_ns=20 * MS)
    assert b.anchor_ns() == 20 * MS
    b.add("cam", Record(stamp_ns=5 * NS, recv_ns=30 * MS), now_ns=30 * MS)  # once joined: kept as it is
    assert len(b.snapshot()["cam"]) == 2


def test_transport_is_raw_if_published_else_compressed():
    assert choose_transport("/c", {"/c/compressed": [COMPRESSED_IMAGE]}) == "compressed"
    assert choose_transport("/c", {"/c": [IMAGE], "/c/compressed": [COMPRESSED_IMAGE]}) == "raw"
    assert choose_transport("/c", {"/c": [], "/c/compressed": []}) is None  # only subscribers so far
    assert choose_transport("/c", {"/c": ["std_msgs/msg/String"]}) is None


def test_dropped_messages_are_counted_and_the_stream_status_says_why():
    from diagnostic_msgs.msg import DiagnosticStatus

    from arm_ros.nodes.diagnostics import stream_status

    drops = DropCounts()
    assert drops.add("cam", "image_encoding", 10 * NS)  # the first of its kind: the one the node logs
    assert not drops.add("cam", "image_encoding", 10 * NS + MS)
    assert drops.add("cam", "stamp_zero", 10 * NS)  # another kind: logged once too
    assert drops.of("cam") == {"image_encoding": 2, "stamp_zero": 1} and drops.of("arm") == {}
    buffers = StreamBuffers(["cam", "arm"], "header", max_age_ns=NS // 2)

    def status(t_ns: int) -> tuple[int, str, dict[str, str]]:
        s = stream_status("n", "cam", "/cam", buffers, t_ns, 0.5, {}, drops)
        return s.level, s.message, {v.key: v.value for v in s.values}

    level, message, values = status(10 * NS)  # nothing good yet
    assert (level, message) == (DiagnosticStatus.ERROR, "no good message received: every message dropped "
                                "(image_encoding, stamp_zero)")
    assert values["dropped_image_encoding"] == "2" and values["dropped_stamp_zero"] == "1"
    buffers.add("cam", Record(stamp_ns=9 * NS, recv_ns=9 * NS), now_ns=9 * NS)
    assert status(10 * NS)[:2] == (DiagnosticStatus.WARN, "stale: every message dropped (image_encoding, stamp_zero)")
    buffers.add("cam", Record(stamp_ns=10 * NS, recv_ns=10 * NS), now_ns=10 * NS)
    assert status(10 * NS)[:2] == (DiagnosticStatus.WARN, "ok, dropping malformed messages (image_encoding, "
                                   "stamp_zero)")
    buffers.add("cam", Record(stamp_ns=20 * NS, recv_ns=20 * NS), now_ns=20 * NS)
    level, message, values = status(20 * NS)  # drops long past: ok, the counts stay
    assert (level, message, values["dropped_image_encoding"]) == (DiagnosticStatus.OK, "ok", "2")


def test_buffers_anchor_where_a_late_first_message_counts():
    """A first frame received 0.3 s after its stamp counts from receive - latency: the anchor waits for it,
    as the offline reader's first tick does (Record.counts_from)."""
    b = StreamBuffers(["cam", "arm"], "header", max_age_ns=NS // 2, latency_ns=50 * MS)
    b.add("arm", Record(stamp_ns=10 * NS, recv_ns=10 * NS + 2 * MS), now_ns=10 * NS + 2 * MS)
    b.add("cam", Record(stamp_ns=10 * NS, recv_ns=10 * NS + 300 * MS), now_ns=10 * NS + 300 * MS)
    assert b.anchor_ns() == 10 * NS + 250 * MS


def test_clock_receipts_give_the_clock_that_stood_when_a_message_came():
    r = ClockReceipts(keep_ns=10 * NS)
    assert r.at(5 * NS) is None  # before the first /clock: the node's own clock, less the wait
    r.add(100 * NS, 20 * NS)
    r.add(100 * NS + 10 * MS, 20 * NS + 20 * MS)
    r.add(100 * NS + 12 * MS, 21 * NS)  # a sim catching up a slow step: 1 s of sim time in 2 ms
    assert r.at(100 * NS + 5 * MS) == 20 * NS  # received before the catch-up: on time, whenever it is read
    assert r.at(100 * NS + 12 * MS) == 21 * NS
    assert r.at(99 * NS) is None
    r.add(100 * NS + 11 * MS, 30 * NS)  # out of order: ignored, the receipts stay sorted
    assert r.at(200 * NS) == 21 * NS  # a paused sim: its last /clock stands
    r.add(120 * NS, 22 * NS)  # 20 s later: the receipts more than 10 s older are gone, the latest kept
    assert r.at(105 * NS) is None and r.at(121 * NS) == 22 * NS

"""Intervention rules (shared by the monitor node and `arm monitor`) and the offline replay."""
from pathlib import Path

import pyarrow.parquet as pq

from arm_ros.cli import main
from arm_ros.core.intervention import CLEAR, REQUEST, InterventionRules, MonitorConfig
from arm_ros.core.time import NS

BAGS = Path(__file__).resolve().parents[2] / "bags"


def feed(rules, ticks):
    """ticks: (advantage, progress, completion) per second; returns (second, kind, reason) events."""
    out = []
    for t, (a, p, c) in enumerate(ticks):
        e = rules.update(t * NS, a, p, c)
        if e:
            out.append((t, e.kind, e.reason))
    return out


def test_a_drop_raises_and_recovery_clears():
    rising = [(1, 0.1 * i, 0.0) for i in range(6)]
    drop = [(-1, 0.3, 0.0), (-1, 0.2, 0.0)]
    after = [(0, 0.2, 0.0)] * 2 + [(1, 0.35, 0.0), (1, 0.45, 0.0), (1, 0.55, 0.0), (1, 0.6, 0.0), (1, 0.7, 0.0)]
    events = feed(InterventionRules(), rising + drop + after)
    assert events[0][:2] == (7, REQUEST)  # the second regressive tick: raised with 2 ticks of evidence
    assert [e[1] for e in events] == [REQUEST, CLEAR]  # cleared once progress is back near its best


def test_one_noisy_tick_raises_nothing():
    ticks = [(1, 0.1 * i, 0.0) for i in range(5)] + [(-1, 0.38, 0.0)] + [(1, 0.4 + 0.1 * i, 0.0) for i in range(5)]
    assert feed(InterventionRules(), ticks) == []


def test_a_stall_raises_only_after_stagnant_s_and_never_when_complete():
    cfg = MonitorConfig(stagnant_s=5.0)
    stall = [(1, 0.2, 0.0)] + [(0, 0.2, 0.0)] * 8
    events = feed(InterventionRules(cfg), stall)
    assert events == [(6, REQUEST, "stagnant")]  # 5 s without progress, plus one tick of hysteresis
    done = [(1, 0.9, 0.0), (1, 1.0, 0.9)] + [(0, 1.0, 0.9)] * 10
    assert feed(InterventionRules(cfg), done) == []


def test_complete_is_each_ticks_verdict_not_a_latch():
    """A task read as complete and then undone (the cube let go after the handover, or one completion
    spike on a knocked-over cube) still raises; waiting while complete never does."""
    rising = [(1, 0.2 * i, 0.1) for i in range(5)] + [(1, 1.0, 0.9), (0, 1.0, 0.9)]
    fell = [(-1, 0.36, 0.2), (0, 0.36, 0.1), (0, 0.36, 0.1)]
    assert feed(InterventionRules(), rising + fell) == [(8, REQUEST, "progress_drop")]
    idle = [(0, 1.0, 0.9)] * 12 + [(0, 1.0, 0.4)] * 3  # complete for 12 s, then the completion dips
    assert feed(InterventionRules(MonitorConfig(stagnant_s=5.0)), rising + idle) == []


def test_arm_monitor_replays_annotations(tmp_path, capsys):
    assert main(["annotate", str(BAGS), "--preset", "trossen_aloha", "--out", str(tmp_path / "ann"), "--mode",
                 "causal", "--no-plots", "--no-mcap"]) == 0
    assert main(["monitor", str(BAGS), "--annotations", str(tmp_path / "ann"), "--out", str(tmp_path / "mon")]) == 0
    table = pq.read_table(tmp_path / "mon" / "interventions.parquet").to_pydict()
    assert {"episode", "t_request_ns", "reason"} <= set(table)
    assert "episode_0901_drop" in table["episode"]  # the dropped cube is flagged
    out = capsys.readouterr().out
    assert "recall 1.00" in out

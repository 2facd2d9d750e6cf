"""`arm annotate` killed with SIGKILL at 20 moments, then run to the end, writes what a run that was
never killed writes, and leaves no stray file in --out or in the cache.

Kills run as sequences (arm_ros.testing.crash): from an empty --out and --cache, kill, restart, kill,
..., then a final run to the end and a comparison of every output (parquet column by column, ints
exact, floats within 1e-6; JSON; MCAP messages decoded; the plots byte for byte) and of the cache.
Five sequences start with a kill inside a write (the steps cache, the features cache, the bag's part
file, a table, the MCAP), the other moments are drawn uniformly over a clean run's length (seeded).
One small bag, and processes forked from a server that imported torch once, keep it near 60 s on 2
cores; bench/crash_bench.py does the same on every sample bag with `python -m arm_ros.cli`.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from arm_ros.core.atomic import TEMP_MARK
from arm_ros.testing import crash

BAGS = Path(__file__).resolve().parents[2] / "bags"
KILLS = 20
INSIDE = ["/cache/episode_", "/features/", "/.parts/", "/progress.parquet", ".mcap"]  # writes killed inside


def _argv(root: Path, out: str, cache: str) -> list[str]:
    return ["annotate", str(root / "bags"), "--preset", "trossen_aloha", "--out", str(root / out),
            "--cache", str(root / cache)]


@pytest.mark.slow
def test_annotate_killed_20_times_equals_a_clean_run(tmp_path):
    t0 = time.monotonic()
    shutil.copytree(BAGS / "episode_0901_drop", tmp_path / "bags" / "episode_0901_drop")
    launch, log = crash.fork_launcher(), tmp_path / "log.txt"
    # the first run also starts the fork server (the import): time the second
    writes, _ = crash.record_writes(launch, _argv(tmp_path, "ref", "cache"), log, tmp_path / "writes.txt")
    code, seconds = crash.run_to_end(launch, _argv(tmp_path, "ref2", "cache2"), log)
    assert code == 0 and crash.compare_trees(tmp_path / "ref", tmp_path / "ref2") == []
    writes = [w.replace(str(tmp_path), "") for w in writes]

    def reset() -> None:
        for name in ("out", "kcache"):
            shutil.rmtree(tmp_path / name, ignore_errors=True)

    def check() -> list[str]:
        return (crash.compare_trees(tmp_path / "ref", tmp_path / "out")
                + crash.compare_trees(tmp_path / "cache", tmp_path / "kcache"))

    moments = crash.plan(writes, [crash.write_index(writes, key) for key in INSIDE], KILLS, seconds, seed=25)
    report = crash.kill_sequences(launch, _argv(tmp_path, "out", "kcache"), reset, check, moments, log, seconds,
                                  seed=25)
    print("\n".join(report.log))
    print(f"annotate: {report.kills} kills in {report.sequences} sequences ({report.runs} runs), clean run "
          f"{seconds:.1f} s, {report.wall_s:.0f} s in all ({time.monotonic() - t0:.0f} s with the clean runs)")
    assert report.differences == []
    assert report.kills == KILLS and report.kills_equal == KILLS and report.equal == report.sequences
    assert sum("killed at write" in line for line in report.log) == len(INSIDE)


def test_comparison_sees_a_changed_float_and_a_stray_temporary(tmp_path):
    """The check above can fail: a float moved by 1e-5, or a temporary left behind, is reported."""
    for name, value in (("ref", 0.5), ("out", 0.50001)):
        (tmp_path / name).mkdir()
        pq.write_table(pa.table({"episode": ["a"], "progress": pa.array([value], pa.float32())}),
                       tmp_path / name / "progress.parquet")
    (tmp_path / "out" / f".progress.parquet{TEMP_MARK}00000000-1-ab").mkdir()
    diffs = crash.compare_trees(tmp_path / "ref", tmp_path / "out")
    assert len(diffs) == 2 and "stray .progress.parquet.arm-tmp-" in diffs[0] and "progress.parquet.progress" in diffs[1]

"""DAgger fragments start where the policy left the task: `arm cut` carries the log's progress_before
into a sidecar, and `arm annotate --fragment` starts the fragment's progress there, MIMO and causal."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.labels import load_labels
from arm_ros.io.fragments import LOG_SCHEMA, sidecar_path

BAGS = Path(__file__).resolve().parents[2] / "bags"
DROP = "episode_0901_drop"  # never completes: no anchor, so the start progress shows


@pytest.fixture(scope="module")
def fragment(tmp_path_factory) -> Path:
    """A 5 s takeover cut from the drop episode with the monitor's log format; progress_before 0.4."""
    root = tmp_path_factory.mktemp("cut")
    ticks = load_labels(BAGS / f"{DROP}.truth.json").tick_ns
    log = root / "interventions.parquet"
    pq.write_table(pa.table({"episode": [DROP], "t_request_ns": [int(ticks[3])], "reason": ["progress_drop"],
                             "t_takeover_start_ns": [int(ticks[4])], "t_takeover_end_ns": [int(ticks[9])],
                             "progress_before": [0.4], "progress_after": [0.3]}, schema=LOG_SCHEMA), log)
    assert main(["cut", str(BAGS / DROP), "--log", str(log), "--out", str(root / "fragments")]) == 0
    return root / "fragments" / f"{DROP}_takeover_0"


def first_progress(out: Path) -> float:
    return pq.read_table(out / "progress.parquet").column("progress")[0].as_py()


def test_cut_writes_the_takeover_beside_the_fragment(fragment):
    side = json.loads(sidecar_path(fragment).read_text())
    assert side["format"] == "arm_ros.fragment/1" and side["source"] == str(BAGS / DROP)
    assert side["progress_before"] == pytest.approx(0.4) and side["progress_after"] == pytest.approx(0.3)
    assert side["reason"] == "progress_drop" and side["end_ns"] - side["start_ns"] == 5 * 10**9


@pytest.mark.parametrize("mode", ["mimo", "causal"])
def test_fragment_progress_starts_at_progress_before(tmp_path, fragment, mode):
    args = ["--fragment", "--mode", mode, "--preset", "trossen_aloha", "--no-plots", "--no-mcap", "--cache",
            str(tmp_path / "cache")]
    assert main(["annotate", str(fragment), "--out", str(tmp_path / "with"), *args]) == 0
    assert first_progress(tmp_path / "with") == pytest.approx(0.4, abs=1e-6)
    bare = tmp_path / "bare" / fragment.name  # the same fragment without its sidecar starts at 0
    shutil.copytree(fragment, bare)
    assert main(["annotate", str(bare), "--out", str(tmp_path / "without"), *args]) == 0
    assert first_progress(tmp_path / "without") == 0.0

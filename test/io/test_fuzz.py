"""The short version of bench/fuzz_bags.py: ten mutated copies of the sample bags (one per kind of damage)
through `arm inspect` and `arm annotate`: no traceback, no hang, every error one line naming the copy,
no input changed."""
from __future__ import annotations

import pytest

import json
import subprocess
import sys
from pathlib import Path

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def test_ten_mutants_give_clear_errors_and_leave_inputs_unchanged(tmp_path):
    report = tmp_path / "fuzz.json"
    cmd = [sys.executable, str(ROOT / "bench" / "fuzz_bags.py"), "--mutants", "10", "--seed", "1", "--jobs", "2",
           "--batch", "10", "--json", str(report), "--keep", str(tmp_path / "work")]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stdout + run.stderr
    rows = json.loads(report.read_text())["rows"]
    total = rows["all"]
    assert total["mutants"] == 10 and total["runs"] == 20 and len(rows) == 11  # every kind once, and the total
    assert total.get("tracebacks", 0) == total.get("hangs", 0) == total.get("unclear", 0) == 0
    assert total.get("inputs changed", 0) == 0
    assert total.get("clear errors", 0) >= 2 and total.get("read", 0) >= 2  # both outcomes were exercised

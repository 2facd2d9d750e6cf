"""The CPU-dependent tests run as a lesser CPU class on this machine: ONEDNN_MAX_CPU_ISA caps torch's and
OpenVINO's kernels and the flags `auto` reads (core.cpu), so a suite written on an AMX or VNNI machine is
also checked the way an AVX2-only robot PC runs it (int8 without VNNI, bf16 only emulated)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CPU_TESTS = ["test/pipeline/test_openvino.py"]  # every expectation there follows the CPU class


@pytest.mark.slow
@pytest.mark.parametrize("isa", ["AVX2"])
def test_the_cpu_dependent_tests_pass_as_a_lesser_cpu(isa, tmp_path):
    env = os.environ | {"ONEDNN_MAX_CPU_ISA": isa, "MKL_ENABLE_INSTRUCTIONS": isa}
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--basetemp",
                          str(tmp_path / "t"), *CPU_TESTS, "-k", "not cuda and not reward_node"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert " passed" in out.stdout.splitlines()[-1] and "failed" not in out.stdout.splitlines()[-1]
    probe = subprocess.run([sys.executable, "-c", "from arm_ros.core.cpu import cpu_class, cpu_info; "
                            "print(cpu_class(cpu_info()[1]))"], env=env, capture_output=True, text=True, timeout=60)
    assert probe.stdout.strip() == isa.lower()

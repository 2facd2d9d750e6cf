"""The live node's `task` parameter: an instruction a cnn checkpoint does not know, or none for a
checkpoint of several tasks, stops the node at start-up with one line naming the known tasks (while
configuring, before any publisher exists: no DDS traffic, as test_reward_node's start-up errors)."""
from __future__ import annotations

import subprocess
import sys

from arm_ros.core.resources import resolve_model
from arm_ros.model.checkpoint import load_config
from arm_ros.testing.tasks import save_task_model


def start(*params: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


def refusal(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("reward_node: cannot start:")
    return line


def test_an_unknown_task_is_refused_in_one_line_naming_the_known_ones():
    model = resolve_model(None)  # the bundled cnn model
    known = load_config(model)[0].tasks
    line = refusal(start(f"model_path:={model}", "task:=fold the towel"))
    assert "'fold the towel' is not one of the checkpoint's tasks" in line and all(t in line for t in known)


def test_a_model_of_several_tasks_needs_the_parameter(tmp_path):
    tasks = ("insert the peg", "transfer the cube")
    save_task_model(tmp_path / "m", tasks, (4.0, 12.0))
    line = refusal(start(f"model_path:={tmp_path / 'm'}"))
    assert "parameter task is empty" in line and all(t in line for t in tasks)

"""The launch file and the parameter file agree with the node they start.

launch_ros has no wheel, so `ros2 launch` cannot run here; what can go wrong in the file without it
running is checked statically: the package and executable it names exist (setup.py's console
scripts, installed under lib/arm_ros/ as test_colcon_install checks) and every launch argument it
passes is a parameter the node declares, with the node's default (config/reward_node.yaml, which
it loads, is checked in test_reward_node). A renamed parameter then fails here instead of on a
robot, where the node would refuse the launch's value at start-up.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

from arm_ros.nodes.reward_node import PARAMS

ROOT = Path(__file__).resolve().parents[2]
LAUNCH = ROOT / "launch" / "reward_node.launch.py"
DECLARED = {p.name for p in PARAMS} | {"use_sim_time"}  # use_sim_time: every rclpy node has it


def _literal(tree: ast.AST, name: str) -> object:
    """The literal value assigned to `name` in the launch file."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError(f"{LAUNCH.name} assigns no {name!r}")


def _node_call(tree: ast.AST) -> dict[str, object]:
    """The constant keyword arguments of the launch file's Node(...) call."""
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node"]
    assert len(calls) == 1, f"{LAUNCH.name}: expected one Node(...), found {len(calls)}"
    return {k.arg: k.value.value for k in calls[0].keywords if isinstance(k.value, ast.Constant)}


def test_launch_starts_an_installed_executable_of_this_package():
    node = _node_call(ast.parse(LAUNCH.read_text()))
    package = re.search(r"<name>(.+?)</name>", (ROOT / "package.xml").read_text()).group(1)
    scripts = re.findall(r'"(\w+) = arm_ros[\w.]*:main"', (ROOT / "setup.py").read_text())
    assert node["package"] == package
    assert node["executable"] in scripts, (node["executable"], scripts)
    assert node["name"] == "reward_node"


def test_launch_arguments_are_declared_parameters():
    args = _literal(ast.parse(LAUNCH.read_text()), "args")
    assert set(args) <= DECLARED, set(args) - DECLARED
    defaults = {p.name: p.default for p in PARAMS}
    for name, value in args.items():  # launch passes strings; the node's parameter has the same default
        if name in defaults:
            assert str(defaults[name]).lower() == value.lower(), (name, value, defaults[name])


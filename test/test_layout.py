"""The architecture holds: the ROS-free rooms import no ROS, and functions stay readable in one screen."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "arm_ros"
ROS_FREE = ("core", "io", "model", "pipeline", "training", "labeler")
ROS_ADAPTERS = ("nodes", "cli")  # the only rooms that may talk to ROS
ROS_MODULES = {"rclpy", "arm_ros_msgs", "sensor_msgs", "std_msgs", "std_srvs", "builtin_interfaces",
               "diagnostic_msgs", "rosgraph_msgs", "lifecycle_msgs", "rcl_interfaces"}
MAX_FUNCTION_LINES = 60


def _modules(rooms: tuple[str, ...] | None = None) -> list[Path]:
    files = sorted(PACKAGE.rglob("*.py"))
    return [f for f in files if rooms is None or f.relative_to(PACKAGE).parts[0] in rooms]


def _imported(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names


def test_ros_free_rooms_do_not_load_rclpy():
    """Importing every module of the ROS-free rooms, in a fresh interpreter, loads no ROS package."""
    modules = [".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts) for f in _modules(ROS_FREE)]
    modules = [m.removesuffix(".__init__") for m in modules]
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            f"print(sorted(k for k in sys.modules if k.split('.')[0] in {sorted(ROS_MODULES)!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"ROS modules loaded by the ROS-free rooms: {out.stdout}"
    assert len(modules) > 30  # the walk found the rooms


def test_only_nodes_and_cli_import_ros():
    offenders = []
    for f in _modules():
        if f.relative_to(PACKAGE).parts[0] in ROS_ADAPTERS:
            continue
        bad = _imported(ast.parse(f.read_text())) & ROS_MODULES
        if bad:
            offenders.append(f"{f.relative_to(PACKAGE.parent)} imports {sorted(bad)}")
    assert not offenders, "\n".join(offenders)


def test_functions_fit_on_a_screen():
    long = []
    for f in _modules():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{f.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} is {n} lines")
    assert not long, "\n".join(long)


def test_every_room_lists_its_public_names():
    for init in sorted(PACKAGE.glob("*/__init__.py")):
        tree = ast.parse(init.read_text())
        assert ast.get_docstring(tree), f"{init} has no docstring saying what the room is for"
        has_all = any(isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in n.targets)
                      for n in tree.body)
        assert has_all, f"{init} does not list its public names in __all__"

"""The architecture holds: imports run one way between the rooms with no circle, the ROS-free rooms import
no ROS, and functions stay readable in one screen."""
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
# Imports run one way: a room imports only rooms of its own rank or lower (docs/architecture.md).
RANKS = {"core": 0, "io": 1, "model": 2, "pipeline": 3, "training": 4, "labeler": 5, "sim": 5, "nodes": 6,
         "cli": 7, "testing": 8}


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


def import_graph() -> dict[str, set[str]]:
    """Module -> the arm_ros modules it imports anywhere (module level, in functions, under TYPE_CHECKING):
    an import moved into a function still counts, so a circle cannot be hidden that way."""
    modules = {".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): f
               for f in _modules()}
    graph = {}
    for name, f in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                deps |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                         for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                component.append(w)
            if component:
                found.append(sorted([v, *component]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 60 and graph["arm_ros.nodes.reward_node"]  # the walk found the package
    assert circles(graph) == []


def test_imports_run_one_way():
    """core imports only core, io only core, pipeline never training, nodes or cli, and so on up the ranks."""
    upward = [f"{a} imports {d}" for a, deps in import_graph().items() for d in sorted(deps)
              if _room(a) in RANKS and RANKS.get(_room(d), -1) > RANKS[_room(a)]]
    assert not upward, "\n".join(upward)
    assert set(RANKS) == {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}


def test_the_layout_checks_can_fail():
    """The checks above on a made-up graph: a circle and an upward import are both caught."""
    graph = {"arm_ros.core.a": {"arm_ros.io.b"}, "arm_ros.io.b": {"arm_ros.core.a"}, "arm_ros.cli.c": set()}
    assert circles(graph) == [["arm_ros.core.a", "arm_ros.io.b"]]
    assert RANKS[_room("arm_ros.io.b")] > RANKS[_room("arm_ros.core.a")]


def test_tests_mirror_the_package():
    """Every test module sits in test/<room>/ for the room it covers; only the whole-tree checks stand at the top."""
    tests = Path(__file__).resolve().parent
    misplaced = [str(f.relative_to(tests)) for f in tests.rglob("test_*.py")
                 if f.parent != tests and f.relative_to(tests).parts[0] not in RANKS]
    top = sorted(f.name for f in tests.glob("test_*.py"))
    assert not misplaced and top == ["test_docs_commands.py", "test_layout.py"], (misplaced, top)

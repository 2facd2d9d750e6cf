"""The README and docs/ run as written: their shell commands, their printed outputs, their links.

Every ```bash block of README.md and docs/*.md is run, command by command, in a scratch folder that
holds a copy of the sample bags and bench/ and a link to the venv (so `out/...` paths land there,
never in the checkout), with the venv's `arm` and nodes first on PATH and a private user cache. A block is left out only when the
line before it says so in the markdown, where a reader sees it:

    <!-- slow -->                 takes more than a minute (make, training runs, the benches)
    <!-- example: why -->         stands for the reader's own data or a running ROS graph

A block preceded by `<!-- output of: COMMAND -->` must be exactly what COMMAND prints on stdout, so
the README's demo table cannot drift from `make demo`. Relative links must name files that exist
(and, for `page.md#anchor`, a heading of that page).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250
COMMAND_TIMEOUT_S = 180  # each command takes under a minute; the margin is for a loaded machine
FENCE = re.compile(r"^```(\w*)\s*$")
MARK = re.compile(r"^<!--\s*(slow|example|output of:)\s*(.*?)\s*-->\s*$")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class Block:
    """A fenced code block: where it is, its language, its text and the marker on the line before it."""

    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    mark: str  # "", "slow", "example" or "output of:"
    note: str  # what follows the marker (the command, for "output of:")

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks(page: Path) -> list[Block]:
    """Every fenced block of a markdown page, with the marker comment on the line just before it."""
    lines = page.read_text().splitlines()
    found, i = [], 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if not fence:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
        mark = MARK.match(lines[i - 1]) if i else None
        found.append(Block(page, i + 1, fence.group(1), "\n".join(lines[i + 1:end]),
                           mark.group(1) if mark else "", mark.group(2) if mark else ""))
        i = end + 1
    return found


def commands(text: str) -> list[str]:
    """The shell commands of a bash block: backslash continuations joined, comments dropped."""
    joined = re.sub(r"\\\n\s*", " ", text)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"\s+#\s.*$", "", line).strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


ALL_BLOCKS = [b for page in PAGES for b in blocks(page)]
RUN = [b for b in ALL_BLOCKS if b.lang == "bash" and b.mark == ""]
OUTPUTS = [b for b in ALL_BLOCKS if b.mark == "output of:"]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """A scratch folder with the sample bags, and the environment the commands run in."""
    work = tmp_path_factory.mktemp("docs")
    shutil.copytree(ROOT / "bags", work / "bags")
    shutil.copytree(ROOT / "bench", work / "bench", ignore=shutil.ignore_patterns("__pycache__"))
    (work / ".venv").symlink_to(Path(sys.executable).parents[1])  # `.venv/bin/python bench/...` as written
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               XDG_CACHE_HOME=str(work / ".cache"), PYTHONWARNINGS="ignore")
    return work, env


def run(command: str, workspace: tuple[Path, dict[str, str]]) -> subprocess.CompletedProcess:
    work, env = workspace
    return subprocess.run(["bash", "-c", command], cwd=work, env=env, capture_output=True, text=True,
                          timeout=COMMAND_TIMEOUT_S)


@pytest.mark.parametrize("block", RUN, ids=lambda b: b.id)
def test_commands_run_as_written(block: Block, workspace):
    for command in commands(block.text):
        done = run(command, workspace)
        assert done.returncode == 0, f"{block.id}: `{command}` exited {done.returncode}\n{done.stderr[-2000:]}"


@pytest.mark.parametrize("block", OUTPUTS, ids=lambda b: b.id)
def test_printed_outputs_match_their_command(block: Block, workspace):
    done = run(block.note, workspace)
    assert done.returncode == 0, f"{block.id}: `{block.note}` exited {done.returncode}\n{done.stderr[-2000:]}"
    printed = [line.rstrip() for line in done.stdout.strip("\n").splitlines()]
    assert printed == [line.rstrip() for line in block.text.splitlines()], f"{block.id}: `{block.note}` printed\n" \
        + done.stdout


def test_the_selection_is_marked_in_the_markdown():
    """Every bash block is either run or carries a reason not to; the README has commands that run."""
    bash = [b for b in ALL_BLOCKS if b.lang == "bash"]
    assert all(b in RUN or b.mark in ("slow", "example") for b in bash)
    assert any(b.page.name == "README.md" for b in RUN) and OUTPUTS


def test_the_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= README_MAX_LINES


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces as hyphens."""
    heads = [line.lstrip("#").strip() for line in page.read_text().splitlines() if line.startswith("#")]
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in heads}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists() or (anchor and dest.suffix == ".md" and anchor not in anchors(dest)):
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: links that resolve to nothing: {broken}"

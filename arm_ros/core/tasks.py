"""Which task instruction an episode shows: one rule for `arm train`, `arm annotate`, `arm eval` and
`arm label`, so a bag is scored as the task it was trained as.

The first of these that says something wins (docs/training.md, "Tasks"):

1. `--task TEXT`: every bag the command is given;
2. `--task-map FILE`: a YAML or JSON mapping of bag name (or a glob over the name or the path) to
   instruction; an exact name wins over a glob, and among globs the first in the file;
3. the `task` field of the bag's labels file (`arm label --task` writes it);
4. the bag's rosbag2 `metadata.yaml`, `custom_data: {task: ...}` (read by `io.discover.metadata_task`);
5. the checkpoint's only task, if it has exactly one.

With several known tasks and none of the above, the bag is refused in one line that names it and the
known tasks: guessing would score a bag as another task's and look plausible.
"""
from __future__ import annotations

import fnmatch
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from arm_ros.core.errors import ArmError


def is_instruction(value: object) -> bool:
    """Whether `value` can be a task instruction: text with something in it. The one test behind every
    place an instruction comes from (--task, a task map, a labels file, a bag's metadata)."""
    return isinstance(value, str) and bool(value.strip())


@dataclass(frozen=True)
class TaskChoice:
    """What the command line says about tasks: `--task` and the `--task-map` entries, in file order."""

    given: str | None = None
    mapping: tuple[tuple[str, str], ...] = ()

    @classmethod
    def of(cls, task: str | None = None, task_map: str | Path | None = None) -> TaskChoice:
        """From the `--task` and `--task-map` flags (a bad mapping file fails here, before any bag is read)."""
        if task is not None and not is_instruction(task):
            raise ArmError("--task: the instruction is empty")
        return cls(task, load_task_map(Path(task_map)) if task_map else ())

    def mapped(self, name: str, path: str) -> str | None:
        """The mapping's instruction for a bag named `name` at `path`: its exact name, else the first
        glob matching the name or the path."""
        for key, task in self.mapping:
            if key == name:
                return task
        for key, task in self.mapping:
            if fnmatch.fnmatchcase(name, key) or fnmatch.fnmatchcase(path, key):
                return task
        return None


def load_task_map(path: Path) -> tuple[tuple[str, str], ...]:
    """A task map file: a YAML (or JSON) mapping of bag name or glob -> instruction, both strings."""
    import yaml

    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise ArmError(f"{path}: cannot read the task map ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict) or not data:
        raise ArmError(f"{path}: a task map is a mapping of bag name or glob to instruction, got "
                       f"{type(data).__name__ if data else 'nothing'}")
    bad = [k for k, v in data.items() if not is_instruction(k) or not is_instruction(v)]
    if bad:
        raise ArmError(f"{path}: entry {bad[0]!r}: bag name and instruction must both be non-empty text")
    return tuple(data.items())


def resolve_task(name: str, path: str, choice: TaskChoice, labels_task: str | None,
                 metadata_task: Callable[[], str | None], known: Sequence[str], required: bool = True) -> str | None:
    """The instruction of the bag `name` at `path` by the rule above. `metadata_task` is called only when
    the levels above it say nothing (it reads a file). Without any and with other than one known task:
    an ArmError naming the bag and the known tasks when `required`, else None."""
    found = choice.given or choice.mapped(name, path) or labels_task or metadata_task()
    if found:
        return found
    if len(known) == 1:
        return known[0]
    if not required:
        return None
    have = f"the checkpoint's tasks are {list(known)}" if known else "no checkpoint task to fall back on"
    raise ArmError(f"{path}: no task instruction (no --task, --task-map entry, labels 'task' or metadata.yaml "
                   f"custom_data.task) and {have}")

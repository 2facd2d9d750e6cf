"""Topic presets: which topics carry the three cameras and the 14-D joint state of a robot.

A preset is a YAML file in `config/presets/` chosen by name (`agilex`, `trossen_aloha`,
`joint_states14`, `lerobot_aloha`) or a path to a user's own file of the same shape. An optional
`lerobot:` section, of the same shape (`cameras`, `state`), maps a LeRobot dataset's feature keys
instead of topics (`observation.images.cam_high`, `observation.state` with the joint `names` to pick, in
ARM's order: io.lerobot_dataset), so one preset reads a robot's bags and the datasets made of them.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NoReturn

import yaml

from arm_ros.core.errors import PresetError
from arm_ros.core.resources import config_path

CAMERAS: tuple[str, ...] = ("high", "left_wrist", "right_wrist")
STATE_DIM = 14
DEFAULT_PRESET = "agilex"


@dataclass(frozen=True)
class StateSource:
    """One JointState topic and how to pick its values: by joint `names`, else by `indices`."""

    topic: str
    indices: tuple[int, ...] = ()
    names: tuple[str, ...] = ()

    @property
    def size(self) -> int:
        return len(self.names) or len(self.indices)


@dataclass(frozen=True)
class Preset:
    name: str
    cameras: dict[str, str]  # camera name (CAMERAS) -> base topic
    state: tuple[StateSource, ...]  # left arm first, then right arm
    leader: tuple[str, ...] = field(default=())  # leader-arm JointState topics (takeover detection)
    lerobot: Preset | None = None  # the same for LeRobot datasets: feature keys in place of topics

    @property
    def camera_topics(self) -> list[str]:
        return [self.cameras[c] for c in CAMERAS]

    @property
    def state_topics(self) -> list[str]:
        return [s.topic for s in self.state]


def available_presets() -> list[str]:
    return sorted(p.stem for p in config_path("presets").glob("*.yaml"))


def load_preset(name_or_path: str | Path = DEFAULT_PRESET) -> Preset:
    """Load a preset by name or YAML path; raise PresetError naming the file and the bad key."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = config_path("presets", f"{name_or_path}.yaml")
        if not path.is_file():
            raise PresetError(
                f"unknown preset {name_or_path!r}; known: {', '.join(available_presets())} "
                "(or give a path to a YAML file)"
            )
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise PresetError(f"{path}: cannot read preset: {' '.join(str(exc).split())}") from None
    return parse_preset(data, source=str(path))


# -- the schema: every key a preset file may have, and what each must hold ---------------------
PRESET_KEYS = ("name", "cameras", "state", "leader", "lerobot")
LEROBOT_KEYS = ("cameras", "state")
STATE_KEYS = ("topic", "names", "indices")
_MISSING = object()


def _found(value: object) -> str:
    """How a wrong value is shown in an error: its YAML-ish repr and its type."""
    if value is _MISSING:
        return "nothing (the key is missing)"
    shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
    return f"{shown} ({'null' if value is None else type(value).__name__})"


class _Schema:
    """Typed reads of one preset file: a failure names the file, the key, what was expected and
    what was found, so a YAML slip (a string where a list belongs) is never silently misread."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, expected: str, found: object, *, as_text: bool = False) -> NoReturn:
        """Raise the error for `key`; `as_text` shows `found` as written (a count, "both")."""
        where = f"{key}: " if key else ""
        raise PresetError(f"{self.source}: {where}expected {expected}, found {found if as_text else _found(found)}")

    def mapping(self, value: object, key: str, known: Sequence[str], expected: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, expected, value)
        unknown = sorted(str(k) for k in value if k not in known)
        if unknown:
            where = f"{key}: " if key else ""
            raise PresetError(f"{self.source}: {where}unknown key{'s' if len(unknown) > 1 else ''} "
                              f"{', '.join(map(repr, unknown))}; known keys: {', '.join(known)}")
        return value

    def text(self, value: object, key: str, what: str) -> str:
        if not isinstance(value, str) or not value.strip():
            self.fail(key, what, value)
        return value

    def items(self, value: object, key: str, what: str) -> list:
        """A YAML list (null or absent: empty); a scalar is refused, never iterated character by character."""
        if value is None or value is _MISSING:
            return []
        if not isinstance(value, list):
            self.fail(key, f"a list of {what}", value)
        return value

    def distinct(self, values: tuple, key: str, what: str) -> tuple:
        seen = set()
        for v in values:
            if v in seen:
                self.fail(key, f"distinct {what}", f"{v!r} twice", as_text=True)
            seen.add(v)
        return values

    def topics(self, value: object, key: str) -> tuple[str, ...]:
        return tuple(self.text(t, f"{key}[{i}]", "a topic name (string)")
                     for i, t in enumerate(self.items(value, key, "topic names")))

    def indices(self, value: object, key: str) -> tuple[int, ...]:
        out = []
        for i, v in enumerate(self.items(value, key, "joint indices (integers >= 0)")):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                self.fail(f"{key}[{i}]", "a joint index (an integer >= 0)", v)
            out.append(v)
        return self.distinct(tuple(out), key, "joint indices")

    def names(self, value: object, key: str) -> tuple[str, ...]:
        names = tuple(self.text(v, f"{key}[{i}]", "a joint name (string)")
                      for i, v in enumerate(self.items(value, key, "joint names")))
        return self.distinct(names, key, "joint names")


def _state_source(check: _Schema, item: object, key: str) -> StateSource:
    item = check.mapping(item, key, STATE_KEYS, "a mapping with 'topic' and 'names' or 'indices'")
    topic = check.text(item.get("topic", _MISSING), f"{key}.topic", "a JointState topic name (string)")
    names = check.names(item.get("names", _MISSING), f"{key}.names")
    indices = check.indices(item.get("indices", _MISSING), f"{key}.indices")
    if bool(names) == bool(indices):
        check.fail(key, "either 'names' or 'indices' (a non-empty list)", "both" if names else "neither",
                   as_text=True)
    return StateSource(topic=topic, indices=indices, names=names)


def _cameras(check: _Schema, value: object) -> dict[str, str]:
    cameras = check.mapping(value, "cameras", CAMERAS, f"a mapping of {', '.join(CAMERAS)} to topics")
    return {c: check.text(cameras.get(c, _MISSING), f"cameras.{c}", "a base topic name (string)")
            for c in CAMERAS}


def parse_preset(data: object, source: str = "<preset>", keys: Sequence[str] = PRESET_KEYS) -> Preset:
    """Check a preset's YAML against the schema above and build the typed Preset."""
    check = _Schema(source)
    data = check.mapping(data, "", keys, "a mapping with 'cameras' and 'state'")
    cameras = _cameras(check, data.get("cameras", _MISSING))
    state_items = data.get("state", _MISSING)
    if not isinstance(state_items, list) or not state_items:
        check.fail("state", "a non-empty list of JointState sources (topic + names or indices)", state_items)
    sources = tuple(_state_source(check, item, f"state[{i}]") for i, item in enumerate(state_items))
    total = sum(s.size for s in sources)
    if total != STATE_DIM:
        check.fail("state", f"{STATE_DIM} selected joint values in all (ARM's state)",
                   f"{total}" + (f" ({' + '.join(str(s.size) for s in sources)})" if len(sources) > 1 else ""),
                   as_text=True)
    name = data.get("name", _MISSING)
    name = Path(source).stem if name is _MISSING else check.text(name, "name", "a preset name (string)")
    lerobot = data.get("lerobot", _MISSING)
    return Preset(
        name=name,
        cameras=cameras,
        state=sources,
        leader=check.topics(data.get("leader", _MISSING), "leader"),
        lerobot=None if lerobot is _MISSING else replace(
            parse_preset(lerobot, f"{source}: lerobot", LEROBOT_KEYS), name=name),
    )

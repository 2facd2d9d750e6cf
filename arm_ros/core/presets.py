"""Topic presets: which topics carry the three cameras and the 14-D joint state of a robot.

A preset is a YAML file in `config/presets/` chosen by name (`agilex`, `trossen_aloha`,
`joint_states14`) or a path to a user's own file of the same shape.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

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
    # what the live node subscribes to per camera: "raw" (TOPIC, Image) or "compressed"
    # (TOPIC/compressed, CompressedImage); bag readers take whichever the recording has
    transport: dict[str, str] = field(default_factory=lambda: dict.fromkeys(CAMERAS, "raw"))

    @property
    def camera_topics(self) -> list[str]:
        return [self.cameras[c] for c in CAMERAS]

    @property
    def state_topics(self) -> list[str]:
        return [s.topic for s in self.state]


def available_presets() -> list[str]:
    return sorted(p.stem for p in config_path("presets").glob("*.yaml"))


def load_preset(name_or_path: str | Path = DEFAULT_PRESET) -> Preset:
    """Load a preset by name or YAML path; raise PresetError naming the file and the bad field."""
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
    except (OSError, yaml.YAMLError) as exc:
        raise PresetError(f"{path}: cannot read preset: {exc}") from None
    return parse_preset(data, source=str(path))


def parse_preset(data: object, source: str = "<preset>") -> Preset:
    if not isinstance(data, dict):
        raise PresetError(f"{source}: expected a mapping with 'cameras' and 'state'")
    cameras = data.get("cameras")
    if not isinstance(cameras, dict) or set(cameras) != set(CAMERAS):
        raise PresetError(f"{source}: 'cameras' must map exactly {list(CAMERAS)} to topics")
    state_items = data.get("state")
    if not isinstance(state_items, list) or not state_items:
        raise PresetError(f"{source}: 'state' must be a list of JointState topics")
    sources = []
    for i, item in enumerate(state_items):
        if not isinstance(item, dict) or "topic" not in item:
            raise PresetError(f"{source}: state[{i}] needs a 'topic'")
        names = tuple(str(n) for n in item.get("names") or ())
        indices = tuple(int(n) for n in item.get("indices") or ())
        if bool(names) == bool(indices):
            raise PresetError(f"{source}: state[{i}] ({item['topic']}) needs either 'names' or 'indices'")
        sources.append(StateSource(topic=str(item["topic"]), indices=indices, names=names))
    transport = data.get("transport") or {}
    if isinstance(transport, str):
        transport = dict.fromkeys(CAMERAS, transport)
    if not isinstance(transport, dict) or set(transport) - set(CAMERAS) or set(transport.values()) - {"raw", "compressed"}:
        raise PresetError(f"{source}: 'transport' must map cameras to raw or compressed")
    total = sum(s.size for s in sources)
    if total != STATE_DIM:
        raise PresetError(f"{source}: state selects {total} values, ARM needs {STATE_DIM}")
    return Preset(
        name=str(data.get("name", Path(source).stem)),
        cameras={c: str(cameras[c]) for c in CAMERAS},
        state=tuple(sources),
        leader=tuple(str(t) for t in data.get("leader") or ()),
        transport={c: str(transport.get(c, "raw")) for c in CAMERAS},
    )

"""Where the package's data files (config, presets, message schemas) live.

Installed by colcon or pip they are under `<prefix>/share/arm_ros`; in a source checkout (editable
install, tests) they are beside the package. The checkout wins so edits take effect at once.
"""
from __future__ import annotations

import sys
from pathlib import Path

from arm_ros.core.errors import ArmError

_CHECKOUT = Path(__file__).resolve().parents[2]


def share_dir() -> Path:
    """The directory that holds `config/` and `msg_schemas/`."""
    if (_CHECKOUT / "config" / "presets").is_dir():
        return _CHECKOUT
    installed = Path(sys.prefix) / "share" / "arm_ros"
    if installed.is_dir():
        return installed
    raise FileNotFoundError(f"arm_ros data files not found under {_CHECKOUT} or {installed}")


def config_path(*parts: str) -> Path:
    return share_dir().joinpath("config", *parts)


def msg_dir() -> Path:
    return share_dir() / "msg_schemas" / "arm_ros_msgs" / "msg"


def fastdds_profile() -> Path:
    return config_path("fastdds_shm.xml")


DEFAULT_MODEL = "arm_sim_cnn"


def resolve_model(path: str | Path | None) -> Path:
    """The checkpoint to load: the given path, else the bundled default (`--model` omitted)."""
    if path:
        return Path(path).expanduser()
    bundled = share_dir() / "models" / DEFAULT_MODEL
    if not bundled.is_dir():
        raise ArmError(f"bundled model {bundled} is missing; pass --model CHECKPOINT")
    return bundled

"""Where the package's data files (config, presets, message schemas) live.

Installed by colcon or pip they are under `<prefix>/share/arm_ros`; in a source checkout (editable
install, tests) they are beside the package. The checkout wins so edits take effect at once.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from arm_ros.core.errors import ArmError

_CHECKOUT = Path(__file__).resolve().parents[2]


def _install_prefixes() -> list[Path]:
    """The package's own install prefix (`<prefix>/lib/pythonX.Y/site-packages/arm_ros/core/` -> `<prefix>`:
    for a colcon install that is install/arm_ros, not sys.prefix), then sys.prefix."""
    parents = Path(__file__).resolve().parents
    return ([parents[5]] if len(parents) > 5 else []) + [Path(sys.prefix)]


def share_dir() -> Path:
    """The directory that holds `config/` and `msg_schemas/`."""
    if (_CHECKOUT / "config" / "presets").is_dir():
        return _CHECKOUT
    candidates = [prefix / "share" / "arm_ros" for prefix in _install_prefixes()]
    for installed in candidates:
        if installed.is_dir():
            return installed
    raise FileNotFoundError(f"arm_ros data files not found under {_CHECKOUT} or {' or '.join(map(str, candidates))}")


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


def user_cache_dir() -> Path:
    """Where decoded steps and features are cached by default: `$XDG_CACHE_HOME/arm_ros`, else
    `~/.cache/arm_ros`; never the working directory, which may be a checkout or a dataset folder.
    A relative XDG_CACHE_HOME is ignored, as the XDG spec says."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(base) if os.path.isabs(base) else Path.home() / ".cache") / "arm_ros"

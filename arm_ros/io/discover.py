"""Finding bags: rosbag2 directories, standalone .mcap files, and folders that hold either."""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from arm_ros.core.errors import BagError


def bag_name(path: Path) -> str:
    """The episode name of a bag, which names its outputs: a file's stem or a directory's name."""
    return path.stem if path.is_file() else path.name


def bag_fingerprint(path: Path) -> list:
    """What identifies a bag's contents for caches: its resolved path and each file's name, size and mtime,
    so an edited, re-recorded or replaced bag is never served from a stale cache entry."""
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
    return [str(path.resolve()), [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]]


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Expand PATHs into bags: rosbag2 directories, .mcap files, and folders holding either."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise BagError(f"{p}: no such file or directory")
        if p.is_file():
            if p.suffix not in (".mcap", ".db3"):
                raise BagError(f"{p}: not a bag (expected a rosbag2 directory or a .mcap file)")
            found.append(p)
        elif (p / "metadata.yaml").is_file() or any(p.glob("*.db3")):  # no metadata: recorder was killed
            found.append(p)
        else:  # a folder of bags: take .mcap files and bag directories, ignore anything else
            for child in sorted(p.iterdir()):
                if child.is_dir():
                    found.extend(find_bags([child]))
                elif child.suffix == ".mcap":
                    found.append(child)
    return found

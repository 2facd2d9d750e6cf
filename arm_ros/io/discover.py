"""Finding bags: rosbag2 directories, standalone .mcap/.db3 files, and folders that hold either.

A recording is one episode. A directory with metadata.yaml is one recording. Without it (the
recorder was killed before writing it), the storage files directly inside a directory are one
recording when they are rosbag2's split files (`<name>_0.mcap`, `<name>_1.mcap`, ...) whose time
ranges chain, or when their time ranges chain end to start; they are separate bags when no two of
them chain (e.g. sim episodes that all start at the same instant). Anything in between is refused
with the list of files found, rather than guessed. The project's sidecars beside a bag (labels,
truth, fragment, policy data, arm label's lock), given among PATHs as a shell glob like `dir/*`
does, are skipped: they belong to a bag, they are not one. A LeRobot dataset root (meta/info.json) is
its episodes, each one unit as a bag is (io.lerobot_dataset names them).
"""
from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from arm_ros.core.errors import BagError
from arm_ros.core.labels import SUFFIXES as LABELS_SUFFIXES
from arm_ros.core.tasks import TaskChoice, is_instruction, resolve_task
from arm_ros.core.time import NS
from arm_ros.io.lerobot_dataset import dataset_episode_paths, dataset_fingerprint, episode_ref, episode_task, is_dataset
from arm_ros.io.storage import COMPRESSED_SUFFIXES, STORAGE_SUFFIXES, file_span

METADATA = "metadata.yaml"
SPLIT_NAME = re.compile(r"(?P<stem>.+)_(?P<index>\d+)(?P<suffix>\.mcap|\.db3)")
# consecutive split files: the next starts at most this long after the previous one's last message ...
CHAIN_GAP_NS = NS
# ... or this much before it (receive times of different topics are stamped by different threads)
CHAIN_OVERLAP_NS = NS // 10
# what this project writes beside a bag: core.labels' files, io.fragments' FRAGMENT_SUFFIX (not imported:
# fragments imports this module), sim.record's policy data; and labeler.lock's LOCK_NAME
SIDECAR_SUFFIXES = (*LABELS_SUFFIXES, ".fragment.json", ".policy.npz")
SIDECAR_NAMES = (".arm-label.lock",)


def bag_name(path: Path) -> str:
    """The episode name of a bag, which names its outputs: a file's stem or a directory's name."""
    return path.stem if path.is_file() else path.name


def bag_fingerprint(path: Path) -> list:
    """What identifies a bag's contents for caches: its resolved path and each file's name, size and mtime,
    so an edited, re-recorded or replaced bag is never served from a stale cache entry (a dataset episode:
    its index and its dataset's files, io.lerobot_dataset.dataset_fingerprint)."""
    ref = episode_ref(path)
    if ref is not None:
        return dataset_fingerprint(ref)
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
    return [str(path.resolve()), [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]]


def reindex_hint(path: Path) -> str:
    return f"write one with `arm reindex {path} --out NEW_DIR` (copies the files; the input is not changed)"


def storage_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix in STORAGE_SUFFIXES)


def compressed_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.is_file() and p.name.endswith(COMPRESSED_SUFFIXES))


@dataclass(frozen=True)
class Layout:
    """How the storage files directly inside a directory without metadata.yaml form bags."""

    recording: list[Path]  # the files of one recording, in time order (empty: none)
    standalone: list[Path]  # files that are bags of their own


def _split_order(files: list[Path]) -> list[Path] | None:
    """The files in index order when all are one rosbag2 split set (`<stem>_<k>`), else None."""
    matches = [SPLIT_NAME.fullmatch(p.name) for p in files]
    if not all(matches) or len({(m["stem"], m["suffix"]) for m in matches}) != 1:
        return None
    by_index = {int(m["index"]): p for m, p in zip(matches, files)}
    absent = sorted(set(range(max(by_index) + 1)) - set(by_index))
    if absent:
        m = matches[0]
        names = ", ".join(f"{m['stem']}_{k}{m['suffix']}" for k in absent)
        raise BagError(f"{files[0].parent}: split files {', '.join(p.name for p in files)} without {METADATA}: "
                       f"{names} {'is' if len(absent) == 1 else 'are'} missing")
    return [by_index[k] for k in sorted(by_index)]


def _chains(a: tuple[int, int] | None, b: tuple[int, int] | None) -> bool:
    """Does the file spanning `b` continue the one spanning `a` (spans: first, one past last message)?"""
    return a is not None and b is not None and -CHAIN_OVERLAP_NS <= b[0] - (a[1] - 1) <= CHAIN_GAP_NS \
        and b[1] >= a[1]


def _ambiguous(directory: Path, files: list[Path], why: str) -> BagError:
    names = " ".join(p.name for p in files)
    return BagError(f"{directory}: no {METADATA}, and the files {', '.join(p.name for p in files)} {why}; "
                    "give the files one by one to read them as separate bags, or make them one recording with "
                    f"`arm reindex {directory} --out NEW_DIR --files {names}` (in their order)")


def dir_layout(directory: Path) -> Layout:
    """Group a metadata-less directory's storage files into one recording or separate bags."""
    files = storage_files(directory)
    if len(files) <= 1:  # a lone database is a recording whose recorder was killed; a lone .mcap a bag
        return Layout(files, []) if files and files[0].suffix == ".db3" else Layout([], files)
    spans = {p: file_span(p) for p in files}
    split = _split_order(files)
    if split is not None:
        if all(_chains(spans[a], spans[b]) for a, b in zip(split, split[1:])):
            return Layout(split, [])
        raise _ambiguous(directory, split, "are named as rosbag2 split files but their time ranges do not chain")
    ordered = sorted(files, key=lambda p: (spans[p] or (0, 0), p.name))
    links = [_chains(spans[a], spans[b]) for a, b in zip(ordered, ordered[1:])]
    if not any(links):
        return Layout([], files)
    if all(links) and len({p.suffix for p in files}) == 1:
        return Layout(ordered, [])
    raise _ambiguous(directory, ordered, "chain in time only in part (one recording or several?)")


def recording_files(directory: Path) -> list[Path]:
    """The storage files of the one recording in a metadata-less directory, in time order."""
    layout = dir_layout(directory)
    if layout.standalone:
        raise BagError(f"{directory}: holds {len(layout.standalone)} separate bags, not one recording: "
                       f"{', '.join(p.name for p in layout.standalone)}")
    return layout.recording


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Expand PATHs into bags: rosbag2 directories, storage files, LeRobot datasets' episodes (a dataset root,
    or one episode's path), and folders holding any of them."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists() and episode_ref(p) is not None:
            found.append(p)
            continue
        if not p.exists():
            raise BagError(f"{p}: no such file or directory")
        if p.is_file() and (p.name.endswith(SIDECAR_SUFFIXES) or p.name in SIDECAR_NAMES):
            continue  # a bag's sidecar, given by a glob over the bags' folder
        if p.is_file():
            found.append(_file_bag(p))
        elif (p / METADATA).is_file():
            found.append(p)
        elif is_dataset(p):
            found.extend(dataset_episode_paths(p))
        else:
            found.extend(_folder_bags(p))
    return found


def find_named_bags(paths: Sequence[str | Path]) -> list[Path]:
    """find_bags for commands whose outputs are named after the bags: none found, or two bags of one name,
    is refused before anything is read."""
    bags = find_bags(paths)
    if not bags:
        raise BagError(f"no bags found in {' '.join(map(str, paths))}")
    names = [bag_name(b) for b in bags]
    if len(set(names)) != len(names):
        raise BagError("two bags share a name; outputs are named after bags, so give them distinct names")
    return bags


def _file_bag(path: Path) -> Path:
    if path.name.endswith(COMPRESSED_SUFFIXES):
        raise BagError(f"{path}: a zstd-compressed storage file is read through its bag's {METADATA}; if that is "
                       f"missing, {reindex_hint(path.parent)}")
    if path.suffix not in STORAGE_SUFFIXES:
        raise BagError(f"{path}: not a bag (expected a rosbag2 directory, a .mcap or a .db3 file)")
    return path


def _folder_bags(folder: Path) -> list[Path]:
    """A metadata-less directory: one recording, compressed files that need metadata (reported when the
    bag is opened), or a folder of bags (its storage files and, recursively, its subdirectories)."""
    layout = dir_layout(folder)
    if layout.recording or (compressed_files(folder) and not layout.standalone):
        return [folder]
    found = list(layout.standalone)
    for child in sorted(folder.iterdir()):
        if child.is_dir():
            found.extend(find_bags([child]))
    return found


def metadata_task(bag: Path) -> str | None:
    """The task instruction a rosbag2 bag carries in its metadata.yaml (`rosbag2_bagfile_information:
    custom_data: {task: ...}`, a str -> str map rosbag2 keeps for users), or None: no metadata.yaml,
    no custom_data or no task in it. A storage file counts as its directory's bag when that directory's
    metadata.yaml lists it."""
    meta = bag / METADATA if bag.is_dir() else bag.parent / METADATA
    if not meta.is_file():
        return None
    try:
        info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information") or {}
    except (OSError, AttributeError, yaml.YAMLError) as exc:
        raise BagError(f"{meta}: unreadable metadata ({' '.join(str(exc).split())})") from None
    if bag.is_file() and bag.name not in [Path(p).name for p in info.get("relative_file_paths") or []]:
        return None
    custom = info.get("custom_data") or {}
    task = custom.get("task") if isinstance(custom, dict) else None
    if task is not None and not is_instruction(task):
        raise BagError(f"{meta}: custom_data.task must be a non-empty instruction, got {task!r}")
    return task


def bag_task(bag: Path, choice: TaskChoice, known: Sequence[str], labels_task: str | None = None,
             required: bool = True) -> str | None:
    """The bag's task instruction by core.tasks' rule: `choice` (--task, --task-map), `labels_task`
    (its labels file's), its metadata.yaml's (a dataset episode: its tasks in meta/episodes), else the only
    one of `known` (the checkpoint's tasks)."""
    ref = episode_ref(bag)
    stored = (lambda: episode_task(ref)) if ref is not None else (lambda: metadata_task(bag))
    return resolve_task(bag_name(bag), str(bag), choice, labels_task, stored, known, required)

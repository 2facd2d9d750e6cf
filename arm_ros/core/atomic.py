"""Atomic outputs: write beside the destination, then rename, so a reader never sees half a file."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(dest: str | Path, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to `dest`; on success move it onto `dest`, on error remove it.

    With `directory=True` the temporary path does not exist yet (for writers that create their
    own directory, like rosbag2) and an existing `dest` directory is replaced.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    tmp = tmp_root / dest.name
    try:
        yield tmp
        if directory and dest.is_dir():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)


def write_json(dest: str | Path, obj: object) -> Path:
    """Write `obj` as indented JSON at `dest`, atomically (small sidecars and metadata files)."""
    with atomic_path(dest) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
    return Path(dest)

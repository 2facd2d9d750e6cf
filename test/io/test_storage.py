"""io/storage: every reader of a recording or one of its files is a `StorageReader` (rosbags' MCAP and
sqlite3 readers, a salvaged file, a Recording), and io's modules stand in layers: they import only core
and io, at the top of the module, with no circle among them."""
from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

from arm_ros.io.recording import open_recording
from arm_ros.io.salvage import SalvagedBag
from arm_ros.io.storage import StorageReader, file_span, open_storage
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic

IO = Path(__file__).resolve().parents[2] / "arm_ros" / "io"


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_files_and_recordings_are_storage_readers_with_one_time_range(tmp_path, trossen, storage):
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(storage=storage, width=32, height=24))
    (file,) = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    reader, note = open_storage(file)
    with open_recording(bag) as recording:
        assert note is None and isinstance(reader, StorageReader) and isinstance(recording, StorageReader)
        assert recording.metadata.message_count == reader.metadata.message_count > 0
        assert file_span(file) == (recording.metadata.start_time, recording.metadata.end_time) \
            == (reader.metadata.start_time, reader.metadata.end_time)
    reader.close()


def test_a_salvaged_file_is_a_storage_reader(tmp_path, trossen):
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(duration_s=6.0, width=160, height=120))
    damaged = tmp_path / "damaged.mcap"
    shutil.copy(bag / "ep.mcap", damaged)
    damaged.write_bytes(damaged.read_bytes()[: int(damaged.stat().st_size * 0.6)])  # no index, no footer
    salvaged, note = open_storage(damaged)
    assert isinstance(salvaged, SalvagedBag) and isinstance(salvaged, StorageReader) and "damaged" in note
    first = next(iter(salvaged.messages(salvaged.connections)))
    assert first[1] == salvaged.metadata.start_time
    salvaged.close()
    assert not isinstance(object(), StorageReader)  # the check looks at the members, not at any class


def _io_imports(path: Path) -> tuple[set[str], list[str]]:
    """The arm_ros modules a module imports at its top, and any import inside a function or class."""
    tree = ast.parse(path.read_text())
    top = {n.module for n in tree.body if isinstance(n, ast.ImportFrom) and n.module} | {
        a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    scopes = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
    nested = [f"{path.name}:{n.lineno}" for scope in scopes for n in ast.walk(scope)
              if isinstance(n, (ast.Import, ast.ImportFrom))]
    return {m for m in top if m.startswith("arm_ros")}, nested


def test_io_imports_only_core_and_io_in_layers():
    graph, hidden = {}, []
    for path in sorted(IO.glob("*.py")):
        imports, nested = _io_imports(path)
        hidden += nested
        assert all(m.startswith(("arm_ros.core.", "arm_ros.io.")) for m in imports), f"{path.name}: {imports}"
        graph[f"arm_ros.io.{path.stem}"] = {m for m in imports if m.startswith("arm_ros.io.")}
    assert not hidden, f"imports inside functions hide the order of io's layers: {hidden}"
    done: set[str] = set()
    while len(done) < len(graph):  # peel off the modules whose imports are all done; a circle is what is left
        ready = {m for m, deps in graph.items() if m not in done and deps <= done}
        assert ready, f"import circle among {sorted(set(graph) - done)}"
        done |= ready

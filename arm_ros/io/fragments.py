"""Cut takeover segments out of a bag as fragment episodes that `arm annotate` accepts.

The intervention log (written by intervention_monitor) gives each takeover's start and end; every
message of the source bag logged in [start - margin, end + margin] goes, unchanged, into a new
rosbag2 directory `<bag>_takeover_<k>`. The source is only read.

Beside each fragment, `<bag>_takeover_<k>.fragment.json` carries what the log knew about the takeover:
its source bag, start and end, and the progress before and after it. `arm annotate --fragment` starts
the fragment's progress at `progress_before` (the live progress when the human took over), since a
fragment picks the task up where the policy left it, not at 0.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.atomic import write_json
from arm_ros.core.errors import ArmError
from arm_ros.core.time import NS
from arm_ros.io.discover import bag_name
from arm_ros.io.recording import open_recording
from arm_ros.io.writer import BagWriter

# The intervention log, one row per request or takeover: written by the intervention_monitor node, read here.
LOG_SCHEMA = pa.schema([("episode", pa.string()), ("t_request_ns", pa.int64()), ("reason", pa.string()),
                        ("t_takeover_start_ns", pa.int64()), ("t_takeover_end_ns", pa.int64()),
                        ("progress_before", pa.float32()), ("progress_after", pa.float32())])


FRAGMENT_SUFFIX = ".fragment.json"
FRAGMENT_FORMAT = "arm_ros.fragment/1"


@dataclass(frozen=True)
class Takeover:
    """One completed takeover of the intervention log."""

    episode: str
    start_ns: int
    end_ns: int
    progress_before: float | None  # the live progress when the human took over
    progress_after: float | None
    reason: str = ""


def takeovers(log_path: Path, episode: str | None = None) -> list[Takeover]:
    """Every completed takeover in the log, optionally for one episode."""
    try:
        table = pq.read_table(log_path).to_pydict()
    except (OSError, ValueError) as exc:
        raise ArmError(f"{log_path}: cannot read intervention log: {exc}") from None
    missing = {"t_takeover_start_ns", "t_takeover_end_ns"} - set(table)
    if missing:
        raise ArmError(f"{log_path}: not an intervention log (no {sorted(missing)})")
    n = len(table["t_takeover_start_ns"])
    column = {name: table.get(name, [None] * n) for name in LOG_SCHEMA.names}
    rows = [Takeover(ep, s, e, before, after, reason or "") for ep, s, e, before, after, reason in
            zip(column["episode"], column["t_takeover_start_ns"], column["t_takeover_end_ns"],
                column["progress_before"], column["progress_after"], column["reason"])]
    return [r for r in rows if r.start_ns is not None and r.end_ns is not None
            and (episode is None or r.episode == episode)]


def cut_fragments(bag: Path, segments: list[Takeover], out_dir: Path, margin_s: float = 0.0) -> list[Path]:
    """Write each takeover's messages as a fragment bag, with its sidecar beside it; returns the bags."""
    out = []
    name = bag_name(bag)
    margin = round(margin_s * NS)
    with open_recording(bag) as reader:
        for k, seg in enumerate(segments):
            dest = out_dir / f"{name}_takeover_{k}"
            with BagWriter(dest, "mcap") as writer:
                for conn, t, raw in reader.messages(start=seg.start_ns - margin, stop=seg.end_ns + margin + 1):
                    writer.write_raw(conn.topic, conn.msgtype, t, raw)
            write_json(sidecar_path(dest), {"format": FRAGMENT_FORMAT, "source": str(bag), "margin_s": margin_s,
                                            **asdict(seg)})
            out.append(dest)
    return out


def sidecar_path(fragment: Path) -> Path:
    """`<fragment>.fragment.json` beside the fragment bag (a directory or an .mcap file)."""
    stem = fragment.with_suffix("") if fragment.suffix == ".mcap" else fragment
    return stem.parent / f"{stem.name}{FRAGMENT_SUFFIX}"


def fragment_start(fragment: Path) -> float | None:
    """The progress a fragment starts from (its sidecar's progress_before), None without a sidecar."""
    path = sidecar_path(fragment)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if data.get("format") != FRAGMENT_FORMAT:
            raise ValueError(f"format is {data.get('format')!r}, not {FRAGMENT_FORMAT!r}")
        before = data["progress_before"]
        start = None if before is None else float(before)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ArmError(f"{path}: not a fragment sidecar ({type(exc).__name__}: {exc})") from None
    if start is not None and not 0.0 <= start <= 1.0:
        raise ArmError(f"{path}: progress_before {start} is outside [0, 1]")
    return start

"""Cut takeover segments out of a bag as fragment episodes that `arm annotate` accepts.

The intervention log (written by intervention_monitor) gives each takeover's start and end; every
message of the source bag logged in [start - margin, end + margin] goes, unchanged, into a new
rosbag2 directory `<bag>_takeover_<k>`. The source is only read.
"""
from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from rosbags.rosbag2 import Reader

from arm_ros.core.errors import ArmError
from arm_ros.core.time import NS
from arm_ros.io.discover import bag_name
from arm_ros.io.writer import BagWriter

# The intervention log, one row per request or takeover: written by the intervention_monitor node, read here.
LOG_SCHEMA = pa.schema([("episode", pa.string()), ("t_request_ns", pa.int64()), ("reason", pa.string()),
                        ("t_takeover_start_ns", pa.int64()), ("t_takeover_end_ns", pa.int64()),
                        ("progress_before", pa.float32()), ("progress_after", pa.float32())])


def takeovers(log_path: Path, episode: str | None = None) -> list[tuple[int, int]]:
    """(start, end) of every completed takeover in the log, optionally for one episode."""
    try:
        table = pq.read_table(log_path).to_pydict()
    except (OSError, ValueError) as exc:
        raise ArmError(f"{log_path}: cannot read intervention log: {exc}") from None
    missing = {"t_takeover_start_ns", "t_takeover_end_ns"} - set(table)
    if missing:
        raise ArmError(f"{log_path}: not an intervention log (no {sorted(missing)})")
    rows = zip(table["episode"], table["t_takeover_start_ns"], table["t_takeover_end_ns"])
    return [(s, e) for ep, s, e in rows if s is not None and e is not None and (episode is None or ep == episode)]


def cut_fragments(bag: Path, segments: list[tuple[int, int]], out_dir: Path, margin_s: float = 0.0) -> list[Path]:
    out = []
    name = bag_name(bag)
    margin = round(margin_s * NS)
    with Reader(bag) as reader:
        for k, (start, end) in enumerate(segments):
            dest = out_dir / f"{name}_takeover_{k}"
            with BagWriter(dest, "mcap") as writer:
                for conn, t, raw in reader.messages(start=start - margin, stop=end + margin + 1):
                    writer.write_raw(conn.topic, conn.msgtype, t, raw)
            out.append(dest)
    return out

"""`arm monitor`: replay the intervention rules over annotated bags (progress.parquet from
`arm annotate`) to tune thresholds on recordings; scores them against labelled failures when the
bags have labels. An episode needs an intervention when its labels contain a regressive second
(a drop, a miss, also a drop later recovered); one without (a clean success, a stall that resumes)
should raise none. The delay is from the first regressive second to the first request.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.errors import ArmError
from arm_ros.core.intervention import REQUEST, InterventionRules, MonitorConfig
from arm_ros.core.labels import labels_path, load_labels
from arm_ros.core.time import NS
from arm_ros.io.discover import bag_name, find_bags
from arm_ros.io.tables import write_table

SCHEMA = pa.schema([("episode", pa.string()), ("t_request_ns", pa.int64()), ("reason", pa.string()),
                    ("progress", pa.float32()), ("advantage", pa.int8())])


@dataclass
class EpisodeResult:
    episode: str
    requests: list  # Events of kind REQUEST
    failed: bool | None  # labels contain a regressive second; None when unlabelled
    failure_ns: int | None  # the first regressive second's end (the failure's onset)


def replay(paths, annotations: Path, cfg: MonitorConfig) -> list[EpisodeResult]:
    table = annotations / "progress.parquet"
    if not table.is_file():
        raise ArmError(f"{table}: not found; run `arm annotate ... --out {annotations}` first")
    rows = pq.read_table(table).to_pydict()
    by_episode: dict[str, list[int]] = {}
    for i, ep in enumerate(rows["episode"]):
        by_episode.setdefault(ep, []).append(i)
    results = []
    for bag in find_bags(paths):
        name = bag_name(bag)
        if name not in by_episode:
            raise ArmError(f"{bag}: episode {name!r} is not in {table}")
        rules = InterventionRules(cfg)
        requests = []
        for i in by_episode[name]:
            completion = rows["completion"][i]
            if completion is None or np.isnan(completion):
                continue  # a skipped tick
            event = rules.update(rows["t_ns"][i], rows["advantage"][i], rows["progress"][i], completion)
            if event is not None and event.kind == REQUEST:
                requests.append(event)
        failed = failure_ns = None
        lp = labels_path(bag)
        if lp is not None:
            labels = load_labels(lp)
            regress = np.flatnonzero(labels.labels == -1)
            failed = bool(len(regress))
            failure_ns = int(labels.tick_ns[regress[0] + 1]) if len(regress) else None
        results.append(EpisodeResult(name, requests, failed, failure_ns))
    return results


def write_interventions(path: Path, results: list[EpisodeResult]) -> Path:
    cols = {k: [] for k in SCHEMA.names}
    for r in results:
        for e in r.requests:
            cols["episode"].append(r.episode)
            cols["t_request_ns"].append(e.t_ns)
            cols["reason"].append(e.reason)
            cols["progress"].append(e.progress)
            cols["advantage"].append(e.advantage)
    return write_table(path, cols, SCHEMA)


def score(results: list[EpisodeResult]) -> dict:
    """Precision/recall of "this episode needed an intervention", delay and false alarms."""
    labelled = [r for r in results if r.failed is not None]
    failed = [r for r in labelled if r.failed]
    ok = [r for r in labelled if not r.failed]
    detected = [r for r in failed if r.requests]
    flagged = [r for r in labelled if r.requests]
    delays = [(r.requests[0].t_ns - r.failure_ns) / NS for r in detected if r.failure_ns is not None]
    return {
        "episodes": len(results), "labelled": len(labelled), "failed": len(failed),
        "recall": len(detected) / len(failed) if failed else float("nan"),
        "precision": sum(r.failed for r in flagged) / len(flagged) if flagged else float("nan"),
        "false_alarms_per_clean_episode": sum(len(r.requests) for r in ok) / len(ok) if ok else float("nan"),
        "delay_s_median": float(np.median(delays)) if delays else float("nan"),
        "delay_s_max": float(np.max(delays)) if delays else float("nan"),
    }

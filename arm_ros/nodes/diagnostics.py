"""What the live node reports on /diagnostics after each tick: one status per input stream (ERROR before
its first message, WARN while stale or bad, with its rate and age) and one for the ticks (the counters
of `live.TickStats`, WARN while a stream has a problem or the last tick overran its period)."""
from __future__ import annotations

from collections.abc import Mapping

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from arm_ros.nodes.live import StreamBuffers, TickStats


def tick_statuses(name: str, topics: Mapping[str, str], buffers: StreamBuffers, t_ns: int, max_age_s: float,
                  stats: TickStats, problems: Mapping[str, str]) -> list[DiagnosticStatus]:
    """The statuses of node `name` at tick t: each stream (`topics`: stream key -> topic, in order), then
    the ticks. `problems`: stream key -> the problem that makes its ticks skipped, until it clears."""
    statuses = [stream_status(name, key, topic, buffers, t_ns, max_age_s, problems) for key, topic in topics.items()]
    warn = bool(problems) or stats.overran
    ticks = DiagnosticStatus(name=f"{name}: ticks", hardware_id=name, level=DiagnosticStatus.WARN if warn else
                             DiagnosticStatus.OK, message=stats.message(bool(problems)))
    ticks.values = [KeyValue(key=k, value=v) for k, v in stats.values()]
    return statuses + [ticks]


def stream_status(name: str, key: str, topic: str, buffers: StreamBuffers, t_ns: int, max_age_s: float,
                  problems: Mapping[str, str]) -> DiagnosticStatus:
    """One stream at tick t: ERROR before its first message, WARN while stale or bad, with rate and age."""
    rate, age = buffers.stats(key, t_ns)
    status = DiagnosticStatus(name=f"{name}: {topic}", hardware_id=topic)
    if age is None:
        status.level, status.message = DiagnosticStatus.ERROR, "no messages received"
    else:
        stale = age > max_age_s
        status.level = DiagnosticStatus.WARN if stale or key in problems else DiagnosticStatus.OK
        status.message = "stale" if stale else problems.get(key) or "ok"
        status.values.append(KeyValue(key="age_s", value=f"{age:.3f}"))
    status.values.append(KeyValue(key="rate_hz", value=f"{rate:.1f}"))
    return status

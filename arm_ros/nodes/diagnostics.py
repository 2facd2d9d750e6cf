"""What the live node reports on /diagnostics after each tick: one status per input stream (ERROR before
its first good message, WARN while stale, bad or dropping malformed messages, with its rate, age and a
`dropped_<kind>` count per kind of message dropped) and one for the ticks (the counters of
`live.TickStats`, WARN while a stream has a problem or the last tick overran its period)."""
from __future__ import annotations

from collections.abc import Mapping

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from arm_ros.nodes.live import DropCounts, StreamBuffers, TickStats


def tick_statuses(name: str, topics: Mapping[str, str], buffers: StreamBuffers, t_ns: int, max_age_s: float,
                  stats: TickStats, problems: Mapping[str, str], drops: DropCounts) -> list[DiagnosticStatus]:
    """The statuses of node `name` at tick t: each stream (`topics`: stream key -> topic, in order), then
    the ticks. `problems`: stream key -> the problem that makes its ticks skipped, until it clears."""
    statuses = [stream_status(name, key, topic, buffers, t_ns, max_age_s, problems, drops)
                for key, topic in topics.items()]
    warn = bool(problems) or stats.overran
    ticks = DiagnosticStatus(name=f"{name}: ticks", hardware_id=name, level=DiagnosticStatus.WARN if warn else
                             DiagnosticStatus.OK, message=stats.message(bool(problems)))
    ticks.values = [KeyValue(key=k, value=v) for k, v in stats.values()]
    return statuses + [ticks]


def stream_status(name: str, key: str, topic: str, buffers: StreamBuffers, t_ns: int, max_age_s: float,
                  problems: Mapping[str, str], drops: DropCounts) -> DiagnosticStatus:
    """One stream at tick t: ERROR before its first good message, WARN while stale or bad or while malformed
    messages keep coming (the message says which kinds), with rate, age and the dropped counts."""
    rate, age = buffers.stats(key, t_ns)
    dropping = drops.recent(key, t_ns)
    why = f"every message dropped ({', '.join(dropping)})" if dropping else ""
    status = DiagnosticStatus(name=f"{name}: {topic}", hardware_id=topic)
    if age is None:
        status.level = DiagnosticStatus.ERROR
        status.message = f"no good message received: {why}" if why else "no messages received"
    else:
        stale = age > max_age_s
        status.level = DiagnosticStatus.WARN if stale or key in problems or dropping else DiagnosticStatus.OK
        if stale:
            status.message = f"stale: {why}" if why else "stale"
        else:
            status.message = problems.get(key) or (f"ok, dropping malformed messages ({', '.join(dropping)})"
                                                   if dropping else "ok")
        status.values.append(KeyValue(key="age_s", value=f"{age:.3f}"))
    status.values.append(KeyValue(key="rate_hz", value=f"{rate:.1f}"))
    status.values += [KeyValue(key=f"dropped_{kind}", value=str(n)) for kind, n in drops.of(key).items()]
    return status

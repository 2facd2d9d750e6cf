"""Malformed messages mixed into a good stream, for the live node's fuzz test and bench (ROS-free: the
publisher that sends them over DDS is bench/live_fuzz_publisher.py, which imports this).

- `at_camera_rate`: a sample bag's cameras at a real camera's rate and size (its frames enlarged and
  repeated at new stamps), for a run at 30 Hz x 640x480 from a 5 Hz x 320x240 sample.
- `with_raw_camera`: a sample bag with one camera turned into raw rgb8 Images, so one bag carries both
  image types (the node takes each camera's one published transport); this is the clean bag.
- `plan` and `malform`: seeded extra messages of each kind in core.messages.KINDS on every topic it
  applies to, each a good message of its topic made bad one way (rclpy and rosbags messages alike).
- `with_bad_messages`: the clean bag with the planned messages written in (the offline side).
- `run_live_fuzz` and `judge`: the real reward_node process fed by the publisher for a number of plays
  of the clean bag, and what it did against the offline causal annotation of the clean bag.
"""
from __future__ import annotations

import bisect
import json
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arm_ros.core.images import decode_image, encode_jpeg
from arm_ros.core.presets import Preset
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.io.reader import EpisodeReader
from arm_ros.io.recording import open_recording
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE, JOINT_STATE, header, typestore
from arm_ros.io.writer import BagWriter, image_msg
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.testing.load import rss_mb
from arm_ros.testing.processes import stop

BAD_KINDS = {
    IMAGE: ("image_geometry", "image_encoding", "stamp_zero", "stamp_future"),
    COMPRESSED_IMAGE: ("compressed_format", "compressed_truncated", "stamp_zero", "stamp_future"),
    JOINT_STATE: ("state_count", "state_names", "state_nonfinite", "stamp_zero", "stamp_future"),
}
LATENCY_S = 0.25  # the node's latency allowance in these runs (generous: frames must arrive on a busy box)
NODE_PARAMS = ("use_sim_time:=true", "preset:=trossen_aloha", f"latency:={LATENCY_S}", "camera_queue_depth:=200",
               "state_queue_depth:=1000")  # deep queues: a best-effort reader on a busy core drops nothing


@dataclass(frozen=True)
class Event:
    """One malformed message: when (bag time), where, what kind, and which variant of that kind."""

    t_ns: int
    topic: str
    kind: str
    variant: int


def plan(topics: Mapping[str, str], ticks_ns: Sequence[int], per_kind: int, seed: int) -> list[Event]:
    """`per_kind` messages of each kind that applies to each topic (topic -> message type), in time order,
    each at a seeded tick, or (odd variants) up to 30 ms before it: where a message that got through would
    be the tick's latest (one at the tick comes after the good one there). Not at the first tick (each bad
    message is made from a good one of its topic) nor the last two (the ticks after the last one report the
    final counts)."""
    rng = np.random.default_rng(seed)
    ticks = list(ticks_ns)[1:-2]
    events = [Event(int(ticks[rng.integers(len(ticks))]) - (int(rng.integers(1, 30)) * NS // 1000 if v % 2 else 0),
                    topic, kind, v) for topic, msgtype in sorted(topics.items())
              for kind in BAD_KINDS.get(msgtype, ()) for v in range(per_kind)]
    return sorted(events, key=lambda e: (e.t_ns, e.topic, e.kind))


def bag_plan(bag: Path, preset: Preset, per_kind: int, seed: int) -> list[Event]:
    """The plan for a bag: its topics, its ticks as the reader finds them."""
    with EpisodeReader(bag, preset) as reader:
        return plan({t: msgtype for t, msgtype, _ in reader.streams.values()}, reader.tick_times(), per_kind, seed)


def _set_bytes(msg: object, data: bytes) -> None:
    msg.data = np.frombuffer(data, np.uint8) if isinstance(msg.data, np.ndarray) else data


def _set_floats(msg: object, values: Sequence[float]) -> None:
    msg.position = np.asarray(values, np.float64) if isinstance(msg.position, np.ndarray) else list(values)


def _set_stamp(msg: object, t_ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = t_ns // NS, t_ns % NS


def malform(msg: object, event: Event) -> object:
    """Make `msg` (a fresh good message of the event's topic, rclpy or rosbags) bad as the event says,
    stamped at the event's time unless the kind is about the stamp; returns it."""
    v, kind = event.variant, event.kind
    _set_stamp(msg, event.t_ns)
    if kind == "image_geometry":
        if v % 3 == 0:
            msg.step = msg.width * 3 - 1
        elif v % 3 == 1:
            _set_bytes(msg, bytes(memoryview(msg.data))[: len(msg.data) // 2])
        else:
            msg.height += 7
    elif kind == "image_encoding":
        msg.encoding = ("yuv422", "16UC1", "bayer_rggb8")[v % 3]
    elif kind == "compressed_format":
        if v % 2:
            _set_bytes(msg, np.random.default_rng(v).integers(0, 256, 4000, dtype=np.uint8).tobytes())
        else:
            msg.format = "bmp"
    elif kind == "compressed_truncated":
        data = bytes(memoryview(msg.data))
        _set_bytes(msg, data[: int(len(data) * (0.3, 0.6, 0.95)[v % 3])])
    elif kind in ("state_count", "state_names", "state_nonfinite"):
        _malform_state(msg, kind, v)
    elif kind == "stamp_zero":
        _set_stamp(msg, 0)
    elif kind == "stamp_future":
        _set_stamp(msg, event.t_ns + (3 + v % 30) * NS)
    else:
        raise ValueError(f"unknown kind {kind!r}")
    return msg


def _malform_state(msg: object, kind: str, v: int) -> None:
    position = [float(p) for p in msg.position]
    if kind == "state_count":
        _set_floats(msg, (position * 3)[: 6 if v % 2 == 0 else 20])
    elif kind == "state_names":
        msg.name = [n.upper() for n in msg.name] if v % 2 == 0 else [f"joint_{i}" for i in range(len(msg.name))]
    else:
        position[v % len(position)] = (float("nan"), float("inf"), float("-inf"))[v % 3]
        _set_floats(msg, position)


def at_camera_rate(src: Path, out: Path, camera_hz: float, size: tuple[int, int]) -> Path:
    """A copy of bag `src` whose CompressedImage cameras run at `camera_hz` and `size` (width, height):
    each of a camera's frames resized and JPEG-encoded once, then sent at every stamp of a `camera_hz`
    grid from the camera's first stamp until its next frame, and no longer than the camera's period (a
    gap in the sample stays a gap), arriving as late after its stamp as the frame did; no stamp past the
    bag's end, so it keeps its ticks. Other topics are copied unread. The content is the sample's, the
    rate and size a real ALOHA camera's (a 5 Hz x 320x240 sample gives each frame 6 times at 30 Hz)."""
    store, rows = typestore(), []
    recording = open_recording(src)
    try:
        end_ns, cams = recording.metadata.end_time, {c.topic for c in recording.connections
                                                      if c.msgtype == COMPRESSED_IMAGE}
        frames: dict[str, list[tuple[int, int, object]]] = {t: [] for t in cams}  # (stamp, delay, resized)
        for conn, t_ns, raw in recording.messages(list(recording.connections)):
            if conn.topic not in cams:
                rows.append((t_ns, conn.topic, conn.msgtype, bytes(raw)))
                continue
            msg = store.deserialize_cdr(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
            jpeg = np.frombuffer(encode_jpeg(decode_image(msg, size)), np.uint8)
            resized = store.types[COMPRESSED_IMAGE](header=header(0, msg.header.frame_id), format="jpeg", data=jpeg)
            frames[conn.topic].append((stamp, t_ns - stamp, resized))
    finally:
        recording.close()
    for topic, got in frames.items():
        rows += [(s + delay, topic, COMPRESSED_IMAGE, store.serialize_cdr(_restamped(msg, s), COMPRESSED_IMAGE))
                 for s, delay, msg in _repeated(got, camera_hz, end_ns)]
    with BagWriter(out) as writer:
        for t_ns, topic, msgtype, raw in sorted(rows, key=lambda r: r[:2]):
            writer.write_raw(topic, msgtype, t_ns, raw)
    return out


def _repeated(frames: Sequence[tuple[int, int, object]], hz: float, end_ns: int) -> list[tuple[int, int, object]]:
    """(stamp, delay, message) at each stamp of an `hz` grid from the first frame's stamp to `end_ns`: the
    latest frame at or before it, where that frame is less than the frames' median period old."""
    stamps = [f[0] for f in frames]
    period = int(np.median(np.diff(stamps))) if len(stamps) > 1 else NS
    out, j = [], 0
    while (s := stamps[0] + round(j * NS / hz)) <= end_ns:
        k = bisect.bisect_right(stamps, s) - 1
        if s - stamps[k] < period:
            out.append((s, frames[k][1], frames[k][2]))
        j += 1
    return out


def _restamped(msg: object, t_ns: int) -> object:
    _set_stamp(msg, t_ns)
    return msg


def with_raw_camera(src: Path, out: Path, camera_topic: str) -> Path:
    """A copy of bag `src` whose camera at `camera_topic`/compressed is written as raw rgb8 Images on
    `camera_topic` (decoded in full), everything else copied unread."""
    store = typestore()
    recording = open_recording(src)
    try:
        with BagWriter(out) as writer:
            for conn, t_ns, raw in recording.messages(list(recording.connections)):
                if conn.topic != camera_topic + "/compressed":
                    writer.write_raw(conn.topic, conn.msgtype, t_ns, bytes(raw))
                    continue
                msg = store.deserialize_cdr(raw, conn.msgtype)
                stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
                writer.write(camera_topic, t_ns, image_msg(stamp, decode_image(msg), frame_id=msg.header.frame_id))
    finally:
        recording.close()
    return out


def with_bad_messages(clean: Path, out: Path, events: Sequence[Event]) -> Path:
    """The clean bag with each event's message written in at its time, made from the latest good message of
    its topic before it, as the publisher sends them live."""
    store, pending, latest = typestore(), list(events), {}
    recording = open_recording(clean)
    try:
        with BagWriter(out) as writer:
            for conn, t_ns, raw in recording.messages(list(recording.connections)):
                while pending and pending[0].t_ns < t_ns:
                    event = pending.pop(0)
                    msgtype, good = latest[event.topic]
                    writer.write(event.topic, event.t_ns, malform(store.deserialize_cdr(good, msgtype), event))
                writer.write_raw(conn.topic, conn.msgtype, t_ns, bytes(raw))
                latest[conn.topic] = conn.msgtype, bytes(raw)
    finally:
        recording.close()
    return out


def offline_annotation(bag: Path, workdir: Path, preset: Preset) -> EpisodeAnnotation:
    """`arm annotate --mode causal` of `bag` with the bundled model and the runs' latency allowance: what
    every good tick of the node must equal."""
    from arm_ros.pipeline.annotate import AnnotateOptions, annotate  # torch: not for the publisher's imports
    from arm_ros.pipeline.engine import load_engine

    engine = load_engine(resolve_model(None))
    (annotation,), failed = annotate([bag], workdir / "out", engine, preset, AnnotateOptions(
        mode="causal", plots=False, mcap=False), cache_dir=workdir / "cache", sampling=Sampling(
        rate_hz=engine.cfg.rate_hz, latency_s=LATENCY_S))
    assert not failed, failed
    return annotation


def sent_counts(events: Sequence[Event], plays: int = 1) -> Counter[tuple[str, str]]:
    """(topic, kind) -> messages sent in `plays` plays of the plan."""
    return Counter({key: n * plays for key, n in Counter((e.topic, e.kind) for e in events).items()})


@dataclass
class FuzzRun:
    """What a run of the node under fuzz gave: the publisher's report (what it sent, the rewards and the
    last /diagnostics it heard), the node's log, whether it was alive at the end, its RSS over the run."""

    report: dict
    log: str
    alive: bool
    rss_mb: list[float] = field(default_factory=list)
    wall_s: float = 0.0


def run_live_fuzz(bag: Path, workdir: Path, publisher: Path, *, plays: int, per_kind: int, seed: int,
                  timeout_s: float) -> FuzzRun:
    """Start reward_node, then the fuzz publisher playing `bag` `plays` times with the plan's bad messages
    mixed in (it also records what the node published); wait for the publisher, then stop the node."""
    report, log_path = workdir / "fuzz_report.json", workdir / "reward_node.log"
    args = [sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args"]
    for p in NODE_PARAMS:
        args += ["-p", p]
    started = time.monotonic()
    with log_path.open("w") as log:
        node = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, text=True)
        try:
            pub = subprocess.Popen([sys.executable, str(publisher), str(bag), "--plays", str(plays), "--per-kind",
                                    str(per_kind), "--seed", str(seed), "--report", str(report)])
            samples = _wait(pub, node.pid, started + timeout_s)
            alive = node.poll() is None
        finally:
            stop(node, timeout=15)
    if pub.returncode != 0:
        raise RuntimeError(f"fuzz publisher failed ({pub.returncode}); node log:\n{log_path.read_text()[-4000:]}")
    return FuzzRun(json.loads(report.read_text()), log_path.read_text(), alive, samples, time.monotonic() - started)


def _wait(proc: subprocess.Popen, node_pid: int, deadline: float) -> list[float]:
    """Wait for `proc` (killed at the deadline), sampling the node's RSS every second."""
    samples = []
    while proc.poll() is None:
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise TimeoutError("the fuzz publisher did not finish in time")
        samples.append(rss_mb(node_pid))
        try:
            proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
    return samples




@dataclass
class Verdict:
    """A fuzz run against the offline causal annotation of the clean bag."""

    plays: int
    ticks_expected: int  # plays x the offline annotation's valid ticks
    ticks_published: int
    ticks_equal: int  # published ticks equal to offline (advantage exact, the rest within 1e-4)
    unequal: list[str]  # the first few that were not, saying how
    stalls: int  # gaps between two rewards of a play longer than 2 periods (wall time)
    worst_gap_s: float
    sent: dict[tuple[str, str], int]  # (topic, kind) -> bad messages sent
    counted: dict[tuple[str, str], int]  # (topic, kind) -> dropped_<kind> on the topic's last /diagnostics status
    logged: dict[tuple[str, str], int]  # (topic, kind) -> the node's log lines about it
    good_sent: dict[str, int]
    worst_latency_s: float


def judge(run: FuzzRun, offline: EpisodeAnnotation, period_s: float = 1.0) -> Verdict:
    """`offline`: the EpisodeAnnotation (causal) of the clean bag. Rewards are split into plays where
    their stamps go back (each play restarts the bag's clock)."""
    rewards = run.report["rewards"]
    plays = _split_plays(rewards)
    valid = np.flatnonzero(offline.valid)
    equal, unequal, gaps = 0, [], []
    for k, play in enumerate(plays):
        by_stamp = {r["stamp_ns"]: r for r in play}
        gaps += [b["wall_s"] - a["wall_s"] for a, b in zip(play, play[1:])]
        for t in valid:
            why = _differs(by_stamp.get(int(offline.newest_ns[t])), offline, t)
            equal += why is None
            if why is not None and len(unequal) < 5:
                unequal.append(f"play {k} tick {t}: {why}")
    sent = {(t, kind): n for t, kinds in run.report["sent"].items() for kind, n in kinds.items()}
    counted = {(t, k.removeprefix("dropped_")): int(v) for t, values in run.report["diagnostics"].items()
               for k, v in values.items() if k.startswith("dropped_")}
    logged = {key: run.log.count(f"dropping malformed messages on {key[0]} ({key[1]})") for key in sent | counted}
    ticks = run.report["diagnostics"].get("ticks", {})
    return Verdict(len(plays), run.report["plays"] * len(valid), len(rewards), equal, unequal,
                   sum(g > 2 * period_s for g in gaps), max(gaps, default=0.0), sent, counted, logged,
                   run.report["good"], float(ticks.get("worst_tick_latency_s", "nan")))


def _split_plays(rewards: Sequence[dict]) -> list[list[dict]]:
    plays: list[list[dict]] = []
    for r in rewards:
        if not plays or r["stamp_ns"] <= plays[-1][-1]["stamp_ns"]:
            plays.append([])
        plays[-1].append(r)
    return plays


def _differs(msg: dict | None, offline: EpisodeAnnotation, t: int) -> str | None:
    """Why reward `msg` is not offline tick t (None when it is): advantage exact, completion, progress and
    (past the first tick) the probabilities within 1e-4."""
    if msg is None:
        return "not published"
    if msg["advantage"] != int(offline.advantage[t]):
        return f"advantage {msg['advantage']} != {int(offline.advantage[t])}"
    for name in ("completion", "progress"):
        if abs(msg[name] - float(getattr(offline, name)[t])) >= 1e-4:
            return f"{name} {msg[name]} != {float(getattr(offline, name)[t])}"
    if t > 0 and not np.allclose(msg["probs"], offline.probs[t], atol=1e-4):
        return f"probs {msg['probs']} != {offline.probs[t].tolist()}"
    return None

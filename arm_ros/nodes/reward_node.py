"""reward_node: ARM alongside teleoperation or a policy rollout, publishing its signals every tick.

Intake and ticks are apart, so a busy CPU cannot make a frame that arrived in time look late:
- intake (the executor thread): each stream's subscription (sensor-data QoS, queue depth a
  parameter) stamps a message's arrival with the rmw receive time from its message info, mapped
  onto the ROS clock, and buffers it; nothing else heavy runs there.
- ticks (a worker thread): at tick t (the checkpoint's rate unless `rate_hz` says otherwise,
  evaluated at t + latency) the shared TickSampler picks the causal step from the buffers, the
  Engine encodes it and the CausalSession reuses the window's past steps. A worker that falls
  behind takes the latest due tick and counts the skipped ones (/diagnostics), never a queue.
  With `early_encode`, the frames are encoded halfway through the latency allowance already, and
  that feature is used at t + latency if the tick's frames are still the same ones.

Cameras: `transport` empty subscribes to TOPIC and TOPIC/compressed and keeps the one that is
published (raw if both), logging the choice; until every stream has a message it logs every 5 s
what it waits for and which image topics it sees. The ROS clock jumping back (sim time restarted,
a bag played again) ends the episode and starts afresh; a jump forward skips to the present.

Publishes ~/reward (arm_ros_msgs/ArmReward), ~/advantage (Int8), ~/completion and ~/progress
(Float32) and /diagnostics. ~/reset (std_srvs/Trigger) or the episode-start topic starts a new
episode. `reward_lifecycle_node` is the same node, managed (configure / activate / deactivate).

    reward_node --ros-args -p preset:=trossen_aloha -p use_sim_time:=true
"""
from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Mapping
from functools import partial

import numpy as np
from arm_ros_msgs.msg import ArmReward
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Empty, Float32, Int8
from std_srvs.srv import Trigger

from arm_ros.core.errors import ArmError
from arm_ros.core.presets import CAMERAS, DEFAULT_PRESET, load_preset
from arm_ros.core.progress import RunningProgress
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Record, Sampling, Tick, TickSampler
from arm_ros.core.time import NS, stamp_ns
from arm_ros.nodes.live import (
    TRANSPORTS,
    ClockWatch,
    StreamBuffers,
    TickSchedule,
    TickStats,
    choose_transport,
    image_topics,
    trim_heap,
)
from arm_ros.nodes.params import Param, declare, help_text
from arm_ros.nodes.spin import spin_node
from arm_ros.pipeline.engine import Engine

CHECK_PERIOD_S = 0.01  # the worker looks at the clock at least this often (clock jumps, the first anchor)
DISCOVERY_PERIOD_S = 1.0  # how often undecided camera transports are looked up in the ROS graph
WAIT_LOG_S = 5.0  # while a stream has no message yet, say so this often
MSG_TYPES = {"raw": Image, "compressed": CompressedImage}

PARAMS = [
    Param("model_path", "", "checkpoint directory; empty = the bundled model"),
    Param("preset", DEFAULT_PRESET, "topic preset: a name in config/presets/ or a YAML file"),
    Param("transport", "", "raw | compressed for every camera; empty = whatever is published (raw if both)"),
    Param("rate_hz", 0.0, "tick rate in Hz; 0 = the checkpoint's (1 Hz for the paper's model)", 0.0, 1000.0),
    Param("max_age", Sampling.max_age_s, "s; a tick is skipped when a stream's latest message is older", 0.001, 60.0),
    Param("latency", Sampling.latency_s, "s; tick t is evaluated at t + latency with what has arrived by then",
          0.0, 10.0),
    Param("stamp_source", Sampling.stamp_source, "message time: header (stamp) | receive (arrival)"),
    Param("device", "cpu", "torch device: cpu | cuda"),
    Param("precision", "fp32", "encoder precision: fp32 | bf16 | fp16 (cuda) | int8 (openvino) | auto (the fastest "
          "this machine runs exactly enough; logged and recorded in model_id)"),
    Param("encoder_backend", "torch", "torch | openvino (a clip checkpoint's vision tower on OpenVINO, CPU; int8 "
          "needs `arm calibrate BAGS --model M` first)"),
    Param("threads", 0, "CPU threads of the encoder and aggregator (torch and OpenVINO); 0 = all cores but one, "
          "which the camera drivers keep", 0, 1024),
    Param("task", "", "task instruction; empty = the checkpoint's first task"),
    Param("episode_start_topic", "", "std_msgs/Empty topic that starts a new episode; empty = none"),
    Param("compile", False, "torch.compile the encoder at start-up (faster ticks with clip + bf16)"),
    Param("camera_queue_depth", 10, "subscription queue per camera topic, in messages", 1, 10000),
    Param("state_queue_depth", 50, "subscription queue per joint-state topic, in messages", 1, 10000),
    Param("early_encode", True, "encode a tick's frames halfway through the latency allowance and use them when "
          "no later frame arrives before the tick is due (lower latency; the same output)"),
]


def make_engine(p: Mapping[str, object], log) -> Engine:  # noqa: ANN001 - an rclpy logger
    """The node's engine; the three images of a tick go through the encoder as one batch (Engine.encode)."""
    threads = p["threads"] or max(1, len(os.sched_getaffinity(0)) - 1)
    engine = Engine(resolve_model(p["model_path"]), device=p["device"], threads=threads, precision=p["precision"],
                    task=p["task"] or None, compile=p["compile"], encoder_backend=p["encoder_backend"])
    for note in engine.backend_notes:  # what auto picked, what the equivalence gate refused
        log.info(note)
    return engine


def sensor_qos(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with the given queue depth."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


class LiveReward:
    """What reward_node does, attached to a plain or a lifecycle node. Constructing it is the configure
    step (model, preset, publishers, ~/reset); `activate` subscribes and starts the tick worker,
    `deactivate` stops both, `destroy` releases the rest."""

    def __init__(self, node: Node, p: Mapping[str, object]) -> None:
        if p["transport"] not in ("", *TRANSPORTS):
            raise ArmError(f"transport must be raw, compressed or empty (discover), got {p['transport']!r}")
        self.node, self.log, self.p = node, node.get_logger(), dict(p)
        self.engine = make_engine(p, self.log)
        self.preset = load_preset(p["preset"])
        cfg = self.engine.cfg
        self.sampling = Sampling(rate_hz=p["rate_hz"] or cfg.rate_hz, max_age_s=p["max_age"],
                                 stamp_source=p["stamp_source"], latency_s=p["latency"])
        self.keys = list(CAMERAS) + [s.topic for s in self.preset.state]
        self.transport: dict[str, str | None] = {cam: p["transport"] or None for cam in CAMERAS}  # None: discover
        self.topics = {cam: self.camera_topic(cam) for cam in CAMERAS} | {s.topic: s.topic for s in self.preset.state}
        self.buffers = StreamBuffers(self.keys, self.sampling.stamp_source, self.sampling.max_age_ns)
        self.schedule = TickSchedule(self.sampling.period_ns, self.sampling.latency_ns)
        self.watch, self.clock_lock = ClockWatch(self.sampling.max_age_ns), threading.Lock()
        self.sampler = TickSampler(self.preset, self.topics, self.sampling, image_size=tuple(cfg.image_size),
                                   source=node.get_name(), warn=lambda k, t: None)
        self.session = self.engine.session()
        self.progress = RunningProgress(cfg.ref_progress_steps, cfg.regress_fraction, hold=cfg.anchor_hold)
        self.early: tuple[int, int, np.ndarray | None, np.ndarray | None] | None = None  # index, t, images, feature
        self.stats, self.problems = TickStats(), {}  # problems: stream -> problem logged once until it clears
        self.resets: queue.SimpleQueue[bool] = queue.SimpleQueue()  # for the worker: True = also the schedule
        self.pubs = {"reward": node.create_publisher(ArmReward, "~/reward", 10),
                     "advantage": node.create_publisher(Int8, "~/advantage", 10),
                     "completion": node.create_publisher(Float32, "~/completion", 10),
                     "progress": node.create_publisher(Float32, "~/progress", 10),
                     "diag": node.create_publisher(DiagnosticArray, "/diagnostics", 10)}
        self.service = node.create_service(Trigger, "~/reset", self.on_reset)
        self.subs: dict[tuple[str, str | None], object] = {}  # (stream, transport) -> subscription
        self.timer, self.worker, self.stop = None, None, threading.Event()
        self.waiting_logged = 0.0
        if p["compile"]:  # compile before the first tick, not during it
            w, h = cfg.image_size
            self.engine.encode(np.zeros((1, len(CAMERAS), h, w, 3), np.uint8))
        self.log.info(f"model {self.engine.model_id}, preset {self.preset.name}, {NS / self.sampling.period_ns:g} Hz, "
                      f"cameras {[self.topics[c] for c in CAMERAS]}")

    def camera_topic(self, cam: str) -> str:
        base, transport = self.preset.cameras[cam], self.transport[cam]
        return base + TRANSPORTS[transport][0] if transport else f"{base}[/compressed]"

    # -- lifecycle ------------------------------------------------------------------------------
    def activate(self) -> None:
        """Subscribe (a fresh episode) and start ticking."""
        self.buffers.clear()
        self.resets.put(True)
        for cam in CAMERAS:
            for transport in [self.transport[cam]] if self.transport[cam] else list(TRANSPORTS):
                self.subs[cam, transport] = self.node.create_subscription(
                    MSG_TYPES[transport], self.preset.cameras[cam] + TRANSPORTS[transport][0],
                    partial(self.on_message, cam, transport), sensor_qos(self.p["camera_queue_depth"]))
        for src in self.preset.state:
            self.subs[src.topic, None] = self.node.create_subscription(JointState, src.topic, partial(
                self.on_message, src.topic, None), sensor_qos(self.p["state_queue_depth"]))
        if self.p["episode_start_topic"]:
            self.subs["episode_start", None] = self.node.create_subscription(
                Empty, self.p["episode_start_topic"], lambda _: self.reset("episode start"), 10)
        self.timer = self.node.create_timer(DISCOVERY_PERIOD_S, self.discover)
        self.waiting_logged = time.monotonic()
        self.stop.clear()
        self.worker = threading.Thread(target=self.work, name="reward_ticks", daemon=True)
        self.worker.start()

    def deactivate(self) -> None:
        """Stop ticking and unsubscribe; a no-op when not active."""
        if self.worker is None:
            return
        self.stop.set()
        self.worker.join()
        self.worker = None
        self.node.destroy_timer(self.timer)
        for sub in self.subs.values():
            self.node.destroy_subscription(sub)
        self.subs.clear()

    def destroy(self) -> None:
        self.deactivate()
        for pub in self.pubs.values():
            self.node.destroy_publisher(pub)
        self.node.destroy_service(self.service)

    # -- intake (executor thread) ---------------------------------------------------------------
    def clock_now(self) -> int:
        """The ROS clock, watched for jumps: every reader (intake and worker) goes through here, under one
        lock, so a jump is seen and handled once, before any message stamped on the new clock is kept."""
        with self.clock_lock:
            now = self.node.get_clock().now().nanoseconds
            jump = self.watch.observe(now, time.monotonic_ns())
            if jump < 0:
                self.buffers.clear(rejoin=True)
                self.resets.put(True)
                self.log.info(f"clock jumped back {-jump / NS:.2f} s (sim time restarted or a bag played again): "
                              "new episode, buffers and tick schedule cleared")
            elif jump > 0 and self.schedule.anchor_ns is not None:
                self.log.info(f"clock jumped {jump / NS:.2f} s forward: ticking resumes from the present")
        return now

    def on_message(self, key: str, transport: str | None, msg: object, info: Mapping[str, int]) -> None:
        now = self.clock_now()
        if transport is not None and transport != self.transport[key] and not self.adopt(key, transport):
            return
        received = info.get("received_timestamp") or 0  # rmw receive time (system clock), 0 if unknown
        dwell = max(0, time.time_ns() - received) if received else 0  # how long it waited for this callback
        self.buffers.add(key, Record(stamp_ns=stamp_ns(msg.header.stamp), recv_ns=now - dwell, msg=msg), now)

    def adopt(self, cam: str, transport: str) -> bool:
        """A first message on `transport` for a camera still being discovered: keep that transport unless
        the raw topic is published too (raw wins). True if the message is on the transport kept."""
        if self.transport[cam] is None:
            self.decide(cam, choose_transport(self.preset.cameras[cam], self.published([cam])) or transport)
        return self.transport[cam] == transport

    def published(self, cams: list[str]) -> dict[str, list[str]]:
        """TOPIC and TOPIC/compressed of these cameras -> the message types of their publishers (the graph
        also lists topics that only have subscribers, this node's own included)."""
        topics = [self.preset.cameras[cam] + suffix for cam in cams for suffix, _ in TRANSPORTS.values()]
        return {t: [info.topic_type for info in self.node.get_publishers_info_by_topic(t)] for t in topics}

    def decide(self, cam: str, transport: str) -> None:
        self.transport[cam] = transport
        self.topics[cam] = self.sampler.topics[cam] = self.camera_topic(cam)
        other = next(t for t in TRANSPORTS if t != transport)
        if (cam, other) in self.subs:
            self.node.destroy_subscription(self.subs.pop((cam, other)))
        self.log.info(f"camera {cam}: {self.topics[cam]} ({MSG_TYPES[transport].__name__}), the transport published")

    def discover(self) -> None:
        """Timer: settle cameras whose transport now shows in the graph; say what is still missing."""
        undecided = [cam for cam in CAMERAS if self.transport[cam] is None]
        published = self.published(undecided)
        for cam in undecided:
            chosen = choose_transport(self.preset.cameras[cam], published)
            if chosen:
                self.decide(cam, chosen)
        missing = self.buffers.missing()
        if missing and time.monotonic() - self.waiting_logged >= WAIT_LOG_S:
            self.waiting_logged = time.monotonic()
            seen = ", ".join(image_topics(self.node.get_topic_names_and_types(), self.node.count_publishers)) or "none"
            self.log.info(f"waiting for a first message on {', '.join(self.topics[k] for k in missing)}; "
                          f"image topics published: {seen}")

    # -- episodes -------------------------------------------------------------------------------
    def reset(self, why: str) -> None:
        self.resets.put(False)
        self.log.info(f"progress reset ({why})")

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.reset("~/reset")
        response.success, response.message = True, "progress reset"
        return response

    def apply_resets(self) -> None:
        """Worker side of reset(), activate() and a backward clock jump: the window and the progress
        restart; after a clock jump the schedule also waits for the new first messages."""
        while not self.resets.empty():
            if self.resets.get():
                self.schedule.reset()
                self.early = None  # its tick index may come again
            self.session.reset()
            self.progress.reset()

    # -- ticks (worker thread) ------------------------------------------------------------------
    def work(self) -> None:
        wait_s = CHECK_PERIOD_S
        while not self.stop.wait(wait_s):
            try:
                self.step()
                wait_s = self.schedule.wait_ns(self.clock_now(), round(CHECK_PERIOD_S * NS), self.early_pending()) / NS
            except Exception as exc:  # noqa: BLE001 - the worker must outlive one bad tick
                self.log.error(f"tick failed: {type(exc).__name__}: {exc}", throttle_duration_sec=10.0)
                wait_s = CHECK_PERIOD_S

    def step(self) -> None:
        now = self.clock_now()
        self.apply_resets()
        if self.schedule.anchor_ns is None:
            anchor = self.buffers.anchor_ns()
            if anchor is None:
                return
            self.schedule.start(anchor)
        due = self.schedule.due(now)
        if due is not None:
            self.tick(*due)
        elif self.p["early_encode"]:
            self.encode_early(now)

    def early_pending(self) -> bool:
        """Whether the next tick's frames are still to be encoded early."""
        return bool(self.p["early_encode"]) and (self.early is None or self.early[0] != self.schedule.next_index)

    def encode_early(self, now: int) -> None:
        """Encode the next tick's frames as they stand halfway through its latency allowance. At the
        tick, `compute` uses this feature only if the tick's decoded frames are the very same, so the
        output is what encoding at the tick gives; a frame that arrives later costs one more encode."""
        early = self.schedule.early(now)
        if early is None or not self.early_pending():
            return
        tick = self.sampler.build(*early, self.buffers.snapshot(), lambda key, rec: rec.msg)
        images = self.images(tick) if tick.valid else None
        self.early = (*early, images, None if images is None else self.engine.encode(images)[0])

    @staticmethod
    def images(tick: Tick) -> np.ndarray:
        """The tick's frames as the encoder takes them: (1, cameras, H, W, 3)."""
        return np.stack([tick.images[c] for c in CAMERAS])[None]

    def tick(self, index: int, t_ns: int, skipped: int) -> None:
        started = time.monotonic()
        if skipped and not self.stats.behind:
            self.log.warning(f"{skipped} due ticks skipped to stay current (the node fell behind the "
                             f"{self.sampling.period_ns / NS:g} s period); counted in /diagnostics")
        self.stats.behind += skipped
        tick = self.sampler.build(index, t_ns, self.buffers.snapshot(), lambda key, rec: rec.msg)
        if tick.valid:
            self.compute(tick)
        else:
            self.skip(tick)
        self.stats.finished(time.monotonic() - started, self.sampling.period_ns / NS)
        self.publish_diagnostics(t_ns)
        trim_heap()  # after publishing: off the latency path

    def skip(self, tick: Tick) -> None:
        self.stats.invalid += 1
        if self.problems.get(tick.problem_key) != tick.problem_kind:
            self.problems[tick.problem_key] = tick.problem_kind
            self.log.warning(f"{tick.problem}; skipping ticks until it recovers")

    def compute(self, tick: Tick) -> None:
        for key in list(self.problems):
            self.log.info(f"{self.topics.get(key, key)} is back ({self.problems.pop(key)} cleared)")
        images, early = self.images(tick), self.early
        if early is not None and early[3] is not None and early[:2] == (tick.index, tick.t_ns) \
                and np.array_equal(early[2], images):
            feature = early[3]
            self.stats.early_used += 1
        else:
            feature = self.engine.encode(images)[0]
        probs, completion = self.session.push(feature, tick.state, tick.newest_stamp_ns, tick.index)
        progress = self.progress.update(probs, completion)
        self.publish(tick.newest_stamp_ns, probs, completion, progress)
        self.stats.published((self.node.get_clock().now().nanoseconds - tick.newest_stamp_ns) / NS)

    # -- outputs --------------------------------------------------------------------------------
    def publish(self, newest_ns: int, probs: np.ndarray | None, completion: float, progress: float) -> None:
        msg = ArmReward()
        msg.header.stamp = Time(nanoseconds=newest_ns).to_msg()
        p = np.array([0.0, 1.0, 0.0], np.float32) if probs is None else probs.astype(np.float32)
        msg.advantage = int(np.argmax(p)) - 1 if probs is not None else 0
        msg.advantage_probs = p
        msg.completion, msg.progress, msg.model_id = float(completion), float(progress), self.engine.model_id
        msg.window_stamps = [Time(nanoseconds=s).to_msg() for s in self.session.window_stamps_ns]
        self.pubs["reward"].publish(msg)
        self.pubs["advantage"].publish(Int8(data=msg.advantage))
        self.pubs["completion"].publish(Float32(data=msg.completion))
        self.pubs["progress"].publish(Float32(data=msg.progress))

    def publish_diagnostics(self, t_ns: int) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.node.get_clock().now().to_msg()
        array.status = [self.stream_status(key, t_ns) for key in self.keys]
        name = self.node.get_name()
        warn = bool(self.problems) or self.stats.overran
        ticks = DiagnosticStatus(name=f"{name}: ticks", hardware_id=name, level=DiagnosticStatus.WARN if warn else
                                 DiagnosticStatus.OK, message=self.stats.message(bool(self.problems)))
        ticks.values = [KeyValue(key=k, value=v) for k, v in self.stats.values()]
        array.status.append(ticks)
        self.pubs["diag"].publish(array)

    def stream_status(self, key: str, t_ns: int) -> DiagnosticStatus:
        """One stream at tick t: ERROR before its first message, WARN while stale or bad, with rate and age."""
        topic = self.topics[key]
        rate, age = self.buffers.stats(key, t_ns)
        status = DiagnosticStatus(name=f"{self.node.get_name()}: {topic}", hardware_id=topic)
        if age is None:
            status.level, status.message = DiagnosticStatus.ERROR, "no messages received"
        else:
            stale = age > self.sampling.max_age_s
            status.level = DiagnosticStatus.WARN if stale or key in self.problems else DiagnosticStatus.OK
            status.message = "stale" if stale else self.problems.get(key) or "ok"
            status.values.append(KeyValue(key="age_s", value=f"{age:.3f}"))
        status.values.append(KeyValue(key="rate_hz", value=f"{rate:.1f}"))
        return status


class RewardNode(Node):
    """The plain node: configured and active from construction until it is destroyed."""

    def __init__(self) -> None:
        super().__init__("reward_node")
        self.live = LiveReward(self, declare(self, PARAMS))
        self.live.activate()

    def destroy_node(self) -> None:
        self.live.destroy()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    spin_node(RewardNode, "reward_node", args, usage=help_text(__doc__, PARAMS))


if __name__ == "__main__":
    main()

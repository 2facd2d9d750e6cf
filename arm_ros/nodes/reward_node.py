"""reward_node: ARM alongside teleoperation or a policy rollout, publishing its signals every tick.

Intake and ticks are apart, so a busy CPU cannot make a frame that arrived in time look late:
- intake (the executor thread): each stream's subscription (sensor-data QoS, queue depth a
  parameter) stamps a message's arrival with the rmw receive time from its message info, mapped
  onto the ROS clock (on sim time, the /clock that stood when DDS received it), checks it
  (core.messages, no decoding) and buffers it; nothing else heavy runs there. A malformed message
  is dropped, never buffered, counted per stream and kind in /diagnostics (`dropped_<kind>`) and
  logged once per stream and kind; the stream's good messages go on feeding the ticks, and a
  stream whose every message is dropped goes stale saying why.
- ticks (a worker thread): at tick t (the checkpoint's rate unless `rate_hz` says otherwise,
  evaluated at t + latency) the shared TickSampler picks the causal step from the buffers, the
  Engine encodes it and the CausalScorer reuses the window's past steps. A worker that falls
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
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Empty
from std_srvs.srv import Trigger

from arm_ros.core.errors import ArmError
from arm_ros.core.presets import CAMERAS, DEFAULT_PRESET, load_preset
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Record, Sampling, Tick, TickSampler
from arm_ros.core.time import NS, stamp_ns
from arm_ros.nodes.diagnostics import tick_statuses
from arm_ros.nodes.live import (
    ClockReceipts,
    ClockWatch,
    DropCounts,
    EarlyEncoding,
    StreamBuffers,
    TickSchedule,
    TickStats,
    image_topics,
    trim_heap,
)
from arm_ros.nodes.outputs import RewardOutputs
from arm_ros.nodes.params import Param, declare, help_text
from arm_ros.nodes.spin import spin_node
from arm_ros.nodes.transport import CameraTransports, check_transport
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.core.progress import ScorerSettings
from arm_ros.pipeline.scorer import CausalScorer

CHECK_PERIOD_S = 0.01  # the worker looks at the clock at least this often (clock jumps, the first anchor)
DISCOVERY_PERIOD_S = 1.0  # how often undecided camera transports are looked up in the ROS graph
CLOCK_QUEUE_DEPTH = 100  # /clock messages queued for ClockReceipts (a sim publishes one per step)
WAIT_LOG_S = 5.0  # while a stream has no message yet, say so this often
INTAKE_WAIT_S = 1.0  # a due tick waits at most this long (ROS time) for the intake to pass it (`intake_now`)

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
    Param("task", "", "task instruction; empty = the checkpoint's only task (required when it has several). One "
          "the checkpoint does not know is refused (cnn) or embedded by CLIP's text tower, with a warning (clip)"),
    Param("episode_start_topic", "", "std_msgs/Empty topic that starts a new episode; empty = none"),
    Param("compile", False, "torch.compile the encoder at start-up (faster ticks with clip + bf16)"),
    Param("camera_queue_depth", 10, "subscription queue per camera topic, in messages", 1, 10000),
    Param("state_queue_depth", 50, "subscription queue per joint-state topic, in messages", 1, 10000),
    Param("early_encode", True, "encode a tick's frames halfway through the latency allowance and use them when "
          "no later frame arrives before the tick is due (lower latency; the same output)"),
    Param("progress_mode", ScorerSettings.progress_mode, "expected | argmax: progress accumulates expected "
          "increments or argmax classes (arm annotate --progress-mode)"),
    Param("completion_threshold", ScorerSettings.completion_threshold, "completion probability that counts as "
          "complete: held for the checkpoint's anchor_hold ticks, it snaps progress to 1", 0.0, 1.0),
]


def make_engine(p: Mapping[str, object], log) -> Engine:  # noqa: ANN001 - an rclpy logger
    """The node's engine; the three images of a tick go through the encoder as one batch (Engine.encode)."""
    threads = p["threads"] or max(1, len(os.sched_getaffinity(0)) - 1)
    engine = load_engine(resolve_model(p["model_path"]), device=p["device"], threads=threads, precision=p["precision"],
                         task=p["task"] or None, compile=p["compile"], encoder_backend=p["encoder_backend"])
    for note in engine.encoder.notes:  # what auto picked, what the equivalence gate refused
        log.info(note)
    if engine.default_task is None:
        raise ArmError(f"{engine.model_path}: parameter task is empty and the checkpoint has {len(engine.cfg.tasks)} "
                       f"tasks: set it to one of {list(engine.cfg.tasks)}")
    if engine.default_task.note:  # a clip model scoring an instruction it was not trained on
        log.warning(engine.default_task.note)
    return engine


def sensor_qos(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with the given queue depth."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


def scorer_settings(p: Mapping[str, object]) -> ScorerSettings:
    """The scorer's settings from the node's parameters of the same names (`arm annotate --mode causal`
    builds its scorer from the same dataclass)."""
    return ScorerSettings(progress_mode=p["progress_mode"], completion_threshold=p["completion_threshold"])


class LiveReward:
    """What reward_node does, attached to a plain or a lifecycle node. Constructing it is the configure
    step (model, preset, scorer, publishers, the discovery timer, ~/reset); `activate` subscribes and
    starts the timer and the tick worker, `deactivate` stops them, `destroy` releases the rest."""

    def __init__(self, node: Node, p: Mapping[str, object]) -> None:
        check_transport(p["transport"])
        self.node, self.log, self.p = node, node.get_logger(), dict(p)
        self.engine = make_engine(p, self.log)
        self.preset = load_preset(p["preset"])
        cfg = self.engine.cfg
        self.sampling = Sampling(rate_hz=p["rate_hz"] or cfg.rate_hz, max_age_s=p["max_age"],
                                 stamp_source=p["stamp_source"], latency_s=p["latency"])
        self.keys = list(CAMERAS) + [s.topic for s in self.preset.state]
        self.cameras = CameraTransports(node, {cam: self.preset.cameras[cam] for cam in CAMERAS}, p["transport"],
                                        self.camera_decided)
        self.topics = {cam: self.cameras.topic(cam) for cam in CAMERAS} | {s.topic: s.topic for s in self.preset.state}
        self.buffers = StreamBuffers(self.keys, self.sampling.stamp_source, self.sampling.max_age_ns,
                                     self.sampling.latency_ns)
        self.schedule = TickSchedule(self.sampling.period_ns, self.sampling.latency_ns)
        self.watch, self.clock_lock = ClockWatch(self.sampling.max_age_ns), threading.Lock()
        self.sampler = TickSampler(self.preset, self.topics, self.sampling, image_size=tuple(cfg.image_size),
                                   source=node.get_name(), warn=lambda k, t: None)
        self.scorer = CausalScorer(self.engine, scorer_settings(p))
        self.early: EarlyEncoding | None = None
        self.stats, self.problems = TickStats(), {}  # problems: stream -> problem logged once until it clears
        self.drops = DropCounts()  # malformed messages the intake dropped
        self.intake_ns = 0  # the latest receive time (ROS clock) of a message the intake has taken in
        self.sim_time = bool(node.get_parameter("use_sim_time").value)
        self.clock_receipts = ClockReceipts()
        self.resets: queue.SimpleQueue[bool] = queue.SimpleQueue()  # for the worker: True = also the schedule
        self.outputs = RewardOutputs(node)
        self.service = node.create_service(Trigger, "~/reset", self.on_reset)
        self.timer = node.create_timer(DISCOVERY_PERIOD_S, self.discover, autostart=False)  # runs while active
        self.subs: dict[str, object] = {}  # joint states and the episode-start topic; cameras: self.cameras
        self.worker, self.stop = None, threading.Event()
        self.waiting_logged = 0.0
        if p["compile"]:  # compile before the first tick, not during it
            w, h = cfg.image_size
            self.engine.encode(np.zeros((1, len(CAMERAS), h, w, 3), np.uint8))
        self.log.info(f"model {self.engine.model_id}, preset {self.preset.name}, {NS / self.sampling.period_ns:g} Hz, "
                      f"cameras {[self.topics[c] for c in CAMERAS]}")

    def camera_decided(self, cam: str) -> None:
        """A discovered camera's transport is settled: logs, /diagnostics and the sampler follow its topic."""
        self.topics[cam] = self.sampler.topics[cam] = self.cameras.topic(cam)

    # -- lifecycle ------------------------------------------------------------------------------
    def activate(self) -> None:
        """Subscribe (a fresh episode) and start ticking."""
        self.buffers.clear()
        self.resets.put(True)
        if self.sim_time:  # before the streams: the executor takes a /clock before a frame received after it
            self.subs["clock"] = self.node.create_subscription(Clock, "/clock", self.on_clock,
                                                               sensor_qos(CLOCK_QUEUE_DEPTH))
        self.cameras.subscribe(self.on_message, sensor_qos(self.p["camera_queue_depth"]))
        for src in self.preset.state:
            self.subs[src.topic] = self.node.create_subscription(JointState, src.topic, partial(
                self.on_message, src.topic, None), sensor_qos(self.p["state_queue_depth"]))
        if self.p["episode_start_topic"]:
            self.subs["episode_start"] = self.node.create_subscription(
                Empty, self.p["episode_start_topic"], lambda _: self.reset("episode start"), 10)
        self.timer.reset()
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
        self.timer.cancel()
        self.cameras.unsubscribe()
        for sub in self.subs.values():
            self.node.destroy_subscription(sub)
        self.subs.clear()

    def destroy(self) -> None:
        self.deactivate()
        self.outputs.destroy()
        self.node.destroy_timer(self.timer)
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
                self.intake_ns = 0
                self.resets.put(True)
                self.log.info(f"clock jumped back {-jump / NS:.2f} s (sim time restarted or a bag played again): "
                              "new episode, buffers and tick schedule cleared")
            elif jump > 0 and self.schedule.anchor_ns is not None:
                self.log.info(f"clock jumped {jump / NS:.2f} s forward: ticking resumes from the present")
        return now

    def on_message(self, key: str, transport: str | None, msg: object, info: Mapping[str, int]) -> None:
        now = self.clock_now()
        if transport is not None and not self.cameras.accepts(key, transport):
            return
        received = info.get("received_timestamp") or 0  # rmw receive time (system clock), 0 if unknown
        on_sim = self.clock_receipts.at(received) if self.sim_time and received else None
        dwell = max(0, time.time_ns() - received) if received else 0  # how long it waited for this callback
        rec = Record(stamp_ns=stamp_ns(msg.header.stamp), recv_ns=now - dwell if on_sim is None else min(now, on_sim),
                     msg=msg)
        self.intake_ns = max(self.intake_ns, rec.recv_ns)
        problem = self.sampler.check(key, msg, rec.stamp_ns, rec.recv_ns)
        if problem is None:
            self.buffers.add(key, rec, now)
        elif self.drops.add(key, problem.kind, rec.recv_ns):
            self.log.warning(f"dropping malformed messages on {self.topics[key]} ({problem.kind}): {problem.text}; "
                             f"counted in /diagnostics as dropped_{problem.kind}, logged once")

    def on_clock(self, msg: Clock, info: Mapping[str, int]) -> None:
        if info.get("received_timestamp"):
            self.clock_receipts.add(info["received_timestamp"], stamp_ns(msg.clock))

    def discover(self) -> None:
        """Timer: settle cameras whose transport now shows in the graph; say what is still missing."""
        self.cameras.settle()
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
            self.scorer.reset()

    # -- ticks (worker thread) ------------------------------------------------------------------
    def work(self) -> None:
        wait_s = CHECK_PERIOD_S
        while not self.stop.wait(wait_s):
            try:
                self.step()
                wait_s = max(self.schedule.wait_ns(self.intake_now(self.clock_now()), round(CHECK_PERIOD_S * NS),
                                                   self.early_pending()) / NS, 0.001)
            except Exception as exc:  # noqa: BLE001 - the worker must outlive one bad tick
                self.log.error(f"tick failed: {type(exc).__name__}: {exc}", throttle_duration_sec=10.0)
                wait_s = CHECK_PERIOD_S

    def intake_now(self, now: int) -> int:
        """The time the ticks go by: the clock, held back to the latest arrival the intake has taken in
        (for up to INTAKE_WAIT_S). A starved process that wakes up reads /clock first, ahead of the
        frames that arrived in time but wait in the executor's queue; a tick evaluated then would miss
        them. Ticks wait until a message received after them is in (joint states come at 50 Hz), so
        every message received by t + latency is buffered before tick t is built."""
        return now if now - self.intake_ns > round(INTAKE_WAIT_S * NS) else min(now, self.intake_ns)

    def step(self) -> None:
        now = self.intake_now(self.clock_now())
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
        return bool(self.p["early_encode"]) and (self.early is None or self.early.index != self.schedule.next_index)

    def encode_early(self, now: int) -> None:
        """Encode the next tick's frames as they stand halfway through its latency allowance. At the
        tick, `compute` uses this feature only if the tick's decoded frames are the very same
        (EarlyEncoding.reusable); a frame that arrives later costs one more encode."""
        early = self.schedule.early(now)
        if early is None or not self.early_pending():
            return
        tick = self.sampler.build(*early, self.buffers.snapshot(), lambda key, rec: rec.msg)
        images = self.images(tick) if tick.valid else None
        self.early = EarlyEncoding(*early, images, None if images is None else self.engine.encode(images)[0])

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
        self.stats.finished(t_ns, time.monotonic() - started, self.sampling.period_ns / NS)
        self.outputs.diagnostics(tick_statuses(self.node.get_name(), {k: self.topics[k] for k in self.keys},
                                               self.buffers, t_ns, self.sampling.max_age_s, self.stats, self.problems,
                                               self.drops))
        trim_heap()  # after publishing: off the latency path

    def skip(self, tick: Tick) -> None:
        self.stats.invalid += 1
        if self.problems.get(tick.problem_key) != tick.problem_kind:
            self.problems[tick.problem_key] = tick.problem_kind
            dropping = self.drops.recent(tick.problem_key, tick.t_ns) if tick.problem_kind == "stale" else []
            why = f": every message dropped ({', '.join(dropping)})" if dropping else ""
            self.log.warning(f"{tick.problem}{why}; skipping ticks until it recovers")

    def compute(self, tick: Tick) -> None:
        for key in list(self.problems):
            self.log.info(f"{self.topics.get(key, key)} is back ({self.problems.pop(key)} cleared)")
        images = self.images(tick)
        if self.early is not None and self.early.reusable(tick.index, tick.t_ns, images):
            feature = self.early.feature
            self.stats.early_used += 1
        else:
            feature = self.engine.encode(images)[0]
        score = self.scorer.push(feature, tick.state, tick.newest_stamp_ns, tick.index)
        self.outputs.reward(tick.newest_stamp_ns, score, self.engine.model_id)
        self.stats.published((self.node.get_clock().now().nanoseconds - tick.newest_stamp_ns) / NS)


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

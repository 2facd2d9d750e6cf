"""reward_node: ARM alongside teleoperation or a policy rollout, publishing its signals every tick.

Subscriptions buffer the preset's three cameras (sensor-data QoS) and joint states; at each tick
t (the model's rate, evaluated at t + latency) the shared TickSampler picks the causal step, the
Engine encodes it once and the CausalSession reuses the cached past steps of the window. Publishes
~/reward (arm_ros_msgs/ArmReward), ~/advantage (Int8), ~/completion and ~/progress (Float32),
and /diagnostics. ~/reset (std_srvs/Trigger) or the episode-start topic starts a new episode.
"""
from __future__ import annotations

from collections import deque

import numpy as np
from arm_ros_msgs.msg import ArmReward
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Empty, Float32, Int8
from std_srvs.srv import Trigger

from arm_ros.core.presets import CAMERAS, DEFAULT_PRESET, load_preset
from arm_ros.core.progress import RunningProgress
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Record, Sampling, TickSampler
from arm_ros.core.time import NS
from arm_ros.nodes.spin import spin_node
from arm_ros.pipeline.engine import Engine

CHECK_PERIOD_S = 0.01  # how often the node looks whether the next tick is due
BUFFER_S = 2.0  # messages older than max_age + this are dropped from the buffers
PARAMS = {"model_path": "", "preset": DEFAULT_PRESET, "transport": "", "rate_hz": 0.0, "max_age": 0.5,
          "latency": 0.05, "stamp_source": "header", "device": "cpu", "precision": "fp32", "threads": 0,
          "task": "", "episode_start_topic": "", "compile": False}


def stamp_ns(stamp) -> int:
    return stamp.sec * NS + stamp.nanosec


class RewardNode(Node):
    def __init__(self) -> None:
        super().__init__("reward_node")
        for name, default in PARAMS.items():
            self.declare_parameter(name, default)
        p = {name: self.get_parameter(name).value for name in PARAMS}
        self.engine = Engine(resolve_model(p["model_path"]), device=p["device"], threads=p["threads"] or None,
                             precision=p["precision"], task=p["task"] or None, compile=p["compile"])
        self.preset = load_preset(p["preset"])
        cfg = self.engine.cfg
        self.sampling = Sampling(rate_hz=p["rate_hz"] or cfg.rate_hz, max_age_s=p["max_age"],
                                 stamp_source=p["stamp_source"], latency_s=p["latency"])
        self.period_ns, self.max_age_ns = self.sampling.period_ns, self.sampling.max_age_ns
        self.latency_ns, self.stamp_source = self.sampling.latency_ns, self.sampling.stamp_source
        self.keys = list(CAMERAS) + [s.topic for s in self.preset.state]
        self.topics: dict[str, str] = {}
        for cam in CAMERAS:
            transport = p["transport"] or self.preset.transport[cam]
            base = self.preset.cameras[cam]
            topic, msg_type = (f"{base}/compressed", CompressedImage) if transport == "compressed" else (base, Image)
            self.topics[cam] = topic
            self.create_subscription(msg_type, topic, lambda m, k=cam: self.on_message(k, m), qos_profile_sensor_data)
        for src in self.preset.state:
            self.topics[src.topic] = src.topic
            self.create_subscription(JointState, src.topic, lambda m, k=src.topic: self.on_message(k, m),
                                     qos_profile_sensor_data)
        self.buffers: dict[str, deque[Record]] = {k: deque() for k in self.keys}
        self.first_ns: dict[str, int] = {}
        self.arrivals: dict[str, deque[int]] = {k: deque() for k in self.keys}
        self.sampler = TickSampler(self.preset, self.topics, self.sampling, image_size=tuple(cfg.image_size),
                                   source=self.get_name(), warn=lambda k, t: None)
        self.session = self.engine.session()
        self.progress = RunningProgress(cfg.ref_progress_steps, cfg.regress_fraction)
        self.pub_reward = self.create_publisher(ArmReward, "~/reward", 10)
        self.pub_advantage = self.create_publisher(Int8, "~/advantage", 10)
        self.pub_completion = self.create_publisher(Float32, "~/completion", 10)
        self.pub_progress = self.create_publisher(Float32, "~/progress", 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "~/reset", self.on_reset)
        if p["episode_start_topic"]:
            self.create_subscription(Empty, p["episode_start_topic"], lambda _: self.reset("episode start"), 10)
        self.next_tick_ns: int | None = None
        self.index = 0
        self.skipped = 0
        self.problems: dict[str, str] = {}  # stream -> problem being reported (logged once until it clears)
        self.latency_s = 0.0
        if p["compile"]:  # compile before the first tick, not during it
            w, h = cfg.image_size
            self.engine.encode(np.zeros((1, len(CAMERAS), h, w, 3), np.uint8))
        self.create_timer(CHECK_PERIOD_S, self.on_timer)
        self.get_logger().info(f"model {self.engine.model_id}, preset {self.preset.name}, "
                               f"{NS / self.period_ns:g} Hz, cameras {list(self.topics.values())[:3]}")

    # -- inputs ---------------------------------------------------------------------------------
    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def on_message(self, key: str, msg: object) -> None:
        now = self.now_ns()
        rec = Record(stamp_ns=stamp_ns(msg.header.stamp), recv_ns=now, msg=msg)
        buf = self.buffers[key]
        buf.append(rec)
        horizon = now - self.max_age_ns - round(BUFFER_S * NS)
        while buf and buf[0].recv_ns < horizon:
            buf.popleft()
        arrivals = self.arrivals[key]
        arrivals.append(now)
        while arrivals and arrivals[0] < now - 2 * NS:
            arrivals.popleft()
        self.first_ns.setdefault(key, rec.time(self.stamp_source))

    # -- ticks ----------------------------------------------------------------------------------
    def on_timer(self) -> None:
        if self.next_tick_ns is None:
            if len(self.first_ns) < len(self.keys):
                return
            self.next_tick_ns = max(self.first_ns.values())  # as EpisodeReader.first_tick_ns
        while self.next_tick_ns is not None and self.now_ns() >= self.next_tick_ns + self.latency_ns:
            self.tick(self.next_tick_ns)
            self.next_tick_ns += self.period_ns

    def tick(self, t_ns: int) -> None:
        tick = self.sampler.build(self.index, t_ns, self.buffers, lambda key, rec: rec.msg)
        self.index += 1
        if not tick.valid:
            self.skipped += 1
            if self.problems.get(tick.problem_key) != tick.problem_kind:
                self.problems[tick.problem_key] = tick.problem_kind
                self.get_logger().warning(f"{tick.problem}; skipping ticks until it recovers")
            self.publish_diagnostics(t_ns)
            return
        for key in list(self.problems):
            self.get_logger().info(f"{self.topics.get(key, key)} is back ({self.problems.pop(key)} cleared)")
        images = np.stack([tick.images[c] for c in CAMERAS])[None]
        feature = self.engine.encode(images)[0]
        probs, completion = self.session.push(feature, tick.state, tick.newest_stamp_ns)
        progress = self.progress.update(probs, completion)
        self.publish(tick.newest_stamp_ns, probs, completion, progress)
        self.latency_s = (self.now_ns() - tick.newest_stamp_ns) / NS
        self.publish_diagnostics(t_ns)

    def publish(self, newest_ns: int, probs: np.ndarray | None, completion: float, progress: float) -> None:
        msg = ArmReward()
        msg.header.stamp.sec, msg.header.stamp.nanosec = newest_ns // NS, newest_ns % NS
        p = np.array([0.0, 1.0, 0.0], np.float32) if probs is None else probs.astype(np.float32)
        msg.advantage = int(np.argmax(p)) - 1 if probs is not None else 0
        msg.advantage_probs = p
        msg.completion, msg.progress, msg.model_id = float(completion), float(progress), self.engine.model_id
        for s in self.session.window_stamps_ns:
            t = type(msg.header.stamp)()
            t.sec, t.nanosec = s // NS, s % NS
            msg.window_stamps.append(t)
        self.pub_reward.publish(msg)
        self.pub_advantage.publish(Int8(data=msg.advantage))
        self.pub_completion.publish(Float32(data=msg.completion))
        self.pub_progress.publish(Float32(data=msg.progress))

    def publish_diagnostics(self, t_ns: int) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        for key in self.keys:
            topic, buf = self.topics[key], self.buffers[key]
            status = DiagnosticStatus(name=f"{self.get_name()}: {topic}", hardware_id=topic)
            rate = len(self.arrivals[key]) / 2.0
            if not buf:
                status.level, status.message = DiagnosticStatus.ERROR, "no messages received"
            else:
                age = (t_ns - buf[-1].time(self.stamp_source)) / NS
                stale = age > self.max_age_ns / NS
                status.level = DiagnosticStatus.WARN if stale or key in self.problems else DiagnosticStatus.OK
                status.message = ("stale" if stale else self.problems.get(key) or "ok")
                status.values.append(KeyValue(key="age_s", value=f"{age:.3f}"))
            status.values.append(KeyValue(key="rate_hz", value=f"{rate:.1f}"))
            array.status.append(status)
        node = DiagnosticStatus(name=f"{self.get_name()}: ticks", hardware_id=self.get_name(),
                                level=DiagnosticStatus.WARN if self.problems else DiagnosticStatus.OK,
                                message="skipping ticks" if self.problems else "ok")
        node.values += [KeyValue(key="ticks", value=str(self.index)), KeyValue(key="skipped", value=str(self.skipped)),
                        KeyValue(key="tick_latency_s", value=f"{self.latency_s:.3f}")]
        array.status.append(node)
        self.pub_diag.publish(array)

    # -- episodes -------------------------------------------------------------------------------
    def reset(self, why: str) -> None:
        self.session.reset()
        self.progress.reset()
        self.get_logger().info(f"progress reset ({why})")

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.reset("~/reset")
        response.success, response.message = True, "progress reset"
        return response


def main(args: list[str] | None = None) -> None:
    spin_node(RewardNode, "reward_node", args)


if __name__ == "__main__":
    main()

"""intervention_monitor: watch ARM during a policy rollout, ask a human to take over when the
policy is failing, and log the human's correction for annotation and AW-BC.

Subscribes to ArmReward (`reward_topic`); the shared InterventionRules raise and clear requests.
Publishes InterventionEvent on ~/events (request, clear, takeover start/end) and a latched
std_msgs/Bool ~/intervention_needed (transient-local). For a driver in lockstep (sim_rollout), two
more, both transient-local: ~/judged (builtin_interfaces/Time), the stamp of each ArmReward taken in,
after what it caused (the driver waits on it before it reads the request), and ~/reward_publishers
(std_msgs/UInt32), how many ArmReward publishers this monitor has matched: a tick published before
the match is lost to it, and the match can complete seconds after the graph shows it on a busy
machine, so the driver starts once this is >= 1. A takeover is detected from a Bool
teleop-active flag (`teleop_topic`) and/or motion of the preset's leader arms above
`leader_threshold` rad within `leader_window_s`. Each request and takeover goes to the
intervention log (`log_path`, Parquet), rewritten atomically as events happen; `arm cut` turns
its takeover segments into fragment bags.
"""
from __future__ import annotations

from collections import deque
from dataclasses import fields

import numpy as np
from arm_ros_msgs.msg import ArmReward, InterventionEvent
from builtin_interfaces.msg import Time
from rclpy.event_handler import QoSSubscriptionMatchedInfo, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, UInt32

from arm_ros.core.errors import ArmError
from arm_ros.core.intervention import (
    REQUEST,
    TAKEOVER_END,
    TAKEOVER_START,
    Event,
    InterventionRules,
    MonitorConfig,
)
from arm_ros.core.presets import DEFAULT_PRESET, load_preset
from arm_ros.core.time import NS, stamp_ns
from arm_ros.io.fragments import LOG_SCHEMA
from arm_ros.io.tables import write_table
from arm_ros.nodes.params import Param, declare, help_text
from arm_ros.nodes.spin import spin_node

_RULES = MonitorConfig()  # the rules' defaults, kept in one place (core.intervention)
PARAMS = [
    Param("reward_topic", "/reward_node/reward", "ArmReward topic to watch"),
    Param("preset", DEFAULT_PRESET, "topic preset, for the leader arms: a name in config/presets/ or a YAML file"),
    Param("takeover_source", "flag", "how a human takeover shows: flag (teleop_topic) | leader (arm motion) | both"),
    Param("teleop_topic", "/teleop_active", "std_msgs/Bool topic, true while a human teleoperates"),
    Param("leader_threshold", 0.05, "rad; leader-arm motion above this within leader_window_s starts a takeover",
          0.0, 10.0),
    Param("leader_window_s", 0.5, "s; the window leader_threshold is measured over", 0.01, 60.0),
    Param("takeover_end_s", 1.0, "s; a leader takeover ends after this long without motion", 0.01, 600.0),
    Param("log_path", "interventions_log.parquet", "intervention log (Parquet), rewritten as events happen; "
          "empty = none"),
    Param("episode", "episode", "episode name written to the log"),
    Param("regress_k", _RULES.regress_k, "request when at least k of the last n ticks were regressive", 1, 1000),
    Param("regress_n", _RULES.regress_n, "the n of the k-of-n regression rule, in ticks", 1, 1000),
    Param("drop_delta", _RULES.drop_delta, "request when progress falls this far below its running maximum",
          0.0, 1.0),
    Param("stagnant_s", _RULES.stagnant_s, "s; request after this long without a progressive tick while not "
          "complete", 0.0, 86400.0),
    Param("completion_threshold", _RULES.completion_threshold, "completion probability that counts as complete",
          0.0, 1.0),
    Param("raise_ticks", _RULES.raise_ticks, "consecutive ticks a rule must hold before a request", 1, 1000),
    Param("clear_ticks", _RULES.clear_ticks, "consecutive quiet ticks before a request clears", 1, 1000),
]


class InterventionMonitor(Node):
    def __init__(self) -> None:
        super().__init__("intervention_monitor")
        self.p = declare(self, PARAMS)
        if self.p["takeover_source"] not in ("flag", "leader", "both"):
            raise ArmError(f"takeover_source must be flag, leader or both, got {self.p['takeover_source']!r}")
        self.rules = InterventionRules(MonitorConfig(**{f.name: self.p[f.name] for f in fields(MonitorConfig)}))
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_events = self.create_publisher(InterventionEvent, "~/events", 10)
        self.pub_needed = self.create_publisher(Bool, "~/intervention_needed", latched)
        self.pub_needed.publish(Bool(data=False))
        self.pub_judged = self.create_publisher(Time, "~/judged", latched)
        self.pub_sources = self.create_publisher(UInt32, "~/reward_publishers", latched)
        self.pub_sources.publish(UInt32(data=0))
        self.create_subscription(ArmReward, self.p["reward_topic"], self.on_reward, 10, event_callbacks=
                                 SubscriptionEventCallbacks(matched=self.on_reward_matched))
        if self.p["takeover_source"] in ("flag", "both"):
            self.create_subscription(Bool, self.p["teleop_topic"], self.on_flag, 10)
        self.leader: dict[str, deque[tuple[int, np.ndarray]]] = {}
        if self.p["takeover_source"] in ("leader", "both"):
            for topic in load_preset(self.p["preset"]).leader:
                self.leader[topic] = deque()
                self.create_subscription(JointState, topic, lambda m, t=topic: self.on_leader(t, m),
                                         qos_profile_sensor_data)
            self.create_timer(0.1, self.check_leader_idle)
        self.last = (0, 0.0, 0)  # (t_ns, progress, advantage) of the latest ArmReward
        self.in_takeover = False
        self.last_motion_ns = 0
        self.rows: list[dict] = []
        self.open_row: dict | None = None

    # -- ARM ------------------------------------------------------------------------------------
    def on_reward(self, msg: ArmReward) -> None:
        self.judge(msg)
        self.pub_judged.publish(msg.header.stamp)

    def on_reward_matched(self, status: QoSSubscriptionMatchedInfo) -> None:
        self.pub_sources.publish(UInt32(data=status.current_count))

    def judge(self, msg: ArmReward) -> None:
        t = stamp_ns(msg.header.stamp)
        self.last = (t, float(msg.progress), int(msg.advantage))
        if self.in_takeover:
            return  # the human is driving: the policy is not being judged
        event = self.rules.update(t, int(msg.advantage), float(msg.progress), float(msg.completion))
        if event is None:
            return
        self.emit(event)
        self.pub_needed.publish(Bool(data=event.kind == REQUEST))
        if event.kind == REQUEST:
            self.open_row = {"episode": self.p["episode"], "t_request_ns": t, "reason": event.reason,
                             "t_takeover_start_ns": None, "t_takeover_end_ns": None,
                             "progress_before": float(msg.progress), "progress_after": None}
            self.rows.append(self.open_row)
            self.write_log()

    # -- takeover -------------------------------------------------------------------------------
    def on_flag(self, msg: Bool) -> None:
        """The teleop flag, stamped with the node's clock, but never before the newest ArmReward taken in:
        /clock and the rewards come on two topics, and a flag that comes after a tick was judged starts
        (or ends) the takeover no earlier than that tick, however late the clock's own message is."""
        now = max(self.get_clock().now().nanoseconds, self.last[0])
        if msg.data and not self.in_takeover:
            self.takeover_start(now, "teleop_flag")
        elif not msg.data and self.in_takeover:
            self.takeover_end(now, "teleop_flag")

    def on_leader(self, topic: str, msg: JointState) -> None:
        t = stamp_ns(msg.header.stamp) or self.get_clock().now().nanoseconds
        history = self.leader[topic]
        history.append((t, np.asarray(msg.position, dtype=np.float64)))
        while history and history[0][0] < t - round(self.p["leader_window_s"] * NS):
            history.popleft()
        positions = [p for _, p in history if p.shape == history[-1][1].shape]
        if len(positions) > 1 and np.max(np.ptp(np.stack(positions), axis=0)) > self.p["leader_threshold"]:
            self.last_motion_ns = t
            if not self.in_takeover:
                self.takeover_start(t, "leader_motion")

    def check_leader_idle(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self.in_takeover and self.last_motion_ns and now - self.last_motion_ns > self.p["takeover_end_s"] * NS:
            self.takeover_end(now, "leader_motion")

    def takeover_start(self, t_ns: int, reason: str) -> None:
        self.in_takeover = True
        self.emit(Event(TAKEOVER_START, t_ns, reason, self.last[1], self.last[2]))
        self.pub_needed.publish(Bool(data=False))
        if self.open_row is None or self.open_row["t_takeover_start_ns"] is not None:
            self.open_row = {"episode": self.p["episode"], "t_request_ns": None, "reason": "", "t_takeover_end_ns": None,
                             "progress_after": None}
            self.rows.append(self.open_row)
        self.open_row.update(t_takeover_start_ns=t_ns, progress_before=self.last[1])
        self.write_log()

    def takeover_end(self, t_ns: int, reason: str) -> None:
        self.in_takeover = False
        self.last_motion_ns = 0
        self.emit(Event(TAKEOVER_END, t_ns, reason, self.last[1], self.last[2]))
        if self.open_row is not None:
            self.open_row.update(t_takeover_end_ns=t_ns, progress_after=self.last[1])
            self.open_row = None
        self.rules.reset()  # judge the policy afresh once it has control again
        self.write_log()

    # -- outputs --------------------------------------------------------------------------------
    def emit(self, event: Event) -> None:
        msg = InterventionEvent(kind=event.kind, reason=event.reason, progress=float(event.progress),
                                advantage=int(event.advantage))
        msg.header.stamp.sec, msg.header.stamp.nanosec = event.t_ns // NS, event.t_ns % NS
        self.pub_events.publish(msg)
        self.get_logger().info(f"{('request', 'clear', 'takeover start', 'takeover end')[event.kind]}"
                               f"{': ' + event.reason if event.reason else ''} (progress {event.progress:.2f})")

    def write_log(self) -> None:
        if self.p["log_path"]:
            write_table(self.p["log_path"], {k: [r.get(k) for r in self.rows] for k in LOG_SCHEMA.names}, LOG_SCHEMA)


def main(args: list[str] | None = None) -> None:
    spin_node(InterventionMonitor, "intervention_monitor", args, usage=help_text(__doc__, PARAMS))


if __name__ == "__main__":
    main()

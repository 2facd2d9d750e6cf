"""sim_rollout: DAgger's closed loop, live (issue 26): a rollout in the transfer-cube sim published
over DDS to the real reward_node and intervention_monitor, on sim time, with the expert taking over
when the monitor asks, as a person at the leader arms would.

It publishes /clock (sim time, from the recorder's START_NS) and the trossen_aloha topics as
`arm sim record` writes them: the three cameras (JPEG CompressedImage at `camera_hz`) and both
follower arms' JointState at 50 Hz, on sensor-data QoS; while the expert drives (arm_ros.sim.closed_loop),
the leader arms' JointState carries its joint commands, so the monitor (`takeover_source:=leader`)
sees the takeover from leader motion; while the policy drives, the leader topics are silent.

LOCKSTEP: at `reaction_s` past each reward tick (t0 + k / tick_hz), the sim stops until the monitor
has judged that tick's ArmReward (its ~/judged stamp), then reads the monitor's latched
~/intervention_needed: a request standing there starts the expert at the next control
step. A tick that reward_node skips (a stale or bad stream; its /diagnostics name the last tick it
evaluated) has nothing to judge: the sim goes on, and the summary lists it. So what ARM says, and
when the expert answers, does not depend on CPU load; `reaction_s` is the
person's reaction time (more than reward_node's latency, else its tick can never be due). The sim
never runs faster than `realtime_factor` times the wall clock, step by step: a slow step (a render,
a lockstep wait) is not caught up on, so the sim clock never races ahead of a message in flight
(reward_node takes a frame's arrival from the /clock received before it, which holds either way).

TRIGGER: what starts a takeover is the monitor's request (`trigger:=monitor`), or, for the DAgger
benchmark's comparison rows, the sim's truth (`truth`), moments fixed in advance (`at:T1,T2,...`) or
nothing (`none`: ARM judges the policy, nobody takes over); the
nodes run and judge the same either way, and the monitor logs each takeover from the leader arms.
`budget_s` caps the expert seconds of the rollout.

Writes `<out_dir>/<episode>` (rosbag2 MCAP, everything published but /clock: `arm cut` with the
monitor's log cuts the takeovers from it) and `<episode>.rollout.json` (success by the sim's truth,
the 1 Hz truth progress, the takeovers in sim seconds, the expert's seconds, the monitor's requests
and events, the ticks judged and those reward_node skipped) and, with `policy_data`,
`<episode>.policy.npz` (every control step as the recorder's policy sidecar, with who drove: the
expert's steps are the DAgger round's new samples).

    python -m arm_ros.nodes.sim_rollout --ros-args -p policy:=scripted:drop -p seed:=3 -p out_dir:=rollouts
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import rclpy
from arm_ros_msgs.msg import ArmReward, InterventionEvent
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CompressedImage, JointState
from std_msgs.msg import Bool, UInt32

from arm_ros.core.atomic import write_json
from arm_ros.core.errors import ArmError
from arm_ros.core.intervention import REQUEST, TAKEOVER_END, TAKEOVER_START
from arm_ros.core.presets import CAMERAS, load_preset
from arm_ros.core.time import NS, stamp_ns
from arm_ros.io.typestore import typestore
from arm_ros.io.writer import BagWriter, joint_state_msg
from arm_ros.nodes.params import Param, declare, help_text
from arm_ros.nodes.player import MATCH_SETTLE_S
from arm_ros.nodes.ros_env import configure_dds
from arm_ros.sim.closed_loop import AtTimes, ClosedLoop, LinkTrigger, Trigger, TruthFalls, start
from arm_ros.sim.record import JOINT_NAMES, START_NS, EpisodeSpec, write_frames, write_joints
from arm_ros.sim.tasks import get_task

CLOCK_REPEAT_S = 0.1  # wall s between repeats of the last /clock while the sim waits
DRAIN_CALLBACKS = 20  # after ~/judged, this many callbacks taken without waiting (one each; none ready: no wait)
KINDS = ("request", "clear", "takeover_start", "takeover_end")  # InterventionEvent.kind, in order

PARAMS = [
    Param("policy", "scripted:drop", "what drives until help comes: a chunk-policy checkpoint (arm_ros.sim.policy) "
          "or scripted:VARIANT (the scripted operator's variant as the policy)"),
    Param("seed", 0, "the cube's pose (gym-aloha's sample_box_pose(seed))", 0, 2**31 - 1),
    Param("slowdown", 1.0, "the scripted policy's and the expert's slowdown", 0.1, 20.0),
    Param("rig", "default", "camera placement (arm_ros.sim.scene.RIGS)"),
    Param("max_s", 40.0, "s of sim time at most", 1.0, 3600.0),
    Param("takeover_s", 0.0, "s the expert drives per takeover; 0 = to the end", 0.0, 3600.0),
    Param("trigger", "monitor", "what starts a takeover: monitor (the intervention monitor's request), truth "
          "(the sim's true progress fell over the last second: the oracle), none (ARM judges, nobody takes over) or "
          "at:T1,T2,... (at these sim seconds)"),
    Param("budget_s", 86400.0, "expert seconds the rollout's takeovers may use in all", 0.0, 86400.0),
    Param("policy_data", False, "also write <episode>.policy.npz: every control step's state, command, action, "
          "who drove (expert) and true progress, as `arm sim record --policy-data` does"),
    Param("settle_s", 3.0, "s the arms hold at the end while the monitor's takeover is still open", 0.0, 60.0),
    Param("camera_hz", 10.0, "camera frame rate (sim time)", 0.5, 50.0),
    Param("width", 320, "image width", 16, 4096),
    Param("height", 240, "image height", 16, 4096),
    Param("jpeg_quality", 85, "JPEG quality", 1, 100),
    Param("replan", 5, "a checkpoint policy's new chunk every this many control steps", 1, 1000),
    Param("ensemble", False, "a checkpoint policy's chunks temporally ensembled (ACT's)"),
    Param("reward_topic", "/reward_node/reward", "reward_node's ArmReward topic"),
    Param("monitor", "/intervention_monitor", "the intervention monitor's node (its ~/judged, "
          "~/reward_publishers, ~/intervention_needed and ~/events)"),
    Param("tick_hz", 1.0, "reward_node's tick rate (its rate_hz, or its checkpoint's)", 0.01, 100.0),
    Param("reaction_s", 0.5, "s of sim time past a tick at which the sim waits for it and reads the request",
          0.06, 10.0),
    Param("wait_s", 60.0, "wall s to wait for the nodes at start and at each lockstep point before giving up",
          1.0, 3600.0),
    Param("realtime_factor", 1.0, "the sim runs at most this many times faster than the wall clock", 0.01, 100.0),
    Param("out_dir", "rollouts", "where the bag and the summary go"),
    Param("episode", "rollout", "the bag's name"),
]


class DdsLink:
    """The closed loop's link to ARM: publishes each control step (and a bag of it), waits in lockstep
    at each tick's reaction point, and keeps what the monitor said."""

    def __init__(self, node: Node, p: dict, bag: BagWriter, dt: float) -> None:
        self.node, self.p, self.bag, self.dt = node, p, bag, dt
        self.preset = load_preset("trossen_aloha")
        self.spec = EpisodeSpec(name=p["episode"], seed=p["seed"], variant="", camera_hz=p["camera_hz"],
                                width=p["width"], height=p["height"], jpeg_quality=p["jpeg_quality"], rig=p["rig"])
        self.store = typestore()
        topics = {f"{self.preset.cameras[c]}/compressed": CompressedImage for c in CAMERAS}
        topics |= {t: JointState for t in (*self.preset.state_topics, *self.preset.leader)}
        self.pubs = {t: node.create_publisher(cls, t, qos_profile_sensor_data) for t, cls in topics.items()}
        self.clock = node.create_publisher(Clock, "/clock", 10)
        self.last_clock: Clock | None = None  # the sim time last published (repeated while waiting)
        self.rewards: list[int] = []  # stamps of the ArmRewards seen (a tick evaluated without one was skipped)
        self.evaluated = 0  # reward_node's last tick evaluated, published or skipped (its /diagnostics)
        self.skipped: list[int] = []  # the ticks reward_node skipped (a stale or bad stream): nothing to judge
        self.judged: list[int] = []  # the monitor's ~/judged stamps, in order
        self.monitor_sources = 0  # the monitor's ~/reward_publishers: ArmReward publishers it has matched
        self.needed, self.events = False, []
        monitor = p["monitor"].rstrip("/")
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(ArmReward, p["reward_topic"], lambda m: self.rewards.append(stamp_ns(m.header.stamp)), 100)
        node.create_subscription(Time, f"{monitor}/judged", self.on_judged, latched)
        reward_node = p["reward_topic"].rstrip("/").rsplit("/", 2)[-2]  # /reward_node/reward -> reward_node
        self.ticks_status = f"{reward_node}: ticks"  # its status in /diagnostics
        node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, 100)
        node.create_subscription(UInt32, f"{monitor}/reward_publishers", self.on_sources, latched)
        node.create_subscription(Bool, f"{monitor}/intervention_needed", self.on_needed, latched)
        node.create_subscription(InterventionEvent, f"{monitor}/events", self.events.append, 100)
        self.period_ns = round(NS / p["tick_hz"])
        self.next_tick = 0  # the tick whose reaction point comes next
        self.next_frame_s = 0.0
        self.seen = {"requested": False, "takeover_open": False}  # as of the latest lockstep point
        self.last_step = time.monotonic()  # wall time the previous control step went out

    def on_judged(self, msg: Time) -> None:
        if not self.judged or stamp_ns(msg) > self.judged[-1]:
            self.judged.append(stamp_ns(msg))

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == self.ticks_status:
                last = next((v.value for v in status.values if v.key == "last_tick_ns"), "0")
                self.evaluated = max(self.evaluated, int(last))

    def on_sources(self, msg: UInt32) -> None:
        self.monitor_sources = msg.data

    def on_needed(self, msg: Bool) -> None:
        self.needed = bool(msg.data)

    @property
    def requested(self) -> bool:
        return self.seen["requested"]

    @property
    def takeover_open(self) -> bool:
        return self.seen["takeover_open"]

    # -- start ----------------------------------------------------------------------------------
    def wait_for_nodes(self) -> None:
        """Until reward_node and the monitor subscribe to what is published, publish what is read, and
        the monitor has matched reward_node (its ~/reward_publishers; seen from here, the graph can show
        the monitor's subscription seconds before the monitor has matched, and a tick before that is
        lost to it). A best-effort reader drops what comes before it has matched: then MATCH_SETTLE_S,
        as `arm play`."""
        monitor = self.p["monitor"].rstrip("/")
        needs = {**{t: (lambda p=pub: p.get_subscription_count() > 0) for t, pub in self.pubs.items()},
                 "/clock": lambda: self.clock.get_subscription_count() > 0,
                 self.p["reward_topic"]: lambda: self.node.count_publishers(self.p["reward_topic"]) > 0,
                 f"{monitor}/judged": lambda: self.node.count_publishers(f"{monitor}/judged") > 0,
                 f"{self.p['reward_topic']} as {monitor} sees it": lambda: self.monitor_sources > 0}
        missing = self.wait(lambda: not [t for t, ok in needs.items() if not ok()])
        if missing:
            late = [t for t, ok in needs.items() if not ok()]
            raise ArmError(f"after {self.p['wait_s']:g} s nobody on {', '.join(late)}: start reward_node and "
                           "intervention_monitor (preset trossen_aloha, use_sim_time:=true, takeover_source:=leader)")
        time.sleep(MATCH_SETTLE_S)
        self.last_step = time.monotonic()

    def wait(self, done) -> bool:
        """Spin until done() or wait_s (wall) passed; True if it timed out. While it waits, the last
        /clock goes out again every CLOCK_REPEAT_S: rclpy's time source takes /clock best-effort,
        and a node that lost the last one before a lockstep stop would wait for its tick forever."""
        deadline = time.monotonic() + self.p["wait_s"]
        repeat = time.monotonic() + CLOCK_REPEAT_S
        while not done():
            now = time.monotonic()
            if now > deadline:
                return True
            if self.last_clock is not None and now > repeat:
                self.clock.publish(self.last_clock)
                repeat = now + CLOCK_REPEAT_S
            rclpy.spin_once(self.node, timeout_sec=0.02)
        return False

    # -- each control step ----------------------------------------------------------------------
    def step(self, step: int, env, qpos, leader) -> None:
        """Publish control step `step` (clock first: the nodes stamp arrivals on it), then, at a tick's
        reaction point, wait in lockstep."""
        self.pace()
        t_ns = START_NS + round(step * self.dt * NS)
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = t_ns // NS, t_ns % NS
        self.clock.publish(clock)
        self.last_clock = clock
        write_joints(self, self.preset, env, qpos, t_ns)
        if step * self.dt >= self.next_frame_s - 1e-9:
            self.next_frame_s += 1 / self.p["camera_hz"]
            write_frames(self, self.preset, env.physics, self.spec, t_ns)
        if leader is not None:
            for arm, topic in enumerate(self.preset.leader):
                self.write(topic, t_ns, joint_state_msg(t_ns, JOINT_NAMES[:7], leader[7 * arm: 7 * arm + 7]))
        tick_ns = START_NS + self.next_tick * self.period_ns
        if t_ns >= tick_ns + round(self.p["reaction_s"] * NS):
            self.lockstep(tick_ns)
            self.next_tick += 1

    def write(self, topic: str, t_ns: int, msg: object) -> None:
        """One message to the bag and over DDS, serialised once (record.py's writers call this)."""
        raw = self.store.serialize_cdr(msg, msg.__msgtype__)
        self.bag.write_raw(topic, msg.__msgtype__, t_ns, raw)
        self.pubs[topic].publish(bytes(raw))

    def pace(self) -> None:
        """The real-time cap: this step goes out dt / realtime_factor (wall) after the previous one, or at
        once if that one took longer (what it lost is not caught up on)."""
        due = self.last_step + self.dt / self.p["realtime_factor"]
        if (ahead := due - time.monotonic()) > 0:
            time.sleep(ahead)
        self.last_step = time.monotonic()

    def lockstep(self, tick_ns: int) -> None:
        """Until the monitor has judged reward_node's tick at tick_ns, or reward_node says it skipped the
        tick (its /diagnostics name it evaluated, and no ArmReward came before them: a reward goes out
        before the node's diagnostics); then what the monitor says, as of this tick."""
        since = tick_ns - self.period_ns // 2  # a reward's stamp is its newest frame's, up to max_age before the tick

        def judged() -> bool:
            return bool(self.judged) and self.judged[-1] >= since

        def skipped() -> bool:
            return self.evaluated >= since and not any(s >= since for s in self.rewards)

        at = f"sim time {(tick_ns - START_NS) / NS:g} s"
        if self.wait(lambda: judged() or skipped()):
            if any(s >= since for s in self.rewards):
                raise ArmError(f"the intervention monitor did not judge reward_node's tick at {at} within "
                               f"{self.p['wait_s']:g} s ({self.p['monitor']}/judged)")
            raise ArmError(f"reward_node published no tick for {at} within {self.p['wait_s']:g} s (is it on preset "
                           f"trossen_aloha with use_sim_time:=true, ticking at tick_hz {self.p['tick_hz']:g} with a "
                           f"latency under reaction_s {self.p['reaction_s']:g}?)")
        if not judged():
            self.skipped.append(tick_ns)
            self.node.get_logger().warning(f"reward_node skipped its tick at {at} (see its log): nothing to judge")
        for _ in range(DRAIN_CALLBACKS):  # the events and request it published before ~/judged, taken in
            rclpy.spin_once(self.node, timeout_sec=0)
        kinds = [e.kind for e in self.events]
        starts, ends = kinds.count(TAKEOVER_START), kinds.count(TAKEOVER_END)
        self.seen = {"requested": self.needed, "takeover_open": starts > ends}

    def summary(self) -> dict:
        """The monitor's side of the rollout, in sim seconds from the start."""
        def sim_s(t_ns: int) -> float:
            return round((t_ns - START_NS) / NS, 3)

        events = [{"kind": KINDS[e.kind], "t_s": sim_s(stamp_ns(e.header.stamp)), "reason": e.reason,
                   "progress": round(float(e.progress), 4)} for e in self.events]
        return {"requests": [e for e in events if e["kind"] == KINDS[REQUEST]], "monitor_events": events,
                "ticks": [sim_s(t) for t in self.judged], "skipped_ticks": [sim_s(t) for t in self.skipped]}


def trigger(spec: str, reaction_s: float) -> Trigger:
    """The `trigger` parameter as a closed_loop Trigger."""
    if spec == "monitor":
        return LinkTrigger()
    if spec == "truth":
        return TruthFalls(reaction_s)
    if spec == "none":
        return AtTimes([])
    if spec.startswith("at:"):
        try:
            return AtTimes(sorted(float(t) for t in spec.removeprefix("at:").split(",") if t.strip()))
        except ValueError:
            pass
    raise ArmError(f"trigger {spec!r}: give monitor, truth, none or at:T1,T2,... (sim seconds)")


def run(node: Node, p: dict) -> dict:
    """The rollout: bag, lockstep, summary."""
    out = Path(p["out_dir"])
    when = trigger(p["trigger"], p["reaction_s"])
    episode, policy = start(p["policy"], p["seed"], p["slowdown"], p["rig"], p["replan"], p["ensemble"])
    out.mkdir(parents=True, exist_ok=True)
    with BagWriter(out / p["episode"], "mcap", custom_data={"task": get_task("transfer").instruction}) as bag:
        link = DdsLink(node, p, bag, episode.dt)
        link.wait_for_nodes()
        result = ClosedLoop(episode, policy, link, p["max_s"], p["takeover_s"], p["slowdown"], p["settle_s"], when,
                            p["budget_s"]).run()
    if p["policy_data"]:
        result.write_policy_data(out / f"{p['episode']}.policy.npz", p["seed"], episode.dt)
    summary = {"episode": p["episode"], "policy": p["policy"], "seed": p["seed"], "trigger": p["trigger"],
               **result.as_dict(), **link.summary()}
    write_json(out / f"{p['episode']}.rollout.json", summary)
    return summary


def main(args: list[str] | None = None) -> None:
    argv = sys.argv if args is None else args
    if {"-h", "--help"} & set(remove_ros_args(argv)[1:]):
        print(help_text(__doc__, PARAMS))
        return
    configure_dds()
    rclpy.init(args=args)
    node = rclpy.create_node("sim_rollout")
    try:
        summary = run(node, declare(node, PARAMS))
        print(f"{summary['episode']}: {'success' if summary['success'] else 'failure'} ({summary['ended']}), "
              f"{len(summary['requests'])} requests, {len(summary['takeovers'])} takeovers, expert {summary['expert_s']:g} s")
    except (ArmError, OSError, ValueError, ParameterException) as exc:  # as spin_node: one line, no traceback
        print(f"sim_rollout: {exc}", file=sys.stderr)
        sys.exit(1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()

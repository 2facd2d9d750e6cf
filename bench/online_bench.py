"""Live node benchmark: reward_node fed by three 30 Hz 640x480 cameras and 50 Hz joints from another
process; per-tick latency (newest input stamp -> ArmReward received), missed ticks, the node's own
account of falling behind (/diagnostics: ticks passed over, overruns), how many ticks used the frames
it encoded early (`early`, the `early_encode` parameter) and its RSS.

Targets on the 2-core machine: cnn p99 <= 150 ms and no missed tick, also with `--hog` (another
process keeping one core busy, as camera drivers and a recorder do on a robot PC); RSS <= 2 GB and,
over a 30-minute soak (`--minutes 30`), growing by no more than 5 % (RSS +%: the median of the last
minute against the median of the first). The latency includes the node's 50 ms latency allowance
(tick t is evaluated at t + 50 ms by design).

    .venv/bin/python bench/online_bench.py [--minutes 5] [--encoders cnn clip] [--hog]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from arm_ros.testing.dds import claim_domain  # noqa: E402

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(claim_domain()))  # not a test session's
sys.path.insert(0, str(Path(__file__).parent))

from arm_ros.nodes.ros_env import configure_dds  # noqa: E402

configure_dds()
import rclpy  # noqa: E402
from arm_ros_msgs.msg import ArmReward  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from arm_ros.core.resources import resolve_model  # noqa: E402
from arm_ros.core.time import stamp_ns  # noqa: E402
from arm_ros.core.cpu import FLAGS, cpu_info  # noqa: E402
from arm_ros.testing.load import cpu_hog, rss_mb  # noqa: E402

HERE = Path(__file__).parent
WARMUP_S = 60.0  # RSS growth is measured from the end of the first minute


def node_params(encoder: str, threads: int, clip: list[str]) -> list[str]:
    if encoder == "clip":
        from model_bench import clip_checkpoint

        params = [f"model_path:={clip_checkpoint()}", *clip]
    else:
        params = [f"model_path:={resolve_model(None)}"]
    return params + ["preset:=trossen_aloha", f"threads:={threads}"]


class Listener:
    """ArmReward latencies and stamps, and the node's latest tick counters from /diagnostics."""

    def __init__(self, encoder: str) -> None:
        self.node = rclpy.create_node(f"online_bench_listener_{encoder}")
        self.latencies: list[float] = []
        self.stamps: list[int] = []
        self.ticks: dict[str, str] = {}
        self.node.create_subscription(ArmReward, "/reward_node/reward", self.on_reward, 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, 10)

    def on_reward(self, msg: ArmReward) -> None:
        stamp = stamp_ns(msg.header.stamp)
        self.latencies.append((time.time_ns() - stamp) / 1e9)
        self.stamps.append(stamp)

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(": ticks"):
                self.ticks = {v.key: v.value for v in status.values}

    def spin_until(self, done, timeout_s: float) -> None:  # noqa: ANN001 - a predicate
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            rclpy.spin_once(self.node, timeout_sec=0.1)


def run(encoder: str, duration_s: float, threads: int, clip: list[str]) -> dict:
    node_proc = subprocess.Popen([sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args",
                                  *sum((["-p", p] for p in node_params(encoder, threads, clip)), [])],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listen = Listener(encoder)
    listen.spin_until(lambda: listen.node.count_publishers("/reward_node/reward") > 0, 120)
    robot = subprocess.Popen([sys.executable, str(HERE / "online_publisher.py"), str(duration_s + 5)])
    listen.spin_until(lambda: bool(listen.latencies), 120)  # the first tick needs every stream
    start, rss = time.monotonic(), []
    listen.latencies.clear()
    listen.stamps.clear()
    while time.monotonic() - start < duration_s:
        rclpy.spin_once(listen.node, timeout_sec=0.1)
        rss.append((time.monotonic() - start, rss_mb(node_proc.pid)))
    elapsed = time.monotonic() - start
    robot.wait(timeout=60)
    node_proc.terminate()
    node_proc.wait(timeout=30)
    listen.node.destroy_node()
    return summary(encoder, listen, rss, elapsed)


def summary(encoder: str, listen: Listener, rss: list[tuple[float, float]], elapsed: float) -> dict:
    lat = np.array(listen.latencies) * 1e3
    gaps = np.diff(np.array(listen.stamps)) / 1e9  # ~1 s apart at 1 Hz; a missed tick leaves a ~2 s gap
    t, mb = np.array(rss).T
    first = mb[t < min(WARMUP_S, elapsed / 2)]
    last = mb[t > elapsed - min(WARMUP_S, elapsed / 2)]
    return {"encoder": encoder, "ticks": len(lat), "missed": int(np.sum(np.maximum(0, np.round(gaps) - 1))),
            "p50": np.percentile(lat, 50), "p95": np.percentile(lat, 95), "p99": np.percentile(lat, 99),
            "rss": float(np.nanmax(mb)), "growth": 100 * (np.nanmedian(last) / np.nanmedian(first) - 1),
            "behind": listen.ticks.get("behind", "?"), "overruns": listen.ticks.get("overruns", "?"),
            "compute": 1e3 * float(listen.ticks.get("worst_compute_s", "nan")),
            "early": listen.ticks.get("early_encoded", "?"),
            "trace": [float(np.nanmedian(mb[(t >= m * 60) & (t < m * 60 + 60)]))
                      for m in range(0, int(elapsed // 60), 5)],
            "seconds": elapsed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=5.0, help="length of each encoder's run (30: the soak)")
    parser.add_argument("--encoders", nargs="+", default=["cnn", "clip"])
    parser.add_argument("--threads", type=int, default=0,
                        help="the node's `threads` parameter (default 0: the node's own default, all cores but one)")
    parser.add_argument("--clip-params", nargs="+", default=["precision:=bf16"], metavar="NAME:=VALUE",
                        help="node parameters of the clip run (default: precision:=bf16; the OpenVINO backend: "
                             "encoder_backend:=openvino precision:=auto, after `arm calibrate` for int8)")
    parser.add_argument("--hog", action="store_true", help="keep one core busy from another process meanwhile")
    args = parser.parse_args()
    name, flags = cpu_info()
    rclpy.init(args=sys.argv[:1])  # the --clip-params NAME:=VALUE are for the node, not remaps here
    with cpu_hog(bound_s=len(args.encoders) * (args.minutes * 60 + 300)) if args.hog else contextlib.nullcontext():
        rows = [run(e, args.minutes * 60, args.threads, args.clip_params) for e in args.encoders]
    rclpy.shutdown()
    print(f"CPU {name} x {os.cpu_count()}; flags {' '.join(f for f in FLAGS if f in flags) or 'none of ' + str(FLAGS)}")
    print(f"reward_node, 3 x 640x480 rgb8 @ 30 Hz + 2 x JointState @ 50 Hz from another process, "
          f"threads:={args.threads} ({'all cores but one' if args.threads == 0 else 'as given'}), "
          f"{'one core busy with a hog' if args.hog else 'no hog'}")
    print(f"{'encoder':8} {'seconds':>8} {'ticks':>6} {'missed':>7} {'behind':>7} {'overruns':>9} {'p50 ms':>7} "
          f"{'p95 ms':>7} {'p99 ms':>7} {'max compute ms':>15} {'RSS MB':>7} {'RSS +%':>7} {'early':>6}")
    for r in rows:
        print(f"{r['encoder']:8} {r['seconds']:8.0f} {r['ticks']:6d} {r['missed']:7d} {r['behind']:>7} "
              f"{r['overruns']:>9} {r['p50']:7.1f} {r['p95']:7.1f} {r['p99']:7.1f} {r['compute']:15.1f} "
              f"{r['rss']:7.0f} {r['growth']:7.1f} {r['early']:>6}")
    for r in rows:
        if len(r["trace"]) > 1:  # a soak: RSS (median MB over a minute) every 5 minutes
            trace = ", ".join(f"{5 * k}: {mb:.0f}" for k, mb in enumerate(r["trace"]))
            print(f"{r['encoder']} RSS MB at minute {trace}")


if __name__ == "__main__":
    main()

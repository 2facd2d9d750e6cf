"""Live node benchmark: reward_node fed by three 30 Hz 640x480 cameras and 50 Hz joints from another
process; per-tick latency (newest input stamp -> ArmReward received), missed ticks and node RSS.

Targets on the 2-core machine: clip p99 <= 150 ms, no missed ticks, RSS <= 2 GB. The latency
includes the node's 50 ms latency allowance (tick t is evaluated at t + 50 ms by design).

    .venv/bin/python bench/online_bench.py [--duration 300] [--encoders cnn clip]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 90))
sys.path.insert(0, str(Path(__file__).parent))

from arm_ros.nodes.ros_env import configure_dds  # noqa: E402

configure_dds()
import rclpy  # noqa: E402
from arm_ros_msgs.msg import ArmReward  # noqa: E402

from arm_ros.core.resources import resolve_model  # noqa: E402

HERE = Path(__file__).parent


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def run(encoder: str, duration_s: float, threads: int) -> dict:
    if encoder == "clip":
        from model_bench import clip_checkpoint

        params = [f"model_path:={clip_checkpoint()}", "precision:=bf16"]
    else:
        params = [f"model_path:={resolve_model(None)}"]
    params += ["preset:=trossen_aloha", f"threads:={threads}"]
    node_proc = subprocess.Popen([sys.executable, "-m", "arm_ros.nodes.reward_node", "--ros-args",
                                  *sum((["-p", p] for p in params), [])],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listener = rclpy.create_node(f"online_bench_listener_{encoder}")
    latencies: list[float] = []
    stamps: list[int] = []

    def on_reward(msg: ArmReward) -> None:
        now = time.time_ns()
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        latencies.append((now - stamp) / 1e9)
        stamps.append(stamp)

    listener.create_subscription(ArmReward, "/reward_node/reward", on_reward, 10)
    deadline = time.monotonic() + 120
    while listener.count_publishers("/reward_node/reward") == 0 and time.monotonic() < deadline:
        rclpy.spin_once(listener, timeout_sec=0.1)
    robot = subprocess.Popen([sys.executable, str(HERE / "online_publisher.py"), str(duration_s + 5)])
    while not latencies and time.monotonic() < deadline:  # the first tick needs every stream
        rclpy.spin_once(listener, timeout_sec=0.1)
    start, rss = time.monotonic(), []
    latencies.clear()
    stamps.clear()
    while time.monotonic() - start < duration_s:
        rclpy.spin_once(listener, timeout_sec=0.1)
        rss.append(rss_mb(node_proc.pid))
    elapsed = time.monotonic() - start
    robot.wait(timeout=60)
    node_proc.terminate()
    node_proc.wait(timeout=30)
    listener.destroy_node()
    lat = np.array(latencies) * 1e3
    gaps = np.diff(np.array(stamps)) / 1e9  # ~1 s apart at 1 Hz; a missed tick leaves a ~2 s gap
    missed = int(np.sum(np.maximum(0, np.round(gaps) - 1)))
    return {"encoder": encoder, "ticks": len(lat), "missed": missed,
            "p50": np.percentile(lat, 50), "p95": np.percentile(lat, 95), "p99": np.percentile(lat, 99),
            "rss": float(np.nanmax(rss)), "seconds": elapsed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--encoders", nargs="+", default=["cnn", "clip"])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    rclpy.init()
    rows = [run(e, args.duration, args.threads) for e in args.encoders]
    rclpy.shutdown()
    print(f"reward_node, 3 x 640x480 rgb8 @ 30 Hz + 2 x JointState @ 50 Hz from another process, "
          f"{args.threads} torch threads")
    print(f"{'encoder':8} {'seconds':>8} {'ticks':>6} {'missed':>7} {'p50 ms':>7} {'p95 ms':>7} {'p99 ms':>7} {'RSS MB':>7}")
    for r in rows:
        print(f"{r['encoder']:8} {r['seconds']:8.0f} {r['ticks']:6d} {r['missed']:7d} {r['p50']:7.1f} {r['p95']:7.1f} "
              f"{r['p99']:7.1f} {r['rss']:7.0f}")


if __name__ == "__main__":
    main()

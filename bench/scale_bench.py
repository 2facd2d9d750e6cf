"""Scaling `arm annotate` out: the Ray runner with 1 and 2 workers against the single-process path,
and the measured parts of the cost model in docs/scaling.md with its predictions.

Default table: `annotate()` over N copies of the 65 s io-bench bag (3 x 640x480 JPEG at 30 Hz,
50 Hz joints; recorded once into bench/.cache/), no step cache, cnn encoder fp32, no plots or MCAP:
  single   this process (torch threads as given)
  ray      RayRunner on a fresh local cluster of 2 CPUs, workers x 1 thread
Ray's overhead is its own column: start-up (ray.init + every worker loading the model) and
serialisation (ray.put + ray.get of every bag's result on the driver); "steady" samples/s leaves
start-up out, "end to end" keeps it.

--cost-model measures, on one bag and one thread (one CPU worker): bytes read per sample (read()
syscalls, /proc/self/io rchar), decode and encoder ms per sample per encoder and precision, result
bytes per episode and the driver's work per episode, then predicts 10,000 one-minute episodes on
1, 8 and 64 workers (docs/scaling.md explains the model; its storage bandwidth and GPU encoder
figures are inputs, printed as such).

    .venv/bin/python bench/scale_bench.py [--bags 8]
    .venv/bin/python bench/scale_bench.py --cost-model [--storage-gbs 1.25] [--gpu-encode-ms X]
"""
from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from annotate_bench import bag_set  # noqa: E402
from model_bench import clip_checkpoint  # noqa: E402

from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.resources import resolve_model  # noqa: E402
from arm_ros.pipeline.annotate import (  # noqa: E402
    AnnotateOptions,
    annotate,
    mimo_predictions,
    write_outputs,
)
from arm_ros.pipeline.cache import read_steps  # noqa: E402
from arm_ros.pipeline.distributed import RayRunner  # noqa: E402
from arm_ros.pipeline.engine import Engine, load_engine  # noqa: E402

PRESET = load_preset("trossen_aloha")
FLEET_EPISODES = 10_000
EPISODE_S = 60  # one-minute episodes: 60 samples at 1 Hz
ENCODE_STEPS = 32  # steps per encoder measurement (clip fp32 takes ~0.7 s a step here)


def machine() -> str:
    """CPU model, the flags that decide bf16 speed, and the load from other processes (a shared machine)."""
    info = Path("/proc/cpuinfo").read_text()
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "?")
    flags = set(next((ln for ln in info.splitlines() if ln.startswith("flags")), "").split())
    has = [f for f in ("avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return f"{model}, {os.cpu_count()} cores, flags {' '.join(has) or 'none of avx512f/avx512_bf16/amx_bf16'}; load {load}"


def run_single(bags: list[Path], threads: int, out: Path) -> dict:
    engine = load_engine(resolve_model(None), threads=threads)
    t0 = time.perf_counter()
    anns, failures = annotate(bags, out, engine, PRESET, AnnotateOptions(plots=False, mcap=False))
    assert not failures, failures
    wall = time.perf_counter() - t0
    return {"path": "single", "workers": 1, "threads": threads, "wall": wall, "startup": 0.0, "ser": 0.0,
            "samples": sum(int(a.valid.sum()) for a in anns), "steady": wall}


def run_ray(bags: list[Path], workers: int, out: Path) -> dict:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 2**20, log_to_driver=False)
    init_s = time.perf_counter() - t0
    try:
        engine = load_engine(resolve_model(None), threads=1)
        runner = RayRunner(None, threads=1, workers=workers)
        t1 = time.perf_counter()
        anns, failures = annotate(bags, out, engine, PRESET, AnnotateOptions(plots=False, mcap=False), runner=runner)
        run_s = time.perf_counter() - t1
        assert not failures, failures
        t2 = time.perf_counter()
        ray.get([ray.put(a) for a in anns])
        ser = time.perf_counter() - t2
    finally:
        ray.shutdown()
    startup = init_s + runner.startup_s
    return {"path": "ray", "workers": workers, "threads": 1, "wall": init_s + run_s, "startup": startup,
            "ser": ser, "samples": sum(int(a.valid.sum()) for a in anns), "steady": run_s - runner.startup_s}


def throughput_table(n_bags: int, single_threads: int, repeat: int) -> None:
    bags = bag_set(n_bags)
    print(f"{len(bags)} bags of 65 s (3 x 640x480 JPEG at 30 Hz, 50 Hz joints), cnn fp32, MIMO, no step cache, "
          f"no plots/MCAP; fastest of {repeat} runs per row\n{machine()}")
    configs = [(run_single, 1), (run_single, single_threads), (run_ray, 1), (run_ray, 2)]
    with tempfile.TemporaryDirectory(prefix="scale_bench_") as tmp:
        run_single(bags[:1], single_threads, Path(tmp) / "warm")  # imports, typestore, first allocations
        rows = [min((fn(bags, n, Path(tmp) / f"{fn.__name__}{n}_{k}") for k in range(repeat)), key=lambda r: r["wall"])
                for fn, n in configs]
    base = max(r["samples"] / r["wall"] for r in rows if r["path"] == "single")
    print(f"{'path':7} {'workers':>7} {'threads':>7} {'samples':>7} {'wall s':>7} {'Ray start-up s':>14} "
          f"{'serialise ms':>12} {'samples/s steady':>16} {'end to end':>10} {'vs single':>9}")
    for r in rows:
        e2e = r["samples"] / r["wall"]
        print(f"{r['path']:7} {r['workers']:7d} {r['threads']:7d} {r['samples']:7d} {r['wall']:7.1f} "
              f"{r['startup']:14.1f} {1e3 * r['ser']:12.1f} {r['samples'] / r['steady']:16.1f} {e2e:10.1f} "
              f"{e2e / base:8.2f}x")
    print(f"vs single: end-to-end samples/s against the faster single-process row; load now "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def rchar() -> int:
    """Bytes this process has asked read() for so far (page-cache hits included: what storage must serve)."""
    return int(next(ln for ln in Path("/proc/self/io").read_text().splitlines() if ln.startswith("rchar")).split()[1])


def fastest(fn, repeat: int) -> tuple[float, object]:
    """(seconds, result) of the fastest of `repeat` calls: on a shared machine the least disturbed."""
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        dt = time.perf_counter() - t0
        best = (dt, result) if best is None or dt < best[0] else best
    return best


def measure_worker(bag: Path, engine: Engine, repeat: int) -> dict:
    """Per sample on one thread: bytes read, decode (seek + JPEG + resize), encoder (over up to ENCODE_STEPS
    steps) and aggregator ms, each the fastest of `repeat` runs after a warm-up."""
    read_steps(bag, PRESET, engine.cfg.image_size)  # warm-up
    r0 = rchar()
    steps = read_steps(bag, PRESET, engine.cfg.image_size)
    n, read_bytes = len(steps), rchar() - r0
    decode_s, _ = fastest(lambda: read_steps(bag, PRESET, engine.cfg.image_size), repeat)
    images = steps.images[:ENCODE_STEPS]
    engine.encode(images[:8])  # warm-up
    encode_s, _ = fastest(lambda: engine.encode(images), repeat)
    feats = engine.encode(steps.images)
    aggregate_s, _ = fastest(lambda: mimo_predictions(engine, [(feats, steps)], AnnotateOptions()), repeat)
    return {"n": n, "bytes": read_bytes / n, "decode_ms": 1e3 * decode_s / n,
            "encode_ms": 1e3 * encode_s / len(images), "aggregate_ms": 1e3 * aggregate_s / n}


def measure_driver(bags: list[Path], out: Path, repeat: int) -> dict:
    """Driver ms per episode: the map step's share (unpickle a result, save its part) and the final
    write_outputs' share (tables, with and without the per-episode MCAP and plot); fastest of `repeat`."""
    engine = load_engine(resolve_model(None), threads=1)
    anns, _ = annotate(bags, out / "a", engine, PRESET, AnnotateOptions(plots=False, mcap=False))
    blobs = [pickle.dumps(a, protocol=5) for a in anns]

    def map_step() -> None:
        for blob, a in zip(blobs, anns):
            pickle.loads(blob)
            a.save(out / f"{a.episode}.npz")

    n = len(anns)
    map_s, _ = fastest(map_step, repeat)
    tables_s, _ = fastest(lambda: write_outputs(anns, out / "t", engine, AnnotateOptions(plots=False, mcap=False)),
                          repeat)
    full_s, _ = fastest(lambda: write_outputs(anns, out / "f", engine, AnnotateOptions()), repeat)
    return {"result_kb": np.mean([len(b) for b in blobs]) / 1e3, "map_ms": 1e3 * map_s / n,
            "tables_ms": 1e3 * tables_s / n, "full_ms": 1e3 * full_s / n,
            "frames": sum(len(a.frame_ns) for a in anns) / n}


def backends(device: str) -> list[tuple[str, Engine]]:
    cnn, clip = resolve_model(None), clip_checkpoint()
    return [(f"{name} {precision}", load_engine(ckpt, threads=1, precision=precision, device=device))
            for name, ckpt in (("cnn", cnn), ("clip", clip)) for precision in ("fp32", "bf16")]


def predict(worker_ms: dict, bytes_per_sample: float, map_ms: float, final_ms: float, storage_gbs: float,
            workers: int, startup_s: float) -> dict:
    """The fleet on `workers` workers: the map step runs at the lowest of three caps (the workers, each
    one bag at a time: decode, then encode, then aggregate; storage: bytes per sample over the
    bandwidth; the driver's share per result), then the final outputs run on the driver alone."""
    per_sample = worker_ms["decode_ms"] + worker_ms["encode_ms"] + worker_ms["aggregate_ms"]
    worker = "encoder" if worker_ms["encode_ms"] >= worker_ms["decode_ms"] else "decode"
    caps = {worker: workers * 1e3 / per_sample, "storage": storage_gbs * 1e9 / bytes_per_sample,
            "driver": 1e3 * EPISODE_S / map_ms}
    limit = min(caps, key=caps.get)
    map_h = FLEET_EPISODES * EPISODE_S / caps[limit] / 3600
    final_h = FLEET_EPISODES * final_ms / 1e3 / 3600
    return {"rate": caps[limit], "limit": limit, "map_h": map_h, "final_h": final_h,
            "wall_h": startup_s / 3600 + map_h + final_h,
            "first": "driver (final outputs)" if final_h > map_h else limit}


def measure_parts(device: str, repeat: int) -> tuple[dict, dict]:
    """The measured parts: per backend (one worker) and the driver's."""
    bags = bag_set(4)
    torch.set_num_threads(1)
    print(f"cost model parts: one 65 s bag (3 x 640x480 JPEG at 30 Hz, 50 Hz joints), 1 thread, encoder on "
          f"{device}; fastest of {repeat} runs per part\n{machine()}")
    print(f"{'backend':10} {'ticks':>5} {'MB read/sample':>14} {'decode ms':>9} {'encode ms':>9} {'aggregate ms':>12}")
    parts = {}
    for name, engine in backends(device):
        parts[name] = m = measure_worker(bags[0], engine, repeat)
        print(f"{name:10} {m['n']:5d} {m['bytes'] / 1e6:14.2f} {m['decode_ms']:9.1f} {m['encode_ms']:9.1f} "
              f"{m['aggregate_ms']:12.2f}")
    with tempfile.TemporaryDirectory(prefix="scale_bench_") as tmp:
        driver = measure_driver(bags, Path(tmp), repeat)
    print(f"driver per episode ({len(bags)} episodes, {driver['frames']:.0f} control frames each): result "
          f"{driver['result_kb']:.0f} kB; map step (unpickle + part save) {driver['map_ms']:.1f} ms; final outputs "
          f"{driver['tables_ms']:.0f} ms tables only, {driver['full_ms']:.0f} ms with MCAP + plot")
    return parts, driver


def cost_model(storage_gbs: float, gpu_encode_ms: float | None, startup_s: float, device: str,
               repeat: int) -> None:
    parts, driver = measure_parts(device, repeat)
    gpu = ("measured above" if device != "cpu" else "ASSUMED 0 (slot: no GPU measured)" if gpu_encode_ms is None
           else f"{gpu_encode_ms} ms (given)")
    print(f"\nprediction: {FLEET_EPISODES} episodes of {EPISODE_S} s; storage {storage_gbs} GB/s (assumed); GPU "
          f"encoder ms/sample {gpu}; Ray start-up {startup_s:.0f} s (assumed); wall = start-up + map step + final "
          f"outputs on the driver, with MCAP + plots, or tables only (--no-plots --no-mcap)")
    print(f"{'backend':10} {'worker':14} {'workers':>7} {'samples/s':>9} {'map limit':>9} {'map h':>6} "
          f"{'wall h':>6} {'first bottleneck':23} {'tables only: wall h':>19}  first bottleneck")
    for kind in ("CPU 1 core", "1 GPU + 1 core"):
        for name, m in parts.items():
            if kind != "CPU 1 core" and device == "cpu" and "bf16" in name:
                continue  # an assumed GPU figure is one figure per encoder
            w = m if kind == "CPU 1 core" or device != "cpu" else {**m, "encode_ms": gpu_encode_ms or 0.0}
            label = name if kind == "CPU 1 core" or device != "cpu" else name.split()[0]
            for workers in (1, 8, 64):
                full, tables = (predict(w, m["bytes"], driver["map_ms"], final_ms, storage_gbs, workers, startup_s)
                                for final_ms in (driver["full_ms"], driver["tables_ms"]))
                print(f"{label:10} {kind:14} {workers:7d} {full['rate']:9.0f} {full['limit']:>9} {full['map_h']:6.2f} "
                      f"{full['wall_h']:6.2f} {full['first']:23} {tables['wall_h']:19.2f}  {tables['first']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bags", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the single-process row")
    parser.add_argument("--repeat", type=int, default=3, help="runs per row; the fastest is shown (shared machines)")
    parser.add_argument("--cost-model", action="store_true", help="measure the cost model's parts and predict")
    parser.add_argument("--storage-gbs", type=float, default=1.25, help="shared storage bandwidth, GB/s (assumed)")
    parser.add_argument("--gpu-encode-ms", type=float, default=None, help="GPU encoder ms per sample, if known")
    parser.add_argument("--device", default="cpu", help="run the cost model's encoders here (cuda: the GPU rows "
                        "use the measured figures)")
    parser.add_argument("--startup-s", type=float, default=15.0, help="Ray start-up for the prediction, s")
    args = parser.parse_args()
    if args.cost_model:
        cost_model(args.storage_gbs, args.gpu_encode_ms, args.startup_s, args.device, args.repeat)
    else:
        throughput_table(args.bags, args.threads, args.repeat)


if __name__ == "__main__":
    main()

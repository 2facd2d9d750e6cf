"""The OpenVINO encoder backend: every precision against torch fp32 through the equivalence gate,
a broken int8 graph refused, `auto`, the cache beside the checkpoint, `arm calibrate`, annotation
on openvino vs torch, the decode thread feeding the encoder, and the CUDA path (skipped without a GPU).

Small random CLIPs (arm_ros.testing.clip_random) stand in for ViT-B/32: the code path is the same.
"""
from __future__ import annotations

import itertools
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from arm_ros.cli import main
from arm_ros.core.errors import ArmError
from arm_ros.core.resources import resolve_model
from arm_ros.core.sampling import Sampling
from arm_ros.io.reader import Reader
from arm_ros.io.typestore import typestore
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.model.openvino import TowerCache, calibrate_int8, ov_version
from arm_ros.pipeline import backends
from arm_ros.core.cpu import NATIVE_BF16 as BF16_FLAGS
from arm_ros.core.cpu import cpu_class, cpu_info, native_precision
from arm_ros.pipeline.backends import UserSteps, auto_precision, calibration_steps, emulation_warning, fallbacks
from arm_ros.pipeline.cache import read_encoded, read_steps
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.testing.clip_random import save_random_clip
from arm_ros.testing.models import small_model

BAGS = Path(__file__).resolve().parents[2] / "bags"
BAG = BAGS / "episode_0900_regrasp"
FLAGS = cpu_info()[1]  # less what ONEDNN_MAX_CPU_ISA caps: the suite follows the CPU class it runs as
NATIVE_BF16 = bool(FLAGS & BF16_FLAGS)
OV_KEEPS_BF16 = "avx512f" in FLAGS  # OpenVINO runs a bf16 hint on AVX-512 (emulated without avx512_bf16), f32 on AVX2


@pytest.fixture(scope="module")
def clip_ckpt(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ov")
    clip = save_random_clip(root / "clip")
    return save_checkpoint(small_model(encoder="clip", clip_path=str(clip), image_size=(32, 32)), root / "ckpt")


@pytest.fixture(scope="module")
def user(trossen) -> UserSteps:
    """The first 40 valid steps of a sample bag, as `arm annotate` would calibrate on them."""
    return calibration_steps([BAG], trossen, (32, 32), Sampling(), None)


@pytest.fixture(scope="module")
def reference(clip_ckpt) -> Engine:
    return load_engine(clip_ckpt)


def fresh_copy(ckpt: Path, dest: Path) -> Path:
    """The checkpoint and its exported fp32 tower (saves exporting it again), without any int8 calibration."""
    shutil.copytree(ckpt, dest, ignore=shutil.ignore_patterns("*-int8-*", "*-frames.npz"))
    return dest


def cosines(a: np.ndarray, b: np.ndarray, cameras: int = 3) -> np.ndarray:
    a, b = a.reshape(len(a) * cameras, -1), b.reshape(len(b) * cameras, -1)
    return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def test_auto_reads_the_cpu_flags(tmp_path, monkeypatch):
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)  # the fake cpuinfo's flags, uncapped
    amx, vnni, none = frozenset({"amx_bf16", "amx_int8", "avx512_vnni"}), frozenset({"avx512_vnni"}), frozenset()
    assert auto_precision("openvino", "cpu", amx)[0] == "bf16"
    assert auto_precision("openvino", "cpu", vnni)[0] == "int8"
    assert auto_precision("openvino", "cpu", frozenset({"avx_vnni"}))[0] == "int8"
    assert auto_precision("openvino", "cpu", none) == ("fp32", "an avx2 CPU without VNNI runs int8 slower than fp32")
    assert auto_precision("openvino", "cpu", frozenset({"avx2", "avx512f"}))[0] == "int8"
    assert auto_precision("torch", "cpu", frozenset({"avx512_bf16"}))[0] == "bf16"
    assert auto_precision("torch", "cpu", vnni)[0] == "fp32"
    assert fallbacks("int8", vnni) == ["int8", "fp32", "torch"]  # emulated bf16 is not worth a try
    assert fallbacks("int8", amx) == ["int8", "bf16", "fp32", "torch"]
    assert fallbacks("bf16", amx) == ["bf16", "fp32", "torch"]
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx512f avx512_vnni\n\n"
                       "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    assert cpu_info(cpuinfo) == ("Test CPU 9000", frozenset({"fpu", "avx512f", "avx512_vnni"}))
    assert cpu_info(tmp_path / "missing") == ("unknown", frozenset())


def test_cpu_classes_and_the_isa_cap(tmp_path, monkeypatch):
    """ONEDNN_MAX_CPU_ISA (which OpenVINO's kernels follow) caps the flags the precision choice
    reads, so a suite written on an AMX machine can be run as an AVX2 one."""
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("model name\t: Sapphire\nflags\t\t: fma avx2 avx512f avx512bw avx512_vnni avx512_bf16 "
                       "amx_tile amx_bf16 amx_int8\n")
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    assert cpu_class(cpu_info(cpuinfo)[1]) == "amx" and native_precision(cpu_info(cpuinfo)[1]) == "bf16"
    expected = {"AVX512_CORE_BF16": ("avx512-bf16", "bf16"), "AVX512_CORE_VNNI": ("avx512-vnni", "int8"),
                "AVX512_CORE": ("avx512", "fp32"), "avx2": ("avx2", "fp32")}
    for isa, (cls, native) in expected.items():
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", isa)
        flags = cpu_info(cpuinfo)[1]
        assert (cpu_class(flags), native_precision(flags)) == (cls, native), isa
    assert cpu_info(cpuinfo)[1] == {"fma", "avx2"}
    assert auto_precision("openvino", "cpu", cpu_info(cpuinfo)[1])[0] == "fp32"
    assert auto_precision("torch", "cpu", cpu_info(cpuinfo)[1])[0] == "fp32"


def test_bf16_where_the_cpu_emulates_it_is_warned_about(monkeypatch, capsys, tmp_path):
    """Asked for bf16 on a CPU without native bf16, every engine (the CLI's, the node's, the labeller's all
    resolve the precision here) says that it runs emulated and points to auto; with native bf16, nothing."""
    assert emulation_warning("bf16", "cpu", frozenset({"avx512_bf16"})) == ""
    assert emulation_warning("fp32", "cpu", frozenset()) == ""
    assert emulation_warning("bf16", "cuda", frozenset()) == ""
    warning = emulation_warning("bf16", "cpu", frozenset({"avx2"}))
    assert "avx2 CPU has no native bf16" in warning and "--precision auto" in warning
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")  # any machine runs as an AVX2 one
    assert backends.resolve_precision("bf16", "torch", "cpu") == ("bf16", emulation_warning("bf16", "cpu",
                                                                                           cpu_info()[1]))
    args = [str(BAG), "--preset", "trossen_aloha", "--no-plots", "--no-mcap", "--precision", "bf16"]
    assert main(["annotate", *args, "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert err.count("runs emulated") == 1 and "arm: precision bf16: this avx2 CPU" in err


@pytest.mark.parametrize("backend, precision, device, match", [
    ("torch", "int8", "cpu", "int8 runs on the openvino backend"),
    ("torch", "fp16", "cpu", "fp16 is for --device cuda"),
    ("openvino", "bf16", "cuda", "openvino backend runs on the CPU"),
    ("onnx", "fp32", "cpu", "encoder backend must be one of"),
    ("torch", "fp8", "cpu", "precision must be one of"),
])
def test_impossible_choices_are_refused(backend, precision, device, match):
    with pytest.raises(ArmError, match=match):
        backends.resolve_precision(precision, backend, device)


@pytest.mark.parametrize("precision", ["fp32", "bf16", "int8"])
def test_every_precision_passes_the_gate_and_matches_torch(clip_ckpt, user, reference, trossen, precision):
    engine = load_engine(clip_ckpt, encoder_backend="openvino", precision=precision, calibration=lambda cfg: user)
    assert engine.encoder.precision == precision and engine.encoder.gate.passed, engine.encoder.notes
    assert engine.model_id == f"{reference.model_id}+openvino-{precision}"
    assert engine.encoder.id != reference.encoder.id  # features cached per backend and precision
    hint = engine.encoder.tower.compiled.get_property("INFERENCE_PRECISION_HINT")
    assert hint.get_type_name() == ("bf16" if precision == "bf16" and OV_KEEPS_BF16 else "f32")
    warned = [n for n in engine.encoder.notes if "runs emulated" in n]
    assert len(warned) == (precision == "bf16" and not NATIVE_BF16)
    steps = read_steps(BAG, trossen, (32, 32))
    got, want = engine.encode(steps.images), reference.encode(steps.images)
    assert got.shape == want.shape and cosines(got, want).min() >= backends.GATE_MIN_COSINE
    clip = engine.model.encoder.clip  # torch's vision tower is freed once OpenVINO runs it; the text tower
    assert clip.vision_model is None and clip.text_model is not None  # stays to embed a new instruction


def test_int8_calibrated_on_black_frames_is_refused(clip_ckpt, user, reference, tmp_path):
    ckpt = fresh_copy(clip_ckpt, tmp_path / "broken")
    cache = TowerCache.for_checkpoint(ckpt, reference.cfg.clip_path, (32, 32))
    black = np.zeros((32 * 3, 32, 32, 3), np.uint8)
    calibrate_int8(cache, reference.model.encoder, (32, 32), black, 3, ["all black"])  # deliberately broken
    engine = load_engine(ckpt, encoder_backend="openvino", precision="int8", calibration=lambda cfg: user)
    fallback = "bf16" if NATIVE_BF16 else "fp32"
    assert engine.encoder.precision == fallback and engine.model_id.endswith(f"+openvino-{fallback}")
    refusal = engine.encoder.notes[0]
    assert "openvino int8 refused by the equivalence gate: lowest cosine vs torch fp32" in refusal
    assert f"using openvino {fallback}" in refusal
    cosine = float(refusal.split("torch fp32 ")[1].split()[0])
    assert cosine < backends.GATE_MIN_COSINE


def test_calibration_refuses_blank_frames(clip_ckpt, reference, tmp_path):
    ckpt = fresh_copy(clip_ckpt, tmp_path / "blank")
    blank = UserSteps(np.zeros((20, 3, 32, 32, 3), np.uint8), np.zeros((20, 14), np.float32), ["capped lens"])
    with pytest.raises(ArmError, match="blank"):
        backends.calibrate(reference.model, ckpt, blank)


def test_int8_without_calibration_falls_back_and_says_how_to_calibrate(clip_ckpt, tmp_path):
    ckpt = fresh_copy(clip_ckpt, tmp_path / "uncalibrated")
    engine = load_engine(ckpt, encoder_backend="openvino", precision="int8")
    assert engine.encoder.precision == ("bf16" if NATIVE_BF16 else "fp32") and engine.encoder.backend == "openvino"
    assert "no int8 calibration cached" in engine.encoder.notes[0]
    assert f"arm calibrate BAGS --model {ckpt}" in engine.encoder.notes[0]


def test_cache_beside_the_checkpoint_is_keyed_and_reused(clip_ckpt, user):
    load_engine(clip_ckpt, encoder_backend="openvino", precision="int8", calibration=lambda cfg: user)
    root = clip_ckpt / "openvino"
    names = {p.name for p in root.iterdir()}
    encoder = TowerCache.for_checkpoint(clip_ckpt, load_engine(clip_ckpt).cfg.clip_path, (32, 32)).encoder
    assert {f"{encoder}-fp32-{ov_version()}", f"{encoder}-int8-{ov_version()}", f"{encoder}-frames.npz",
            "blobs"} <= names
    assert any((root / "blobs").iterdir())  # OpenVINO's compiled blobs: a restart loads instead of compiling
    graphs = {p: p.stat().st_mtime_ns for p in root.glob("*/model.xml")}
    load_engine(clip_ckpt, encoder_backend="openvino", precision="int8")  # no calibration given: the cached one
    assert {p: p.stat().st_mtime_ns for p in root.glob("*/model.xml")} == graphs


def test_cnn_checkpoint_on_openvino_is_refused():
    with pytest.raises(ArmError, match="openvino backend runs CLIP's frozen vision tower"):
        load_engine(resolve_model(None), encoder_backend="openvino")


def test_arm_calibrate(clip_ckpt, tmp_path, capsys):
    ckpt = fresh_copy(clip_ckpt, tmp_path / "cal")
    rc = main(["calibrate", str(BAG), "--model", str(ckpt), "--preset", "trossen_aloha", "--cache", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0 and "calibrated on 21 of 26 steps from 1 bag(s)" in out and "equivalence gate passed" in out
    assert (ckpt / "openvino" / f"{TowerCache.for_checkpoint(ckpt, load_engine(ckpt).cfg.clip_path, (32, 32)).encoder}"
            f"-int8-{ov_version()}" / "model.xml").is_file()
    rc = main(["calibrate", str(BAG), "--model", str(resolve_model(None)), "--preset", "trossen_aloha"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "openvino backend runs CLIP's frozen vision tower" in err


def test_annotate_on_openvino_auto_gives_torch_fp32s_advantage(clip_ckpt, tmp_path, capsys):
    args = [str(BAG), "--model", str(clip_ckpt), "--preset", "trossen_aloha", "--no-plots", "--cache", str(tmp_path)]
    assert main(["annotate", *args, "--out", str(tmp_path / "torch")]) == 0
    assert main(["annotate", *args, "--out", str(tmp_path / "ov"), "--encoder-backend", "openvino",
                 "--precision", "auto"]) == 0
    err = capsys.readouterr().err
    assert "arm: precision auto -> " in err and "passed the equivalence gate" in err
    a, b = (pq.read_table(tmp_path / d / "progress.parquet").column("advantage").to_numpy() for d in ("torch", "ov"))
    assert len(a) == 26 and np.mean(a == b) >= 0.99
    with Reader(tmp_path / "ov" / "episode_0900_regrasp.mcap") as r:
        msg = typestore().deserialize_cdr(next(r.messages())[2], "arm_ros_msgs/msg/ArmReward")
    assert msg.model_id.endswith(f"+openvino-{auto_precision('openvino', 'cpu', cpu_info()[1])[0]}")


def test_decode_thread_feeds_the_encoder_chunk_by_chunk(reference, trossen, tmp_path):
    steps = read_steps(BAG, trossen, (32, 32))
    chunks = []
    streamed = read_steps(BAG, trossen, (32, 32), on_chunk=lambda images: chunks.append(images.copy()), chunk=8)
    assert [len(c) for c in chunks] == [8, 8, 8, 2]
    assert np.array_equal(np.concatenate(chunks), steps.images) and np.array_equal(streamed.images, steps.images)
    assert streamed.warnings == steps.warnings and np.array_equal(streamed.state, steps.state)
    got, feats = read_encoded(BAG, trossen, reference.encoder, Sampling(), cache_dir=tmp_path)
    assert np.array_equal(got.images, steps.images) and np.allclose(feats, reference.encode(steps.images), atol=1e-6)
    again, cached = read_encoded(BAG, trossen, reference.encoder, Sampling(), cache_dir=tmp_path)  # both caches hit
    assert np.array_equal(cached, feats) and np.array_equal(again.images, steps.images)


def test_openvino_streams_queue_chunks_in_order(clip_ckpt, user, reference, trossen, tmp_path):
    """Two single-threaded streams take the parts of uneven chunks as they come free: the features
    still come back in the steps' order, the same as one call and as read_encoded's."""
    engine = load_engine(clip_ckpt, encoder_backend="openvino", precision="fp32", threads=2,
                         calibration=lambda cfg: user)
    assert engine.encoder.tower.streams == 2 and engine.encoder.tower.requests == 2
    steps = read_steps(BAG, trossen, (32, 32))
    encoding = engine.encoding()
    bounds = [0, 1, 4, 5, 13, len(steps)]
    for a, b in itertools.pairwise(bounds):
        encoding.add(steps.images[a:b])
    feats = encoding.features()
    want = reference.encode(steps.images)
    assert feats.shape == want.shape and cosines(feats, want).min() >= backends.GATE_MIN_COSINE
    assert np.allclose(feats, engine.encode(steps.images), atol=1e-5)
    _, streamed = read_encoded(BAG, trossen, engine.encoder, Sampling(), cache_dir=None)
    assert np.allclose(streamed, feats, atol=1e-5)
    assert engine.encoding().features().shape == (0, want.shape[1])


def test_an_error_in_the_encoder_stops_the_decode_thread(trossen):
    import threading

    def fail(images):
        raise ArmError("encoder failed")

    with pytest.raises(ArmError, match="encoder failed"):
        read_steps(BAG, trossen, (32, 32), on_chunk=fail, chunk=4)
    assert not any(t.name == "arm-decode" for t in threading.enumerate())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp16", "bf16", "auto"])
def test_cuda_path(clip_ckpt, reference, trossen, precision):
    engine = load_engine(clip_ckpt, device="cuda", precision=precision)
    steps = read_steps(BAG, trossen, (32, 32))
    assert cosines(engine.encode(steps.images), reference.encode(steps.images)).min() >= 0.99
    assert engine.model_id.endswith(f"+torch-{engine.encoder.precision}-cuda")


@pytest.mark.ros
def test_reward_node_runs_clip_on_openvino(rclpy_context, clip_ckpt, user, trossen, tmp_path):
    """The live node's engine on openvino int8 (calibrated beforehand, as `arm calibrate` leaves it), threads
    0 = all cores but one, and its ticks give what `arm annotate --mode causal` gives on the same backend."""
    from arm_ros.io import EpisodeReader
    from arm_ros.nodes.reward_node import PARAMS, LiveReward
    from arm_ros.pipeline.annotate import AnnotateOptions, annotate

    load_engine(clip_ckpt, encoder_backend="openvino", precision="int8", calibration=lambda cfg: user)
    node, threads = rclpy_context.create_node("reward_node_openvino"), torch.get_num_threads()
    params = {p.name: p.default for p in PARAMS} | {"model_path": str(clip_ckpt), "preset": "trossen_aloha",
                                                    "encoder_backend": "openvino", "precision": "auto"}
    live = LiveReward(node, params)
    try:
        assert live.engine.model_id.endswith(f"+openvino-{live.engine.encoder.precision}")
        assert torch.get_num_threads() == max(1, len(os.sched_getaffinity(0)) - 1)
        with EpisodeReader(BAG, trossen, image_size=(32, 32)) as reader:
            for tick in reader.ticks():
                live.compute(tick)
        (offline,), _ = annotate([BAG], tmp_path / "out", live.engine, trossen,
                                 AnnotateOptions(mode="causal", plots=False, mcap=False))
        assert abs(live.scorer.progress - offline.progress[-1]) < 1e-5
    finally:
        live.destroy()
        node.destroy_node()
        torch.set_num_threads(threads)

"""What this CPU runs natively: its flags, its class, and which precisions it only emulates.

Machines of one kind come with different CPUs (AMX, AVX-512 with bf16/VNNI, AVX-512 alone, AVX2
alone), and the fast precision on one is emulated and tens of times slower on another, so every
choice that depends on the CPU (`--precision auto`, the benchmarks' roofline) reads it here.

`ONEDNN_MAX_CPU_ISA` (oneDNN's own cap, which OpenVINO's kernels follow; MKL_ENABLE_INSTRUCTIONS
does the same for torch's fp32 ones) caps the flags reported too, so one machine can run the suite
as a lesser CPU does and the precision choice agrees with the kernels the libraries dispatch:
`ONEDNN_MAX_CPU_ISA=AVX2 make test`.
"""
from __future__ import annotations

import os
from pathlib import Path

FLAGS = ("amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni", "avx_vnni", "avx512f", "avx2", "fma")  # printed
NATIVE_BF16 = frozenset({"amx_bf16", "avx512_bf16"})
VNNI = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
AMX = frozenset({"amx_bf16", "amx_int8", "amx_tile"})
AVX512 = frozenset({"avx512f", "avx512dq", "avx512cd", "avx512bw", "avx512vl", "avx512_bf16", "avx512_vnni",
                    "avx512_fp16", "avx512_vbmi", "avx512ifma"})

# What each ONEDNN_MAX_CPU_ISA level takes away from the flags (oneDNN's order: AVX2 < AVX2_VNNI,
# AVX2 < AVX512_CORE < AVX512_CORE_VNNI < AVX512_CORE_BF16 < AVX512_CORE_AMX).
ISA_CAPS = {
    "AVX2": AVX512 | VNNI | NATIVE_BF16 | AMX,
    "AVX2_VNNI": AVX512 | AMX | NATIVE_BF16 | {"avx512_vnni"},
    "AVX512_CORE": VNNI | NATIVE_BF16 | AMX,
    "AVX512_CORE_VNNI": NATIVE_BF16 | AMX | {"avx_vnni"},
    "AVX512_CORE_BF16": AMX,
}


def cpu_info(path: str | Path = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, flags) of the first CPU listed, less what ONEDNN_MAX_CPU_ISA caps; ("unknown", no
    flags) where the file is missing."""
    name, flags = "unknown", frozenset()
    try:
        text = Path(path).read_text()
    except OSError:
        return name, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and name == "unknown":
            name = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = frozenset(value.split())
    return name, flags - ISA_CAPS.get(os.environ.get("ONEDNN_MAX_CPU_ISA", "").upper(), frozenset())


def cpu_class(flags: frozenset[str]) -> str:
    """The class that decides precision and speed: amx, avx512-bf16 (with VNNI), avx512-vnni, avx512,
    avx2-vnni or avx2."""
    if flags & AMX:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512-bf16"
    if "avx512_vnni" in flags:
        return "avx512-vnni"
    if "avx512f" in flags:
        return "avx512"
    return "avx2-vnni" if "avx_vnni" in flags else "avx2"


def native_precision(flags: frozenset[str]) -> str:
    """The fastest precision this CPU's matrix units run natively: bf16 (AMX or avx512_bf16), int8
    (VNNI), else fp32 (FMA)."""
    if flags & NATIVE_BF16:
        return "bf16"
    return "int8" if flags & VNNI else "fp32"


def flags_line(flags: frozenset[str]) -> str:
    """The flags that decide precision, for benchmark headers and logs."""
    return ", ".join(f"{f} {'yes' if f in flags else 'no'}" for f in FLAGS)

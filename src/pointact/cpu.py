"""What this machine's CPU computes fast, for the settings that depend on it.

bfloat16 matmuls have hardware support on CPUs with AMX-BF16 (Intel Xeon since Sapphire Rapids) or
AVX512-BF16; elsewhere (AMD EPYC with AVX2 only, for one) oneDNN emulates them and bf16 autocast is
several times slower than float32: PTv3-Large forward at 4096 points on 2 threads took 3652 ms under
bf16 autocast against 610 ms in float32 on an AMD EPYC (AVX2). Kernels also round differently across
these CPU types, so results are bit-reproducible on one machine, not across them.
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path

import torch

__all__ = ["cpu_capability", "cpu_has_fast_bf16", "cpu_model", "describe_cpu"]


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else the platform's), e.g. ``AMD EPYC 7B13``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_capability() -> str:
    """The vector ISA torch's CPU kernels use here: ``AVX512``, ``AVX2``, ``DEFAULT``, ..."""
    return torch.backends.cpu.get_cpu_capability()


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """Whether bfloat16 matmuls run on hardware units (AMX-BF16 tiles or AVX512-BF16) on this CPU."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(bool(check()) for check in checks if check is not None)


def describe_cpu() -> str:
    """One line for logs and benchmark records: model, torch's ISA level, and bf16 support."""
    return f"{cpu_model()} ({cpu_capability()}, bf16 {'in hardware' if cpu_has_fast_bf16() else 'emulated'})"

"""What the CPU can do fast, for the choices that depend on it (bf16 or fp32).

bf16 matrix products are only fast on CPUs with bf16 matrix hardware: AMX-BF16 tiles (Intel Sapphire
Rapids and later). Elsewhere torch falls back to a slow path: on an AMD EPYC with AVX2 only, a
1024² bf16 matmul ran at 0.95 GFLOP/s against 141 GFLOP/s in fp32 (docs/lessons.md), so a bf16 feature
cache there built at 17 images/s instead of hundreds. ``auto`` precisions use bf16 only where this
says so.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path


@cache
def cpuinfo() -> str:
    """``/proc/cpuinfo`` ("" where there is none)."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name as the kernel gives it ("" when it does not)."""
    return next((ln.split(":", 1)[1].strip() for ln in cpuinfo().splitlines() if ln.startswith("model name")), "")


@cache
def has_amx_bf16() -> bool:
    """Whether this CPU has AMX-BF16 tiles (where bf16 matrix products are several times faster)."""
    if " amx_bf16" in cpuinfo():
        return True
    import torch

    return torch.backends.cpu.get_cpu_capability().upper().startswith("AMX")

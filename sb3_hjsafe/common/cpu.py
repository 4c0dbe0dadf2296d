"""What this CPU runs fast: the instruction-set extensions that decide which precision a shield should use.

Machines of one kind differ (AVX-512 with native bf16 on some, AVX2 alone on others, where bf16 is emulated and
several times slower than float32), so this is read at run time, never assumed.
"""

from __future__ import annotations

import platform
from functools import cache
from pathlib import Path

#: the extensions recorded beside every measured number
RELEVANT_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16")


def cpu_flags() -> list[str]:
    """The :data:`RELEVANT_FLAGS` this CPU has, sorted."""
    flags = _cpuinfo("flags").split()
    return sorted(flag for flag in flags if flag in RELEVANT_FLAGS)


def cpu_model() -> str:
    """The CPU's model name, as ``/proc/cpuinfo`` gives it (``platform.processor()`` where there is none)."""
    return _cpuinfo("model name") or platform.processor()


def has_native_bf16() -> bool:
    """Whether the CPU computes bfloat16 in hardware (avx512_bf16 or AMX), where bf16 autocast pays off."""
    return any(flag in cpu_flags() for flag in ("avx512_bf16", "amx_bf16"))


@cache
def _cpuinfo(field: str) -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    return next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.split(":")[0].strip() == field), "")

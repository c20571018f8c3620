"""What this machine's CPU is, read once from /proc/cpuinfo: its flags and model name.

A compile never reads it (its output depends on `QuantConfig.cpu`, the deployment CPU, not on the
host); latency measurements and benchmarks record it beside every number.
"""

from __future__ import annotations

import functools
import platform

# int8 dot-product instructions: whether ORT's U8S8 GEMM adds u8 x s8 pairs without int16 saturation
INT8_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


@functools.cache
def _cpuinfo() -> tuple[frozenset[str], str]:
    flags, model = frozenset(), platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags") and not flags:
                    flags = frozenset(line.split(":", 1)[1].split())
                elif line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return flags, model


def cpu_flags() -> frozenset[str]:
    """The x86 feature flags of the first processor (empty where /proc/cpuinfo has none)."""
    return _cpuinfo()[0]


def cpu_model() -> str:
    return _cpuinfo()[1]


def is_x86() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64", "i686", "x86")

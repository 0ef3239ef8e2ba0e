"""What CPU this is, from /proc/cpuinfo: its model name and feature flags (empty where the file is not there).

Machines here differ (AMX-BF16 Xeons, AVX-512-only ones), so speeds are only comparable on one CPU kind:
every reported speed names it (`describe()`).
"""
from __future__ import annotations

import functools
import platform


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's 'key: value' lines."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def model_name() -> str:
    return _cpuinfo().get("model name") or platform.processor() or platform.machine() or "unknown CPU"


def flags() -> frozenset[str]:
    return frozenset(_cpuinfo().get("flags", "").split())


def describe() -> str:
    """'Intel(R) Xeon(R) Processor @ 2.60GHz, AVX-512, no AMX' — the model and the matmul units that set its speed."""
    have = flags()
    units = [name for flag, name in (("avx512f", "AVX-512"), ("avx512_bf16", "AVX512-BF16"), ("amx_bf16", "AMX-BF16")) if flag in have]
    if "amx_bf16" not in have:
        units.append("no AMX")
    return ", ".join([model_name(), *units])

"""What CPU this is, from /proc/cpuinfo: its model name and feature flags (empty where the file is not there).

Machines here differ (AMX-BF16 Xeons, AVX-512-only ones), so speeds are only comparable on one CPU kind:
every reported speed names it (`describe()`).
"""
from __future__ import annotations

import functools
import platform
import re
from typing import Iterable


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


def generation() -> str | None:
    """'family 26, model 2': the x86 family and model numbers, which tell CPUs of one model name apart (a KVM guest's
    'AMD EPYC' is a Zen 4 at family 25 and a Zen 5 at family 26, whose bf16 speeds differ 2×); None where not given."""
    info = _cpuinfo()
    family, model = info.get("cpu family"), info.get("model")
    return f"family {family}, model {model}" if family and model else None


def kind() -> str:
    """'AMD EPYC (family 26, model 2)': the model and its family and model numbers, what a speed or a precision's
    validation holds for (describe() without the units, which these imply)."""
    return model_name() + (f" ({numbers})" if (numbers := generation()) else "")


def describe() -> str:
    """'AMD EPYC (family 26, model 2), AVX-512, AVX512-BF16, no AMX' — the model and the matmul units that set its
    speed."""
    have = flags()
    units = [name for flag, name in (("avx512f", "AVX-512"), ("avx512_bf16", "AVX512-BF16"), ("amx_bf16", "AMX-BF16")) if flag in have]
    if "amx_bf16" not in have:
        units.append("no AMX")
    return ", ".join([kind(), *units])


def same(recorded: str, now: str) -> bool:
    """Whether `recorded` (a describe() a run or generation kept) names this CPU, `now`: equal, or equal to it without
    the family and model numbers, which records written before they were named lack."""
    return recorded == now or recorded == re.sub(r" \(family [^,]+, model [^)]+\)", "", now)


def stretches(names: Iterable[str]) -> list[tuple[int, str]]:
    """(index of its first entry, its latest name) of each stretch of consecutive records naming one CPU (`same`,
    either way round: a CPU named vaguely, then precisely, is one stretch)."""
    found: list[tuple[int, str]] = []
    for i, name in enumerate(names):
        if found and (same(found[-1][1], name) or same(name, found[-1][1])):
            found[-1] = (found[-1][0], name)
        else:
            found.append((i, name))
    return found

"""CPU threads: the cores this process may use, torch's --threads, and a warning when others hold the cores.

Torch splits each CPU op across its OpenMP threads and waits for the slowest one. When another process
holds a core, that wait becomes a scheduler time slice: on this project's 2-core machines, training with
2 threads beside one busy process (even at nice 19) ran at 1.0 s/step, against 36 steps/s alone.
"""
from __future__ import annotations

import contextlib
import os
import time
from typing import Iterator

import click

AUTO = "auto"
LOADAVG = "/proc/loadavg"


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def other_runnable(samples: int = 5, interval_s: float = 0.04) -> int | None:
    """Threads of other processes running or waiting for a core right now; None where /proc is missing.

    /proc/loadavg's fourth field counts runnable threads, this reader included; the least of a few samples
    ignores short-lived blips (a shell's `ls`). The 1-minute load average would lag by a minute.
    """
    counts = []
    try:
        for i in range(samples):
            if i:
                time.sleep(interval_s)
            with open(LOADAVG) as f:
                counts.append(int(f.read().split()[3].split("/")[0]) - 1)
    except (OSError, ValueError, IndexError):
        return None
    return max(0, min(counts))


def free_cores() -> int:
    """Usable cores not already taken by other runnable threads; at least 1."""
    return max(1, usable_cores() - (other_runnable() or 0))


def parse_threads(value: str | int | None) -> int | None:
    """A --threads value: None (torch's default, every core), 'auto' (free_cores() now) or a count ≥ 1."""
    if value is None or isinstance(value, int):
        threads = value
    elif value.strip().lower() == AUTO:
        return free_cores()
    else:
        try:
            threads = int(value)
        except ValueError:
            raise click.BadParameter(f"{value!r}: expected a positive integer or 'auto'") from None
    if threads is not None and threads < 1:
        raise click.BadParameter(f"{threads}: expected a positive integer or 'auto'")
    return threads


def threads_option(ctx, param, value):
    """click callback for --threads."""
    return parse_threads(value)


def oversubscription(threads: int) -> str | None:
    """A one-line warning when `threads` > 1 torch threads plus other runnable threads exceed the cores, else None.

    One thread just shares its core fairly; only several threads wait on each other's stalls.
    """
    if threads < 2:
        return None
    busy, cores = other_runnable(), usable_cores()
    if not busy or threads + busy <= cores:
        return None
    return (f"{busy} runnable thread(s) of other processes share the {cores} cores with {threads} torch threads; "
            f"oversubscribed CPU training can run tens of times slower: consider --threads {max(1, cores - busy)}")


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[int]:
    """Run the block with `threads` torch CPU threads (None: leave them as they are), then restore them."""
    import torch  # here, so that parsing --threads does not load torch

    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(previous)

"""--threads: parsing, the runnable-thread count it reads, the oversubscription warning, and torch's count."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import click
import pytest
import torch

from geo_common import threads


def fake_loadavg(monkeypatch, tmp_path: Path, runnable: int, cores: int = 2) -> None:
    """/proc/loadavg as the kernel writes it, `runnable` counting this reader too."""
    path = tmp_path / "loadavg"
    path.write_text(f"1.52 1.31 1.20 {runnable}/230 4242\n")
    monkeypatch.setattr(threads, "LOADAVG", str(path))
    monkeypatch.setattr(threads, "usable_cores", lambda: cores)


def test_other_runnable_excludes_the_reader(monkeypatch, tmp_path):
    fake_loadavg(monkeypatch, tmp_path, runnable=3)
    assert threads.other_runnable(samples=2, interval_s=0) == 2
    fake_loadavg(monkeypatch, tmp_path, runnable=1)
    assert threads.other_runnable(samples=2, interval_s=0) == 0


def test_unreadable_loadavg_means_unknown(monkeypatch, tmp_path):
    monkeypatch.setattr(threads, "LOADAVG", str(tmp_path / "missing"))
    assert threads.other_runnable() is None
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    assert threads.free_cores() == 4


@pytest.mark.parametrize("runnable, free", [(1, 2), (2, 1), (3, 1), (9, 1)])
def test_free_cores_subtracts_other_runnable_threads_and_keeps_one(monkeypatch, tmp_path, runnable, free):
    fake_loadavg(monkeypatch, tmp_path, runnable)
    assert threads.free_cores() == free
    assert threads.parse_threads("auto") == free
    assert threads.parse_threads(" AUTO ") == free


def test_parse_threads_counts_and_rejections():
    assert threads.parse_threads(None) is None
    assert threads.parse_threads("3") == 3 and threads.parse_threads(2) == 2
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(click.BadParameter):
            threads.parse_threads(bad)


def test_warning_only_when_threads_and_others_exceed_the_cores(monkeypatch, tmp_path):
    fake_loadavg(monkeypatch, tmp_path, runnable=2)  # one other runnable thread on 2 cores
    assert threads.oversubscription(1) is None
    warning = threads.oversubscription(2)
    assert warning is not None and "--threads 1" in warning and "1 runnable" in warning
    fake_loadavg(monkeypatch, tmp_path, runnable=1)
    assert threads.oversubscription(2) is None
    fake_loadavg(monkeypatch, tmp_path, runnable=5)
    assert threads.oversubscription(1) is None  # one thread shares its core; nothing better to suggest


def test_a_busy_process_is_counted():
    # Sampled once the child is spinning: while Python starts it may wait on disk, which is not runnable.
    busy = subprocess.Popen([sys.executable, "-c", "print('spinning', flush=True)\nwhile True: pass"], stdout=subprocess.PIPE, text=True)
    try:
        assert busy.stdout.readline() == "spinning\n"
        assert threads.other_runnable() >= 1
    finally:
        busy.kill()
        busy.wait()


def test_torch_threads_sets_and_restores():
    torch.set_num_threads(2)
    before = torch.get_num_threads()
    with threads.torch_threads(1) as inside:
        assert inside == 1 == torch.get_num_threads()
    assert torch.get_num_threads() == before
    with threads.torch_threads(None) as inside:
        assert inside == before

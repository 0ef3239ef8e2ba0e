"""An exclusive lock on something one process writes at a time (a run directory, a dataset being generated).

Without torch or numpy, so that it loads in a moment.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import signal
import socket
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any, Callable, Iterator

from geo_common.atomic import ensure_folder, pid_alive, remove_empty, write_error
from geo_common.errors import UserError


class ProcessLock:
    """A lock file, flock(2)-ed while one process writes what it guards, holding "<pid> <hostname>". The kernel
    drops the flock when its process dies however it dies, so a lock file left by a killed process is stale: the
    next process takes it over (with a warning). The file is removed on release (normal return, exception,
    SIGINT/SIGTERM). Where the filesystem has no flock, a lock file's pid is checked instead: alive on this host
    means in use.

    `guarded` names what is locked in messages; `in_use` is the advice after "GUARDED is in use by pid N on HOST".
    """

    def __init__(self, path: Path, guarded: Path | str, in_use: str, writable: str = ""):
        self.path = Path(path)
        self.guarded, self.advice, self.writable = guarded, in_use, writable
        self._fd: int | None = None
        self._sigterm: Callable[[int, FrameType | None], Any] | int | None = None  # the handler replaced, until release

    def __enter__(self) -> "ProcessLock":
        if self._fd is None:  # taken already (RunDir.lock())
            self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        me = f"{os.getpid()} {socket.gethostname()}"
        for _ in range(20):  # retried only while the file is swapped under us (its owner removing it)
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:  # a read-only folder, no permission, a parent that is a file
                raise write_error(self.path, exc, self.writable) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                flocked = True
            except OSError as exc:
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    owner = _owner(fd)
                    os.close(fd)
                    raise self._in_use(owner) from None
                flocked = False  # no flock on this filesystem (e.g. some network mounts): the pid decides
            if not _same_file(fd, self.path):  # its owner released (removed) it between our open and flock
                os.close(fd)
                continue
            previous = _owner(fd)
            if previous and previous[:2] != (os.getpid(), socket.gethostname()):
                if not flocked and _alive_here(*previous[:2]):
                    os.close(fd)
                    raise self._in_use(previous)
                pid, host = previous[:2]
                print(f"warning: {self.path}: taking over the stale lock of pid {pid} on {host}, which no longer "
                      "runs (it was killed?)", file=sys.stderr)
            os.ftruncate(fd, 0)
            os.pwrite(fd, (me + "\n").encode(), 0)
            self._fd = fd
            self._catch_sigterm()
            return
        raise UserError(f"{self.guarded}: could not lock {self.path}: it keeps changing; is another process starting on it?")

    def release(self) -> None:
        if self._fd is None:
            return
        self._restore_sigterm()
        try:
            if _same_file(self._fd, self.path):
                try:
                    self.path.unlink()
                except OSError:  # the folder turned read-only under us: the flock still goes with the fd
                    pass  # before the flock goes: a waiting process then finds the file gone and retries
        finally:
            os.close(self._fd)
            self._fd = None

    def _in_use(self, owner: tuple | None) -> UserError:
        who = f"pid {owner[0]} on {owner[1]}" if owner else "another process"
        return UserError(f"{self.guarded} is in use by {who}; {self.advice} (lock: {self.path})")

    def _catch_sigterm(self) -> None:
        """SIGTERM's default ends the process without unwinding; as SystemExit the lock is released
        (the training loop's and the generator's own handler, geo_common.signals.StopSignals, checkpoints first and
        restores this one)."""
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            self._sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)

    def _restore_sigterm(self) -> None:
        if self._sigterm is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._sigterm)
        self._sigterm = None


@contextlib.contextmanager
def output_lock(target: str | os.PathLike, advice: str) -> Iterator[None]:
    """Held while one process writes `target` (.<name>.lock beside it): a second writer of the same output is one
    error, where both would work for minutes and the last rename would win, the first's summary stale. The folder the
    lock needs is made, and removed again where the write put nothing in it."""
    target = Path(target)
    made = ensure_folder(target.parent, target)
    try:
        with ProcessLock(target.parent / f".{target.name}.lock", target, advice, "its folder must be writable"):
            yield
    finally:
        remove_empty(made)


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def _owner(fd: int) -> tuple[int, str] | None:
    """(pid, host) a lock file holds, None if it holds none (yet)."""
    try:
        text = os.pread(fd, 4096, 0).decode(errors="replace")
    except OSError:
        return None
    match = re.match(r"\s*(\d+)\s+(\S+)", text)
    return (int(match.group(1)), match.group(2)) if match else None


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def _alive_here(pid: int, host: str) -> bool:
    """Whether pid runs on this host; a lock of another host counts as alive (it cannot be checked from here)."""
    return host != socket.gethostname() or pid_alive(pid)

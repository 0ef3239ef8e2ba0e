"""An exclusive lock on a run directory while one process writes it (DIR/.lock).

Kept apart from trainer.run (which needs torch) so that it loads in a moment.
"""
from __future__ import annotations

import os
from pathlib import Path

from geo_common.lock import ProcessLock


def run_files(directory: str | os.PathLike) -> list[Path]:
    """The files a run directory is made of (what --resume, geo-export and geo-plot read): never an output."""
    directory = Path(directory)
    checkpoints = directory / "checkpoints"
    return [directory / name for name in ("config.json", "metrics.csv", "summary.json", RunLock.NAME)] + [
        checkpoints / "latest.pt", *(checkpoints.glob("*") if checkpoints.is_dir() else [])]


class RunLock(ProcessLock):
    """A run directory's lock, DIR/.lock (geo_common.lock.ProcessLock), while one process writes the run."""

    NAME = ".lock"

    def __init__(self, directory: Path, remove_if_unused: bool = False):
        self.directory = Path(directory)
        super().__init__(self.directory / self.NAME, self.directory,
                         "wait for that run to end (or stop it): a run directory is written by one process at a time",
                         "a run directory must be writable")
        self.remove_if_unused = remove_if_unused  # a new run's folder: removed again if the run wrote nothing

    def release(self) -> None:
        held = self._fd is not None
        super().release()
        if held and self.remove_if_unused:
            try:
                self.directory.rmdir()  # only if empty: the run failed before writing anything
            except OSError:
                pass

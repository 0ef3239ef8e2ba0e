"""Where a run's metrics go besides metrics.csv (always written): TensorBoard, one event folder per seed."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geo_common.errors import UserError

LOGGERS = ("csv", "tensorboard")


def check_loggers(logger) -> tuple[str, ...]:
    """("csv", ...): csv always first; tensorboard only when torch.utils.tensorboard imports."""
    names = [logger] if isinstance(logger, str) else list(logger)
    names = [n.strip() for name in names for n in name.split(",") if n.strip()]
    if bad := [n for n in names if n not in LOGGERS]:
        raise UserError(f"--logger {','.join(names)}: unknown {', '.join(bad)} (expected a comma-separated list of {', '.join(LOGGERS)})")
    loggers = tuple(dict.fromkeys(["csv", *names]))
    if "tensorboard" in loggers:
        tensorboard_writer()
    return loggers


def tensorboard_writer():
    """torch.utils.tensorboard.SummaryWriter, or the one-line error saying what to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError("--logger tensorboard needs the tensorboard package: pip install tensorboard, or the extra from a checkout or wheel: pip install '.[tensorboard]' (geo-pessimism is not on PyPI)") from None
    return SummaryWriter


class TensorBoard:
    """One event folder per seed, DIR/tensorboard/seed_<s>/, tags `<phase>/<metric>`: TensorBoard overlays the
    seeds of a run. A resume purges events after the checkpoint it starts from, as metrics.csv drops its rows."""

    def __init__(self, folder: Path, seeds: list[int], purge_step: int | None):
        writer = tensorboard_writer()
        self.seeds = seeds
        self.writers = [writer(log_dir=str(folder / f"seed_{s}"), purge_step=purge_step, flush_secs=10) for s in seeds]

    def log(self, step: int, phase: str, values: dict) -> None:
        for name, per_seed in values.items():
            for w, value in zip(self.writers, np.asarray(per_seed, dtype=np.float64).reshape(-1)):
                w.add_scalar(f"{phase}/{name}", float(value), step)
        if phase == "eval":
            for w in self.writers:
                w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()

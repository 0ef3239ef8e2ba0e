"""Where a run's metrics go besides metrics.csv (always written): TensorBoard, one event folder per seed, and
Weights & Biases, one W&B run per seed grouped by the run directory. Both get the run's hyperparameters too."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from geo_common.errors import UserError

LOGGERS = ("csv", "tensorboard", "wandb")
WANDB_PROJECT = "geo-pessimism"  # unless $WANDB_PROJECT names another


def check_loggers(logger) -> tuple[str, ...]:
    """("csv", ...): csv always first; tensorboard and wandb only when their packages import."""
    names = [logger] if isinstance(logger, str) else list(logger)
    names = [n.strip() for name in names for n in name.split(",") if n.strip()]
    if bad := [n for n in names if n not in LOGGERS]:
        raise UserError(f"--logger {','.join(names)}: unknown {', '.join(bad)} (expected a comma-separated list of {', '.join(LOGGERS)})")
    loggers = tuple(dict.fromkeys(["csv", *names]))
    if "tensorboard" in loggers:
        tensorboard_writer()
    if "wandb" in loggers:
        wandb_module()
    return loggers


def _missing(logger: str, package: str) -> UserError:
    return UserError(f"--logger {logger} needs the {package} package: pip install {package}, or the extra from a checkout "
                     f"or wheel: pip install '.[{logger}]' (geo-pessimism is not on PyPI)")


def tensorboard_writer():
    """torch.utils.tensorboard.SummaryWriter, or the one-line error saying what to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise _missing("tensorboard", "tensorboard") from None
    return SummaryWriter


def wandb_module():
    """The wandb package, or the one-line error saying what to install."""
    try:
        import wandb
    except ImportError:
        raise _missing("wandb", "wandb") from None
    return wandb


def hyperparameters(config: dict) -> dict[str, bool | int | float | str]:
    """config.json's train options, settings and hyperparameters as one flat dict ("hyperparameters.beta": 3.0),
    what TensorBoard's HParams and a W&B run's config take: numbers, strings and booleans as they are, anything
    else (None, a tuple of layer widths) as its text."""
    flat: dict[str, bool | int | float | str] = {}
    for section in ("train", "settings", "hyperparameters"):
        for key, value in (config.get(section) or {}).items():
            flat[f"{section}.{key}"] = value if isinstance(value, (bool, int, float, str)) else str(value)
    flat["dataset.name"] = str((config.get("dataset") or {}).get("name"))
    return flat


def open_loggers(names: Iterable[str], run_dir: Path, seeds: list[int], resumed_at: int | None, config: dict,
                 metrics: Iterable[str]) -> list[Any]:
    """The loggers named besides csv, each with log(step, phase, values) and close(). `resumed_at`: the checkpoint
    step a resume starts from (None for a new run); `metrics`: the eval metrics, as "eval/<name>" tags."""
    opened: list[Any] = []
    if "tensorboard" in names:
        opened.append(TensorBoard(run_dir / "tensorboard", seeds, None if resumed_at is None else resumed_at + 1,
                                  hyperparameters(config), [f"eval/{m}" for m in metrics]))
    if "wandb" in names:
        opened.append(WandB(run_dir, seeds, hyperparameters(config)))
    return opened


def _per_seed(values: dict, seeds: list[int]):
    """(seed index, {name: float}) for each seed of `values` ({name: per-seed values [S]})."""
    columns = {name: np.asarray(v, dtype=np.float64).reshape(-1) for name, v in values.items()}
    for i in range(len(seeds)):
        yield i, {name: float(column[i]) for name, column in columns.items()}


class TensorBoard:
    """One event folder per seed, DIR/tensorboard/seed_<s>/, tags `<phase>/<metric>`: TensorBoard overlays the
    seeds of a run, and its HParams tab lists each seed's hyperparameters. A resume purges events after the
    checkpoint it starts from, as metrics.csv drops its rows."""

    def __init__(self, folder: Path, seeds: list[int], purge_step: int | None, hparams: dict | None = None,
                 metrics: list[str] | None = None):
        writer = tensorboard_writer()
        self.seeds = seeds
        self.writers = [writer(log_dir=str(folder / f"seed_{s}"), purge_step=purge_step, flush_secs=10) for s in seeds]
        if hparams is not None:
            from torch.utils.tensorboard.summary import hparams as hparams_summaries

            # Into each seed's own folder (add_hparams would open a sub-run): the HParams plugin's three summaries;
            # the metrics are the tags logged anyway (their values here are unused).
            for w, seed in zip(self.writers, seeds):
                for summary in hparams_summaries({**hparams, "seed": seed}, {m: 0.0 for m in metrics or ()}):
                    w.file_writer.add_summary(summary)

    def log(self, step: int, phase: str, values: dict) -> None:
        for i, row in _per_seed(values, self.seeds):
            for name, value in row.items():
                self.writers[i].add_scalar(f"{phase}/{name}", value, step)
        if phase == "eval":
            for w in self.writers:
                w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


class WandB:
    """One W&B run per seed (name `seed_<s>`, group: the run directory's name, config: the hyperparameters and
    `seed`), in $WANDB_PROJECT or geo-pessimism; files under DIR/wandb/. Its id is derived from the run directory
    and the seed, so a resume continues the same W&B run. WANDB_MODE=offline logs without a network."""

    def __init__(self, run_dir: Path, seeds: list[int], hparams: dict):
        wandb = wandb_module()
        self.seeds = seeds
        path = Path(run_dir).resolve()
        key = hashlib.sha256(str(path).encode()).hexdigest()[:12]
        self.runs = [wandb.init(project=os.environ.get("WANDB_PROJECT") or WANDB_PROJECT, group=path.name,
                                name=f"seed_{s}", id=f"{key}-seed{s}", resume="allow", dir=str(path),
                                config={**hparams, "seed": s}, reinit="create_new")
                     for s in seeds]  # fmt: skip

    def log(self, step: int, phase: str, values: dict) -> None:
        for i, row in _per_seed(values, self.seeds):
            self.runs[i].log({f"{phase}/{name}": value for name, value in row.items()}, step=step)

    def close(self) -> None:
        for run in self.runs:
            run.finish()

"""How long the plan takes: seconds per unit of work, measured on this machine where known.

Until this machine has measured itself (artifacts/reproduce/speed.json, refreshed by every finished
stage), the nominal speeds of geo_reproduce/speeds.json stand.
"""
from __future__ import annotations

import json
import math
import os
import platform
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from geo_common import cpu
from geo_common.atomic import write_text_atomic
from geo_common.errors import UserError
from geo_common.jsonfile import read_json
from geo_data.generate import D4RL_SIZES
from geo_reproduce.plan import DataJob, TrainJob
from trainer.run import RunDir, cpu_history

NOMINAL = json.loads(resources.files("geo_reproduce").joinpath("speeds.json").read_text())
SEPSIS_ROWS = 17_083 * 13  # icu-sepsis-v2: patients × steps each


def machine() -> str:
    import torch

    # The CPU's model and units, not just the host name: machines named alike here are of different CPU kinds.
    device = f"CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else f"{cpu.describe()} × {os.cpu_count()} cores"
    return f"{platform.node()} ({device}, {torch.get_num_threads()} torch threads, torch {torch.__version__})"


def same_machine(a: str, b: str) -> bool:
    """Whether two `machine()` strings name one machine. The thread count is left out: it is the reproduce
    process's, which differs with --threads, while each training run sets its own (one under --jobs)."""
    without_threads = lambda m: re.sub(r", \d+ torch threads", "", m)  # noqa: E731
    return without_threads(a) == without_threads(b)


def _train_speeds(by_name: dict[str, float]) -> dict[tuple[str, str], float]:
    """{"mujoco/iql": x} → {("mujoco", "iql"): x}."""
    return {(domain, algo): v for k, v in by_name.items() for domain, algo in [k.split("/", 1)]}


def _speed(value: Any) -> Any:
    """A recorded speed as it must be: a finite number > 0, or a dict of them (per domain); else ValueError."""
    if isinstance(value, dict):
        return {str(k): _speed(v) for k, v in value.items()}
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"a speed must be a number > 0, got {value!r}")
    return float(value)


@dataclass
class Rates:
    """Seconds per unit of work: measured on this machine where known, else NOMINAL."""

    train_steps_per_s: dict[tuple[str, str], float] = field(default_factory=lambda: _train_speeds(NOMINAL["train_steps_per_s"]))
    eval_s_per_episode: dict[str, float] = field(default_factory=lambda: dict(NOMINAL["eval_s_per_episode"]))
    sac_steps_per_s: float = NOMINAL["sac_steps_per_s"]
    build_s_per_row: float = NOMINAL["build_s_per_row"]
    source: str = NOMINAL["source"]

    def save(self, path: Path) -> None:
        """What this machine measured, and only that: a nominal speed frozen into the cache would outlive every
        better nominal one (a measured speed equal to the nominal one is lost, and nothing with it)."""
        nominal = Rates()
        measured: dict[str, Any] = {
            "train_steps_per_s": {f"{d}/{a}": v for (d, a), v in self.train_steps_per_s.items() if v != nominal.train_steps_per_s.get((d, a))},
            "eval_s_per_episode": {d: v for d, v in self.eval_s_per_episode.items() if v != nominal.eval_s_per_episode.get(d)},
            **{key: getattr(self, key) for key in ("sac_steps_per_s", "build_s_per_row") if getattr(self, key) != getattr(nominal, key)}}
        write_text_atomic(path, json.dumps({"machine": machine(), "source": self.source, "measured": measured}, indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> Rates:
        """This machine's measured speeds from `path` over the nominal ones. A file of another machine, or of the
        older format that cached nominal speeds beside measured ones without telling them apart, counts for nothing."""
        damaged = "measured speeds are a cache: delete the file to start again from the nominal speeds"
        data = read_json(path, "speeds file", damaged)
        if data is None or not same_machine(str(data.get("machine", "")), machine()) or "measured" not in data:
            return cls()
        try:
            measured = data["measured"]
            rates = cls(source=str(data["source"]))
            rates.train_steps_per_s.update({key: _speed(v) for key, v in _train_speeds(measured.get("train_steps_per_s", {})).items()})
            rates.eval_s_per_episode.update(_speed(measured.get("eval_s_per_episode", {})))
            for key in ("sac_steps_per_s", "build_s_per_row"):
                if key in measured:
                    setattr(rates, key, _speed(measured[key]))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise UserError(f"{path}: not a readable speeds file ({type(exc).__name__}: {exc}); {damaged}") from None
        return rates

    def learn_from_run(self, job: TrainJob, run: RunDir) -> None:
        """A finished fp32 run's speed on this machine replaces the estimate for its (domain, algorithm): the rates are
        fp32's (a bf16 run's would misprice every fp32 plan; a bf16 plan is estimated at fp32's, an upper bound)."""
        if job.budget.get("precision", "fp32") != "fp32":
            return
        summary = run.read_summary()
        sps, wall, steps = summary.get("steps_per_s"), summary.get("wall_time_s"), summary.get("steps_done", 0)
        if not sps or not wall or not steps:
            return
        self.train_steps_per_s[(job.data.domain, job.algo)] = window_rate(run) or sps
        episodes = n_evals(job) * (job.budget["eval_episodes"] or 1)
        self.eval_s_per_episode[job.data.domain] = max(0.0, wall - steps / sps) / episodes  # whole-run times, both
        self.source = "measured on this machine"


def window_rate(run: RunDir) -> float | None:
    """The median steps/s of the windows a run logged since it last changed CPU: this machine's rate. The summary's
    is the whole run's, steps trained on other machines included, and a pause (SIGSTOP) lands in it whole, where
    here it moves one window. None where no window was logged (a run shorter than its log interval)."""
    curve = run.curve("steps_per_s", "train")
    if curve is None:
        return None
    since = cpu_history(run.recorded_config())[-1][0]
    rates = curve.values[curve.steps > since, 0]  # every seed logs the one rate of their shared steps
    rates = rates[np.isfinite(rates) & (rates > 0)]
    return float(np.median(rates)) if rates.size else None


def n_evals(job: TrainJob) -> int:
    steps, every = job.budget["steps"], job.budget["eval_every"]
    return steps // every + (steps % every != 0)


def train_seconds(job: TrainJob, rates: Rates) -> float:
    train = job.budget["steps"] / rates.train_steps_per_s[(job.data.domain, job.algo)]
    return train + n_evals(job) * (job.budget["eval_episodes"] or 1) * rates.eval_s_per_episode[job.data.domain]


def generation_steps(data: DataJob) -> int:
    """Env steps of the regeneration: its cap, else what a full one records before reaching "medium"."""
    return data.cap or D4RL_SIZES[data.family]


def generation_seconds(data: DataJob, rates: Rates) -> float:
    """The steps still to go (a checkpoint's are done) at the measured SAC rate."""
    return (generation_steps(data) - data.generated_steps()) / rates.sac_steps_per_s if data.needs_generation else 0.0


def build_seconds(data: DataJob, rates: Rates) -> float:
    rows = data.cap or (SEPSIS_ROWS if data.kind == "sepsis" else D4RL_SIZES[data.family])
    return rows * rates.build_s_per_row


def wall_estimate(prep: list, training: list, jobs: int) -> float:
    """Seconds for the plan: preparation in order, then training on `jobs` slots (no better than its longest run)."""
    runs = [s.estimate() for s in training]
    return sum(s.estimate() for s in prep) + max(max(runs, default=0.0), sum(runs) / jobs)


def hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}h{rest // 60:02d}m" if h else f"{rest // 60}m{rest % 60:02d}s"

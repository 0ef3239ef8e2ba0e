"""Reading run directories for the report: a run's summary, config, reproduce's stamp, and how to name it.

Reads only what the run-directory contract of ARCHITECTURE.md promises (config.json, metrics.csv,
summary.json, plus reproduce's stamp `reproduce.json` when present), so any runs that keep the
contract can be reported.
"""
from __future__ import annotations

import functools
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from geo_common.jsonfile import read_json
from geo_reproduce import provenance
from trainer.run import REPRODUCE_RECORD, RunDir, cpu_history, history

MUJOCO_TASKS = ("halfcheetah-medium-replay", "hopper-medium-replay", "walker2d-medium-replay")
SEPSIS_TASK = "icu-sepsis"


@dataclass
class Run:
    """One run directory: a (dataset, algorithm) trained over several batched seeds."""

    path: Path
    summary: dict[str, Any]
    config: dict[str, Any]
    stamp: dict[str, Any]  # reproduce.json: profile, budget, dataset provenance, command

    @property
    def algo(self) -> str:
        return str(self.summary.get("algo") or self.config.get("train", {}).get("algo"))

    @property
    def dataset(self) -> str:
        return str(self.summary.get("dataset") or self.config.get("train", {}).get("dataset"))

    @property
    def task(self) -> str:
        return task_of(self.dataset)

    @property
    def finished(self) -> bool:
        return bool(self.summary.get("finished", False))

    @property
    def steps_done(self) -> int:
        """The steps trained so far (summary.json's steps_done, else its step budget)."""
        return int(self.summary.get("steps_done", self.summary.get("steps", 0)) or 0)

    @property
    def shuffle_penalty_seed(self) -> int | None:
        """The seed of the permutation a shuffle control trained its P under (trainer.algos.geo_iql); None: P as built."""
        seed = self.config.get("settings", {}).get("shuffle_penalty_seed")
        return None if seed is None else int(seed)

    @property
    def seeds(self) -> list[int]:
        return list(self.summary.get("seeds") or [])

    @property
    def precision(self) -> str:
        """What the networks computed in (RunDir.precision: its last change, else config.json's), not what was asked."""
        return RunDir.precision(self.config)

    @functools.cached_property
    def last_evaluated(self) -> int | None:
        """The step of its last score evaluation (None: none), read once: every budget line of a report names it."""
        curve = self.curve("score")
        return None if curve is None else int(curve[0][-1])

    @property
    def lambda_base(self) -> float | None:
        """The λ_base the penalty trained at (config.json's table.lambda_base_used); None for a run that trained on no
        penalty, a table beside it or not (runs from before recorded the table's λ_base for an IQL run too)."""
        table = self.config.get("table") or {}
        return None if table.get("penalty_used") is False else table.get("lambda_base_used")

    def stat(self, name: str) -> Stat | None:
        entry = self.summary.get("metrics", {}).get(name)
        if entry is None:
            return None
        return Stat(_float(entry["mean"]), _float(entry["std"]), [_float(v) for v in entry["per_seed"]])

    def curve(self, metric: str, phase: str | None = "eval") -> tuple[np.ndarray, np.ndarray] | None:
        """(steps [T], values [T, seeds]) of one metric from metrics.csv; None if never logged."""
        found = RunDir(self.path).curve(metric, phase, self.seeds)
        return None if found is None else (found.steps, found.values)


@dataclass
class Stat:
    mean: float
    std: float
    per_seed: list[float] = field(default_factory=list)

    def scaled(self, factor: float) -> Stat:
        return Stat(self.mean * factor, self.std * factor, [v * factor for v in self.per_seed])


def _float(value: float | None) -> float:
    """summary.json writes a non-finite value as null."""
    return float("nan") if value is None else float(value)


def task_of(dataset: str) -> str:
    """'hopper-medium-replay' for 'hopper-medium-replay-v2', '...-gen', '...-d4rlsize-gen', '...-gen-cap20000', a file path."""
    name = Path(dataset).name
    name = re.sub(r"\.(hdf5|h5|npz)$", "", name)
    return re.sub(r"-(v\d+|(d4rlsize-)?gen)(-.*)?$", "", name)


def load_run(path: Path) -> Run:
    run, stamp = RunDir(path), Path(path) / REPRODUCE_RECORD  # reproduce's own file beside the trainer's
    return Run(path, run.read_summary(), run.recorded_config(), read_json(stamp, "reproduce record", missing={}))


def profile_of(run: Run) -> str | None:
    """The reproduce profile that planned the run (its stamp's budget), None for a run trained by hand."""
    return run.stamp.get("budget", {}).get("profile")


def find_runs(roots: Iterable[Path], profile: str | None = None) -> list[Run]:
    """Every run under the roots (a run directory or a folder of them), only `profile`'s if given; the newest per
    (task, algo) wins, and each run it sets aside is said (artifacts/reproduce holds every profile's runs: a
    λ_base sensitivity run would otherwise stand in for the profile's Geo-IQL unannounced)."""
    runs: dict[tuple[str, str], Run] = {}
    found = []
    for root in roots:
        root = Path(root)
        found += [root] if (root / "summary.json").is_file() else sorted(p.parent for p in root.rglob("summary.json"))
    for path in sorted(found, key=lambda p: (p / "summary.json").stat().st_mtime):
        run = load_run(path)
        if profile is not None and profile_of(run) != profile:
            continue
        if (older := runs.get((run.task, run.algo))) is not None:
            warnings.warn(f"two {run.algo} runs on {run.task}: {older.path} (profile {profile_of(older)}) set aside for "
                          f"the newer {run.path} (profile {profile_of(run)}); --profile picks one profile's runs",
                          stacklevel=2)
        runs[(run.task, run.algo)] = run
    return list(runs.values())


def final_scores(run: Run | None, metric: str = "score") -> np.ndarray | None:
    """The run's final `metric` per seed, or None where it has none."""
    stat = run.stat(metric) if run else None
    return None if stat is None or not stat.per_seed else np.asarray(stat.per_seed, dtype=np.float64)


def provenance_of(run: Run) -> dict[str, Any]:
    """The run's provenance record: reproduce's stamp, else (older stamps) its words, else guessed from the dataset's name."""
    if run.stamp.get("provenance"):
        return run.stamp["provenance"]
    if run.stamp.get("dataset_source"):
        return provenance.from_words(run.stamp["dataset_source"], Path(run.dataset).name)
    return guessed_provenance(run.dataset)


def guessed_provenance(name: str, capped_steps: int | None = None) -> dict[str, Any]:
    """A provenance record from a dataset's name alone, for runs that reproduce did not stamp."""
    base = Path(name).name
    if "-gen" in base:
        return provenance.record("capped-regeneration" if capped_steps else "regeneration", base, cap=capped_steps)
    if task_of(base) == SEPSIS_TASK:
        return provenance.record("sepsis", base)
    if re.search(r"-v\d+$", base) and task_of(base) in MUJOCO_TASKS:
        return provenance.record("d4rl", base)
    return provenance.record("other", base)


def dataset_source(run: Run) -> str:
    """Where the data came from, in words; a local regeneration is never passed off as D4RL's file, nor a penalised
    copy (geo-data export: rewards r − P) as the dataset it was made from."""
    if copied := penalised_copy(run):
        return copied
    if not run.stamp.get("provenance") and run.stamp.get("dataset_source"):  # stamped before records: its own words
        return str(run.stamp["dataset_source"])
    return provenance.describe(provenance_of(run))


def penalised_copy(run: Run) -> str:
    """'' unless the run trained on a penalised copy (config.json's dataset.penalised_copy): then what it is."""
    copied = (run.config.get("dataset") or {}).get("penalised_copy")
    if not isinstance(copied, dict):
        return ""
    return (f"{display_name(run.dataset)}: a penalised copy (geo-data export, rewards r − P at λ_base "
            f"{copied.get('lambda_base')}) of {copied.get('dataset')}, not that dataset")


def describe_dataset(name: str, capped_steps: int | None = None) -> str:
    return provenance.describe(guessed_provenance(name, capped_steps))


def display_name(dataset: str) -> str:
    """A registry name as it is; a file by its folder and name (a capped regeneration's folder says so)."""
    path = Path(str(dataset))
    return str(dataset) if len(path.parts) == 1 else f"{path.parent.name}/{path.name}"


def labelled(dataset: str) -> str:
    """display_name, plus the warning every output gives a local regeneration."""
    return display_name(dataset) + (" (local regeneration, not D4RL)" if "-gen" in Path(str(dataset)).name else "")


def dataset_short(run: Run) -> str:
    """The dataset's name with its kind, for table cells and figure titles."""
    short = provenance.short(provenance_of(run), Path(run.dataset).name)
    return f"{short} (penalised copy, r − P)" if penalised_copy(run) else short


def budget_of(run: Run) -> str:
    """The budget a run trained on, in one short phrase (stamped beside every number)."""
    budget = run.stamp.get("budget", {})
    steps = budget.get("steps", run.summary.get("steps"))
    done = run.summary.get("steps_done", steps)
    seeds = len(run.seeds) or len(budget.get("seeds", []))
    text = f"{int(done):,}" + (f"/{int(steps):,}" if steps is not None and done != steps else "") + f" steps × {seeds} seeds"
    if budget.get("eval_episodes"):
        text += f", {budget['eval_episodes']} eval ep"
    if run.precision != "fp32":  # computed, else asked
        text += f", {run.precision}"
    if profile := profile_of(run):
        text = f"{profile}: {text}"
    if not run.finished:  # its numbers are its last evaluation's, which may lie before the steps trained
        at = run.last_evaluated
        text += f" (unfinished, last evaluated at step {at:,})" if at is not None else " (unfinished)"
    return text


def cpus_of(run: Run) -> list[str]:
    """The CPUs a run computed on, in order (trainer.run.cpu_history: its start's, then each resume's change)."""
    return [cpu for _, cpu in cpu_history(run.config)]


def machine_of(run: Run) -> str:
    """Machine, device and thread count a run's speed was measured on. The thread count is the run's own (config.json's
    torch_threads, and each resume's change of it: "1 → 2"): reproduce.json's stamp names the orchestrating process's,
    which may be another (2 for 1)."""
    stamp = str(run.stamp.get("machine") or run.summary.get("device", ""))
    counts = [n for _, n in history(run.config, "threads") if n is not None]
    counts = [n for i, n in enumerate(counts) if i == 0 or n != counts[i - 1]]  # a resume at the same count is no change
    return stamp if not counts else re.sub(r"\d+ torch threads", f"{' → '.join(map(str, counts))} torch threads", stamp)

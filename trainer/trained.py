"""A run's trained algorithm: rebuilt by trainer.algos.build_algorithm from config.json, its weights from the
latest checkpoint, with the run's state normalisation; what trainer/policy.py acts with."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from geo_common.errors import UserError
from trainer.algos import Dims, algorithm_class, build_algorithm
from trainer.algos.common import state_mismatch
from trainer.config import from_dict
from trainer.run import RunDir
from trainer.settings import Settings, check_hyperparameters


@dataclass
class Trained:
    """A run's algorithm as its latest checkpoint left it, with what acting on raw observations needs."""

    algo: Any
    seeds: list[int]
    action_kind: str
    precision: str
    step: int  # the checkpoint's
    obs_mean: np.ndarray  # the run's state normalisation: (s − μ)/σ, σ + 1e-3 included
    obs_std: np.ndarray


def load_trained(run: RunDir, device: torch.device) -> Trained:
    """The algorithm rebuilt from config.json (algo, hyperparameters, seeds, dims) and the latest checkpoint,
    in the run's own precision (its evaluation acted in it), with the run's state normalisation."""
    config = run.read_config()
    train, dataset = config["train"], config.get("dataset") or {}
    seeds = [int(s) for s in train["seeds"]]
    dims = Dims(dataset["action_kind"], int(dataset["obs_dim"]), int(dataset["action_dim"]))
    hyperparameters = from_dict(algorithm_class(dims.action_kind, train["algo"]).Config, config["hyperparameters"],
                                f"{run.config_path} hyperparameters")
    check_hyperparameters(hyperparameters, {}, str(run.config_path))
    precision = run.precision(config)
    algo = build_algorithm(train["algo"], hyperparameters, dims, seeds, device, precision, int(train["steps"]))
    path, state = run.load_latest(device)  # a non-finite one refused: its actions would be NaN
    settings = Settings.from_record(config["settings"], f"{run.config_path} settings")
    load_checked(algo, state, path, run.config_path, trained_under(train["algo"], seeds, hyperparameters, settings,
                                                                   dataset.get("fingerprint"), (config.get("table") or {}).get("sha256")))
    mean, std = _state_normalisation(run, config)
    return Trained(algo, seeds, dims.action_kind, precision, int(state["step"]), mean, std)


def trained_under(algo: str, seeds: Sequence[int], hyperparameters: Any, settings: Settings,
                  dataset_fingerprint: str | None, table_sha256: str | None) -> dict:
    """What a checkpoint records it was trained under (its "trained_under"), as config.json holds it: the data too,
    so another run's checkpoint of the same settings (another dataset, another table) is never taken for this one's."""
    data = {key: value for key, value in (("dataset_fingerprint", dataset_fingerprint), ("table_sha256", table_sha256))
            if value is not None}  # a config.json from before it recorded one: not compared (keys one side lacks)
    return json.loads(json.dumps({"algo": algo, "seeds": [int(s) for s in seeds], "hyperparameters": dataclasses.asdict(hyperparameters),
                                  "settings": settings.to_dict(), **data}))


def load_checked(algo: Any, state: dict, path: Path, config_path: Path, under: dict) -> None:
    """Checkpoint `state` (read from `path`) loaded into `algo`, the algorithm its config.json builds, once it is
    checked to fit: what it records it was trained under against `under` (config.json's now: a hand edit of a
    hyperparameter that changes no shape, a learning rate, is found too), and every tensor's shape and dtype
    (a checkpoint from before it recorded that). A mismatch is one error naming both files, never torch's."""
    if problem := _difference(state.get("trained_under"), under) or state_mismatch(algo.state_dict(), state["algo"]):
        raise UserError(f"{path} does not fit {config_path}: {problem}; was config.json edited, or is the checkpoint another run's? A run resumes and acts with "
                        "what it trained under: restore config.json (or start a new run)")
    algo.load_state_dict(state["algo"])


def _difference(recorded: Any, now: Any, where: str = "") -> str:
    """The first value a checkpoint recorded (`recorded`; None: it recorded none) that config.json holds otherwise now.
    Keys only one side has are not compared: a setting added since keeps its default, what the run did."""
    if recorded is None:
        return ""
    if isinstance(recorded, dict) and isinstance(now, dict):
        return next((d for key in recorded if key in now and (d := _difference(recorded[key], now[key], f"{where}.{key}".lstrip(".")))), "")
    return "" if recorded == now else f"{where} is {now!r} in config.json, {recorded!r} in the checkpoint"


def _state_normalisation(run: RunDir, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """μ, σ + 1e-3 from config.json; a run from before they were saved refits them on its dataset."""
    saved = config.get("state_normalisation")
    if saved:
        return np.asarray(saved["mean"], dtype=np.float32), np.asarray(saved["std"], dtype=np.float32)
    from geo_data.registry import load_dataset
    from trainer.replay import state_normalisation

    dataset = config.get("dataset") or {}
    if dataset.get("in_memory") or not dataset.get("where"):
        raise UserError(f"{run.config_path} records no state normalisation and no dataset to refit it on")
    t = load_dataset(run.dataset_where(config))
    if t.fingerprint != dataset.get("fingerprint"):
        raise UserError(f"{run.config_path} records no state normalisation, and {t.where} is no longer the dataset "
                        f"it trained on (fingerprint {t.fingerprint}, the run's {dataset.get('fingerprint')})")
    return state_normalisation(t.observations, t.training_rows())

"""A run's identity: its full configuration, location-independent, hashed into its directory's name.

The identity dict and its hashing are frozen: committed runs (docs/results/*/runs/<hash>/) are found by
the hash, so any change here would make them strangers. What was added since keeps every earlier hash: a key
appears only where its value differs from what every earlier run had (the device: only when it is not the CPU).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

from geo_reproduce.plan import DataJob, TrainJob


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


# Settings added after runs were committed, with the value every earlier run had: at that value a setting stays out
# of the hash (c·(r − P); the table's own P, unshuffled).
LATER_SETTINGS = {"scale_penalty": True, "shuffle_penalty_seed": None}


def job_identity(job: TrainJob, dataset_fingerprint: str | None, penalty_sha: str | None) -> dict[str, Any]:
    """The full configuration of a run, location-independent: the data by fingerprint, not by path."""
    cfg = dataclasses.asdict(job.train_config())
    # Where, how it is watched and what it is called do not change a run's numbers.
    for key in ("out", "resume", "progress", "device", "dataset", "penalties", "logger", "run_name"):
        cfg.pop(key)
    if not cfg["overrides"]:  # hashes from before --set existed stay valid
        cfg.pop("overrides")
    if cfg["scale_penalty"] is None:  # likewise for hashes from before scale_penalty existed
        cfg.pop("scale_penalty")
    identity = {"train": cfg, "dataset_fingerprint": dataset_fingerprint, "penalty_sha256": penalty_sha}
    identity["hyperparameters"], settings = resolved_hyperparameters(job)
    identity["settings"] = {key: value for key, value in settings.items()
                            if not (key in LATER_SETTINGS and value is LATER_SETTINGS[key])}
    if job.device_kind != "cpu":  # a GPU run is another run: never found as (or resumed from) a CPU one
        identity["device"] = job.device_kind
    return identity


def resolved_hyperparameters(job: TrainJob) -> tuple[dict, dict]:
    """The algorithm's Config after trainer/configs/<task>.toml, by the trainer's own flags → hyperparameters step."""
    from trainer.setup import resolve_hyperparameters

    kind = "discrete" if job.data.domain == "sepsis" else "continuous"
    r = resolve_hyperparameters(job.train_config(), job.algo, kind, job.data.dataset)
    return dataclasses.asdict(r.algo_cfg), r.settings.to_dict()


def job_key(identity: dict[str, Any]) -> str:
    return _sha(identity)[:16]


class Fingerprints:
    """Dataset fingerprints and penalty-column hashes, each computed once per process."""

    def __init__(self):
        self._data: dict[str, str] = {}
        self._tables: dict[Path, str] = {}
        self._copies: dict[Path, Callable[[], Path | None]] = {}  # a missing table → the committed one to be copied there

    def expect_copy(self, path: Path, source: Callable[[], Path | None]) -> None:
        """The plan's penalty stage will copy `source()` (when not None) to the missing table `path`: a dry run names
        the runs' hashes, and so their committed or parked copies, before the copy is made."""
        self._copies[path] = source

    def dataset(self, data: DataJob) -> str | None:
        if data.needs_generation:
            return None
        if data.dataset not in self._data:
            from geo_data.registry import load_dataset

            self._data[data.dataset] = load_dataset(data.dataset).fingerprint
        return self._data[data.dataset]

    def table(self, path: Path) -> str | None:
        if path not in self._tables:
            read = path if path.is_file() else (self._copies[path]() if path in self._copies else None)
            if read is None:
                return None
            from geo_data.table import read_table

            self._tables[path] = hashlib.sha256(read_table(read).penalty.tobytes()).hexdigest()
        return self._tables[path]

    def forget(self, path: Path) -> None:
        self._tables.pop(path, None)

    def key(self, job: TrainJob) -> str | None:
        """The run's hash, or None while its data or table does not exist yet."""
        fp, table = self.dataset(job.data), self.table(job.table)
        return None if fp is None or table is None else job_key(job_identity(job, fp, table))

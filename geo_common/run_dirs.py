"""What makes a folder one of geo-train's run directories, for every command that must never write inside one: a
run's files are its own, and a finished run is read-only (a .pt in its checkpoints/ would be read as a checkpoint)."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from geo_common.errors import UserError

CONFIG_KEYS = {"train": dict, "hyperparameters": dict, "settings": dict, "config_files": list}  # what a resume reads
RESUMES = "resumes"  # config.json's list of resume records (trainer/run.py)
# Sections a resume reads where a run recorded them (older runs lack some): each of its type, or the config is damaged.
RECORDED_KEYS = {"dataset": dict, "table": (dict, type(None)), "device_info": dict, "versions": dict, "precision": str,
                 "device": str, "torch_threads": int, "code": (str, type(None))}


def resumes_malformed(config: dict) -> bool:
    records = config.get(RESUMES, [])
    return not isinstance(records, list) or not all(
        isinstance(r, dict) and isinstance(r.get("step"), int) and isinstance(r.get("changed"), dict)
        and all(isinstance(v, list) and len(v) == 2 for v in r["changed"].values()) for r in records)


def malformed_sections(config: Any) -> list[str]:
    """The sections of CONFIG_KEYS that a run config lacks or holds as another type (all of them: not a dict)."""
    if not isinstance(config, dict):
        return [*CONFIG_KEYS, RESUMES]
    return [key for key, kind in CONFIG_KEYS.items() if not isinstance(config.get(key), kind)] + \
        ([RESUMES] if resumes_malformed(config) else [])


def mistyped_sections(config: dict) -> list[str]:
    """The sections of RECORDED_KEYS a run config holds as another type (a hand edit, a damaged file)."""
    return [key for key, kind in RECORDED_KEYS.items() if key in config and not isinstance(config[key], kind)]


def is_run_dir(path: Path) -> bool:
    """A run directory geo-train made: its config.json is a dict with the sections every run records (CONFIG_KEYS),
    as every version has written them. A user's folder with files of the same names is not."""
    try:
        return not malformed_sections(json.loads((Path(path) / "config.json").read_text()))
    except (OSError, ValueError):
        return False


def refuse_inside_run(path: str | os.PathLike, flag: str) -> None:
    """UserError when `path` lies inside a run directory (a folder above it holds a run's config.json), through a
    symlink too (resolved: a link to a run's checkpoints/ is that folder)."""
    path = Path(path).expanduser().resolve()
    if run := next((p for p in path.parents if is_run_dir(p)), None):
        raise UserError(f"{flag} {path} is inside the run directory {run}: a run's folder holds its own files only; "
                        "choose a path outside it")

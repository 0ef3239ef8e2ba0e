"""Dataset names → loaders. Each source module contributes its names through `datasets()`."""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from geo_data.errors import UserError
from geo_data.transitions import Transitions

# Modules that each define `datasets() -> list[DatasetInfo]`.
PROVIDERS = ("geo_data.d4rl", "geo_data.sepsis", "geo_data.generate", "geo_data.minari_store")
# File suffix → "module:function" that loads a file of that layout into Transitions.
PATH_LOADERS = {
    ".hdf5": "geo_data.d4rl:load_hdf5",
    ".h5": "geo_data.d4rl:load_hdf5",
    ".csv": "geo_data.mimic_csv:load_csv",
}


def store_dir() -> Path:
    """The local dataset store (generated and downloaded files): `$GEO_DATASETS_DIR`, else the repository's `datasets/`."""
    env = os.environ.get("GEO_DATASETS_DIR")
    return Path(env).expanduser() if env else Path(__file__).resolve().parents[1] / "datasets"


@dataclass(frozen=True)
class DatasetInfo:
    name: str
    source: str  # "D4RL" | "Minari" | "ICU-Sepsis" | "generated"
    load: Callable[[], Transitions]
    env_id: str | None = None
    description: str = ""
    locate: Callable[[], Path | None] = lambda: None  # the local file, if present
    downloadable: bool = False
    generatable: bool = False


def known() -> dict[str, DatasetInfo]:
    infos: dict[str, DatasetInfo] = {}
    for module in PROVIDERS:
        for info in importlib.import_module(module).datasets():
            infos[info.name] = info
    return infos


def _call(spec: str, *args):
    module, fn = spec.split(":")
    return getattr(importlib.import_module(module), fn)(*args)


def load_dataset(name_or_path: str | Path) -> Transitions:
    """Load a registered dataset by name, or a file by path (its layout chosen by suffix)."""
    path = Path(name_or_path).expanduser()
    if path.exists() and path.is_file():
        loader = PATH_LOADERS.get(path.suffix.lower())
        if loader is None:
            raise UserError(f"{path}: unknown dataset file type {path.suffix!r} (expected one of {', '.join(PATH_LOADERS)})")
        return _call(loader, path)
    infos = known()
    if str(name_or_path) in infos:
        return infos[str(name_or_path)].load()
    if path.suffix or "/" in str(name_or_path):
        raise UserError(f"{path}: no such file")
    raise UserError(f"unknown dataset {str(name_or_path)!r}; `geo-data list` shows the known names")

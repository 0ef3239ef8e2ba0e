"""Dataset names → loaders. Each source module contributes its names through `datasets()`."""
from __future__ import annotations

import importlib
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from geo_common.errors import UserError
from geo_data.transitions import Transitions

# Modules that each define `datasets() -> list[DatasetInfo]`.
PROVIDERS = ("geo_data.d4rl", "geo_data.sepsis", "geo_data.generate", "geo_data.minari_store")
# The tasks `geo-data generate` regenerates (medium-replay by SAC, geo_data/generate.py: its protocol, keyed by family).
TASKS = ("hopper-medium-replay", "walker2d-medium-replay", "halfcheetah-medium-replay")
# The name each `geo-data generate` rule's file registers under, never D4RL's (geo_data/generate.py: where SAC stops).
REGENERATION_RULES = {"medium": "-gen", "d4rl-size": "-d4rlsize-gen"}
# File suffix → "module:function" that loads a file of that layout into Transitions.
HDF5_SUFFIXES = (".hdf5", ".h5")  # D4RL's layout; what a file written in it must be named to load as one
PATH_LOADERS = {
    **{suffix: "geo_data.d4rl:load_hdf5" for suffix in HDF5_SUFFIXES},
    ".csv": "geo_data.mimic_csv:load_csv",
}


PROJECT = "geo-pessimism"
# The repository folder the code lives in (an editable install, or a checkout on sys.path); in a
# wheel install this is site-packages, which holds no pyproject.toml of ours.
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def _is_checkout(folder: Path) -> bool:
    """Whether `folder` holds a pyproject.toml whose project is geo-pessimism."""
    try:
        with open(folder / "pyproject.toml", "rb") as f:
            return tomllib.load(f).get("project", {}).get("name") == PROJECT
    except (OSError, tomllib.TOMLDecodeError):
        return False


def user_data_dir() -> Path:
    """The per-user data folder: `$XDG_DATA_HOME/geo-pessimism`, else `~/.local/share/geo-pessimism`
    (`%LOCALAPPDATA%\\geo-pessimism` on Windows)."""
    if os.name == "nt" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"]) / PROJECT
    xdg = os.environ.get("XDG_DATA_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".local" / "share") / PROJECT


def checkout_dir() -> Path | None:
    """The repository checkout the code runs from (an editable install or a checkout on sys.path); None in a wheel."""
    return _SOURCE_ROOT if _is_checkout(_SOURCE_ROOT) else None


def store_dir() -> Path:
    """The local dataset store (generated and downloaded files), the first of:

    `$GEO_DATASETS_DIR`; `./datasets` when the current directory is a checkout (a pyproject.toml
    naming geo-pessimism beside a datasets/ folder); the `datasets/` of the repository the code
    lives in (an editable install); else `datasets/` in the user data folder (`user_data_dir()`),
    never inside site-packages.
    """
    env = os.environ.get("GEO_DATASETS_DIR")
    if env:
        return Path(env).expanduser()
    here = Path.cwd()
    if (here / "datasets").is_dir() and _is_checkout(here):
        return (here / "datasets").resolve()
    if checkout_dir() is not None:
        return _SOURCE_ROOT / "datasets"
    return user_data_dir() / "datasets"


def regeneration_path(task: str, rule: str = "medium") -> Path:
    """Where the store keeps the regeneration of `task` (one of TASKS) under `rule`."""
    return store_dir() / f"{task}{REGENERATION_RULES[rule]}.hdf5"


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
    """Load a registered dataset by name, a file by path (its layout chosen by suffix), or a Minari dataset
    by its folder or main_data.hdf5."""
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise UserError(f"dataset {name_or_path!r}: expected a name or a path (str or Path), got {type(name_or_path).__name__}")
    path = Path(name_or_path).expanduser()
    if path.exists() and _call("geo_data.minari_store:dataset_folder", path) is not None:
        return _call("geo_data.minari_store:load_folder", path)
    if path.exists() and path.is_file():
        loader = PATH_LOADERS.get(path.suffix.lower())
        if loader is None:
            raise UserError(f"{path}: unknown dataset file type {path.suffix!r} (expected one of {', '.join(PATH_LOADERS)})")
        return _call(loader, path)
    infos = known()
    if str(name_or_path) in infos:
        return infos[str(name_or_path)].load()
    if path.is_dir():
        raise UserError(f"{path}: a folder that is not a Minari dataset (no data/main_data.hdf5 with metadata.json)")
    if "/" in str(name_or_path) and not path.suffix:  # Minari's ids: namespace/name-vN
        raise _call("geo_data.minari_store:not_found", str(name_or_path))
    if path.suffix or "/" in str(name_or_path):
        raise UserError(f"{path}: no such file")
    raise UserError(f"unknown dataset {str(name_or_path)!r}; `geo-data list` shows the known names")

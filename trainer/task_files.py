"""Where the task files are read from: per-task hyperparameters (`<task>.toml`, `default.toml`) and
the paper's published numbers (`paper_results.toml`).

Lookup order for the folder, `configs_dir()`:

1. `$GEO_CONFIGS_DIR`, when set (it must be a folder);
2. `./configs` in the current directory, when it holds `default.toml` (a copy of the task files to
   edit); an unrelated `configs/` folder elsewhere is not taken for ours;
3. the copy shipped with the code, `trainer/configs/`: package data of `trainer`, found with
   importlib.resources, so a checkout, an editable install and a wheel read it alike.
"""
from __future__ import annotations

import atexit
import contextlib
import os
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

from geo_common.errors import UserError

ENV = "GEO_CONFIGS_DIR"
PACKAGE, FOLDER = "trainer", "configs"  # the shipped copy: trainer/configs/, package data of `trainer`
DEFAULT = "default.toml"  # every copy of the task files has it
PAPER_RESULTS = "paper_results.toml"

_extracted = contextlib.ExitStack()  # packaged files copied out to real paths (zip installs only)
atexit.register(_extracted.close)


def _shipped() -> Traversable:
    return resources.files(PACKAGE).joinpath(FOLDER)


def packaged_configs() -> Traversable:
    """The task files installed with the package."""
    folder = _shipped()
    if folder.joinpath(DEFAULT).is_file():
        return folder
    raise UserError(
        f"geo-pessimism's task files ({PACKAGE}/{FOLDER}/*.toml) are not installed: reinstall the package "
        f"(pip install .), or set ${ENV} to a folder of task files"
    )


def configs_dir() -> Path | Traversable:
    """The folder the task files are read from: $GEO_CONFIGS_DIR, else a copy in ./configs, else the shipped one."""
    env = os.environ.get(ENV)
    if env:
        path = Path(env).expanduser().resolve()
        if not path.is_dir():
            raise UserError(f"${ENV}={env}: no such folder")
        return path
    here = Path.cwd() / "configs"
    if (here / DEFAULT).is_file():
        return here.resolve()
    return packaged_configs()


def paper_results_path() -> Path:
    """paper_results.toml as a file on disk: configs_dir()'s if it has one, else the installed copy.

    Never raises (geo_reproduce.report.paper calls it at import): when no copy is found, the path it would have,
    so that reading it fails with that path.
    """
    for find in (configs_dir, packaged_configs):
        try:
            candidate = find().joinpath(PAPER_RESULTS)
        except UserError:
            continue
        if candidate.is_file():
            return candidate if isinstance(candidate, Path) else _extracted.enter_context(resources.as_file(candidate))
    return Path(str(_shipped().joinpath(PAPER_RESULTS)))

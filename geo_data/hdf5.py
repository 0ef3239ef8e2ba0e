"""HDF5 I/O in D4RL's layout: open and check a file, read its arrays and metadata, write one atomically.

What the arrays mean (terminals, timeouts, the successor rule) is `geo_data.d4rl.load_hdf5`'s; this module
only reads and writes them, so the loader and the generator (`geo_data.generate`) share it without
importing each other.
"""
from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from geo_common.atomic import atomic_path
from geo_common.errors import UserError

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
OPTIONAL_KEYS = ("timeouts", "next_observations")
# metadata/* matrices (the behaviour policy's weights) and vectors longer than this are summarised, not
# copied; a regeneration's learning curves (one value per evaluation) are kept.
METADATA_MAX_ELEMENTS = 10_000


def _open(path: Path, where: str | Path | None = None) -> h5py.File:
    where = where or path
    if not path.is_file():
        raise UserError(f"{where}: no such file")
    if not h5py.is_hdf5(path):
        raise UserError(f"{where}: not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{where}: cannot open the HDF5 file, it may be truncated or corrupt ({exc})") from None


def is_generation(path: Path) -> bool:
    """Whether `path` is a dataset geo-data generate made (its metadata/generated_locally, which every regeneration
    records): a file of someone else's, in D4RL's layout or not, is not."""
    try:
        with h5py.File(path, "r") as f:
            return "metadata/generated_locally" in f
    except OSError:
        return False


def _missing_keys(f: h5py.File) -> list[str]:
    return [key for key in REQUIRED_KEYS if not isinstance(f.get(key), h5py.Dataset)]


def _misspelt(f: h5py.File) -> dict[str, str]:
    """{key the loader reads but the file lacks: the file's own key that looks like a misspelling of it}. D4RL's files
    carry keys the loader ignores (infos/*, metadata/*), so an unknown key is no error; but `timeout` for `timeouts`
    would load every time-limit cut-off as the middle of one episode, and `next_observation` would be ignored."""
    known = {*REQUIRED_KEYS, *OPTIONAL_KEYS, "infos", "metadata"}
    others = [key for key in f.keys() if key not in known]
    return {key: close[0] for key in (*REQUIRED_KEYS, *OPTIONAL_KEYS)
            if key not in f and (close := difflib.get_close_matches(key, others, n=1, cutoff=0.85))}


def _check_keys(f: h5py.File, where: str | Path) -> None:
    missing, misspelt = _missing_keys(f), _misspelt(f)
    said = [f"{key} (the file has {misspelt[key]!r}: a misspelling?)" if key in misspelt else key for key in missing]
    if missing:
        raise UserError(f"{where}: not a D4RL dataset, missing {', '.join(said)}")
    if misspelt:
        raise UserError(f"{where}: {'; '.join(f'{v!r} is no key the loader reads ({k} misspelt?)' for k, v in misspelt.items())}"
                        ": rename it (or delete it: without timeouts, episodes end at terminals only)")


def check_file(path: str | Path, where: str | None = None) -> None:
    """Cheap check that a file opens as HDF5 and has D4RL's required arrays (no data read)."""
    path = Path(path)
    with _open(path, where) as f:
        _check_keys(f, where or path)


def _to_plain(value: Any) -> Any:
    """A metadata value as JSON-friendly Python: bytes → str, numpy scalars → numbers, small arrays → lists."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.ndim > 1 or value.size > METADATA_MAX_ELEMENTS:
            return f"<array {value.dtype} {list(value.shape)}>"
        return [_to_plain(v) for v in value.tolist()] if value.ndim else _to_plain(value.item())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _read_metadata(f: h5py.File) -> dict[str, Any]:
    group = f.get("metadata")
    if not isinstance(group, h5py.Group):
        return {}
    out: dict[str, Any] = {}
    group.visititems(lambda key, obj: out.__setitem__(key, _to_plain(obj[()])) if isinstance(obj, h5py.Dataset) else None)
    return out


def _read_arrays(f: h5py.File, path: Path) -> dict[str, np.ndarray]:
    """Every array the loader uses, read whole, with the file-level checks (shapes, lengths, types)."""
    _check_keys(f, path)
    keys = [*REQUIRED_KEYS, *(key for key in OPTIONAL_KEYS if key in f)]
    infos = f.get("infos")
    if isinstance(infos, h5py.Group):
        keys += [f"infos/{key}" for key, obj in infos.items() if isinstance(obj, h5py.Dataset)]
    arrays = {}
    for key in keys:
        obj = f[key]
        if not isinstance(obj, h5py.Dataset) or obj.dtype.kind not in "biuf":
            raise UserError(f"{path}: {key} must be a numeric array, got {getattr(obj, 'dtype', type(obj).__name__)}")
        try:
            arrays[key] = obj[()]
        except OSError as exc:
            raise UserError(f"{path}: cannot read {key}, the file may be truncated or corrupt ({exc})") from None
    for key in ("observations", "actions", "next_observations"):
        if key in arrays and arrays[key].ndim != 2:
            raise UserError(f"{path}: {key} must be 2-D [N, dim], got shape {arrays[key].shape}")
    for key in ("rewards", "terminals", "timeouts"):
        a = arrays.get(key)
        if a is not None and not (a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1)):
            raise UserError(f"{path}: {key} must be 1-D [N], got shape {a.shape}")
    n = len(arrays["observations"])
    for key, a in arrays.items():
        if len(a) != n:
            raise UserError(f"{path}: ragged lengths: {key} has {len(a)} rows, observations {n}")
    return arrays


def read_file(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A D4RL-layout file's arrays (checked: `_read_arrays`) and its metadata/* values."""
    with _open(path) as f:
        return _read_arrays(f, path), _read_metadata(f)


def write_file(out: Path, arrays: dict[str, np.ndarray], metadata: dict[str, Any]) -> None:
    """Arrays at their keys and metadata under metadata/<key>, written atomically (temp file + rename)."""
    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, arr in arrays.items():
                f.create_dataset(key, data=arr)
            for key, value in metadata.items():
                # str() turns str subclasses (torch's TorchVersion) into what h5py stores as a string.
                f.create_dataset(f"metadata/{key}", data=str(value) if isinstance(value, str) else value)

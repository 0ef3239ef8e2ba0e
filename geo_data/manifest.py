"""The dataset store's manifest (`manifest.json` beside the files): what each committed dataset file is.

SAC regenerations are not bit-identical across CPU kinds, so the datasets a committed result trained on are
committed themselves (datasets/ in the repository), and a file loads only as the one its entry names:
`verify` compares its size and sha256 before any loader reads it. `publish` puts a dataset file into that
form: HDF5 compressed (gzip + shuffle), without the simulator states `infos/qpos` and `infos/qvel` (no stage
reads them; they would make the three D4RL-sized regenerations exceed what a repository should carry), and
writes its entry: name, sha256, size, how it was made, the generator's settings, the CPU(s) it ran on.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from geo_common.atomic import atomic_path, write_text_atomic
from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_data.hdf5 import is_generation

MANIFEST = "manifest.json"
DROPPED = ("infos/qpos", "infos/qvel")  # simulator states: D4RL layout, read by no stage here
_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def _read(manifest: Path) -> dict[str, Any]:
    if not manifest.is_file():
        return {}
    try:
        files = json.loads(manifest.read_text())["files"]
        if not isinstance(files, dict):
            raise TypeError("files is not a mapping")
        return files
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{manifest}: not a readable dataset manifest ({exc})") from None


def entry(path: str | Path) -> dict[str, Any] | None:
    """The manifest entry of a dataset file (by its name, in the manifest beside it), if any."""
    path = Path(path)
    return _read(path.parent / MANIFEST).get(path.name)


def committed(path: str | Path) -> bool:
    """Whether `path` is a dataset file the store's manifest lists (a committed dataset, checked on every load)."""
    return Path(path).is_file() and entry(path) is not None


def verify(path: str | Path) -> None:
    """A file with a manifest entry is the file the entry names (size, then sha256), else one UserError."""
    path = Path(path)
    recorded = entry(path)
    if recorded is None:
        return
    size = path.stat().st_size
    if size != recorded["bytes"]:
        raise UserError(f"{path}: {size:,} bytes, but {path.parent / MANIFEST} records {recorded['bytes']:,} "
                        f"(sha256 {recorded['sha256']}); the file is not the committed dataset")
    digest = file_sha256(path)
    if digest != recorded["sha256"]:
        raise UserError(f"{path}: sha256 {digest}, but {path.parent / MANIFEST} records {recorded['sha256']}; "
                        "the file is not the committed dataset")


def publish(path: str | Path, made_by: str) -> dict[str, Any]:
    """Rewrite `path` in the committed form (compressed, without DROPPED) and record it in the manifest beside it.

    The arrays Transitions reads and every metadata value are kept bit for bit (so the dataset fingerprint and
    every run on it are unchanged); the entry is written after the file, atomically.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    if not is_generation(path):  # rewritten in place, DROPPED dropped: only a file of ours (D4RL's own has metadata too)
        raise UserError(f"{path}: not a dataset geo-data generate made (no metadata/generated_locally); nothing was "
                        "written: publish puts regenerations in the committed form")
    with h5py.File(path, "r") as f:
        meta = {key: f["metadata"][key][()] for key in f["metadata"] if key != "dropped"}  # published before: said again
        keys = []
        f.visit(lambda key: keys.append(key) if isinstance(f[key], h5py.Dataset) and not key.startswith("metadata/") else None)
        arrays = {key: f[key][()] for key in keys if key not in DROPPED}
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=value, **_COMPRESSION)
            for key, value in meta.items():
                f.create_dataset(f"metadata/{key}", data=value)
            f.create_dataset("metadata/dropped", data=", ".join(DROPPED))
    text = lambda v: v.decode() if isinstance(v, bytes) else v  # noqa: E731  (h5py gives strings back as bytes)
    record = {
        "name": path.stem,
        "sha256": file_sha256(path),
        "bytes": path.stat().st_size,
        "transitions": int(len(arrays["rewards"])),
        "made_by": made_by,
        "generator_settings": json.loads(text(meta["generator_settings"])) if "generator_settings" in meta else None,
        "generated_on": text(meta.get("generated_on", "")),
        "sessions": json.loads(text(meta["sessions"])) if "sessions" in meta else None,  # each session's CPU and versions
        "dropped": list(DROPPED),
        "note": text(meta.get("note", "")),
    }
    manifest = path.parent / MANIFEST
    files = {**_read(manifest), path.name: record}
    write_text_atomic(manifest, json.dumps({"files": dict(sorted(files.items()))}, indent=2) + "\n")
    return record

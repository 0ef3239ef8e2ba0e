"""Minari datasets already on disk (`MINARI_DATASETS_PATH`, else `~/.minari/datasets`), via the
optional `minari` package (`pip install minari`, or `pip install '.[minari]'` from a checkout). Without the package, or with
no local datasets, this provider lists nothing and never fails: Minari is an extra, not a need.

A dataset loads by its id (under the datasets path) or by where it is: its folder (`<id>/`, holding
`data/`), its `data/` folder, or `data/main_data.hdf5` (`dataset_folder` recognises the layout without the
package). Nothing is downloaded: an id that is not on disk is an error naming Minari and MINARI_DATASETS_PATH.

Each episode's T+1 observations give T transitions (s_t, s_{t+1}); terminations are the
non-bootstrapping terminals and every episode's last step is an episode end (truncated or not).

What the dataset says about itself goes into the Transitions: `env_id` is its env spec's id (the env
the data came from), `metadata["env_id"]` the env to evaluate in (its eval env spec, else that env),
which geo-train uses when no --env is given, and `metadata["ref_min_score"]`, `["ref_max_score"]` its
reference returns, which the normalised score then uses instead of D4RL's.
"""
from __future__ import annotations

import importlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from geo_common.errors import UserError
from geo_data.registry import DatasetInfo
from geo_data.transitions import CONTINUOUS, DISCRETE, PENALISED_COPY, Transitions


def _minari() -> Any | None:
    try:
        return importlib.import_module("minari")
    except ImportError:
        return None


def datasets() -> list[DatasetInfo]:
    minari = _minari()
    if minari is None:
        return []
    try:
        ids = sorted(minari.list_local_datasets())  # honours MINARI_DATASETS_PATH
    except Exception:  # a broken local store must not break `geo-data list` or any other lookup
        return []
    return [DatasetInfo(name=dataset_id, source="Minari", load=lambda dataset_id=dataset_id: load(dataset_id),
                        description=f"Minari {dataset_id} (local)") for dataset_id in ids]


def _spec_id(spec: Any) -> str | None:
    """An EnvSpec's id; Minari's metadata holds specs as JSON strings (EnvSpec.to_json())."""
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except ValueError:
            return spec or None
    if isinstance(spec, dict):
        spec = spec.get("id")
        return spec if isinstance(spec, str) and spec else None
    found = getattr(spec, "id", None)
    return found if isinstance(found, str) and found else None


# What geo-data export's Minari copy keeps of its dataset beside the geo.* provenance, for this loader to restore:
# Minari's own fields hold none of it, and a sepsis copy without its patient split would train on its test patients.
EXTRAS = "geo.extras"  # {infos name: the Transitions' extras key}: each per-row side array, as a step info
SOURCE_METADATA = "geo.source_metadata"  # the dataset's metadata (its JSON-able entries: "mdp", reference scores)
ACTION_ENCODING, ENV_ID = "geo.action_encoding", "geo.env_id"
RESERVED_INFOS = ("raw_rewards", "penalties")  # the copy's own step infos


def extras_infos(extras: dict[str, np.ndarray], where: str) -> dict[str, str]:
    """{infos name: extras key} for a Minari copy's side arrays: D4RL's `infos/qpos` becomes the step info `qpos`."""
    names = {key.removeprefix("infos/"): key for key in extras}
    if len(names) < len(extras) or set(names) & set(RESERVED_INFOS) or any("/" in name for name in names):
        raise UserError(f"{where}: its side arrays {', '.join(extras)} cannot be Minari step infos beside raw_rewards and "
                        "penalties (a name taken twice, or nested with '/'); use --format d4rl")
    return names


def source_description(t: Transitions, extras: dict[str, str]) -> dict[str, Any]:
    """The metadata entries (EXTRAS and the rest) that let `transitions` give back `t`'s own description."""
    kept = {key: value for key, value in t.metadata.items() if not key.startswith("geo.") and key != "env_id" and _jsonable(value)}
    return {EXTRAS: extras, SOURCE_METADATA: kept, ACTION_ENCODING: t.action_encoding, ENV_ID: t.env_id}


def _step_infos(episodes: list, name: str, dataset_id: str) -> np.ndarray:
    """A side array back from its step infos: entry 0 of each episode's is the reset's (a copy of step 0's)."""
    try:
        return np.concatenate([np.asarray(ep.infos[name])[1:] for ep in episodes])
    except (KeyError, TypeError):
        raise UserError(f"{dataset_id}: its metadata names the step info {name!r} ({EXTRAS}), which an episode lacks: "
                        "an edited copy; export it again") from None


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)  # metadata.json is JSON: no NaN, no arrays
    except (TypeError, ValueError):
        return False
    return True


def _dict(value: Any) -> dict:
    return value if isinstance(value, dict) else {}


def _metadata(dataset: Any) -> dict:
    storage = getattr(dataset, "storage", None)
    meta = getattr(storage, "metadata", None)
    return dict(meta) if isinstance(meta, dict) else {}


def _env_id(dataset: Any, key: str = "env_spec") -> str | None:
    """The dataset's `key` env spec's id (env_spec or eval_env_spec): the dataset's attribute, its spec's, its metadata's."""
    for spec in (getattr(dataset, key, None), getattr(getattr(dataset, "spec", None), key, None), _metadata(dataset).get(key)):
        if (found := _spec_id(spec)) is not None:
            return found
    return None


def _reference_scores(dataset: Any) -> dict:
    """ref_min_score / ref_max_score, when the dataset has both as finite numbers."""
    meta = _metadata(dataset)
    spec = getattr(dataset, "spec", None)
    found = {}
    for key in ("ref_min_score", "ref_max_score"):
        value = meta.get(key, getattr(spec, key, None))
        try:
            value = float(np.asarray(value).reshape(-1)[0]) if value is not None else None
        except (TypeError, ValueError, IndexError):
            value = None
        if value is not None and math.isfinite(value):
            found[key] = value
    return found if len(found) == 2 else {}


MAIN_DATA, METADATA = "main_data.hdf5", "metadata.json"  # a Minari dataset's data/ folder holds both


def datasets_path() -> Path:
    """Where Minari keeps datasets: $MINARI_DATASETS_PATH, else ~/.minari/datasets (minari's own rule)."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets").expanduser()


def dataset_folder(path: str | os.PathLike) -> Path | None:
    """The data/ folder of the Minari dataset at `path` (the dataset's folder, its data/ folder or its
    main_data.hdf5), or None when `path` is not laid out as one."""
    path = Path(path).expanduser()
    for folder in ((path.parent,) if path.name == MAIN_DATA else (path / "data", path)):
        if (folder / MAIN_DATA).is_file() and (folder / METADATA).is_file():
            return folder
    return None


def not_found(name: str) -> UserError:
    """The error for a name that is neither a file nor a known dataset, when it could be a Minari id."""
    root = datasets_path()
    where = "MINARI_DATASETS_PATH" if os.environ.get("MINARI_DATASETS_PATH") else "MINARI_DATASETS_PATH unset: ~/.minari/datasets"
    return UserError(f"{name}: no such file or folder, and no Minari dataset of that id in {root} ({where}); nothing is "
                     f"downloaded here: fetch it with Minari (minari download {name}), then give its id, or give its folder")


def package() -> Any:
    minari = _minari()
    if minari is None:
        raise UserError("Minari datasets need the optional package: pip install minari, or the extra from a checkout or "
                        "wheel: pip install '.[minari]' (geo-pessimism is not on PyPI)")
    return minari


def load_folder(path: str | os.PathLike) -> Transitions:
    """The Minari dataset at `path` (dataset_folder's forms) as Transitions, named by its own dataset_id."""
    folder = dataset_folder(path)
    if folder is None:
        raise UserError(f"{path}: not a Minari dataset (no data/{MAIN_DATA} with {METADATA} beside it)")
    minari = package()
    try:
        dataset = minari.MinariDataset(folder)
    except Exception as exc:  # minari raises its own error types for unreadable datasets
        raise UserError(f"{path}: cannot load the Minari dataset ({exc})") from None
    dataset_id = getattr(getattr(dataset, "spec", None), "dataset_id", None) or folder.parent.name
    return transitions(dataset, dataset_id, source=str(Path(path).expanduser()))  # `where`: the path, loadable again


def load(dataset_id: str) -> Transitions:
    """A local Minari dataset by id, as Transitions."""
    minari = package()
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError:
        raise not_found(dataset_id) from None
    except Exception as exc:  # minari raises its own error types for missing or unreadable datasets
        raise UserError(f"{dataset_id}: cannot load the Minari dataset ({exc})") from None
    return transitions(dataset, dataset_id, source=f"minari:{dataset_id}")


def transitions(dataset: Any, dataset_id: str, source: str) -> Transitions:
    """A Minari dataset's episodes as Transitions, concatenated in Minari's order."""
    episodes = list(dataset.iterate_episodes())
    if not episodes:
        raise UserError(f"{dataset_id}: the Minari dataset has no episodes")
    if any(not isinstance(ep.observations, np.ndarray) for ep in episodes):
        raise UserError(f"{dataset_id}: only flat array observations are supported (this dataset has dict or tuple observations)")
    obs = np.concatenate([ep.observations[:-1] for ep in episodes])
    next_obs = np.concatenate([ep.observations[1:] for ep in episodes])
    ends = np.concatenate([np.arange(len(ep.rewards)) == len(ep.rewards) - 1 for ep in episodes])
    space = getattr(dataset, "action_space", None)
    discrete = hasattr(space, "n")
    env_id = _env_id(dataset)
    eval_env_id = _env_id(dataset, "eval_env_spec") or env_id
    metadata = {"minari_total_episodes": len(episodes), **_reference_scores(dataset)}
    own = _metadata(dataset)
    copy = PENALISED_COPY in own  # geo-data export's: what the dataset said of itself comes back with it
    if copy:
        metadata = {**_dict(own.get(SOURCE_METADATA)), **metadata, **{k: v for k, v in own.items() if k.startswith("geo.")}}
        eval_env_id = eval_env_id or own.get("env_id")  # its env need not be registered here (Sepsis/ICU-Sepsis-v2)
    if eval_env_id is not None:
        metadata["env_id"] = eval_env_id  # the evaluation env geo-train defaults to (trainer/setup.py make_evaluator)
    extras = {key: _step_infos(episodes, name, dataset_id) for name, key in _dict(own.get(EXTRAS)).items()}
    return Transitions(
        observations=obs.reshape(len(obs), -1),
        actions=np.concatenate([ep.actions for ep in episodes]),
        rewards=np.concatenate([ep.rewards for ep in episodes]),
        next_observations=next_obs.reshape(len(next_obs), -1),
        terminals=np.concatenate([ep.terminations for ep in episodes]),
        episode_ends=ends,
        name=dataset_id,
        env_id=env_id or (own.get(ENV_ID) if copy else None),
        action_kind=DISCRETE if discrete else CONTINUOUS,
        n_actions=int(space.n) if discrete else None,
        action_encoding=(copy and own.get(ACTION_ENCODING)) or ("index" if discrete else "raw"),
        extras=extras,
        metadata=metadata,
        source=source,
    )

"""A penalised copy of a dataset (`geo-data export`): its rewards r − P, for any offline-RL library to train on.

The table is keyed by transition index, so matching it to a library's own copy of the data is the error-prone
step; this writes the dataset itself, row for row as this project loads it, with

    rewards = r − P     float32, P the table's penalty at λ_base (PenaltyTable.rescaled: geo-train's own P)

the subtraction geo-train makes before its reward scale c (trainer/algos/geo_iql.py: r' = c·(r − P)). No c is
applied: the raw returns' range is in the metadata, for a library's reward scaler (docs/other-libraries.md).

Layouts: D4RL's HDF5 (observations, actions, rewards, next_observations, terminals, timeouts, infos/*,
metadata/*) or Minari's folder (data/main_data.hdf5 and data/metadata.json, written by minari's own storage:
the `minari` extra). Both keep the raw rewards (`infos/raw_rewards`) and P (`infos/penalties`), and say in
their metadata which dataset and table made them (the `geo.*` keys of `provenance`). Minari's fields hold no
per-row side arrays and no dataset metadata, so its copy keeps them as step infos and geo.* keys
(minari_store.source_description), and this project's loader gives them back: a sepsis copy keeps its patient split.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from geo_common.atomic import atomic_folder, check_writable, refuse_input
from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_common.lock import output_lock
from geo_common.run_dirs import refuse_inside_run
from geo_common.versions import versions
from geo_data import minari_store
from geo_data.hdf5 import write_file
from geo_data.registry import HDF5_SUFFIXES, load_dataset
from geo_data.table import PenaltyTable, read_meta, read_table, valid_lambda_base
from geo_data.transitions import DISCRETE, PENALISED_COPY, Transitions

FORMATS = ("d4rl", "minari")
JSON_KEYS = ("geo.params", "geo.versions")  # dicts, kept as JSON text in HDF5
MARK = PENALISED_COPY  # the metadata key (its value: this layout's version) of every copy written here
LAYOUT_VERSION = 1
REWARDS = ("r - P: the dataset's reward minus the table's penalty at geo.lambda_base, float32, no reward scale "
           "applied; infos/raw_rewards holds r, infos/penalties P")


def read_provenance(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a copy written here (`provenance`'s keys, JSON values decoded), from a D4RL-layout file or
    a Minari folder; {} for anything else, unreadable included (so never replaced by an export)."""
    path = Path(path).expanduser()
    folder = minari_store.dataset_folder(path) if path.is_dir() else None
    try:
        if folder is not None:
            found = json.loads((folder / minari_store.METADATA).read_text())
        elif path.is_file() and h5py.is_hdf5(path):
            with h5py.File(path, "r") as f:
                if not isinstance(f.get(f"metadata/{MARK}"), h5py.Dataset):  # D4RL's own: nothing more is read
                    return {}
                found = {key: _plain(obj[()]) for key, obj in f["metadata"].items() if isinstance(obj, h5py.Dataset)}
        else:
            return {}
        if not isinstance(found, dict) or MARK not in found:
            return {}
        return {key: json.loads(found[key]) if key in JSON_KEYS and isinstance(found[key], str) else found[key]
                for key in found if key.startswith("geo.") or key == "env_id"}
    except (OSError, ValueError):  # ValueError: json's too (an edited geo.params)
        return {}


def _plain(value: Any) -> Any:
    """An HDF5 scalar as Python: bytes → str, numpy numbers → numbers."""
    return value.decode() if isinstance(value, bytes) else value.item() if isinstance(value, np.generic) else value


def _check_out(out: Path, format: str, inputs: list[str]) -> None:
    """Before any data loads: --out is writable, never an input, outside every run directory, and either new or a copy
    of ours."""
    refuse_input(out, inputs, "--out")
    refuse_inside_run(out, "--out")
    if format == "d4rl" and out.suffix.lower() not in HDF5_SUFFIXES:  # another name is another loader's (.csv)
        raise UserError(f"--out {out}: a D4RL-layout copy is HDF5; name it .hdf5 or .h5")
    if out.exists() and not read_provenance(out):
        what = "a file" if out.is_file() else "a folder"
        raise UserError(f"cannot write {out}: it is {what} that geo-data export did not write (nothing was written); "
                        "an export replaces only its own copies: move it or choose another --out")
    if format == "minari" and out.is_file():
        raise UserError(f"cannot write {out}: --format minari writes a folder (data/main_data.hdf5 and metadata.json), "
                        "and this is a file; choose a folder path for --out")
    check_writable(out, "nothing was written", folder=format == "minari")
    if format == "minari":
        minari_store.package()  # the extra's install hint before the data loads


def provenance(transitions: Transitions, table: PenaltyTable, lambda_base: float) -> dict[str, Any]:
    """The copy's metadata: which dataset and table made it, λ_base, what its rewards are, the raw returns' range."""
    returns = transitions.episode_returns()  # the episodes geo-train's reward scale c is computed over
    found = {
        MARK: LAYOUT_VERSION,
        "geo.rewards": REWARDS,
        "geo.dataset": transitions.name,
        "geo.dataset_fingerprint": table.meta["dataset_fingerprint"],
        "geo.table": table.path.name,
        "geo.table_sha256": file_sha256(table.path),
        "geo.params": table.meta["params"],  # as built: its lambda_base is the table's own
        "geo.lambda_base": float(lambda_base) + 0.0,  # −0 → 0
        "geo.raw_return_min": float(returns.min()),
        "geo.raw_return_max": float(returns.max()),
        "geo.versions": versions(["geo-pessimism", "numpy", "h5py"]),
    }
    env_id = transitions.metadata.get("env_id") or transitions.env_id  # the env geo-train would evaluate in
    if env_id:
        found["env_id"] = env_id
    return found


def penalised_copy(dataset: str | os.PathLike | Transitions | None, penalties: str | os.PathLike, out: str | os.PathLike,
                   lambda_base: float | None = None, format: str = "d4rl") -> Path:
    """Write `dataset` (a name, a path or Transitions; None: the one the table names) with rewards r − P to `out`.

    P is the table's penalty rescaled to `lambda_base` (None: the table's own), exactly as geo-train rescales it;
    geo-train's default λ_base is the task file's [geo-iql] lambda_base where it sets one (`geo-train --penalties
    TABLE --print-config` shows it), so pass that value to export what geo-train trains on. A table built for
    another dataset is refused (its fingerprint); `out` is written atomically and replaces only a copy written here.
    Returns `out`.
    """
    if format not in FORMATS:
        raise UserError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
    if lambda_base is not None and not valid_lambda_base(lambda_base):
        raise UserError(f"--lambda-base {lambda_base!r}: λ_base must be a finite number >= 0")
    out = Path(out).expanduser()
    meta = read_meta(penalties)
    named = meta["dataset"] if dataset is None else dataset
    source = named.source if isinstance(named, Transitions) else str(named)
    _check_out(out, format, [str(penalties), source])
    with output_lock(out, "wait for that export to end (or stop it): a copy is written by one process at a time"):
        _export(named, penalties, meta, out, lambda_base, format)
    return out


def _export(named: str | os.PathLike | Transitions, penalties: str | os.PathLike, meta: dict, out: Path,
            lambda_base: float | None, format: str) -> None:
    """penalised_copy's work once `out` is checked and locked: the data loaded and matched to its table, the copy written."""
    transitions = named if isinstance(named, Transitions) else load_dataset(named)
    refuse_input(out, [transitions.source], "--out")  # a name resolves to a file only now
    transitions.refuse_penalised_copy("exporting it with a penalty table")
    if format == "d4rl" and transitions.action_kind == "discrete":  # its indices would load as one continuous dimension
        raise UserError(f"{transitions.name}: its actions are discrete, and D4RL's layout holds continuous ones (out "
                        "of a tanh actor's reach, its split lost); nothing was written: use --format minari")
    table = read_table(penalties, fingerprint=transitions.fingerprint, dataset_where=transitions.where,
                       n=len(transitions), meta=meta)
    lam = table.lambda_base if lambda_base is None else lambda_base
    penalty = table.rescaled(lam).penalty
    rewards = transitions.rewards - penalty  # float32 − float32: geo-train's r − P (trainer/algos/geo_iql.py) before c
    found = provenance(transitions, table, lam)
    (_write_d4rl if format == "d4rl" else _write_minari)(out, transitions, rewards, penalty, found)


def _write_d4rl(out: Path, t: Transitions, rewards: np.ndarray, penalty: np.ndarray, found: dict[str, Any]) -> None:
    """D4RL's layout, every row of the Transitions (so the table's row i is the copy's row i), next_observations
    stored; terminals true terminations, timeouts the other episode ends; the dataset's own side arrays under infos/."""
    infos = {(key if key.startswith("infos/") else f"infos/{key}"): value for key, value in t.extras.items()}
    arrays = {
        "observations": t.observations, "actions": t.actions, "rewards": rewards,
        "next_observations": t.next_observations, "terminals": t.terminals, "timeouts": t.episode_ends & ~t.terminals,
        **infos, "infos/raw_rewards": t.rewards, "infos/penalties": penalty,
    }  # fmt: skip
    # h5py stores numbers and strings; a dict (the table's params, the versions) as its JSON text.
    write_file(out, arrays, {k: json.dumps(v) if k in JSON_KEYS else v for k, v in found.items()})


def _write_minari(out: Path, t: Transitions, rewards: np.ndarray, penalty: np.ndarray, found: dict[str, Any]) -> None:
    """Minari's layout through minari's own storage: one episode per episode of the Transitions, T + 1
    observations each, so a row's next observation must be the next row's observation within its episode."""
    minari = minari_store.package()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.dataset.minari_storage import MinariStorage

    dataset_id = _minari_id(out)
    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        raise UserError(f"--out {out}: a Minari dataset is named by its folder, {dataset_id!r} is not a Minari id "
                        "((namespace/)name(-vN), e.g. hopper-penalised-v0)") from None
    slices = t.episode_slices()
    inside = np.ones(len(t), bool)
    inside[[s.stop - 1 for s in slices]] = False  # rows whose successor row is in the same episode
    moved = np.flatnonzero(inside[:-1] & np.any(t.next_observations[:-1] != t.observations[1:], axis=1))
    if len(moved):
        raise UserError(f"{t.where}: row {moved[0]}'s next observation is not row {moved[0] + 1}'s observation, so its "
                        "episodes cannot be laid out as Minari's (T + 1 observations an episode); use --format d4rl")
    extras = minari_store.extras_infos(t.extras, t.where)
    nan = np.full(1, np.nan, np.float32)  # a Minari episode's infos[0] is the reset's: it has no reward
    buffers = [EpisodeBuffer(
        id=i, observations=np.concatenate([t.observations[s], t.next_observations[s.stop - 1:s.stop]]),
        actions=t.actions[s], rewards=rewards[s], terminations=t.terminals[s],
        truncations=t.episode_ends[s] & ~t.terminals[s],
        infos={"raw_rewards": np.concatenate([nan, t.rewards[s]]), "penalties": np.concatenate([nan, penalty[s]]),
               **{name: np.concatenate([t.extras[key][s][:1], t.extras[key][s]]) for name, key in extras.items()}},
    ) for i, s in enumerate(slices)]  # fmt: skip
    box = lambda shape: gym.spaces.Box(-np.inf, np.inf, shape, np.float32)  # noqa: E731 (no bounds are recorded)
    actions = gym.spaces.Discrete(t.n_actions) if t.action_kind == DISCRETE else box((t.action_dim,))
    metadata = {"dataset_id": dataset_id, "minari_version": minari.__version__, **found,
                **minari_store.source_description(t, extras),
                "description": f"{t.name} with rewards r - P (geo-data export)", "algorithm_name": "geo-data export"}
    if (evaluation := _registered(gym, found.get("env_id"))) is not None:  # what this project's loader evaluates in
        metadata["eval_env_spec"] = evaluation.to_json()
    with atomic_folder(out) as tmp:
        # An absolute path: minari 0.5.4 joins a relative one onto itself when it sizes the file.
        storage = MinariStorage.new(tmp.resolve() / "data", observation_space=box((t.obs_dim,)), action_space=actions,
                                    env_spec=_registered(gym, t.env_id), data_format="hdf5")
        storage.update_metadata(metadata)
        storage.update_episodes(buffers)


def _registered(gym: Any, env_id: str | None) -> Any:
    """The EnvSpec of a registered env id, else None (a dataset's env need not be installed here)."""
    try:
        return gym.spec(env_id) if env_id else None
    except gym.error.Error:
        return None


def _minari_id(out: Path) -> str:
    """The dataset id Minari finds the folder by: its path under Minari's datasets folder, else its name."""
    try:
        return out.resolve().relative_to(minari_store.datasets_path().resolve()).as_posix()
    except ValueError:
        return out.name

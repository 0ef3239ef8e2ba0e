"""The one dataset type both stages use, with validation and a machine-independent fingerprint."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from geo_common.errors import UserError
from geo_common.fields import is_int

PENALISED_COPY = "geo.penalised_copy"  # the metadata key of a copy geo-data export wrote (rewards r − P): geo_data.export
STATE_STD_EPS = 1e-3  # state normalisation's σ + 1e-3 (CORL's), for the trainer's inputs and the embedding φ alike
CONTINUOUS = "continuous"
DISCRETE = "discrete"

# The arrays that define a dataset's content, in fingerprint order.
CANONICAL = ("observations", "actions", "rewards", "next_observations", "terminals", "episode_ends")


def as_flags(values, where: str, key: str) -> np.ndarray:
    """0/1 (or bool) values as a bool array; a UserError for any other value (NaN, 0.5, 2, -1), which a cast
    to bool would read as true: a terminal nobody recorded."""
    values = np.asarray(values)
    if values.dtype != bool:
        bad = ~((values == 0) | (values == 1))
        if bad.any():
            first = int(np.argwhere(bad.reshape(-1))[0, 0])
            raise UserError(f"{where}: {key} must be 0 or 1 (true or false), got {values.reshape(-1)[first].item()!r} "
                            f"(row {first}; {int(bad.sum())} such values)")
    return values.astype(bool)


@dataclass(eq=False)
class Transitions:
    """N transitions in row order; row i is the key `transition_index = i` of a penalty table.

    observations, next_observations: float32 [N, ds]
    actions: float32 [N, da] (continuous) or int64 [N] (discrete, 0..n_actions-1)
    rewards: float32 [N]; terminals: bool [N] (true termination: no bootstrap)
    episode_ends: bool [N] (the last transition of an episode: terminal or time-limit)
    extras: per-row side arrays that are not part of the MDP sample (e.g. sepsis state ids, splits)
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    episode_ends: np.ndarray
    name: str
    env_id: str | None = None
    action_kind: str = CONTINUOUS
    n_actions: int | None = None
    # How a discrete action becomes numbers in the embedding: "index" or "dose-levels-5x5".
    action_encoding: str = "raw"
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str = ""  # where it was read from (a path), for messages

    def __post_init__(self) -> None:
        self.observations = np.ascontiguousarray(self.observations, dtype=np.float32)
        self.next_observations = np.ascontiguousarray(self.next_observations, dtype=np.float32)
        if self.action_kind == DISCRETE:
            self.actions = self._indices(self.actions)
        else:
            self.actions = np.ascontiguousarray(self.actions, dtype=np.float32)
        self.rewards = np.ascontiguousarray(self._per_row(self.rewards, "rewards"), dtype=np.float32)
        self.terminals = np.ascontiguousarray(as_flags(self._per_row(self.terminals, "terminals"), self.where, "terminals"))
        self.episode_ends = np.ascontiguousarray(as_flags(self._per_row(self.episode_ends, "episode_ends"), self.where,
                                                          "episode_ends"))
        if self.action_kind == CONTINUOUS and self.actions.ndim == 1:
            self.actions = self.actions[:, None]
        self.validate()
        for key in CANONICAL:  # read-only views: an edit in place (data.actions /= 2) would keep the old fingerprint
            view = getattr(self, key).view()
            view.flags.writeable = False
            object.__setattr__(self, key, view)

    def __setattr__(self, key: str, value: Any) -> None:
        """A canonical array assigned anew (data.actions = data.actions / 2) is another dataset: its fingerprint goes."""
        super().__setattr__(key, value)
        if key in CANONICAL:
            self.__dict__.pop("fingerprint", None)

    def __len__(self) -> int:
        return self.observations.shape[0]

    def _per_row(self, values: Any, key: str) -> np.ndarray:
        """One value per row, [N] or [N, 1]; another shape ([N/2, 2]) flattened would pass the length check."""
        if values is None:
            raise UserError(f"{self.where}: {key} missing (one value per row)")
        values = np.asarray(values)
        if values.ndim == 2 and values.shape[1] == 1:
            values = values[:, 0]
        if values.ndim != 1:
            raise UserError(f"{self.where}: {key} must hold one value per row ([N] or [N, 1]), got shape {values.shape}")
        return values

    def _indices(self, actions: Any) -> np.ndarray:
        """Discrete actions as int64 indices; a value that is no whole number (1.7, −0.5, NaN) would be cast to
        another action. n_actions a whole number too."""
        if self.n_actions is not None and not is_int(self.n_actions):
            raise UserError(f"{self.where}: n_actions must be an int, got {self.n_actions!r}")
        values = np.asarray(actions)
        if values.dtype.kind == "f" and not (np.isfinite(values).all() and (values == np.round(values)).all()):
            bad = values[~(np.isfinite(values) & (values == np.round(values)))]
            raise UserError(f"{self.where}: discrete actions must be whole numbers (indices), got {bad.flat[0]!r} "
                            f"({bad.size} such values)")
        if values.dtype.kind not in "biuf":
            raise UserError(f"{self.where}: discrete actions must be whole numbers (indices), got dtype {values.dtype}")
        return np.ascontiguousarray(values, dtype=np.int64)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def action_dim(self) -> int:
        """Width of the action as the networks see it (1 index for discrete actions)."""
        return 1 if self.action_kind == DISCRETE else self.actions.shape[1]

    @property
    def algorithm_action_dim(self) -> int:
        """The `action_dim` an algorithm is built with: the number of actions (discrete), else the action's width."""
        if self.action_kind == DISCRETE:
            assert self.n_actions is not None  # __post_init__ refuses discrete actions without it
            return self.n_actions
        return self.action_dim

    @property
    def domain(self) -> str:
        """"sepsis" (evaluated by the sepsis metrics) or "mujoco": the metadata's "domain" (real MIMIC cohorts,
        geo_data/mimic_csv.py, record it); else the ICU-Sepsis MDP's own mark or env id."""
        if "domain" in self.metadata:
            return str(self.metadata["domain"])
        sepsis = self.metadata.get("mdp") == "icu-sepsis" or (self.env_id or "").startswith("Sepsis/")
        return "sepsis" if sepsis else "mujoco"

    @property
    def where(self) -> str:
        return self.source or self.name

    @property
    def penalised_copy(self) -> bool:
        """Whether this is a copy geo-data export wrote, its rewards already r − P: a table built from it, or one
        subtracted from it, would count the penalty twice."""
        return PENALISED_COPY in self.metadata

    def refuse_penalised_copy(self, doing: str) -> None:
        """UserError when this is a penalised copy: `doing` (e.g. "a penalty table") would subtract P a second time."""
        if self.penalised_copy:
            raise UserError(f"{self.where} is a penalised copy (geo-data export: its rewards are already r − P of "
                            f"{self.metadata.get('geo.dataset', 'its dataset')}); {doing} would subtract the penalty "
                            "twice: use the dataset it was made from")

    def validate(self) -> None:
        """Raise UserError naming the dataset and the first problem found."""
        # The name is a folder of the default outputs (artifacts/runs/<name>/, artifacts/<name>-k10-…): a relative path
        # (a Minari id's "/" nests), never one that leaves them.
        if not isinstance(self.name, str) or not self.name.strip() or Path(self.name).is_absolute() or ".." in Path(self.name).parts:
            raise UserError(f"{self.where}: name {self.name!r} must be a relative name without '..' (it names the default "
                            "output folders), e.g. hopper-medium-replay-v2")
        n = self.observations.shape[0] if self.observations.ndim >= 1 else 0
        if self.observations.ndim != 2 or n == 0 or self.observations.shape[1] == 0:
            raise UserError(f"{self.where}: observations must be a non-empty [N, obs_dim] array with obs_dim >= 1, "
                            f"got shape {self.observations.shape}")
        if self.next_observations.shape != self.observations.shape:
            raise UserError(f"{self.where}: next_observations shape {self.next_observations.shape} != observations shape {self.observations.shape}")
        expected_action_ndim = 1 if self.action_kind == DISCRETE else 2
        if self.actions.ndim != expected_action_ndim:
            raise UserError(f"{self.where}: actions must be {expected_action_ndim}-D for {self.action_kind} actions, got shape {self.actions.shape}")
        if expected_action_ndim == 2 and self.actions.shape[1] == 0:  # a policy with nothing to choose would "train"
            raise UserError(f"{self.where}: continuous actions need action_dim >= 1, got shape {self.actions.shape}")
        for key in ("actions", "rewards", "terminals", "episode_ends"):
            if getattr(self, key).shape[0] != n:
                raise UserError(f"{self.where}: ragged lengths: {key} has {getattr(self, key).shape[0]} rows, observations {n}")
        for key in ("observations", "actions", "rewards", "next_observations"):
            arr = getattr(self, key)
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                bad = int(np.argwhere(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0, 0])
                raise UserError(f"{self.where}: {key} has NaN or inf values (first at row {bad})")
        if self.action_kind == DISCRETE:
            if not self.n_actions or self.n_actions < 2:
                raise UserError(f"{self.where}: discrete actions need n_actions >= 2")
            if self.actions.min() < 0 or self.actions.max() >= self.n_actions:
                raise UserError(f"{self.where}: discrete actions must lie in 0..{self.n_actions - 1}")
        elif self.action_kind != CONTINUOUS:
            raise UserError(f"{self.where}: unknown action kind {self.action_kind!r}")
        for key, arr in self.extras.items():
            if len(arr) != n:
                raise UserError(f"{self.where}: ragged lengths: extra {key!r} has {len(arr)} rows, observations {n}")
        if (inside := self.terminals & ~self.episode_ends).any():  # a return, c and a copy's episodes would run on past it
            raise UserError(f"{self.where}: row {int(np.argmax(inside))} is a terminal but not an episode end (every terminal "
                            f"ends its episode; {int(inside.sum())} such rows)")

    @cached_property
    def fingerprint(self) -> str:
        """sha256 over each canonical array's name, dtype, shape and little-endian C-order bytes."""
        h = hashlib.sha256()
        for key in CANONICAL:
            arr = getattr(self, key)
            arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
            h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode())
            h.update(arr.tobytes())
        return h.hexdigest()

    @property
    def split_digest(self) -> str | None:
        """sha256 of the per-row split (extras["split"]), None without one: the fingerprint is of the MDP sample, and
        the split chooses the rows trained on and the statistics' rows, so a run records this beside it."""
        split = self.extras.get("split")
        if split is None:
            return None
        return hashlib.sha256(np.ascontiguousarray(split, dtype="<i8").tobytes()).hexdigest()

    def training_rows(self) -> np.ndarray | None:
        """Split 0 (train) where the dataset has a per-row split, else None (every row): what is trained on,
        and the only rows any statistic (state normalisation, the kNN index, τ, σ_MAD) may be fitted on."""
        split = self.extras.get("split")
        if split is None:
            return None
        rows = np.flatnonzero(np.asarray(split) == 0)
        if len(rows) == 0:
            raise UserError(f"{self.where}: no rows with split == 0 to train on or fit statistics on")
        return rows

    def action_features(self) -> np.ndarray:
        """Actions as float32 [N, d] numbers for the embedding φ(s, a): raw, as the paper keeps them."""
        return encode_actions(self.actions, self.action_kind, self.action_encoding)

    def episode_slices(self) -> list[slice]:
        """Row ranges of whole episodes (a trailing unfinished episode counts as one)."""
        ends = np.flatnonzero(self.episode_ends) + 1
        if len(ends) == 0 or ends[-1] != len(self):
            ends = np.append(ends, len(self))
        starts = np.concatenate([[0], ends[:-1]])
        return [slice(int(s), int(e)) for s, e in zip(starts, ends)]

    def episode_returns(self) -> np.ndarray:
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return np.array([csum[s.stop] - csum[s.start] for s in self.episode_slices()])


def encode_actions(actions: np.ndarray, action_kind: str, encoding: str = "raw") -> np.ndarray:
    """Numeric encoding of actions for φ(s, a).

    continuous: the raw action vector (the paper: no action normalisation).
    discrete "index": the action index as one number.
    discrete "dose-levels-5x5": sepsis' index 5·fluid + vaso as its two dose levels (fluid, vaso) ∈ 0..4,
    so that distance between actions is distance between doses.
    """
    if action_kind == CONTINUOUS:
        return np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)
    actions = np.asarray(actions, dtype=np.int64)
    if encoding == "dose-levels-5x5":
        return np.stack([actions // 5, actions % 5], axis=1).astype(np.float32)
    if encoding in ("index", "raw"):
        return actions.astype(np.float32)[:, None]
    raise UserError(f"unknown discrete action encoding {encoding!r}")

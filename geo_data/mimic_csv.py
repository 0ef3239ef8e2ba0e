"""Real MIMIC-III sepsis cohorts from the CSV that the public pipelines write.

Layout (e.g. microsoft/mimic_sepsis's `sepsis_final_data_withTimes.csv`): one row per patient time step,
`traj` (stay id), `step` (order within the stay), `m:*` (bookkeeping such as charttime: ignored),
`o:<feature>` (the state features, used in file order), `a:action` (0..24 = 5·fluid + vaso) and
`r:reward` (used as written; those pipelines put ±1 or 0/1 on a stay's last row).

Transitions: rows sorted by (traj, step); the next observation is the next row of the same stay. A stay's
last row is terminal (the stay ended in death or discharge: no bootstrap) and its next observation is a
copy of its own observation (never used by a learner, and it keeps φ on the data's manifold).
Split 70/10/20 by a seeded permutation of the stay ids into extras["split"] = 0/1/2.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geo_common.errors import UserError
from geo_data.sepsis import SPLIT_FRACTIONS, split_patients
from geo_data.transitions import DISCRETE, Transitions

REQUIRED = ("traj", "step", "a:action", "r:reward")
N_ACTIONS = 25


def _read_table(path: Path):
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        return pacsv.read_csv(path)
    except (pa.ArrowInvalid, UnicodeDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UserError(f"{path}: not a readable CSV ({first})") from None


def _numeric(table, column: str, path: Path) -> np.ndarray:
    import pyarrow as pa

    col = table.column(column)
    if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_null(col.type)):
        raise UserError(f"{path}: column {column!r} must be numeric, found {col.type}")
    values = col.to_numpy(zero_copy_only=False).astype(np.float64)
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise UserError(f"{path}: column {column!r} has an empty, NaN or inf value (data row {bad + 1})")
    return values


def load_csv(path: str | Path, split_seed: int = 0) -> Transitions:
    path = Path(path)
    table = _read_table(path)
    read = [c for c in table.column_names if c in REQUIRED or c.startswith("o:")]  # the columns the loader takes
    if twice := sorted({c for c in read if table.column_names.count(c) > 1}):  # arrow cannot pick one of them
        raise UserError(f"{path}: column(s) {', '.join(map(repr, twice))} appear more than once; each must be named once")
    missing = [c for c in REQUIRED if c not in table.column_names]
    features = [c for c in table.column_names if c.startswith("o:")]
    if missing:
        raise UserError(f"{path}: missing column(s) {', '.join(missing)} (expected traj, step, o:<feature>..., a:action, r:reward)")
    if not features:
        raise UserError(f"{path}: no state columns (o:<feature>)")
    if table.num_rows == 0:
        raise UserError(f"{path}: no data rows")

    traj_raw, step = _numeric(table, "traj", path), _numeric(table, "step", path)
    action_raw, reward = _numeric(table, "a:action", path), _numeric(table, "r:reward", path)
    obs = np.stack([_numeric(table, c, path) for c in features], axis=1)
    if (action_raw != np.round(action_raw)).any() or action_raw.min() < 0 or action_raw.max() >= N_ACTIONS:
        raise UserError(f"{path}: a:action must be integers 0..{N_ACTIONS - 1} (5·fluid + vaso)")

    order = np.lexsort((step, traj_raw))
    traj_raw, step, obs, reward = traj_raw[order], step[order], obs[order], reward[order]
    action = action_raw[order].astype(np.int64)
    new_stay = np.r_[True, traj_raw[1:] != traj_raw[:-1]]
    duplicate = ~new_stay & (step == np.r_[np.nan, step[:-1]])
    if duplicate.any():
        i = int(np.flatnonzero(duplicate)[0])
        raise UserError(f"{path}: traj {traj_raw[i]:g} has step {step[i]:g} twice")

    last = np.r_[new_stay[1:], True]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = obs[last]

    patient = np.cumsum(new_stay) - 1  # 0..n_stays-1 in sorted traj order
    n_stays = int(patient[-1]) + 1
    stay_split = split_patients(n_stays, np.random.default_rng(split_seed))
    position = np.arange(len(step)) - np.flatnonzero(new_stay)[patient]

    return Transitions(
        observations=obs,
        actions=action,
        rewards=reward,
        next_observations=next_obs,
        terminals=last,
        episode_ends=last,
        name=path.stem,
        action_kind=DISCRETE,
        n_actions=N_ACTIONS,
        action_encoding="dose-levels-5x5",
        extras={"split": stay_split[patient], "patient": patient, "step": position, "traj": traj_raw},
        metadata={
            "domain": "sepsis",
            "format": "mimic-csv",
            "features": [c[2:] for c in features],
            "n_patients": n_stays,
            "split_seed": split_seed,
            "split_fractions": list(SPLIT_FRACTIONS),
        },
        source=str(path),
    )

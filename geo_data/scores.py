"""D4RL's normalised score and the MuJoCo tasks it is defined for."""
from __future__ import annotations

import numpy as np

# D4RL's reference returns (random, expert) for the gym-mujoco v2 tasks.
REFERENCE_SCORES = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}
# The family's current Gymnasium environment (MuJoCo v5): what `geo-data generate` collects the local
# regenerations on (their files record it as metadata/env_id), and the default for files that name no env.
GYMNASIUM_ENV = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
# D4RL's own gym-mujoco files (`*-v2`) were collected with mujoco-py on gym's v3 models; Gymnasium's v4
# envs are those models and reward definitions on the `mujoco` bindings. v5 changed Walker2d's physics
# (right-foot friction 0.9 → 1.9) and, for hopper and walker2d, the fall step's reward (docs/datasets.md,
# "Evaluation envs"); HalfCheetah-v4 and -v5 give identical episodes.
D4RL_ENV = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}


def task_family(name: str | None) -> str | None:
    """'hopper' for 'hopper-medium-replay-v2', 'Hopper-v5', 'hopper-medium-replay-gen', ...; else None."""
    if not name:
        return None
    head = name.lower().split("-")[0]
    return head if head in REFERENCE_SCORES else None


def dataset_reference_scores(metadata: dict | None) -> tuple[float, float] | None:
    """A dataset's own (random, expert) returns: Minari's ref_min_score / ref_max_score, when it has both
    (finite, max > min); else None."""
    meta = metadata or {}
    try:
        low, high = float(np.asarray(meta["ref_min_score"])), float(np.asarray(meta["ref_max_score"]))
    except (KeyError, TypeError, ValueError):
        return None
    return (low, high) if np.isfinite(low) and np.isfinite(high) and high > low else None


def normalized_score(family: str | None, returns: np.ndarray | float, reference: tuple[float, float] | None = None) -> np.ndarray:
    """100 · (R − random) / (expert − random): `reference` (a dataset's own, e.g. Minari's) when given,
    else D4RL's for the family."""
    low, high = reference if reference is not None else REFERENCE_SCORES[family]
    return 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)


def is_d4rl_name(name: str | None) -> bool:
    """True for D4RL's own gym-mujoco dataset names, 'walker2d-medium-replay-v2' (or D4RL's file stem, with '_')."""
    if not name:
        return False
    return task_family(name.replace("_", "-")) is not None and name.lower().endswith("-v2")


def evaluation_env(name: str | None, recorded: str | None = None) -> str | None:
    """The Gymnasium env a policy trained on dataset `name` is scored in: the env its file records
    (`recorded`, e.g. metadata/env_id of a local regeneration), else for D4RL's own files the env of their
    collection model (D4RL_ENV), else the family's v5 env; None for a dataset of no MuJoCo family."""
    if isinstance(recorded, str) and recorded:
        return recorded
    family = task_family(name.replace("_", "-") if name else name)
    if family is None:
        return None
    return (D4RL_ENV if is_d4rl_name(name) else GYMNASIUM_ENV)[family]

"""Algorithm registry: (action kind, --algo) → "module:Class", imported only when asked for; `build_algorithm`.

Geo-IQL is IQL's classes trained on the penalised reward r' = c·(r − P[I]): trainer/algos/geo_iql.py.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence

from geo_common.errors import UserError

if TYPE_CHECKING:  # torch loads with the first algorithm built: geo-train --help reads NAMES only
    import torch

    from trainer.algos.common import Algorithm

# --algo → its class for each action kind, and which [section]s of trainer/configs/<task>.toml it reads, in order
# (later wins). The one list of algorithms: geo-train's choices, the registry and the config layering.
_IQL = {"continuous": "trainer.algos.iql:IQL", "discrete": "trainer.algos.discrete_iql:DiscreteIQL"}
_ALGORITHMS = {
    "geo-iql": (_IQL, ("iql", "geo-iql")),  # IQL on geo_iql.penalised_reward's r' (the replay applies it)
    "iql": (_IQL, ("iql",)),
    "bc": ({"continuous": "trainer.algos.bc:BC", "discrete": "trainer.algos.discrete_bc:DiscreteBC"}, ("bc",)),
    "cql": ({"continuous": "trainer.algos.cql:CQL", "discrete": "trainer.algos.discrete_cql:DiscreteCQL"}, ("cql",)),
}
NAMES = tuple(_ALGORITHMS)
CONFIG_SECTIONS = {name: sections for name, (_, sections) in _ALGORITHMS.items()}


def algorithm_class(action_kind: str, algo: str) -> type[Algorithm]:
    spec = _ALGORITHMS[algo][0].get(action_kind) if algo in _ALGORITHMS else None
    if spec is None:
        raise UserError(f"no {algo!r} algorithm for {action_kind} actions (known: {', '.join(NAMES)})")
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def all_hyperparameters() -> set[str]:
    """Every field of every algorithm's Config, for either action kind: the keys a task file's [common] may hold."""
    return {f.name for algo, (kinds, _) in _ALGORITHMS.items() for kind in kinds
            for f in dataclasses.fields(algorithm_class(kind, algo).Config)}


class Dims(NamedTuple):
    """What an algorithm's networks are built for (config.json's dataset: action_kind, obs_dim, action_dim)."""

    action_kind: str  # continuous | discrete
    obs_dim: int
    action_dim: int  # the action's dimension; for discrete actions, their number


def build_algorithm(algo: str, config: Any, dims: Dims, seeds: Sequence[int], device: torch.device | str,
                    precision: str, total_steps: int) -> Algorithm:
    """The one place an algorithm is made: --algo's class for the action kind, `config` its hyperparameters
    (its Config), one ensemble member per seed, its networks computing in `precision` (trainer/nets.py);
    `total_steps` sets the learning-rate schedules. A new run, a resume and a loaded policy all come from here."""
    from trainer.nets import set_precision

    algorithm = algorithm_class(dims.action_kind, algo)(config, int(dims.obs_dim), int(dims.action_dim), [int(s) for s in seeds],
                                                        device, int(total_steps))
    set_precision(algorithm.networks().values(), precision)
    return algorithm

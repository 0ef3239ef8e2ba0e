"""Algorithm registry: (action kind, --algo) → "module:Class", imported only when asked for.

Geo-IQL is not a class of its own: it is IQL trained on the penalised reward r' = c·(r − P[I]).
"""
from __future__ import annotations

import dataclasses
import importlib

from geo_common.errors import UserError

# --algo → its class for each action kind, and which [section]s of configs/<task>.toml it reads, in order
# (later wins). The one list of algorithms: geo-train's choices, the registry and the config layering.
_IQL = {"continuous": "trainer.algos.iql:IQL", "discrete": "trainer.algos.discrete_iql:DiscreteIQL"}
_ALGORITHMS = {
    "geo-iql": (_IQL, ("iql", "geo-iql")),
    "iql": (_IQL, ("iql",)),
    "bc": ({"continuous": "trainer.algos.bc:BC", "discrete": "trainer.algos.discrete_bc:DiscreteBC"}, ("bc",)),
    "cql": ({"continuous": "trainer.algos.cql:CQL", "discrete": "trainer.algos.discrete_cql:DiscreteCQL"}, ("cql",)),
}
NAMES = tuple(_ALGORITHMS)
CONFIG_SECTIONS = {name: sections for name, (_, sections) in _ALGORITHMS.items()}


def algorithm_class(action_kind: str, algo: str) -> type:
    spec = _ALGORITHMS[algo][0].get(action_kind) if algo in _ALGORITHMS else None
    if spec is None:
        raise UserError(f"no {algo!r} algorithm for {action_kind} actions (known: {', '.join(NAMES)})")
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)


def all_hyperparameters() -> set[str]:
    """Every field of every algorithm's Config, for either action kind: the keys a task file's [common] may hold."""
    return {f.name for algo, (kinds, _) in _ALGORITHMS.items() for kind in kinds
            for f in dataclasses.fields(algorithm_class(kind, algo).Config)}

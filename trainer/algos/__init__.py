"""Algorithm registry: (action kind, --algo) → "module:Class", imported only when asked for.

Geo-IQL is not a class of its own: it is IQL trained on the penalised reward r' = c·(r − P[I]).
"""
from __future__ import annotations

import importlib

from geo_common.errors import UserError

ALGORITHMS: dict[tuple[str, str], str] = {
    ("continuous", "iql"): "trainer.algos.iql:IQL",
    ("continuous", "geo-iql"): "trainer.algos.iql:IQL",
    ("continuous", "bc"): "trainer.algos.bc:BC",
    ("continuous", "cql"): "trainer.algos.cql:CQL",
    ("discrete", "iql"): "trainer.algos.discrete_iql:DiscreteIQL",
    ("discrete", "geo-iql"): "trainer.algos.discrete_iql:DiscreteIQL",
    ("discrete", "bc"): "trainer.algos.discrete_bc:DiscreteBC",
    ("discrete", "cql"): "trainer.algos.discrete_cql:DiscreteCQL",
}
NAMES = ("geo-iql", "iql", "bc", "cql")
# Which [section]s of configs/<task>.toml an algorithm reads, in order (later wins).
CONFIG_SECTIONS = {"geo-iql": ("iql", "geo-iql"), "iql": ("iql",), "bc": ("bc",), "cql": ("cql",)}


def algorithm_class(action_kind: str, algo: str) -> type:
    spec = ALGORITHMS.get((action_kind, algo))
    if spec is None:
        raise UserError(f"no {algo!r} algorithm for {action_kind} actions (known: {', '.join(NAMES)})")
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)

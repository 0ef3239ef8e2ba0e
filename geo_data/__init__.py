"""Datasets for offline RL: one `Transitions` type, loaders, generators and the penalty-table contract.

`load_dataset` and `read_table` are imported on first use (PEP 562): `geo-data` and the other CLIs
import this package, and pyarrow and the loaders are not needed to list datasets (docs/api.md)."""
from __future__ import annotations

import importlib

from geo_data.errors import UserError
from geo_data.transitions import Transitions

_LAZY = {"load_dataset": "geo_data.registry", "read_table": "geo_data.table"}
__all__ = ["Transitions", "UserError", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # once: later lookups skip __getattr__
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

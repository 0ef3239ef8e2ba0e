"""Stage 1: φ(s, a) → kNN → robust standardisation → density-adaptive penalty table.

`build_penalties`, `build_table` (penalty_builder/build.py) and `read_dataframe` (geo_data/table.py: the table
as a pandas DataFrame, its metadata in df.attrs) are imported on first use (PEP 562), so
importing a submodule does not load FAISS (docs/api.md)."""
from __future__ import annotations

import importlib

_LAZY = {"build_penalties": "penalty_builder.build", "build_table": "penalty_builder.build",
         "read_dataframe": "geo_data.table"}
__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

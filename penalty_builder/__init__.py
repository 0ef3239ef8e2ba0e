"""Stage 1: φ(s, a) → kNN → robust standardisation → density-adaptive penalty table.

`build_penalties`, `build_table` (penalty_builder/build.py) and `read_dataframe` (geo_data/table.py: the table
as a pandas DataFrame, its metadata in df.attrs) are imported on first use (PEP 562), so
importing a submodule does not load FAISS (docs/api.md)."""
from __future__ import annotations

from geo_common.lazy import lazy_attributes

_LAZY = {"build_penalties": "penalty_builder.build", "build_table": "penalty_builder.build",
         "read_dataframe": "geo_data.table"}
__all__ = list(_LAZY)
__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)

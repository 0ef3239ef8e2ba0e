"""Stage 1: φ(s, a) → kNN → robust standardisation → density-adaptive penalty table.

`build_penalties`, `build_table` (penalty_builder/build.py) and `read_dataframe` (geo_data/table.py: the table
as a pandas DataFrame, its metadata in df.attrs) are imported on first use (PEP 562), so
importing a submodule does not load FAISS (docs/api.md). Type checkers read the real names from the
TYPE_CHECKING block."""
from __future__ import annotations

from typing import TYPE_CHECKING

from geo_common.lazy import lazy_attributes

if TYPE_CHECKING:
    from geo_data.table import read_dataframe
    from penalty_builder.build import build_penalties, build_table

_LAZY = {"build_penalties": "penalty_builder.build", "build_table": "penalty_builder.build",
         "read_dataframe": "geo_data.table"}
__all__ = list(_LAZY)
__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)

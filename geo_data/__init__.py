"""Datasets for offline RL: one `Transitions` type, loaders, generators and the penalty-table contract.

`load_dataset` and `read_table` are imported on first use (PEP 562): `geo-data` and the other CLIs
import this package, and pyarrow and the loaders are not needed to list datasets (docs/api.md).
Type checkers read the real names from the TYPE_CHECKING block."""
from __future__ import annotations

from typing import TYPE_CHECKING

from geo_common.errors import UserError
from geo_common.lazy import lazy_attributes
from geo_data.transitions import Transitions

if TYPE_CHECKING:
    from geo_data.registry import load_dataset
    from geo_data.table import read_table

_LAZY = {"load_dataset": "geo_data.registry", "read_table": "geo_data.table"}
__all__ = ["Transitions", "UserError", *_LAZY]
__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)

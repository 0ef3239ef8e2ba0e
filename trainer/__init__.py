"""Stage 2: device-resident replay, O(1) penalty gather, IQL / Geo-IQL / BC / CQL with batched seeds.

`train` and `RunInterrupted` (trainer/loop.py), `TrainConfig` (trainer/options.py, torch-free), `load_policy` and `Policy`
(trainer/policy.py) are imported on first use (PEP 562): torch is not loaded by `import trainer` itself
(docs/api.md). Type checkers read the real names from the TYPE_CHECKING block."""
from __future__ import annotations

from typing import TYPE_CHECKING

from geo_common.lazy import lazy_attributes

if TYPE_CHECKING:
    from trainer.loop import RunInterrupted, train
    from trainer.policy import Policy, load_policy
    from trainer.options import TrainConfig

_LAZY = {"train": "trainer.loop", "RunInterrupted": "trainer.loop", "TrainConfig": "trainer.options",
         "load_policy": "trainer.policy", "Policy": "trainer.policy"}
__all__ = list(_LAZY)
__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)

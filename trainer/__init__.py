"""Stage 2: device-resident replay, O(1) penalty gather, IQL / Geo-IQL / BC / CQL with batched seeds.

`train` and `RunInterrupted` (trainer/loop.py), `TrainConfig` (trainer/options.py, torch-free), `load_policy` and `Policy`
(trainer/policy.py) are imported on first use (PEP 562): torch is not loaded by `import trainer` itself
(docs/api.md). Type checkers read the real names from the TYPE_CHECKING block."""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from geo_common.lazy import lazy_attributes

# Torch's CPU allocator backs each tensor of 2 MB or more with transparent huge pages where this is set; it reads it
# at its first allocation, so it is set here, before any trainer module imports torch. CQL's [S, B·31, 256]
# activations otherwise fault in one 4 KiB page at a time every step: 1.23× slower on the Zen 4 guest, idle cores
# (bench/bench_train.py's "huge pages" line). Results are bit-identical (only the pages change); a user's own
# value, e.g. 0, stands.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

if TYPE_CHECKING:
    from trainer.loop import RunInterrupted, train
    from trainer.policy import Policy, load_policy
    from trainer.options import TrainConfig

_LAZY = {"train": "trainer.loop", "RunInterrupted": "trainer.loop", "TrainConfig": "trainer.options",
         "load_policy": "trainer.policy", "Policy": "trainer.policy"}
__all__ = list(_LAZY)
__getattr__, __dir__ = lazy_attributes(globals(), _LAZY)

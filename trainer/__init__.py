"""Stage 2: device-resident replay, O(1) penalty gather, IQL / Geo-IQL / BC / CQL with batched seeds.

`train` (trainer/train.py), `TrainConfig` (trainer/setup.py) and `load_policy` (trainer/policy.py) are imported on first use
(PEP 562): torch is not loaded by `import trainer` itself (docs/api.md). `trainer.train` is the submodule
(Python binds a package's submodule to its name); the module is callable, `train(config)` is train.train(config)."""
from __future__ import annotations

import importlib

from geo_common.lazy import lazy_attributes

_LAZY = {"TrainConfig": "trainer.setup", "RunInterrupted": "trainer.train",
         "load_policy": "trainer.policy", "Policy": "trainer.policy"}
__all__ = ["train", *_LAZY]


_lazy_getattr, __dir__ = lazy_attributes(globals(), _LAZY)


def __getattr__(name: str):
    if name == "train":  # the submodule, callable (trainer/train.py, _CallableModule)
        return importlib.import_module("trainer.train")
    return _lazy_getattr(name)

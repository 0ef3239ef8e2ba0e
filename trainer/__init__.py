"""Stage 2: device-resident replay, O(1) penalty gather, IQL / Geo-IQL / BC / CQL with batched seeds.

`train`, `TrainConfig` (trainer/train.py) and `load_policy` (trainer/policy.py) are imported on first use
(PEP 562): torch is not loaded by `import trainer` itself (docs/api.md). `trainer.train` is the submodule
(Python binds a package's submodule to its name); the module is callable, `train(config)` is train.train(config)."""
from __future__ import annotations

import importlib

_LAZY = {"TrainConfig": "trainer.train", "RunInterrupted": "trainer.train",
         "load_policy": "trainer.policy", "Policy": "trainer.policy"}
__all__ = ["train", *_LAZY]


def __getattr__(name: str):
    if name == "train":  # the submodule, callable (trainer/train.py, _CallableModule)
        return importlib.import_module("trainer.train")
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""PEP 562 lazy re-exports for the package __init__s: names imported from their modules on first use."""
from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_attributes(namespace: dict[str, Any], lazy: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """(__getattr__, __dir__) for the package whose globals() is `namespace`; `lazy` maps a name to its module."""

    def __getattr__(name: str) -> Any:
        if name in lazy:
            value = getattr(importlib.import_module(lazy[name]), name)
            namespace[name] = value  # once: later lookups skip __getattr__
            return value
        raise AttributeError(f"module {namespace['__name__']!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(namespace["__all__"]))

    return __getattr__, __dir__

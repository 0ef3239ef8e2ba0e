"""A dataclass's fields checked against their annotations at construction: `steps="300"` is a UserError
naming the field, not a TypeError deep inside a run (or a string compared with an int there)."""
from __future__ import annotations

import dataclasses
import numbers
import os
import types
import typing
from typing import Any

from geo_common.errors import UserError


def checked_fields(instance: Any) -> dict[str, Any]:
    """{field: value} of a dataclass instance whose value needs normalising (a list or one value for a tuple
    field), after checking every field against its annotation; raises UserError for the first wrong one.

    Understood annotations: int, float, bool, str, classes, `X | None` unions and `tuple[X, ...]`. An int is
    not a bool and a bool not an int (`steps=True` is a mistake); an int is a float; numpy integers and floats count;
    a path (os.PathLike) is its str."""
    hints = typing.get_type_hints(type(instance))
    normalised = {}
    for field in dataclasses.fields(instance):
        value, annotation = getattr(instance, field.name), hints[field.name]
        fixed = _check(value, annotation)
        if fixed is _WRONG:
            raise UserError(f"{type(instance).__name__}({field.name}={value!r}): expected {_describe(annotation)}, "
                            f"got {type(value).__name__}")
        if fixed is not value:
            normalised[field.name] = fixed
    return normalised


_WRONG = object()


def is_int(value: Any) -> bool:
    """An integer (numpy's too) and not a bool: True is no count, no seed."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A real number (an int counts, numpy's too) and not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check(value: Any, annotation: Any) -> Any:
    """`value` itself when it fits, a normalised copy (a tuple) when it fits after that, else _WRONG."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(annotation):
            if (fixed := _check(value, option)) is not _WRONG:
                return fixed
        return _WRONG
    if origin is tuple:
        item = typing.get_args(annotation)[0]  # tuple[X, ...]
        items = [value] if isinstance(value, (str, numbers.Number)) else value  # one seed, one logger name
        if not isinstance(items, (tuple, list)) or any(_check(v, item) is _WRONG for v in items):
            return _WRONG
        return value if isinstance(value, tuple) else tuple(items)
    if annotation is type(None):
        return value if value is None else _WRONG
    if annotation is bool:
        return value if isinstance(value, bool) else _WRONG
    if annotation is int:
        return value if is_int(value) else _WRONG
    if annotation is float:
        return value if is_real(value) else _WRONG
    if annotation is str and isinstance(value, os.PathLike):  # build_table's Path as penalties=, a run's as resume=
        return os.fspath(value)
    return value if isinstance(value, annotation) else _WRONG


def _describe(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(annotation))
    if origin is tuple:
        return f"a tuple of {_describe(typing.get_args(annotation)[0])}"
    return "None" if annotation is type(None) else annotation.__name__

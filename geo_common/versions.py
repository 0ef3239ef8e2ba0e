"""The installed versions a result was made with, as every output records them."""
from __future__ import annotations

import platform
from importlib import metadata
from typing import Iterable, Mapping


def versions(dists: Iterable[str] | Mapping[str, str], *, python: bool = True, missing: str | None = None) -> dict[str, str]:
    """{"python": "3.11.7", name: installed version, ...}, in the order given.

    `dists` are distribution names, or {name to record it under: distribution}. A distribution that is
    not installed is left out, or recorded as `missing`."""
    named = dict(dists) if isinstance(dists, Mapping) else {d: d for d in dists}
    found = {"python": platform.python_version()} if python else {}
    for name, dist in named.items():
        try:
            found[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            if missing is not None:
                found[name] = missing
    return found

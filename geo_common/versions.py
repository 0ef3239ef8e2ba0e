"""The installed versions a result was made with, as every output records them."""
from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path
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


def code_revision(checkout: Path | None) -> str | None:
    """The git commit of the checkout the code runs from, "<sha> (uncommitted changes)" where its tracked files
    differ from it: the package's version is one number across every commit. None outside a git checkout (an
    installed wheel: its version says which) or without git."""
    if checkout is None:
        return None
    try:
        git = lambda *args: subprocess.run(["git", "-C", str(checkout), *args], capture_output=True, text=True,  # noqa: E731
                                           timeout=10, check=True).stdout.strip()
        commit, changes = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):  # no git, not a repository, a hung file system
        return None
    return f"{commit} (uncommitted changes)" if changes else commit

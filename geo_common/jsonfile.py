"""Reading the JSON files the tools wrote (summary.json, config.json, speeds.json, reproduce.json, ...): a file
that is truncated, garbled or of the wrong shape is one UserError naming it, never a traceback."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def read_json(path: str | os.PathLike, what: str, hint: str = "", missing: Any = None, kind: type = dict) -> Any:
    """The JSON value in `path` (a `kind`), `missing` where there is no such file; else UserError:
    "PATH: not a readable WHAT (reason)[; HINT]"."""
    from geo_common.errors import UserError

    path = Path(path)
    if not path.is_file():
        return missing
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: JSONDecodeError, UnicodeDecodeError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UserError(f"{path}: not a readable {what} ({reason}){'; ' + hint if hint else ''}") from None
    if not isinstance(value, kind):
        raise UserError(f"{path}: not a readable {what} (a JSON {type(value).__name__}, not a {kind.__name__})"
                        f"{'; ' + hint if hint else ''}")
    return value

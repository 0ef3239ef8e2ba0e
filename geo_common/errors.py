"""User-facing errors: the CLIs print these as one `error: ...` line and exit non-zero."""
from __future__ import annotations

import functools
import sys
from typing import Callable


class UserError(Exception):
    """A mistake in the user's input (file, flag, table); never a bug in this package."""


def cli_errors(fn: Callable) -> Callable:
    """Wrap a click entry point so a UserError ends in one line, exit status 2, no traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)

    return wrapper


def console_script(command, prog_name: str) -> Callable[[list[str] | None], None]:
    """The console entry point of a click command: click's own usage errors (a bad flag value, a
    missing argument) also end in one `error: ...` line, as a UserError does, instead of three."""
    import click  # here: importing this module must stay free of click for the library API

    def entry(argv: list[str] | None = None) -> None:
        try:
            command.main(args=argv, prog_name=prog_name, standalone_mode=False)
        except click.ClickException as exc:
            print(f"error: {exc.format_message()}", file=sys.stderr)
            sys.exit(exc.exit_code)
        except click.Abort:
            print("error: aborted", file=sys.stderr)
            sys.exit(130)

    return entry

"""User-facing errors: the CLIs print these as one `error: ...` line and exit non-zero."""
from __future__ import annotations

import contextlib
import functools
import sys
import warnings
from typing import Callable, Iterator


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


def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """`warnings.showwarning` for the CLIs: `warning: MESSAGE` on one line, as an error is `error: ...`. Python's own
    form names this package's file and line and prints a line of its source under it: nothing a user can act on."""
    print("warning: " + " ".join(str(message).split()), file=sys.stderr if file is None else file)


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
    """Every warning shown while inside is one `warning: ...` line (show_warning); the previous hook is restored after
    (a test or a notebook calling a CLI's entry point in its own process keeps its own)."""
    previous, warnings.showwarning = warnings.showwarning, show_warning
    try:
        yield
    finally:
        warnings.showwarning = previous


def console_script(command, prog_name: str) -> Callable[[list[str] | None], None]:
    """The console entry point of a click command: click's own usage errors (a bad flag value, a
    missing argument) also end in one `error: ...` line, as a UserError does, instead of three, and
    warnings in one `warning: ...` line (one_line_warnings). `entry.command` is the click command."""
    import click  # here: importing this module must stay free of click for the library API

    def entry(argv: list[str] | None = None) -> None:
        with one_line_warnings():
            try:
                command.main(args=argv, prog_name=prog_name, standalone_mode=False)
            except click.ClickException as exc:
                print(f"error: {exc.format_message()}", file=sys.stderr)
                sys.exit(exc.exit_code)
            except click.Abort:
                print("error: aborted", file=sys.stderr)
                sys.exit(130)

    entry.command = command  # type: ignore[attr-defined]  # the docs' command check reads its options
    return entry

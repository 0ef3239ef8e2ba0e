"""--seeds as every CLI here reads it: comma-separated plain integers (int() alone would read 1_0 as seed 10, and an
empty item between commas would hide a seed lost in an edit). Distinctness and range are each caller's rule."""
from __future__ import annotations

import re

import click


def parse_seeds(value: str) -> tuple[int, ...]:
    """The seeds of '0,1,2'; click.BadParameter (one `error:` line under console_script) for anything else."""
    parts = [s.strip() for s in value.split(",")]
    if parts == [""]:
        raise click.BadParameter("give at least one seed")
    if not all(re.fullmatch(r"-?[0-9]+", s) for s in parts):
        raise click.BadParameter(f"{value!r}: expected comma-separated integers, e.g. 0,1,2")
    return tuple(int(s) for s in parts)


def seeds_option(ctx, param, value):
    """click callback for --seeds (None stays None: an option without a default)."""
    return None if value is None else parse_seeds(value)

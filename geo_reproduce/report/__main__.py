"""`python -m geo_reproduce.report`: the report of any run directories and penalty tables, outside a plan."""
from __future__ import annotations

from pathlib import Path

import click

from geo_common.errors import cli_errors, console_script
from geo_reproduce.report.render import build_report
from geo_reproduce.report.runs import find_runs


def main(argv: list[str] | None = None) -> None:
    @click.command(help="Build artifacts/report/ from run directories and penalty tables.")
    @click.option("--runs", "run_roots", multiple=True, default=["artifacts/reproduce"], show_default=True,
                  type=click.Path(path_type=Path), help="A run directory or a folder of them (repeatable).")
    @click.option("--tables", "table_root", default="artifacts", show_default=True, type=click.Path(path_type=Path),
                  help="A penalty table or a folder whose *.parquet files are penalty tables.")
    @click.option("--out", default="artifacts/report", show_default=True, type=click.Path(path_type=Path),
                  help="Where REPORT.md, the CSVs and figures go.")
    @cli_errors
    def cli(run_roots: tuple[Path, ...], table_root: Path, out: Path) -> None:
        tables = [table_root] if table_root.is_file() else sorted(table_root.glob("*.parquet"))
        path = build_report(find_runs(run_roots), tables, out, context={"commands": ["python -m geo_reproduce.report"]})
        print(path)

    console_script(cli, "python -m geo_reproduce.report")(argv)  # a bad flag: one `error:` line, as every CLI here


if __name__ == "__main__":  # importable, so tests can call main()
    main()

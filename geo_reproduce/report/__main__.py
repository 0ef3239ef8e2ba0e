"""`python -m geo_reproduce.report`: the report of any run directories and penalty tables, outside a plan; with
--readme, README.md's results block from the committed runs (geo_reproduce.report.readme)."""
from __future__ import annotations

import shlex
from pathlib import Path

import click
from click.core import ParameterSource

from geo_common.errors import UserError, cli_errors, console_script
from geo_reproduce.plan import PROFILES
from geo_reproduce.report.render import build_report
from geo_reproduce.report.runs import find_runs
from geo_reproduce.results import dataset_loader, embedding_loader


@click.command(help="Build artifacts/report/ from run directories and penalty tables.")
@click.option("--runs", "run_roots", multiple=True, default=["artifacts/reproduce"], show_default=True,
              type=click.Path(path_type=Path), help="A run directory or a folder of them (repeatable).")
@click.option("--tables", "table_root", default="artifacts", show_default=True, type=click.Path(path_type=Path),
              help="A penalty table or a folder whose *.parquet files are penalty tables.")
@click.option("--out", default="artifacts/report", show_default=True, type=click.Path(path_type=Path),
              help="Where REPORT.md, the CSVs and figures go.")
@click.option("--profile", help="Only the runs this reproduce profile planned (their reproduce.json), e.g. cpu; "
                                "default: every run, the newest per task and algorithm.")
@click.option("--readme", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Instead of a report: rewrite this file's results block (README.md's) from the committed runs under "
                   "its folder's docs/results/ (geo_reproduce/report/readme.py names them); `make results`.")
@cli_errors
def cli(run_roots: tuple[Path, ...], table_root: Path, out: Path, profile: str | None, readme: Path | None) -> None:
    if readme is not None:
        ctx = click.get_current_context()
        if given := [p.opts[0] for p in ctx.command.params
                     if p.name != "readme" and ctx.get_parameter_source(p.name) is not ParameterSource.DEFAULT]:
            raise UserError(f"--readme rewrites the results block from the committed runs it names; {', '.join(given)} "
                            "would be ignored: give --readme alone")
        from geo_reproduce.report.readme import rewrite

        print(f"{readme}: results block {'rewritten' if rewrite(readme) else 'unchanged'}")
        return
    tables = [table_root] if table_root.is_file() else sorted(table_root.glob("*.parquet"))
    runs = find_runs(run_roots, profile)
    if profile and not runs:  # a typo must not give an empty report
        raise UserError(f"no runs of profile {profile} under {', '.join(map(str, run_roots))}")
    command = ["python", "-m", "geo_reproduce.report", *(a for r in run_roots for a in ("--runs", str(r))),
               "--tables", str(table_root), "--out", str(out), *(["--profile", profile] if profile else [])]
    context = {"commands": [shlex.join(command)]}  # after each run's own (build_report: its reproduce stamp)
    if profile:  # a plan's profile: the note its own reports carry (what it cannot tell)
        context |= {"profile": profile, "note": PROFILES[profile].note if profile in PROFILES else ""}
    path = build_report(runs, tables, out, context=context, embeddings=embedding_loader(runs), datasets=dataset_loader)
    print(path)


def main(argv: list[str] | None = None) -> None:
    console_script(cli, "python -m geo_reproduce.report")(argv)  # a bad flag: one `error:` line, as every CLI here


if __name__ == "__main__":  # importable, so tests can call main()
    main()

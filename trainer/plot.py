"""`geo-plot`: one metric of geo-train runs by step, the mean over seeds with a band, from metrics.csv.

    geo-plot artifacts/runs/hopper-medium-replay-v2/geo-iql/beta5 artifacts/runs/hopper-medium-replay-v2/iql/* --metric score

Each run is one line (its mean over seeds at each step) and a shaded band (± the sample std over seeds,
ddof 1, what papers mean by ± over seeds; `--band minmax` for the seeds' range, `none` for no band).
Rows come from metrics.csv's eval phase (`--phase train` for losses). A run's label is its algo and folder name
(with its parents where two runs' would read alike).
"""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from geo_common.atomic import refuse_input
from geo_common.errors import UserError, cli_errors, console_script
from geo_common.run_dirs import refuse_inside_run
from trainer.run import RunDir
from trainer.runlock import run_files

BANDS = ("std", "minmax", "none")


def curve(run: str | Path, metric: str, phase: str = "eval") -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(steps [T], values [T, S] (NaN where a seed has no row), seeds) of one run's metric."""
    run_dir = RunDir(run)
    if not run_dir.metrics_path.is_file():
        raise UserError(f"{run}: not a geo-train run directory (no metrics.csv)")
    found = run_dir.curve(metric, phase)
    if found is None:
        known = ", ".join(sorted(run_dir.metric_names(phase))) or "none yet"
        raise UserError(f"{run}: no {phase} rows of {metric!r} in metrics.csv ({phase} metrics: {known})")
    return found


def band(values: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) per step over the seeds present."""
    mean = np.nanmean(values, axis=1)
    if kind == "minmax":
        return mean, np.nanmin(values, axis=1), np.nanmax(values, axis=1)
    if kind == "std":
        counts = np.sum(~np.isnan(values), axis=1)
        std = np.zeros_like(mean)
        many = counts > 1
        std[many] = np.nanstd(values[many], axis=1, ddof=1)
        return mean, mean - std, mean + std
    return mean, mean, mean


def _recorded(run: Path, key: str) -> str | None:
    """config.json's train.<key> (algo, dataset), or None where the run does not say."""
    try:
        return str(RunDir(run).recorded_config()["train"][key])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def labels(runs: list[Path]) -> list[str]:
    """Each run's legend entry: its algo and folder name, with as many parent folders as tell apart the runs that
    would read alike (runs/lam0.1/iql and runs/lam0.3/iql: "iql lam0.1/iql", "iql lam0.3/iql")."""
    parts = [Path(run).resolve().parts for run in runs]
    algos = [_recorded(run, "algo") for run in runs]
    depth = 1
    while depth < max(map(len, parts)) and len({(a, p[-depth:]) for a, p in zip(algos, parts)}) < len(set(parts)):
        depth += 1
    return [" ".join(filter(None, (a, "/".join(p[-depth:])))) for a, p in zip(algos, parts)]


def _datasets(runs: list[Path]) -> str:
    """The data the runs trained on, by the names their config.json records (a file by its own name)."""
    names = list(dict.fromkeys(Path(name).name for run in runs if (name := _recorded(run, "dataset")) is not None))
    return ", ".join(names) if len(names) <= 2 else f"{len(names)} datasets"


# A run's own headline metric where none is asked for: MuJoCo's normalised score, sepsis's exact survival.
DOMAIN_METRICS = ("score", "true_survival")


def default_metric(run: str | Path, phase: str = "eval") -> str:
    """The first of DOMAIN_METRICS the run logged in `phase` (losses for train), else "score" (whose error lists what is there)."""
    names = RunDir(run).metric_names(phase) if RunDir(run).metrics_path.is_file() else set()
    candidates = DOMAIN_METRICS if phase == "eval" else ("q_loss", "actor_loss")
    return next((m for m in candidates if m in names), candidates[0])


def plot_runs(runs: list[str | Path], metric: str | None = None, out: str | Path | None = None, phase: str = "eval",
              kind: str = "std") -> Path:
    """Draw every run's mean ± band over seeds per step into one figure (PNG, PDF or SVG by --out's suffix); return its path. `metric` defaults to the
    first run's domain metric (score, or true_survival on sepsis)."""
    from geo_common.figures import figure_format, finish_axes, panel_title, pyplot, save_figure, steps_axis

    if kind not in BANDS:
        raise UserError(f"--band {kind!r}: expected one of {', '.join(BANDS)}")
    metric = metric or default_metric(runs[0], phase)
    curves = [(Path(run), *curve(run, metric, phase)) for run in runs]  # every run checked before drawing
    target = Path(out) if out else Path(runs[0]) / f"{metric}.png"
    refuse_input(target, [f for run in runs for f in run_files(run)], "--out")  # e.g. --out RUN/metrics.csv
    if target.resolve().parent not in {Path(run).resolve() for run in runs}:  # the one exception: a plotted run's own top
        refuse_inside_run(target, "--out")  # folder, as the default RUN/<metric>.png; never another run's, nor checkpoints/
    figure_format(target)  # before drawing: a known suffix, and no file of someone else's replaced
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (run, steps, values, seeds), label in zip(curves, labels([c[0] for c in curves])):
        mean, low, high = band(values, kind)
        (line,) = ax.plot(steps, mean, marker="o" if len(steps) < 30 else None, ms=3,
                          label=f"{label} ({len(seeds)} seed{'s' if len(seeds) != 1 else ''})")
        if kind != "none":
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    what = {"std": "mean ± std over seeds", "minmax": "mean, min–max over seeds", "none": "mean over seeds"}[kind]
    ax.set(xlabel="step", ylabel=metric)
    panel_title(ax, f"{metric} ({phase}): {what}", *([data] if (data := _datasets([c[0] for c in curves])) else []))
    steps_axis(ax)
    finish_axes(ax)
    return save_figure(fig, target)


@click.command(context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(package_name="geo-pessimism", prog_name="geo-plot")
@click.argument("runs", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--metric", help="Which metric of metrics.csv (eval: score, return, length, ood_distance; sepsis: true_survival, agreement, ...). Default: the run's own, score on MuJoCo, true_survival on sepsis (train: q_loss).")
@click.option("--phase", type=click.Choice(("eval", "train")), default="eval", help="metrics.csv rows to read (train: losses).")
@click.option("--band", "kind", type=click.Choice(BANDS), default="std", help="The shaded band: ± sample std over seeds, the seeds' min–max, or none.")
@click.option("--out", type=click.Path(dir_okay=False), help="Figure to write, .png, .pdf or .svg (default: <first RUN>/<metric>.png).")
@cli_errors
def main(runs, metric, phase, kind, out) -> None:
    """Plot METRIC of one or more geo-train run directories by step: each run's mean over seeds with a band."""
    click.echo(plot_runs(list(runs), metric, out, phase, kind))


entry = console_script(main, "geo-plot")  # the console entry point: click's usage errors are one `error:` line too

if __name__ == "__main__":
    entry()

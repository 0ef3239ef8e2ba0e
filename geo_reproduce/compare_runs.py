"""Compare run directories trained on one schedule, seed set against seed set: bf16 vs fp32, or λ_base values.

    python -m geo_reproduce.compare_runs fp32=RUN bf16=RUN [--baseline fp32] [--step N] [--out DIR]
    python -m geo_reproduce.compare_runs λ0=IQL_RUN λ0.1=RUN λ0.3=RUN λ1=RUN --baseline λ0 --out DIR

The runs must share dataset, seeds and step budget (so their schedules, e.g. IQL's cosine actor lr,
agree), or, with --any-budget, only dataset and seeds (CQL's 20,000-step run against IQL's 200,000-step
one at step 20,000: each at that step of its own schedule, said in the output); the script prints what
else differs between them (algorithm, precision, λ_base). At
evaluation step N (default: the last one every run evaluated, so unfinished runs compare too) it
reports per run the evaluation metric (--metric: score for MuJoCo, e.g. true_survival for sepsis), its
best up to N and the mean Q logged at N, each as an IQM with a
95% stratified-bootstrap CI over seeds, and for every other run the CI of its difference from the
baseline (the first run unless --baseline) with P(run > baseline). "Within seed noise": the CI of the
difference contains 0; with fewer than 4 seeds a run (or a NaN score) nothing is decided ("not tested", as the
report's rule: pairs.MIN_SEEDS). A run given twice, or a folder that is no run, is refused; an unfinished run is
said so. Writes comparison.csv, curves.png (IQM learning curves with bootstrap bands) and runs.json under --out,
never inside a run directory.
"""
from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from geo_common.atomic import write_text_atomic
from geo_common.errors import UserError, cli_errors, console_script
from geo_common.figures import pyplot, save_figure, steps_axis
from geo_common.run_dirs import refuse_inside_run
from geo_reproduce import stats
from geo_reproduce.report.pairs import evaluated_steps, scores_unfit
from geo_reproduce.report.runs import Run, load_run
from geo_reproduce.report.tables import csv_text

SHARED = ("dataset", "seeds", "steps")  # a schedule: runs that differ here are not comparable step by step
COLUMNS = ["step", "quantity", "run", "iqm", "iqm_low", "iqm_high", "delta", "delta_low", "delta_high",
           "p_improvement", "p_low", "p_high", "within_noise"]
OUTPUTS = ("comparison.csv", "curves.png", "runs.json")


def at_step(curve, step: int) -> np.ndarray:
    """Per-seed value of a curve at `step` (train metrics: the last log at or before it)."""
    steps, values = curve
    return values[np.flatnonzero(steps <= step)[-1]]


def evaluated_at(evals: dict, step: int | None) -> int:
    """The evaluation step to compare at: `step` if every run evaluated there (another step's score must not stand
    in for it), else the last step every run evaluated; a UserError when there is none."""
    common = set.intersection(*(evaluated_steps(curve) for curve in evals.values()))
    if step is None:
        if not common:
            raise UserError("no evaluation step every run has (each run's every seed evaluated there)")
        return max(common)
    if step not in common:
        raise UserError(f"--step {step}: not an evaluation step of every run (all of them evaluated at: "
                        f"{', '.join(f'{s:,}' for s in sorted(common)) or 'no common step'})")
    return step


def best_until(curve, step: int) -> np.ndarray:
    steps, values = curve
    return values[steps <= step].max(axis=0)


def labelled(specs: tuple[str, ...]) -> dict[str, Path]:
    """{label: run directory} of LABEL=RUN arguments; a malformed one, a label given twice or a path that is no run
    is an error (a second run of one label would silently replace the first)."""
    runs: dict[str, Path] = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise UserError(f"{spec!r}: expected LABEL=RUN_DIR")
        if label in runs:
            raise UserError(f"label {label!r} given twice ({runs[label]} and {path}): one label per run")
        if twice := next((other for other, seen in runs.items() if seen.resolve() == Path(path).resolve()), None):
            raise UserError(f"{path} is given twice ({twice} and {label}): a run compared with itself says nothing")
        runs[label] = Path(path)
    if missing := [f"{label}={path}" for label, path in runs.items() if not path.exists()]:
        raise UserError(f"no such folder: {', '.join(missing)}")
    if strays := [f"{label}={path}" for label, path in runs.items() if not (path / "config.json").is_file()]:
        raise UserError(f"not a run directory (no config.json): {', '.join(strays)}")
    return runs


def setting(run: Run, key: str):
    """From config.json, which a run writes first: the dataset by its fingerprint, the rest as resolved (a
    value from a task file is in "settings"; what no setting covers, e.g. the algorithm, as flagged)."""
    if key == "dataset":
        return run.config["dataset"]["fingerprint"]
    return run.config["settings"].get(key, run.config["train"].get(key))


def described(run: Run) -> str:
    """What may differ between compared runs, as each ran: the precision computed, the λ_base its penalty used."""
    return f"algo {run.algo}, precision {run.precision}, lambda_base {run.lambda_base if run.lambda_base is not None else '— (no penalty)'}"


def check_out(out: Path) -> None:
    """A comparison replaces only a comparison's files: where --out holds one of OUTPUTS, its comparison.csv must be
    ours (COLUMNS its first line). Before anything is written."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: not a folder (nothing was written)")
    refuse_inside_run(out / "comparison.csv", "--out")  # a run's folder (the compared runs' own too) holds its files only
    found = [name for name in OUTPUTS if (out / name).exists()]
    csv = out / "comparison.csv"
    ours = csv.is_file() and csv.read_text(errors="replace").partition("\n")[0] == ",".join(COLUMNS)
    if found and not ours:
        raise UserError(f"cannot write a comparison into {out}: it holds {', '.join(found)} but no comparison of ours "
                        "(comparison.csv); nothing was written: choose another --out")


@click.command(help=__doc__.splitlines()[0], context_settings={"show_default": True})
@click.argument("specs", nargs=-1, required=True, metavar="LABEL=RUN...")
@click.option("--baseline", help="The label every other run is compared with (default: the first).")
@click.option("--metric", default="score", help="The evaluation metric compared.")
@click.option("--step", type=click.IntRange(min=0), help="The evaluation step to compare at (default: the last every run evaluated).")
@click.option("--out", type=click.Path(path_type=Path), default=Path("artifacts/comparison"),
              help="Where comparison.csv, curves.png and runs.json go.")
@click.option("--any-budget", is_flag=True, help="Compare runs of different step budgets, each at the step of its own "
              "schedule (e.g. CQL's 20,000-step run with IQL's 200,000-step run at step 20,000).")
@cli_errors
def cli(specs: tuple[str, ...], baseline: str | None, metric: str, step: int | None, out: Path, any_budget: bool) -> None:
    paths = labelled(specs)
    check_out(out)
    runs = {label: load_run(path) for label, path in paths.items()}
    baseline = baseline or next(iter(runs))
    if baseline not in runs:
        raise UserError(f"--baseline {baseline}: not one of {', '.join(runs)}")
    for key in SHARED[:2] if any_budget else SHARED:
        if len({json.dumps(setting(r, key)) for r in runs.values()}) > 1:
            hint = " (--any-budget compares them at one step of their own schedules)" if key == "steps" else ""
            raise UserError(f"the runs differ in {key}: {({label: setting(r, key) for label, r in runs.items()})}{hint}")

    evals = {label: r.curve(metric) for label, r in runs.items()}  # each metrics.csv read twice: eval, train
    q_means = {label: r.curve("q_mean", phase="train") for label, r in runs.items()}
    if missing := [label for label, curve in evals.items() if curve is None]:
        raise UserError(f"no {metric} evaluations in {', '.join(missing)}")
    step = evaluated_at(evals, step)
    dataset, seeds, budget = runs[baseline].config["train"]["dataset"], setting(runs[baseline], "seeds"), setting(runs[baseline], "steps")
    budgets = {label: setting(r, "steps") for label, r in runs.items()}
    schedule = (f"a {budget:,}-step schedule" if len(set(budgets.values())) == 1 else
                "each run's own schedule (" + ", ".join(f"{label} {b:,} steps" for label, b in budgets.items()) + ")")
    print(f"{dataset}, {len(seeds)} seeds, at step {step:,} of {schedule}; baseline {baseline}")
    for label, run in runs.items():
        unfinished = "" if run.finished else f"; unfinished: {run.summary.get('steps_done') or 0:,} of {setting(run, 'steps'):,} steps"
        print(f"  {label}: {run.path} ({described(run)}{unfinished})")
    quantities = {
        metric: {label: at_step(curve, step) for label, curve in evals.items()},
        f"best {metric}": {label: best_until(curve, step) for label, curve in evals.items()},
    }
    if all(curve is not None for curve in q_means.values()):  # BC learns no Q
        quantities["mean Q"] = {label: at_step(curve, step) for label, curve in q_means.items()}
    rows = []
    for name, values in quantities.items():
        est = stats.interval_estimates(values)
        print(f"  {name}")
        for label in runs:
            row = [step, name, label, *(round(getattr(est[label]["iqm"], a), 4) for a in ("point", "low", "high"))]
            line = f"    {label:<8} IQM {est[label]['iqm']}"
            if label == baseline:
                row += [""] * 7
            else:
                delta = stats.difference(values[label], values[baseline])
                better = stats.probability_of_improvement(values[label], values[baseline])
                # As the report: below MIN_SEEDS a bootstrap CI decides null pairs far too often (one seed: zero width)
                unfit = scores_unfit(values[label], values[baseline])
                within = "" if unfit else delta.low <= 0 <= delta.high
                row += [round(delta.point, 4), round(delta.low, 4), round(delta.high, 4),
                        round(better.point, 3), round(better.low, 3), round(better.high, 3), within]
                said = f"not tested: {unfit}" if unfit else "within seed noise" if within else "BEYOND seed noise"
                line += f"  − {baseline} {delta}  P(>) {better}  {said}"
            rows.append(row)
            print(line)

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for (label, (steps, per_seed)), color in zip(evals.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        iqm, low, high = stats.curve_bands(per_seed)
        ax.plot(steps, iqm, color=color, label=label, marker="o", markersize=3)
        ax.fill_between(steps, low, high, color=color, alpha=0.2)
    algos = "/".join(dict.fromkeys(r.algo for r in runs.values()))
    steps_text = f"{budget:,} steps" if len(set(budgets.values())) == 1 else "budgets " + "/".join(f"{b:,}" for b in budgets.values())
    ax.set_title(f"{algos} on {dataset}, {len(seeds)} seeds, {steps_text}: {metric} IQM, 95% bootstrap band", fontsize=8)
    ax.set_xlabel("gradient steps")
    steps_axis(ax)
    ax.set_ylabel("D4RL normalised score" if metric == "score" else metric)
    ax.legend(fontsize=8)
    # The figure first: it is the one write that can still refuse (a PNG of someone else's), before the CSV changes.
    save_figure(fig, out / "curves.png")
    write_text_atomic(out / "comparison.csv", csv_text(COLUMNS, rows))
    write_text_atomic(out / "runs.json", json.dumps({label: str(r.path) for label, r in runs.items()}, indent=2) + "\n")
    print(f"wrote {out / 'comparison.csv'} and {out / 'curves.png'}")


main = console_script(cli, "python -m geo_reproduce.compare_runs")  # a bad flag: one `error:` line, as every CLI here

if __name__ == "__main__":
    main()

"""Choose Geo-IQL's λ_base and IQL's β for icu-sepsis-v2 on the validation patients; report the choices on the test patients.

    python -m geo_reproduce.sweep_sepsis_lambda --lambdas 0.003,0.01,0.03,0.1,0.3 --betas 1,2,3,5,10 \\
        --steps 3000 --seeds 0,1,2 --jobs 2 [--out artifacts/sweeps/sepsis-select] [--report-seeds 3,4,5]

Budget: Geo-IQL gets one candidate per λ_base (at the configured β, trainer/configs/icu-sepsis.toml [iql]),
IQL one per β; both lists must be equally long, and every candidate trains the same steps on the same
seeds (all seeds batched, one geo-build table: the trainer rescales P to each λ_base). The configured
IQL (λ = 0, the configured β) is the baseline row; when that β is among --betas it is the same run.

Selection rule (`choose`): for each algorithm, the candidate with the highest mean over seeds of
`--select-by` (default wis_survival) on split 1, the validation patients; a tie (means within 1e-9)
goes to the higher mean split-1 agreement, then to the smaller hyperparameter value (the one closer to
the clinicians: less penalty, weaker advantage weighting). Only then is split 2 read: the chosen Geo-IQL,
the chosen IQL and the baseline are evaluated on the test patients (with --report-seeds, retrained on
those other seeds first, so the reported numbers carry no winner's curse from the choice).

Why it cannot read split 2: training runs with no evaluator (env "none": no metric of any split is
computed while training); the selection step (`selection_step`) evaluates only through
`validation_metrics`, which builds `SepsisEvaluator(..., split=VALIDATION)` and nothing else; the test
evaluators are built in `report_step`, which main calls once `choose` has fixed the choice and
selection.json records it (tests/test_sepsis_selection.py records every split an evaluator is built for).

Why wis_survival, estimated from the validation patients' stays: true_survival is the exact survival in
the ICU-Sepsis MDP of the policy at each state's cluster centre and reads no patient rows, so it is the
same number on split 1 and split 2 — the reported metric itself, an oracle an offline study does not
have. Selecting by it (`--select-by true_survival`) would report the best of each algorithm's
candidates on the metric that chose it.

Resumable: each candidate's run (artifacts: OUT/runs/<name>/) checkpoints as it trains and its split-1
metrics are written to OUT/validation/<name>.json as it finishes; a rerun skips finished candidates and
resumes interrupted runs. --jobs N runs N candidates at once, each in its own single-thread process.
Writes OUT/selection.json (the rule, the split-1 table, the choice), OUT/test/<name>.json and
OUT/results.{json,md}.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import shutil
import time
from pathlib import Path

import click
import numpy as np

from geo_common.atomic import write_text_atomic
from geo_common.errors import UserError, cli_errors, console_script
from geo_common.seeds import seeds_option
from geo_data.transitions import DISCRETE
from trainer.sepsis_eval import TEST, VALIDATION, SepsisEvaluator

DATASET = "icu-sepsis-v2"
TIE = 1e-9  # means closer than this are a tie
COLUMNS = ("true_survival", "true_survival_softmax", "wis_survival", "delta_q", "delta_q_common", "agreement",
           "terminal_agreement", "entropy", "vaso_deviation", "fluid_deviation", "extreme_agreement")
SELECT_BY = "wis_survival"  # the default selection metric: see the docstring
SELECTABLE = ("true_survival", "true_survival_softmax", "wis_survival", "agreement", "terminal_agreement",
              "delta_q_common")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One configuration: Geo-IQL at a λ_base, or IQL at a β."""

    algo: str  # "geo-iql" | "iql"
    beta: float
    lambda_base: float | None = None  # geo-iql only

    @property
    def value(self) -> float:
        """The hyperparameter under selection: λ_base for Geo-IQL, β for IQL."""
        return self.lambda_base if self.algo == "geo-iql" else self.beta

    @property
    def name(self) -> str:
        return f"geo-iql-lambda-{self.lambda_base:g}" if self.algo == "geo-iql" else f"iql-beta-{self.beta:g}"


@dataclasses.dataclass(frozen=True)
class Budget:
    table: str
    steps: int
    seeds: tuple[int, ...]
    out: str
    threads: int = 1


def configured_beta() -> float:
    """IQL's β for icu-sepsis-v2 as trainer/configs/icu-sepsis.toml gives it (CORL's 3.0)."""
    from trainer.algos import algorithm_class
    from trainer.config import resolve

    return float(resolve("iql", algorithm_class(DISCRETE, "iql").Config, DATASET).algo_cfg.beta)


def make_candidates(lambdas, betas, base_beta: float) -> tuple[list[Candidate], list[Candidate], Candidate]:
    """(Geo-IQL's candidates, IQL's candidates, the baseline): the same number for each algorithm."""
    lambdas, betas = [float(x) for x in lambdas], [float(x) for x in betas]
    if len(lambdas) != len(betas):
        raise UserError(f"equal selection budgets: {len(lambdas)} λ_base candidates but {len(betas)} β candidates")
    if len(set(lambdas)) != len(lambdas) or len(set(betas)) != len(betas) or not lambdas:
        raise UserError("--lambdas and --betas: distinct values, at least one each")
    if any(not (np.isfinite(x) and x > 0) for x in lambdas + betas):
        raise UserError("every λ_base and β candidate must be > 0 (λ = 0 is the IQL baseline, always run)")
    geo = [Candidate("geo-iql", base_beta, lam) for lam in sorted(lambdas)]
    iql = [Candidate("iql", b) for b in sorted(betas)]
    return geo, iql, Candidate("iql", base_beta)


# --- training (no evaluator: no metric of any split while training) ------------------------------------

def train_candidate(c: Candidate, budget: Budget, seeds: tuple[int, ...] | None = None) -> Path:
    """The candidate's finished run directory: trained now, resumed from its last checkpoint, or as found."""
    from trainer.run import RunDir
    from trainer.runlock import RunLock
    from trainer.loop import TrainConfig, train

    seeds = tuple(seeds or budget.seeds)
    tag = "" if seeds == tuple(budget.seeds) else "-seeds-" + "_".join(map(str, seeds))
    path = Path(budget.out) / "runs" / (c.name + tag)
    summary = path / "summary.json"
    if summary.exists() and json.loads(summary.read_text()).get("finished"):
        return path
    run = RunDir(path)
    if run.config_path.exists():
        if (run.checkpoints / "latest.pt").exists() or run.step_checkpoints():
            train(TrainConfig(resume=str(path), progress=False, threads=budget.threads))
            return path
        with RunLock(path):  # a UserError if another process holds it; else nothing to resume: start again
            pass
        shutil.rmtree(path)
    overrides = (f"{'geo-iql' if c.algo == 'geo-iql' else 'iql'}.beta={c.beta!r}",)
    train(TrainConfig(penalties=budget.table, algo=c.algo, lambda_base=c.lambda_base, steps=budget.steps,
                      eval_every=budget.steps, seeds=seeds, out=str(path), env="none", progress=False,
                      checkpoint_every=max(1, budget.steps // 4), log_every=max(1, min(1000, budget.steps)),
                      threads=budget.threads, overrides=overrides))
    return path


def _evaluate(run_dir: Path, split: int) -> dict:
    """Every sepsis metric of a finished run on one split: {metric: [per seed]}."""
    from geo_data.registry import load_dataset
    from trainer.policy import load_policy
    from trainer.run import RunDir

    run = RunDir(run_dir)
    config = run.read_config()
    seeds = [int(s) for s in config["train"]["seeds"]]
    policy = load_policy(run_dir, seeds[0])  # its .algo is the whole seed ensemble
    transitions = load_dataset(run.dataset_where(config))
    if transitions.fingerprint != config["dataset"]["fingerprint"]:
        raise UserError(f"{run_dir} trained on another {transitions.where} (fingerprint {config['dataset']['fingerprint']})")
    evaluator = SepsisEvaluator(transitions, policy.obs_mean, policy.obs_std, seeds, "cpu", split=split,
                                discount=config["hyperparameters"].get("discount"))
    out = evaluator.evaluate(policy.algo, policy.step)
    return {k: np.asarray(v, dtype=np.float64).tolist() for k, v in out.items()}


def validation_metrics(run_dir: Path) -> dict:
    """The selection step's only evaluation: split 1, the validation patients."""
    return _evaluate(run_dir, VALIDATION)


def report_metrics(run_dir: Path) -> dict:
    """The report's evaluation: split 2, the test patients. Called only by report_step."""
    return _evaluate(run_dir, TEST)


# --- the selection step: split 1 only -----------------------------------------------------------------

def _record(c: Candidate, budget: Budget) -> dict:
    return {"candidate": dataclasses.asdict(c), "name": c.name, "steps": budget.steps, "seeds": list(budget.seeds)}


def validate(c: Candidate, budget: Budget) -> dict:
    """Train one candidate and score it on split 1; written to OUT/validation/<name>.json (a rerun reads it)."""
    path = Path(budget.out) / "validation" / f"{c.name}.json"
    if path.exists():
        row = json.loads(path.read_text())
        if (row["steps"], row["seeds"]) != (budget.steps, list(budget.seeds)):
            raise UserError(f"{path} is from another budget ({row['steps']} steps, seeds {row['seeds']}): use another --out")
        return row
    t0 = time.perf_counter()
    metrics = validation_metrics(train_candidate(c, budget))
    row = {**_record(c, budget), "split": VALIDATION, "seconds": round(time.perf_counter() - t0, 1), "metrics": metrics}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(row, indent=2) + "\n")
    return row


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def selection_step(candidates: list[Candidate], budget: Budget, jobs: int = 1) -> dict[str, dict]:
    """Every candidate's split-1 row, by name; `jobs` candidates at a time, each in its own process."""
    rows: dict[str, dict] = {}
    if jobs <= 1:
        for c in candidates:
            rows[c.name] = validate(c, budget)
            print(_progress(rows[c.name]), flush=True)
        return rows
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init,
                                                initargs=(budget.threads,)) as pool:
        futures = {pool.submit(validate, c, budget): c for c in candidates}
        for f in concurrent.futures.as_completed(futures):
            row = f.result()
            rows[row["name"]] = row
            print(_progress(row), flush=True)
    return {c.name: rows[c.name] for c in candidates}


def _progress(row: dict) -> str:
    m = row["metrics"]
    return (f"{row['name']}: split-1 true_survival {np.mean(m['true_survival']):.4f}, "
            f"agreement {np.mean(m['agreement']):.4f} ({row.get('seconds', 0):.0f} s)")


def choose(candidates: list[Candidate], rows: dict[str, dict], metric: str = SELECT_BY) -> Candidate:
    """The selection rule: highest mean `metric` over seeds in the rows (split 1); ties (within 1e-9) to the
    higher mean agreement, then to the smaller hyperparameter value."""
    if not candidates:
        raise ValueError("nothing to choose from")
    for c in candidates:
        if rows[c.name].get("split") != VALIDATION:
            raise ValueError(f"{c.name}: selection reads split-1 rows only, got split {rows[c.name].get('split')}")

    def mean(c: Candidate, key: str) -> float:
        return float(np.mean(rows[c.name]["metrics"][key]))

    best = max(mean(c, metric) for c in candidates)
    tied = [c for c in candidates if mean(c, metric) >= best - TIE]
    best_agreement = max(mean(c, "agreement") for c in tied)
    tied = [c for c in tied if mean(c, "agreement") >= best_agreement - TIE]
    return min(tied, key=lambda c: c.value)


# --- the report: split 2, after the choice ------------------------------------------------------------

def report_step(chosen: list[tuple[str, Candidate]], budget: Budget, report_seeds: tuple[int, ...] | None) -> dict[str, dict]:
    """Split-2 metrics of the chosen configurations (and the baseline), by label."""
    rows = {}
    for label, c in chosen:
        seeds = tuple(report_seeds or budget.seeds)
        path = Path(budget.out) / "test" / (c.name + ("" if seeds == tuple(budget.seeds) else "-seeds-" + "_".join(map(str, seeds))) + ".json")
        if path.exists():
            rows[label] = json.loads(path.read_text())
            continue
        metrics = report_metrics(train_candidate(c, budget, seeds))
        rows[label] = {**_record(c, budget), "seeds": list(seeds), "split": TEST, "metrics": metrics}
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(rows[label], indent=2) + "\n")
    return rows


def _cell(values) -> str:
    v = np.asarray(values, dtype=np.float64)
    std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return f"{v.mean():.4f} ± {std:.4f}"


def _table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| configuration | " + " | ".join(COLUMNS) + " |", "|" + " --- |" * (len(COLUMNS) + 1)]
    for label, row in rows:
        m = row["metrics"]
        lines.append(f"| {label} | " + " | ".join(_cell(m[k]) if k in m else "—" for k in COLUMNS) + " |")
    return "\n".join(lines)


def run_sweep(lambdas, betas, budget: Budget, jobs: int = 1, metric: str = SELECT_BY,
              report_seeds: tuple[int, ...] | None = None, base_beta: float | None = None) -> dict:
    """Selection on split 1, then the report on split 2; returns what results.json holds."""
    if metric not in SELECTABLE:
        raise UserError(f"--select-by {metric!r}: expected one of {', '.join(SELECTABLE)}")
    base_beta = configured_beta() if base_beta is None else float(base_beta)
    geo, iql, baseline = make_candidates(lambdas, betas, base_beta)
    out = Path(budget.out)

    # 1. Selection: split 1 only.
    rows = selection_step(geo + iql, budget, jobs)
    chosen_geo, chosen_iql = choose(geo, rows, metric), choose(iql, rows, metric)
    rule = (f"per algorithm, the highest mean {metric} over seeds {list(budget.seeds)} on split 1 (validation), "
            f"{budget.steps} steps; ties within {TIE:g} to the higher mean split-1 agreement, then the smaller value")
    selection = {"rule": rule, "select_by": metric, "steps": budget.steps, "seeds": list(budget.seeds),
                 "base_beta": base_beta, "chosen": {"geo-iql": chosen_geo.name, "iql": chosen_iql.name},
                 "validation": rows}
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "selection.json", json.dumps(selection, indent=2) + "\n")
    validation_md = _table([(name, row) for name, row in rows.items()])
    print(f"\nsplit 1 (validation), {rule}:\n{validation_md}\nchosen: {chosen_geo.name}, {chosen_iql.name}\n", flush=True)

    # 2. Report: split 2, for the fixed choice only.
    report = report_step([(f"Geo-IQL (λ_base = {chosen_geo.lambda_base:g}, chosen)", chosen_geo),
                          (f"IQL (β = {chosen_iql.beta:g}, chosen)", chosen_iql),
                          (f"IQL (β = {base_beta:g}, configured; λ = 0)", baseline)], budget, report_seeds)
    test_md = _table(list(report.items()))
    seeds = list(report_seeds or budget.seeds)
    md = (f"## Selection on split 1 (validation)\n\n{rule}.\n\n{validation_md}\n\n"
          f"## The choices on split 2 (test), seeds {seeds}\n\n{test_md}\n")
    print(test_md)
    results = {**{k: v for k, v in selection.items() if k != "validation"}, "report_seeds": seeds, "test": report}
    write_text_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_text_atomic(out / "results.md", md)
    return results


def _floats(ctx, param, value: str) -> list[float]:
    """click callback: comma-separated finite numbers (float('nan') would train, and every comparison lose)."""
    try:
        values = [float(x) for x in value.split(",")]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected comma-separated numbers, e.g. 0.01,0.1") from None
    if not all(math.isfinite(v) for v in values):
        raise click.BadParameter(f"{value!r}: expected finite numbers")
    return values


@click.command(help=__doc__.splitlines()[0], context_settings={"show_default": True})
@click.option("--lambdas", default="0.003,0.01,0.03,0.1,0.3", callback=_floats, help="Geo-IQL's λ_base candidates.")
@click.option("--betas", default="1,2,3,5,10", callback=_floats, help="IQL's β candidates (as many as --lambdas).")
@click.option("--steps", type=click.IntRange(min=1), default=3000, help="Training steps of each candidate.")
@click.option("--seeds", default="0,1,2", callback=seeds_option, help="Comma-separated seeds of the selection.")
@click.option("--report-seeds", callback=seeds_option, help="Retrain the choices on these seeds for the split-2 report.")
@click.option("--select-by", default=SELECT_BY, type=click.Choice(SELECTABLE), help="The split-1 metric that chooses.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, help="Candidates at once, one single-thread process each.")
@click.option("--threads", type=click.IntRange(min=1), default=1, help="torch threads per process (1 is fastest on a shared box).")
@click.option("--table", help="geo-build table (default: artifacts/icu-sepsis-v2-k10-a0.3.parquet, built if missing).")
@click.option("--out", default="artifacts/sweeps/sepsis-select", help="Where the runs, results.json and results.md go.")
@cli_errors
def cli(lambdas, betas, steps, seeds, report_seeds, select_by, jobs, threads, table, out) -> None:
    if table is None:
        from penalty_builder.build import build_table, default_table_path

        table = default_table_path(DATASET, 10, 0.3)
        if not table.exists():
            build_table(DATASET)
    budget = Budget(table=str(table), steps=steps, seeds=seeds, out=out, threads=threads)
    run_sweep(lambdas, betas, budget, jobs, select_by, report_seeds)


main = console_script(cli, "python -m geo_reproduce.sweep_sepsis_lambda")  # one `error:` line, as every CLI here

if __name__ == "__main__":
    main()

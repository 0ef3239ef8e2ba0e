"""`make reproduce`'s report: the paper's tables with its numbers beside ours, claim verdicts, figures.

Reads only run directories (the contract of ARCHITECTURE.md: config.json, metrics.csv, summary.json,
plus reproduce's stamp `reproduce.json` when present) and penalty tables (geo_data.table). It never
imports the trainer, so any runs that keep the contract can be reported.

    python -m trainer.report --runs artifacts/reproduce --tables artifacts --out artifacts/report
"""
from __future__ import annotations

import csv
import io
import json
import platform
import re
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from geo_data.atomic import write_text_atomic
from geo_data.figures import pyplot, save_figure
from geo_data.table import PenaltyTable, read_table
from trainer import stats
from trainer.task_files import paper_results_path

PAPER_RESULTS = paper_results_path()
ALGOS = ("bc", "cql", "iql", "geo-iql")
ALGO_NAMES = {"bc": "BC", "cql": "CQL", "iql": "IQL", "geo-iql": "Geo-IQL"}
ALGO_COLORS = {"bc": "tab:gray", "cql": "tab:blue", "iql": "tab:orange", "geo-iql": "tab:green"}
MUJOCO_TASKS = ("halfcheetah-medium-replay", "hopper-medium-replay", "walker2d-medium-replay")
SEPSIS_TASK = "icu-sepsis"
TABLE2_METRICS = ("agreement", "p_clinician_action", "kl_divergence", "delta_q", "entropy", "terminal_agreement")
TABLE3_METRICS = ("vaso_deviation", "fluid_deviation", "extreme_agreement")
METRIC_NAMES = {
    "agreement": "P-C Agr.", "p_clinician_action": "P(Clin. Act.)", "kl_divergence": "KL-Div.",
    "delta_q": "ΔQ", "entropy": "Entropy", "terminal_agreement": "Term. Agr.",
    "vaso_deviation": "Vaso. Dev.", "fluid_deviation": "Fluids Dev.", "extreme_agreement": "Ext. Agr.",
}
WIS_METRIC = "wis_survival"
PACKAGES = ("numpy", "torch", "faiss-cpu", "pyarrow", "gymnasium", "mujoco", "stable-baselines3", "icu-sepsis", "matplotlib")


# ----------------------------------------------------------------------------- runs

@dataclass
class Run:
    """One run directory: a (dataset, algorithm) trained over several batched seeds."""

    path: Path
    summary: dict[str, Any]
    config: dict[str, Any]
    stamp: dict[str, Any]  # reproduce.json: profile, budget, dataset provenance, command

    @property
    def algo(self) -> str:
        return str(self.summary.get("algo") or self.config.get("train", {}).get("algo"))

    @property
    def dataset(self) -> str:
        return str(self.summary.get("dataset") or self.config.get("train", {}).get("dataset"))

    @property
    def task(self) -> str:
        return task_of(self.dataset)

    @property
    def seeds(self) -> list[int]:
        return list(self.summary.get("seeds") or [])

    def stat(self, name: str) -> Stat | None:
        entry = self.summary.get("metrics", {}).get(name)
        if entry is None:
            return None
        return Stat(_float(entry["mean"]), _float(entry["std"]), [_float(v) for v in entry["per_seed"]])

    def curve(self, metric: str, phase: str | None = "eval") -> tuple[np.ndarray, np.ndarray] | None:
        """(steps [T], values [T, seeds]) of one metric from metrics.csv; None if never logged."""
        return read_curve(self.path / "metrics.csv", metric, phase, self.seeds)


@dataclass
class Stat:
    mean: float
    std: float
    per_seed: list[float] = field(default_factory=list)

    def scaled(self, factor: float) -> Stat:
        return Stat(self.mean * factor, self.std * factor, [v * factor for v in self.per_seed])


def _float(value: float | None) -> float:
    """summary.json writes a non-finite value as null."""
    return float("nan") if value is None else float(value)


def task_of(dataset: str) -> str:
    """'hopper-medium-replay' for 'hopper-medium-replay-v2', '...-gen', '...-gen-cap20000', a file path."""
    name = Path(dataset).name
    name = re.sub(r"\.(hdf5|h5|npz)$", "", name)
    return re.sub(r"-(v\d+|gen)(-.*)?$", "", name)


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def load_run(path: Path) -> Run:
    return Run(path, _read_json(path / "summary.json"), _read_json(path / "config.json"), _read_json(path / "reproduce.json"))


def find_runs(roots: Iterable[Path]) -> list[Run]:
    """Every run under the roots (a run directory or a folder of them); the newest per (task, algo) wins."""
    runs: dict[tuple[str, str], Run] = {}
    found = []
    for root in roots:
        root = Path(root)
        found += [root] if (root / "summary.json").is_file() else sorted(p.parent for p in root.rglob("summary.json"))
    for path in sorted(found, key=lambda p: (p / "summary.json").stat().st_mtime):
        run = load_run(path)
        runs[(run.task, run.algo)] = run
    return list(runs.values())


def read_curve(csv_path: Path, metric: str, phase: str | None, seeds: list[int]) -> tuple[np.ndarray, np.ndarray] | None:
    if not csv_path.is_file():
        return None
    by_step: dict[int, dict[int, float]] = {}
    with csv_path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row["metric"] == metric and (phase is None or row["phase"] == phase):
                by_step.setdefault(int(float(row["step"])), {})[int(row["seed"])] = float(row["value"])
    if not by_step:
        return None
    seeds = seeds or sorted({s for values in by_step.values() for s in values})
    steps = np.array(sorted(by_step))
    values = np.array([[by_step[t].get(s, np.nan) for s in seeds] for t in steps])
    return steps, values


# ----------------------------------------------------------------------------- stamps

def dataset_source(run: Run) -> str:
    """Where the data came from, in words; a local regeneration is never passed off as D4RL's file."""
    if run.stamp.get("dataset_source"):
        return str(run.stamp["dataset_source"])
    return describe_dataset(run.dataset)


def describe_dataset(name: str, capped_steps: int | None = None) -> str:
    base = Path(name).name
    if "-gen" in base:
        what = f"capped local regeneration ({capped_steps:,} env steps)" if capped_steps else "local regeneration"
        return f"{base}: {what} by geo-data generate (SAC replay buffer), not D4RL's dataset"
    if task_of(base) == SEPSIS_TASK:
        return f"{base}: patients sampled from the ICU-Sepsis MDP (estimated from MIMIC-III), not the paper's MIMIC-III cohort"
    if re.search(r"-v\d+$", base) and task_of(base) in MUJOCO_TASKS:
        return f"{base}: D4RL's dataset file"
    return base


def display_name(dataset: str) -> str:
    """A registry name as it is; a file by its folder and name (a capped regeneration's folder says so)."""
    path = Path(str(dataset))
    return str(dataset) if len(path.parts) == 1 else f"{path.parent.name}/{path.name}"


def labelled(dataset: str) -> str:
    """display_name, plus the warning every output gives a local regeneration."""
    return display_name(dataset) + (" (local regeneration, not D4RL)" if "-gen" in Path(str(dataset)).name else "")


def dataset_short(run: Run) -> str:
    """The dataset's name with its kind, for table cells and figure titles."""
    source = dataset_source(run)
    base = Path(run.dataset).name
    for kind in ("capped local regeneration", "local regeneration", "D4RL's dataset file", "ICU-Sepsis MDP"):
        if kind in source:
            return f"{base} ({'not D4RL: ' if 'regeneration' in kind else ''}{kind})"
    return base


def budget_of(run: Run) -> str:
    """The budget a run trained on, in one short phrase (stamped beside every number)."""
    budget = run.stamp.get("budget", {})
    steps = budget.get("steps", run.summary.get("steps"))
    done = run.summary.get("steps_done", steps)
    seeds = len(run.seeds) or len(budget.get("seeds", []))
    text = f"{int(done):,}" + (f"/{int(steps):,}" if steps is not None and done != steps else "") + f" steps × {seeds} seeds"
    if budget.get("eval_episodes"):
        text += f", {budget['eval_episodes']} eval ep"
    precision = run.config.get("train", {}).get("precision")
    if precision and precision != "fp32":
        text += f", {precision}"
    if budget.get("profile"):
        text = f"{budget['profile']}: {text}"
    if not run.summary.get("finished", False):
        text += " (unfinished)"
    return text


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


# ----------------------------------------------------------------------------- paper numbers

def load_paper(path: Path = PAPER_RESULTS) -> dict[str, Any]:
    with Path(path).open("rb") as f:
        return tomllib.load(f)


def paper_table1(paper: dict[str, Any]) -> dict[tuple[str, str], Stat]:
    return {(task_of(task), algo): Stat(*values) for task, row in paper["table1"].items() for algo, values in row.items()}


def paper_sepsis(paper: dict[str, Any], table: str) -> tuple[dict[tuple[str, str], float], dict[str, str]]:
    """{(algo, metric): value as printed} and the metrics printed as percent."""
    section = dict(paper[table])
    units = section.pop("units", {})
    return {(algo, m): float(v) for algo, row in section.items() for m, v in row.items()}, units


# ----------------------------------------------------------------------------- tables

def fmt(value: float | None, digits: int = 2) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def fmt_stat(stat: Stat | None, digits: int = 2) -> str:
    return "—" if stat is None else f"{stat.mean:.{digits}f} ± {stat.std:.{digits}f}"


def diff(ours: Stat | None, paper: Stat | float | None) -> float | None:
    if ours is None or paper is None:
        return None
    return ours.mean - (paper.mean if isinstance(paper, Stat) else paper)


@dataclass
class Table:
    """One table, kept as rows of plain values so it renders to markdown and CSV alike."""

    name: str
    columns: list[str]
    rows: list[list[Any]]

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.columns) + " |", "|" + "---|" * len(self.columns)]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in self.rows]
        return "\n".join(lines)


def csv_text(columns: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    return buf.getvalue()


@dataclass
class TableSet:
    """A table's markdown (formatted cells) and its CSV (raw numbers)."""

    md: Table
    csv_columns: list[str]
    csv_rows: list[list[Any]]

    def write_csv(self, path: Path) -> None:
        write_text_atomic(path, csv_text(self.csv_columns, self.csv_rows))


def _num(x: float | None) -> Any:
    """A CSV cell: the number, or empty where there is none."""
    return "" if x is None else round(float(x), 6)


def _mean(stat: Stat | None) -> Any:
    return _num(stat.mean if stat else None)


def _std(stat: Stat | None) -> Any:
    return _num(stat.std if stat else None)


def table1(runs: dict[tuple[str, str], Run], paper: dict[tuple[str, str], Stat]) -> TableSet:
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        for algo in ALGOS:
            run, ref = runs.get((task, algo)), paper.get((task, algo))
            last, best = (run.stat("score"), run.stat("score_best")) if run else (None, None)
            md_rows.append([task, ALGO_NAMES[algo], fmt_stat(last), fmt_stat(best), fmt_stat(ref),
                            fmt(diff(last, ref)), fmt(diff(best, ref)),
                            dataset_short(run) if run else "not run", budget_of(run) if run else "—"])
            csv_rows.append([task, algo, _mean(last), _std(last), _mean(best),
                             _std(best), _mean(ref), _std(ref), _num(diff(last, ref)),
                             _num(diff(best, ref)), run.dataset if run else "", dataset_source(run) if run else "",
                             budget_of(run) if run else ""])
    md = Table("Table 1", ["Task", "Algorithm", "Ours (last)", "Ours (best)", "Paper", "Δ last − paper",
                           "Δ best − paper", "Dataset used", "Budget"], md_rows)
    return TableSet(md, ["task", "algo", "score_mean", "score_std", "score_best_mean", "score_best_std", "paper_mean",
                         "paper_std", "diff_last", "diff_best", "dataset", "dataset_source", "budget"], csv_rows)


def sepsis_table(name: str, metrics: tuple[str, ...], runs: dict[tuple[str, str], Run],
                 paper: dict[tuple[str, str], float], percent: dict[str, str]) -> TableSet:
    """Tables 2 and 3: one row per (algorithm, metric), in the paper's units (percent where it prints %)."""
    md_rows, csv_rows = [], []
    for algo in ALGOS:
        run = runs.get((SEPSIS_TASK, algo))
        for metric in metrics:
            factor = 100.0 if metric in percent else 1.0
            ours = run.stat(metric).scaled(factor) if run and run.stat(metric) else None
            ref = paper.get((algo, metric))
            digits = 2 if metric in percent else 4
            unit = " %" if metric in percent else ""
            md_rows.append([ALGO_NAMES[algo], METRIC_NAMES[metric] + unit, fmt_stat(ours, digits), fmt(ref, digits),
                            fmt(diff(ours, ref), digits), budget_of(run) if run else "not run"])
            csv_rows.append([algo, metric, "percent" if factor != 1 else "", _mean(ours),
                             _std(ours), _num(ref), _num(diff(ours, ref)),
                             dataset_source(run) if run else "", budget_of(run) if run else ""])
    md = Table(name, ["Algorithm", "Metric", "Ours", "Paper", "Δ ours − paper", "Budget"], md_rows)
    return TableSet(md, ["algo", "metric", "unit", "mean", "std", "paper", "diff", "dataset_source", "budget"], csv_rows)


def survival_table(runs: dict[tuple[str, str], Run]) -> TableSet:
    """Exact survival in the ICU-Sepsis MDP: what no offline MIMIC-III study (the paper included) can measure."""
    md_rows, csv_rows = [], []
    for algo in ALGOS:
        run = runs.get((SEPSIS_TASK, algo))
        true, wis = (run.stat("true_survival"), run.stat(WIS_METRIC)) if run else (None, None)
        ref = run.summary.get("reference", {}) if run else {}
        clin, opt = ref.get("clinician_survival"), ref.get("optimal_survival")
        md_rows.append([ALGO_NAMES[algo], fmt_stat(true, 4), fmt_stat(wis, 4), fmt(clin, 4), fmt(opt, 4),
                        budget_of(run) if run else "not run"])
        csv_rows.append([algo, _mean(true), _std(true), _mean(wis),
                         _std(wis), _num(clin), _num(opt), budget_of(run) if run else ""])
    md = Table("True survival", ["Algorithm", "True survival (exact)", "WIS estimate", "Clinicians' policy",
                                 "Optimal policy", "Budget"], md_rows)
    return TableSet(md, ["algo", "true_survival_mean", "true_survival_std", "wis_mean", "wis_std",
                         "clinician_survival", "optimal_survival", "budget"], csv_rows)


def compute_table(runs: dict[tuple[str, str], Run]) -> TableSet:
    """Wall time and steps/s per (dataset, algorithm), with the ratio to IQL on the same data and machine."""
    md_rows, csv_rows = [], []
    for task in (*MUJOCO_TASKS, SEPSIS_TASK):
        iql = runs.get((task, "iql"))
        for algo in ALGOS:
            run = runs.get((task, algo))
            if run is None:
                continue
            sps = run.summary.get("steps_per_s")
            ratio = sps / iql.summary["steps_per_s"] if iql and sps and iql.summary.get("steps_per_s") else None
            machine = machine_of(run)
            load = run.stamp.get("load_average_at_start")  # other work on a shared machine skews speeds
            md_rows.append([task, ALGO_NAMES[algo], fmt(run.summary.get("wall_time_s"), 0), fmt(sps, 1),
                            fmt(ratio, 2), machine, fmt(load, 1), budget_of(run)])
            csv_rows.append([task, algo, _num(run.summary.get("wall_time_s")), _num(sps), _num(ratio), machine,
                             _num(load), budget_of(run)])
    md = Table("Compute", ["Task", "Algorithm", "Wall time (s)", "Steps/s (all seeds at once)", "× IQL's speed",
                           "Machine", "Load average at start", "Budget"], md_rows)
    return TableSet(md, ["task", "algo", "wall_time_s", "steps_per_s", "ratio_to_iql", "machine", "load_average",
                         "budget"], csv_rows)


def penalty_stats(table: PenaltyTable) -> dict[str, Any]:
    """N, τ, σ_MAD, share penalised and penalty quantiles: from the metadata, the columns where it is silent."""
    stats, params = table.meta.get("stats", {}), table.meta.get("params", {})
    p = table.penalty
    quantiles = {q: float(np.quantile(p, q)) for q in (0.5, 0.9, 0.99)}
    return {
        "dataset": table.meta.get("dataset"),
        "N": int(stats.get("n", len(table))),
        "k": params.get("k"), "alpha": params.get("alpha"), "lambda_base": params.get("lambda_base"),
        "tau": float(stats.get("tau", np.quantile(table.columns["knn_distance"], params.get("alpha", 0.3)))),
        "sigma_mad": float(stats["sigma_mad"]) if "sigma_mad" in stats else None,
        "share_penalised": float(stats.get("fraction_penalised", np.mean(p > 0))),
        "p50": quantiles[0.5], "p90": quantiles[0.9], "p99": quantiles[0.99], "p_max": float(p.max()),
    }


def penalties_table(tables: list[PenaltyTable]) -> TableSet:
    keys = ["dataset", "N", "k", "alpha", "lambda_base", "tau", "sigma_mad", "share_penalised", "p50", "p90", "p99", "p_max"]
    stats = [penalty_stats(t) for t in tables]
    md_rows = [[labelled(s["dataset"]), f"{s['N']:,}", s["k"], s["alpha"], s["lambda_base"], fmt(s["tau"], 4), fmt(s["sigma_mad"], 4),
                f"{100 * s['share_penalised']:.1f} %", fmt(s["p50"], 4), fmt(s["p90"], 4), fmt(s["p99"], 4), fmt(s["p_max"], 4)]
               for s in stats]
    md = Table("Penalties", ["Dataset", "N", "k", "α", "λ_base", "τ", "σ_MAD", "Penalised", "P median", "P 90 %",
                             "P 99 %", "P max"], md_rows)
    return TableSet(md, keys, [[s[k] if s[k] is not None else "" for k in keys] for s in stats])


# ----------------------------------------------------------------------------- statistics over seeds

def _ci(e: stats.Estimate, digits: int = 2) -> str:
    return f"{e.point:.{digits}f} [{e.low:.{digits}f}, {e.high:.{digits}f}]"


def statistics_table(runs: dict[tuple[str, str], Run], paper: dict[tuple[str, str], Stat]) -> TableSet:
    """Per task and algorithm: IQM and mean of the final score with 95% stratified-bootstrap CIs, the sample std."""
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        for algo in ALGOS:
            run = runs.get((task, algo))
            last, best = _scores(run), _scores(run, "score_best")
            if last is None:
                continue
            est = stats.interval_estimates({"last": last, **({"best": best} if best is not None else {})})
            ref = paper.get((task, algo))
            md_rows.append([task, ALGO_NAMES[algo], len(last), _ci(est["last"]["iqm"]), _ci(est["last"]["mean"]),
                            fmt(stats.sample_std(last)), _ci(est["best"]["iqm"]) if best is not None else "—",
                            fmt_stat(ref), budget_of(run)])
            csv_rows.append([task, algo, len(last), *(_num(getattr(est["last"][k], a)) for k in ("iqm", "mean")
                                                      for a in ("point", "low", "high")),
                             _num(stats.sample_std(last)), _mean(ref), _std(ref), budget_of(run)])
    md = Table("Statistics", ["Task", "Algorithm", "Seeds", "IQM [95% CI]", "Mean [95% CI]", "Sample std (ddof 1)",
                              "IQM of best [95% CI]", "Paper (mean ± std)", "Budget"], md_rows)
    columns = ["task", "algo", "seeds", "iqm", "iqm_low", "iqm_high", "mean", "mean_low", "mean_high", "sample_std",
               "paper_mean", "paper_std", "budget"]
    return TableSet(md, columns, csv_rows)


def comparisons_table(runs: dict[tuple[str, str], Run]) -> TableSet:
    """Geo-IQL against each baseline per task: Δ IQM with its CI, P(Geo-IQL > baseline), the verdict it gives."""
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        geo = _scores(runs.get((task, "geo-iql")))
        for algo in ("iql", "cql", "bc"):
            other = _scores(runs.get((task, algo)))
            if geo is None or other is None:
                continue
            delta, poi = stats.difference(geo, other), stats.probability_of_improvement(geo, other)
            md_rows.append([task, f"Geo-IQL vs {ALGO_NAMES[algo]}", _ci(delta), _ci(poi), f"**{stats.verdict(delta)}**"])
            csv_rows.append([task, algo, *(_num(getattr(e, a)) for e in (delta, poi) for a in ("point", "low", "high")),
                             stats.verdict(delta)])
    md = Table("Comparisons", ["Task", "Pair", "Δ IQM [95% CI]", "P(Geo-IQL > other) [95% CI]", "Geo-IQL > other"], md_rows)
    columns = ["task", "other", "delta_iqm", "delta_low", "delta_high", "p_improvement", "p_low", "p_high", "verdict"]
    return TableSet(md, columns, csv_rows)


CONVERGENCE_SHARE = 0.5  # the threshold: this share of the best final IQM among a task's algorithms


def steps_to_threshold(runs: dict[tuple[str, str], Run], task: str) -> tuple[float, dict[str, np.ndarray], dict[str, int]]:
    """(threshold, {algo: steps per seed}, {algo: seeds that reached it}) for a task's algorithms with curves.

    The threshold is common to the task: CONVERGENCE_SHARE of the best final IQM among its algorithms. A seed
    that never reaches it counts at its last evaluation step, so an estimate over such seeds is a lower bound.
    """
    finals = {a: v for a in ALGOS if (v := _scores(runs.get((task, a)))) is not None}
    if not finals:
        return float("nan"), {}, {}
    threshold = CONVERGENCE_SHARE * max(stats.AGGREGATES["iqm"](v) for v in finals.values())
    steps, reached = {}, {}
    for algo in finals:
        curve = runs[(task, algo)].curve("score")
        if curve is not None:
            first = stats.steps_to_reach(*curve, threshold)
            reached[algo] = int(np.isfinite(first).sum())
            steps[algo] = np.where(np.isfinite(first), first, curve[0][-1])
    return threshold, steps, reached


def convergence_table(runs: dict[tuple[str, str], Run]) -> TableSet:
    """Steps until the score first reaches the task's common threshold, per seed; IQM with its CI."""
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        threshold, steps, reached = steps_to_threshold(runs, task)
        for algo, per_seed in steps.items():
            est = stats.interval_estimates({"s": per_seed})["s"]["iqm"]
            bound = "" if reached[algo] == len(per_seed) else " (lower bound)"
            md_rows.append([task, ALGO_NAMES[algo], f"{threshold:.1f}", f"{reached[algo]}/{len(per_seed)}", _ci(est, 0) + bound])
            csv_rows.append([task, algo, _num(threshold), reached[algo], len(per_seed), _num(est.point), _num(est.low), _num(est.high)])
    md = Table("Convergence", ["Task", "Algorithm", "Threshold (score)", "Seeds reaching it", "Steps to reach, IQM [95% CI]"], md_rows)
    return TableSet(md, ["task", "algo", "threshold", "reached", "seeds", "steps_iqm", "steps_low", "steps_high"], csv_rows)


# ----------------------------------------------------------------------------- verdicts

@dataclass
class Verdict:
    claim: str
    status: str  # "held" | "not held" | "inconclusive at this budget" (CI of the difference spans 0) | "not tested"
    evidence: str
    ran_on: str = ""  # the datasets and budgets behind the numbers


def _missing(claim: str, what: str) -> Verdict:
    return Verdict(claim, "not tested", f"no finished run for {what}")


def _status(ok: bool) -> str:
    return "held" if ok else "not held"


def _scores(run: Run | None, metric: str = "score") -> np.ndarray | None:
    stat = run.stat(metric) if run else None
    return None if stat is None or not stat.per_seed else np.asarray(stat.per_seed, dtype=np.float64)


def _greater(x: np.ndarray, y: np.ndarray, x_name: str, y_name: str, digits: int = 2) -> tuple[str, str]:
    """(verdict, evidence) for "x > y": the bootstrap CI of Δ IQM decides; P(x > y) and the means stand beside it."""
    delta, poi = stats.difference(x, y), stats.probability_of_improvement(x, y)
    f = lambda e: f"{e.point:+.{digits}f} [{e.low:+.{digits}f}, {e.high:+.{digits}f}]"  # noqa: E731
    return stats.verdict(delta), (f"IQM {x_name} − {y_name} = {f(delta)} (95% CI); P({x_name} > {y_name}) = "
                                  f"{poi.point:.2f} [{poi.low:.2f}, {poi.high:.2f}]; means {x.mean():.{digits}f} vs {y.mean():.{digits}f}")


def verdict_hopper_gain(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Geo-IQL beats IQL on hopper-medium-replay (paper: +18.85 points, IQL's std ≈ 4× Geo-IQL's) (Table 1)"
    g, i = (_scores(runs.get(("hopper-medium-replay", a))) for a in ("geo-iql", "iql"))
    if g is None or i is None:
        return _missing(claim, "hopper-medium-replay IQL and Geo-IQL")
    status, evidence = _greater(g, i, "Geo-IQL", "IQL")
    sg, si = stats.sample_std(g), stats.sample_std(i)
    ratio = si / sg if sg > 0 else float("inf")
    return Verdict(claim, status, f"{evidence}; sample std (ddof 1) Geo-IQL {sg:.2f}, IQL {si:.2f}: "
                                  f"IQL's / Geo-IQL's = {ratio:.2f}")


def verdict_hopper_spread(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Geo-IQL's spread across seeds is lower than IQL's on hopper-medium-replay (paper: ≈ 4× lower std) (Table 1)"
    g, i = (_scores(runs.get(("hopper-medium-replay", a))) for a in ("geo-iql", "iql"))
    if g is None or i is None or len(g) < 3 or len(i) < 3:
        return _missing(claim, "hopper-medium-replay IQL and Geo-IQL with 3 or more seeds")
    delta = stats.difference(i, g, statistic="std")
    ratio = stats.sample_std(i) / stats.sample_std(g) if stats.sample_std(g) > 0 else float("inf")
    return Verdict(claim, stats.verdict(delta), f"sample std IQL − Geo-IQL = {delta.point:+.2f} [{delta.low:+.2f}, "
                                                f"{delta.high:+.2f}] (95% CI); ratio {ratio:.2f}")


def verdict_convergence(runs: dict[tuple[str, str], Run], task: str = "hopper-medium-replay") -> Verdict:
    claim = (f"Geo-IQL reaches {CONVERGENCE_SHARE:.0%} of the best final IQM in fewer gradient steps than IQL "
             f"on {task} (Fig. 6)")
    threshold, steps, _ = steps_to_threshold(runs, task)
    if "geo-iql" not in steps or "iql" not in steps:
        return _missing(claim, f"{task} IQL and Geo-IQL learning curves")
    delta = stats.difference(steps["iql"], steps["geo-iql"])
    return Verdict(claim, stats.verdict(delta), f"threshold {threshold:.1f}; IQM steps IQL − Geo-IQL = {delta.point:+,.0f} "
                                                f"[{delta.low:+,.0f}, {delta.high:+,.0f}] (95% CI; a seed that never "
                                                "reaches it counts at its last evaluation)")


EQUIVALENCE_MARGIN = 5.0  # points of normalised score: "≈" in the paper's sense; stated, not tuned


def verdict_equivalent(runs: dict[tuple[str, str], Run], task: str) -> Verdict:
    claim = f"Geo-IQL ≈ IQL on {task}: the 95% CI of Δ IQM inside ±{EQUIVALENCE_MARGIN:g} points (Table 1)"
    g, i = (_scores(runs.get((task, a))) for a in ("geo-iql", "iql"))
    if g is None or i is None:
        return _missing(claim, f"{task} IQL and Geo-IQL")
    delta = stats.difference(g, i)
    if -EQUIVALENCE_MARGIN <= delta.low and delta.high <= EQUIVALENCE_MARGIN:
        status = "held"
    elif delta.low > 0 or delta.high < 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return Verdict(claim, status, f"IQM Geo-IQL − IQL = {delta.point:+.2f} [{delta.low:+.2f}, {delta.high:+.2f}] (95% CI)")


def verdict_beats(runs: dict[tuple[str, str], Run], task: str, winner: str, loser: str, claim: str) -> Verdict:
    a, b = _scores(runs.get((task, winner))), _scores(runs.get((task, loser)))
    if a is None or b is None:
        return _missing(claim, f"{task} {ALGO_NAMES[winner]} and {ALGO_NAMES[loser]}")
    return Verdict(claim, *_greater(a, b, ALGO_NAMES[winner], ALGO_NAMES[loser]))


def verdict_bc_floor(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "BC is the floor: CQL, IQL and Geo-IQL each score above BC on every task (Table 1)"
    found = []
    for task in MUJOCO_TASKS:
        bc = _scores(runs.get((task, "bc")))
        for algo in ("cql", "iql", "geo-iql"):
            other = _scores(runs.get((task, algo)))
            if bc is not None and other is not None:
                delta = stats.difference(other, bc)
                found.append((stats.verdict(delta), f"{ALGO_NAMES[algo]} − BC on {task}: {delta}"))
    if not found:
        return _missing(claim, "BC and an offline RL algorithm on one task")
    statuses = {v for v, _ in found}
    status = "not held" if "not held" in statuses else "held" if statuses == {"held"} else "inconclusive at this budget"
    return Verdict(claim, status, "; ".join(text for _, text in found) + " (IQM differences, 95% CIs)")


def verdict_delta_q_signs(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "On sepsis IQL's ΔQ < 0 and Geo-IQL's ΔQ > 0 (Table 2)"
    g, i = (_scores(runs.get((SEPSIS_TASK, a)), "delta_q") for a in ("geo-iql", "iql"))
    if g is None or i is None:
        return _missing(claim, "sepsis IQL and Geo-IQL")
    est = stats.interval_estimates({"geo": g, "iql": i})
    ge, ie = est["geo"]["iqm"], est["iql"]["iqm"]
    if ie.high < 0 < ge.low:
        status = "held"
    elif ie.low > 0 or ge.high < 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return Verdict(claim, status, f"IQM ΔQ (95% CI): IQL {ie.point:.4f} [{ie.low:.4f}, {ie.high:.4f}], "
                                  f"Geo-IQL {ge.point:.4f} [{ge.low:.4f}, {ge.high:.4f}]")


def verdict_sepsis_order(runs: dict[tuple[str, str], Run], metric: str, higher: str, claim: str, digits: int = 4) -> Verdict:
    """`higher` ('geo-iql' or 'iql') has the larger `metric`, by the CI of the IQM difference."""
    g, i = (_scores(runs.get((SEPSIS_TASK, a)), metric) for a in ("geo-iql", "iql"))
    if g is None or i is None:
        return _missing(claim, "sepsis IQL and Geo-IQL")
    pair = (g, i, "Geo-IQL", "IQL") if higher == "geo-iql" else (i, g, "IQL", "Geo-IQL")
    return Verdict(claim, *_greater(*pair, digits=digits))


def verdict_delta_q_curves(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Over training (Fig. 7) IQL's ΔQ is negative at every evaluation and Geo-IQL's ends positive"
    geo, iql = (runs.get((SEPSIS_TASK, a)) for a in ("geo-iql", "iql"))
    curves = [r.curve("delta_q") if r else None for r in (geo, iql)]
    if any(c is None for c in curves):
        return _missing(claim, "sepsis IQL and Geo-IQL ΔQ curves")
    (_, g), (_, i) = curves
    i_mean, g_mean = np.nanmean(i, axis=1), np.nanmean(g, axis=1)
    negative = int(np.sum(i_mean < 0))
    return Verdict(claim, _status(negative == len(i_mean) and g_mean[-1] > 0),
                   f"IQL's seed-mean ΔQ < 0 at {negative}/{len(i_mean)} evaluations; Geo-IQL's final {g_mean[-1]:.4f}")


def verdict_survival(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = ("Geo-IQL improves on the clinicians ('active policy improvement'), tested beyond the paper by exact "
             "survival in the ICU-Sepsis MDP: Geo-IQL's true survival > clinicians' and ≥ IQL's")
    g, i = (_scores(runs.get((SEPSIS_TASK, a)), "true_survival") for a in ("geo-iql", "iql"))
    geo = runs.get((SEPSIS_TASK, "geo-iql"))
    clin = geo.summary.get("reference", {}).get("clinician_survival") if geo else None
    if g is None or i is None or clin is None:
        return _missing(claim, "sepsis IQL and Geo-IQL with true survival")
    above = stats.difference(g, np.array([clin]))  # the clinicians' survival is exact: one value, no spread
    vs_iql = stats.difference(g, i)
    if above.low > 0 and vs_iql.low >= 0:
        status = "held"
    elif above.high < 0 or vs_iql.high < 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return Verdict(claim, status, f"IQM Geo-IQL − clinicians = {above.point:+.4f} [{above.low:+.4f}, {above.high:+.4f}], "
                                  f"Geo-IQL − IQL = {vs_iql.point:+.4f} [{vs_iql.low:+.4f}, {vs_iql.high:+.4f}] (95% CIs)")


def machine_of(run: Run) -> str:
    """Machine, device and thread count a run's speed was measured on."""
    return str(run.stamp.get("machine") or run.summary.get("device", ""))


def verdict_speed(runs: dict[tuple[str, str], Run], min_ratio: float = 0.97) -> list[Verdict]:
    """Geo-IQL at IQL's speed (≥ 0.97×, issue 3's bar) and CQL slower than IQL, per dataset, same machine."""
    geo_claim = f"Geo-IQL trains at IQL's speed (steps/s ≥ {min_ratio}× IQL's on every dataset)"
    cql_claim = "CQL trains slower than IQL (steps/s below IQL's on every dataset)"
    geo_lines, cql_lines, geo_ok, cql_ok = [], [], [], []
    for task in (*MUJOCO_TASKS, SEPSIS_TASK):
        iql = runs.get((task, "iql"))
        base = iql.summary.get("steps_per_s") if iql else None
        if not base:
            continue
        for algo, lines, oks, ok_fn in (("geo-iql", geo_lines, geo_ok, lambda r: r >= min_ratio),
                                        ("cql", cql_lines, cql_ok, lambda r: r < 1)):
            run = runs.get((task, algo))
            if run and run.summary.get("steps_per_s") and machine_of(run) != machine_of(iql):
                lines.append(f"{task} not comparable (ran on {machine_of(run)}, IQL on {machine_of(iql)})")
            elif run and run.summary.get("steps_per_s"):
                ratio = run.summary["steps_per_s"] / base
                oks.append(ok_fn(ratio))
                lines.append(f"{task} {ratio:.2f}×")
    verdicts = []
    for claim, lines, oks in ((geo_claim, geo_lines, geo_ok), (cql_claim, cql_lines, cql_ok)):
        if not oks:
            verdicts.append(Verdict(claim, "not tested", "; ".join(lines)) if lines else
                            _missing(claim, "IQL and the compared algorithm on one dataset"))
        else:
            verdicts.append(Verdict(claim, _status(all(oks)), "ratio to IQL: " + ", ".join(lines)))
    return verdicts


def ran_on(runs: dict[tuple[str, str], Run], tasks: Iterable[str]) -> str:
    """The distinct datasets and budgets of a domain's runs: what a verdict's numbers stand on."""
    chosen = [r for (task, _), r in runs.items() if task in tasks]
    datasets, budgets = sorted({dataset_short(r) for r in chosen}), sorted({budget_of(r) for r in chosen})
    return "; ".join(datasets) + (" — " + "; ".join(budgets) if budgets else "")


def verdicts(runs: dict[tuple[str, str], Run]) -> list[Verdict]:
    hopper = "hopper-medium-replay"
    groups = [
        (MUJOCO_TASKS, [
            verdict_hopper_gain(runs),
            verdict_hopper_spread(runs),
            verdict_convergence(runs),
            verdict_beats(runs, hopper, "geo-iql", "cql", "Geo-IQL surpasses CQL on hopper-medium-replay (Table 1)"),
            verdict_equivalent(runs, "halfcheetah-medium-replay"),
            verdict_equivalent(runs, "walker2d-medium-replay"),
            verdict_bc_floor(runs),
        ]),
        ([SEPSIS_TASK], [
            verdict_delta_q_signs(runs),
            verdict_delta_q_curves(runs),
            verdict_sepsis_order(runs, "terminal_agreement", "geo-iql", "Geo-IQL's terminal agreement > IQL's (Table 2)"),
            verdict_sepsis_order(runs, "agreement", "iql", "IQL agrees with clinicians more often than Geo-IQL (Table 2)"),
            verdict_sepsis_order(runs, "entropy", "iql", "Geo-IQL's policy entropy < IQL's (Table 2)"),
            verdict_sepsis_order(runs, "vaso_deviation", "geo-iql",
                                 "IQL deviates less from clinicians' vasopressor doses than Geo-IQL (Table 3)"),
            verdict_survival(runs),
        ]),
        ((*MUJOCO_TASKS, SEPSIS_TASK), verdict_speed(runs)),
    ]
    for tasks, group in groups:
        for verdict in group:
            verdict.ran_on = ran_on(runs, tasks)
    return [v for _, group in groups for v in group]


def verdicts_table(found: list[Verdict]) -> TableSet:
    md = Table("Verdicts", ["Claim", "Verdict", "Numbers", "Ran on"],
               [[v.claim, f"**{v.status}**", v.evidence, v.ran_on] for v in found])
    return TableSet(md, ["claim", "status", "evidence", "ran_on"], [[v.claim, v.status, v.evidence, v.ran_on] for v in found])


# ----------------------------------------------------------------------------- figures

def _band(ax, steps: np.ndarray, values: np.ndarray, algo: str) -> None:
    """IQM over seeds with its 95% stratified-bootstrap band."""
    iqm, low, high = stats.curve_bands(values)
    ax.plot(steps, iqm, label=ALGO_NAMES[algo], color=ALGO_COLORS[algo])
    ax.fill_between(steps, low, high, alpha=0.2, color=ALGO_COLORS[algo])


def fig_learning_curves(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """Fig. 6: normalised score over training, IQM over seeds with a 95% bootstrap band, one panel per task."""
    tasks = [t for t in MUJOCO_TASKS if any((t, a) in runs for a in ALGOS)]
    if not tasks:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        stamp = ""
        for algo in ALGOS:
            run = runs.get((task, algo))
            curve = run.curve("score") if run else None
            if curve is not None:
                _band(ax, *curve, algo)
                stamp = f"{dataset_short(run)}\n{budget_of(run)}"
        ax.set_title(f"{task}\n{stamp}", fontsize=9)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("D4RL normalised score (IQM, 95% CI band)")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def fig_performance_profiles(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """rliable's performance profile per task: the share of runs whose final score exceeds τ, with 95% CIs."""
    tasks = [t for t in MUJOCO_TASKS if any(_scores(runs.get((t, a))) is not None for a in ALGOS)]
    if not tasks:
        return None
    from rliable import library as rly

    plt = pyplot()
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        scores = {ALGO_NAMES[a]: v[:, None] for a in ALGOS if (v := _scores(runs.get((task, a)))) is not None}
        top = max(float(v.max()) for v in scores.values())
        taus = np.linspace(0.0, max(top * 1.05, 1.0), 101)
        with stats._quiet():
            profiles, cis = rly.create_performance_profile(scores, taus, reps=2000)
        for name, profile in profiles.items():
            algo = next(a for a, n in ALGO_NAMES.items() if n == name)
            ax.plot(taus, profile, label=name, color=ALGO_COLORS[algo])
            ax.fill_between(taus, cis[name][0], cis[name][1], alpha=0.2, color=ALGO_COLORS[algo])
        run = next(runs[(task, a)] for a in ALGOS if (task, a) in runs)
        ax.set_title(f"{task}\n{dataset_short(run)}, {budget_of(run)}", fontsize=9)
        ax.set_xlabel("final D4RL normalised score τ")
        ax.set_ylabel("fraction of runs with score > τ")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def fig_delta_q(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """Fig. 7: ΔQ = E[Q(s, π(s)) − Q(s, a_clin)] over training, IQL vs Geo-IQL."""
    pairs = [(a, runs[(SEPSIS_TASK, a)]) for a in ("iql", "geo-iql") if (SEPSIS_TASK, a) in runs]
    curves = [(a, r, r.curve("delta_q")) for a, r in pairs]
    curves = [c for c in curves if c[2] is not None]
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for algo, run, curve in curves:
        _band(ax, *curve, algo)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_title(f"Q-improvement ΔQ on {dataset_short(curves[0][1])}\n{budget_of(curves[0][1])}", fontsize=9)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("ΔQ (held-out patients)")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def pca_3d(points: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    """Project points (and others, in the same basis) onto the points' first three principal axes."""
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    basis = vt[:3].T
    if basis.shape[1] < 3:  # fewer than 3 dimensions: pad with zeros so the plot stays 3-D
        basis = np.pad(basis, ((0, 0), (0, 3 - basis.shape[1])))
    return [(x - mean) @ basis for x in (points, *others)]


def fig_embedding(table: PenaltyTable, embedding: np.ndarray, path: Path, policy_embedding: np.ndarray | None = None,
                  max_points: int = 20_000, seed: int = 0) -> Path:
    """Figs. 1–2: the dataset's φ(s, a) in 3-D (PCA) coloured by penalty, the policy's (s, π(s)) on top."""
    rng = np.random.default_rng(seed)
    keep = rng.choice(len(embedding), size=min(max_points, len(embedding)), replace=False)
    others = [] if policy_embedding is None else [policy_embedding[rng.permutation(len(policy_embedding))[:max_points // 10]]]
    projected = pca_3d(embedding[keep], *others)
    plt = pyplot()
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    dots = ax.scatter(*projected[0].T, c=table.penalty[keep], cmap="viridis", s=2, alpha=0.5)
    fig.colorbar(dots, ax=ax, shrink=0.6, label="penalty P")
    if others:
        ax.scatter(*projected[1].T, c="red", s=6, marker="^", label="Geo-IQL's (s, π(s)) on dataset states")
        ax.legend(fontsize=8)
    ax.set_title(f"{labelled(table.meta.get('dataset'))}: φ(s, a), first 3 principal axes\n"
                 f"{len(keep):,} of {len(embedding):,} points", fontsize=9)
    return save_figure(fig, path)


def fig_penalty_histogram(table: PenaltyTable, path: Path) -> Path:
    """Ũ with the safe threshold τ marked (left) and the penalty P of the penalised rows (right)."""
    stats = penalty_stats(table)
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.5))
    left.hist(table.columns["knn_distance"], bins=100, color="tab:blue")
    left.axvline(stats["tau"], color="red", label=f"τ = {stats['tau']:.3g} (α = {stats['alpha']})")
    left.set_xlabel("mean kNN distance Ũ")
    left.legend(fontsize=8)
    penalised = table.penalty[table.penalty > 0]
    right.hist(penalised if len(penalised) else [0.0], bins=100, color="tab:orange", log=True)
    right.set_xlabel(f"penalty P > 0 ({100 * stats['share_penalised']:.1f} % of {stats['N']:,} rows)")
    fig.suptitle(labelled(table.meta.get("dataset")), fontsize=10)
    return save_figure(fig, path)


# ----------------------------------------------------------------------------- the report

EmbeddingFn = Callable[[PenaltyTable], tuple[np.ndarray, np.ndarray | None] | None]


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", display_name(text))


def build_report(runs: Iterable[Run], tables: Iterable[Path], out: Path, *, paper_path: Path = PAPER_RESULTS,
                 context: dict[str, Any] | None = None, embeddings: EmbeddingFn | None = None) -> Path:
    """Write REPORT.md, the tables as CSV and the figures under `out`; return REPORT.md's path.

    context: what reproduce knows (profile, commands, machine, timings) for the report's header.
    embeddings: table → (dataset φ [N, d], policy φ [M, d] or None), for Figs. 1–2; skipped if None.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    context = context or {}
    by_key = {(r.task, r.algo): r for r in runs}
    paper = load_paper(paper_path)
    penalty_tables = [read_table(p) for p in tables]
    t2_paper, t2_units = paper_sepsis(paper, "table2")
    t3_paper, t3_units = paper_sepsis(paper, "table3")
    sections = {
        "table1": ("Table 1: D4RL normalised score (mean ± sample std over seeds)", table1(by_key, paper_table1(paper))),
        "statistics": ("Table 1 as the field reports it now: IQM and mean with 95% stratified-bootstrap CIs over seeds "
                       "(rliable); the paper prints mean ± std (its ddof is not stated)", statistics_table(by_key, paper_table1(paper))),
        "comparisons": ("Geo-IQL against each baseline: the CI of the IQM difference decides (held / not held / "
                        "inconclusive at this budget)", comparisons_table(by_key)),
        "convergence": (f"Convergence: steps until the score first reaches {CONVERGENCE_SHARE:.0%} of the task's best final IQM",
                        convergence_table(by_key)),
        "table2": ("Table 2: clinician agreement and policy quality (sepsis)",
                   sepsis_table("Table 2", TABLE2_METRICS, by_key, t2_paper, t2_units)),
        "table3": ("Table 3: safety (sepsis)", sepsis_table("Table 3", TABLE3_METRICS, by_key, t3_paper, t3_units)),
        "survival": ("True survival in the ICU-Sepsis MDP (beyond the paper)", survival_table(by_key)),
        "compute": ("Compute: wall time and steps/s on this machine", compute_table(by_key)),
        "penalties": ("Penalty statistics per dataset (geo-build)", penalties_table(penalty_tables)),
        "verdicts": ("Verdicts on the paper's claims", verdicts_table(verdicts(by_key))),
    }
    for name, (_, table) in sections.items():
        table.write_csv(out / f"{name}.csv")
    figures = write_figures(by_key, penalty_tables, out / "figures", embeddings)
    text = render(sections, figures, by_key, context, out)
    write_text_atomic(out / "REPORT.md", text)
    return out / "REPORT.md"


def write_figures(runs: dict[tuple[str, str], Run], tables: list[PenaltyTable], folder: Path,
                  embeddings: EmbeddingFn | None) -> list[Path]:
    written = [fig_learning_curves(runs, folder / "fig6_learning_curves.png"), fig_delta_q(runs, folder / "fig7_delta_q.png"),
               fig_performance_profiles(runs, folder / "performance_profiles.png")]
    for table in tables:
        name = slug(table.meta.get("dataset"))
        written.append(fig_penalty_histogram(table, folder / f"penalty_hist_{name}.png"))
        found = embeddings(table) if embeddings else None
        if found is not None:
            written.append(fig_embedding(table, found[0], folder / f"fig1_embedding_{name}.png", found[1]))
    return [p for p in written if p is not None]


def render(sections: dict[str, tuple[str, TableSet]], figures: list[Path], runs: dict[tuple[str, str], Run],
           context: dict[str, Any], out: Path) -> str:
    profile = context.get("profile", "unknown")
    lines = [
        f"# Reproduction report: Geometric Pessimism (profile `{profile}`)",
        "",
        f"**Budget:** {'; '.join(sorted({budget_of(r) for r in runs.values()})) or 'no runs'}. "
        f"**Data:** {'; '.join(sorted({dataset_source(r) for r in runs.values()})) or 'none'}.",
        "",
        f"Written {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}. Every number below carries the budget it "
        "ran on; the paper's numbers are from 5 seeds × 1M steps on D4RL's files and the MIMIC-III cohort.",
        "",
        *([context["note"], ""] if context.get("note") else []),
        "## Datasets used",
        "",
        *sorted({f"- {dataset_source(r)}" for r in runs.values()}),
        "",
    ]
    for name, (title, table) in sections.items():
        lines += [f"## {title}", "", table.md.markdown(), "", f"CSV: `{name}.csv`", ""]
    lines += ["## Figures", ""] + [f"- `{p.relative_to(out)}`" for p in figures] + [""]
    lines += ["## Commands", ""] + [f"    {c}" for c in context.get("commands", [])] + [""]
    if context.get("timings"):
        lines += ["## Stage timings", ""] + [f"- {k}: {v}" for k, v in context["timings"].items()] + [""]
    lines += ["## Versions", ""] + [f"- {k}: {v}" for k, v in {**versions(), **context.get("versions", {})}.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    import click

    @click.command(help="Build artifacts/report/ from run directories and penalty tables.")
    @click.option("--runs", "run_roots", multiple=True, default=["artifacts/reproduce"], show_default=True,
                  type=click.Path(path_type=Path), help="A run directory or a folder of them (repeatable).")
    @click.option("--tables", "table_root", default="artifacts", show_default=True, type=click.Path(path_type=Path),
                  help="A penalty table or a folder whose *.parquet files are penalty tables.")
    @click.option("--out", default="artifacts/report", show_default=True, type=click.Path(path_type=Path),
                  help="Where REPORT.md, the CSVs and figures go.")
    def cli(run_roots: tuple[Path, ...], table_root: Path, out: Path) -> None:
        tables = [table_root] if table_root.is_file() else sorted(table_root.glob("*.parquet"))
        path = build_report(find_runs(run_roots), tables, out, context={"commands": ["python -m trainer.report"]})
        print(path)

    cli.main(args=argv, standalone_mode=True)


if __name__ == "__main__":
    main()

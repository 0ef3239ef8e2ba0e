"""The report's tables, each kept as plain rows so it renders to markdown (formatted) and CSV (raw numbers)."""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geo_common.atomic import write_text_atomic
from geo_data.table import PenaltyTable
from geo_reproduce import stats
from geo_reproduce.plan import ALGOS
from geo_reproduce.report.pairs import Alignment, align, paired, progress, speeds_incomparable
from geo_reproduce.report.paper import ALGO_NAMES, METRIC_NAMES, WIS_METRIC
from geo_reproduce.report.quality import BANDS, Measured
from geo_reproduce.report.runs import (MUJOCO_TASKS, SEPSIS_TASK, Run, Stat, budget_of, cpus_of, dataset_short,
                                   dataset_source, final_scores, labelled, machine_of)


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
    footnote: str = ""  # a paragraph under the table

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.columns) + " |", "|" + "---|" * len(self.columns)]
        lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in self.rows]
        return "\n".join(lines + (["", self.footnote] if self.footnote else []))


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
            ours = stat.scaled(factor) if run and (stat := run.stat(metric)) else None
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


def _direction(delta: stats.Estimate, subject: str = "Geo-IQL", undecided: str = "inconclusive at this budget") -> str:
    """What the CI of subject − other excludes: 'Geo-IQL higher', 'Geo-IQL lower', else `undecided`."""
    return f"{subject} higher" if delta.low > 0 else f"{subject} lower" if delta.high < 0 else undecided


def sepsis_statistics_table(runs: dict[tuple[str, str], Run], metrics: tuple[str, ...]) -> TableSet:
    """Tables 2-3 as the field reports them now: per metric, each algorithm's IQM over seeds with its 95%
    stratified-bootstrap CI, and Geo-IQL − IQL (IQM difference, its CI, and what the CI says)."""
    md_rows, csv_rows = [], []
    for metric in metrics:
        finals = {a: final_scores(runs.get((SEPSIS_TASK, a)), metric) for a in ALGOS}
        present = {a: v for a, v in finals.items() if v is not None}
        if not present:
            continue
        est = stats.interval_estimates(present)
        cells = [_ci(est[a]["iqm"], 4) if a in est else "—" for a in ALGOS]
        pair = paired(runs, SEPSIS_TASK, "geo-iql", "iql", metric)
        delta = stats.difference(pair[0], pair[1]) if pair else None
        says = "—" if pair is None or delta is None else _direction(delta) if not pair[2].note else f"{pair[2].note}: {_direction(delta)}"
        md_rows.append([METRIC_NAMES.get(metric, metric), *cells,
                        f"{delta.point:+.4f} [{delta.low:+.4f}, {delta.high:+.4f}]" if delta else "—", says])
        csv_rows.append([metric, *(_num(est[a]["iqm"].point) if a in est else "" for a in ALGOS),
                         *((_num(delta.point), _num(delta.low), _num(delta.high)) if delta else ("", "", ""))])
    md = Table("Sepsis statistics", ["Metric", *(f"{ALGO_NAMES[a]} IQM [95% CI]" for a in ALGOS),
                                     "Geo-IQL − IQL [95% CI]", "The CI says"], md_rows)
    return TableSet(md, ["metric", *(f"iqm_{a}" for a in ALGOS), "diff_geo_iql", "diff_low", "diff_high"], csv_rows)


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
    """Wall time and steps/s per (dataset, algorithm), with the ratio to IQL on the same data and machine (none where
    pairs.speeds_incomparable says why not)."""
    md_rows, csv_rows = [], []
    for task in (*MUJOCO_TASKS, SEPSIS_TASK):
        iql = runs.get((task, "iql"))
        for algo in ALGOS:
            run = runs.get((task, algo))
            if run is None:
                continue
            sps = run.summary.get("steps_per_s")
            base = iql.summary.get("steps_per_s") if iql is not None and not speeds_incomparable(run, iql) else None
            ratio = sps / base if sps and base else None
            cpus = cpus_of(run)
            machine = machine_of(run) + (f"; CPUs {' → '.join(cpus)}" if len(set(cpus)) > 1 else "")
            load = run.stamp.get("load_average_at_start")  # other work on a shared machine skews speeds
            md_rows.append([task, ALGO_NAMES[algo], fmt(run.summary.get("wall_time_s"), 0), fmt(sps, 1),
                            fmt(ratio, 2), machine, fmt(load, 1), budget_of(run)])
            csv_rows.append([task, algo, _num(run.summary.get("wall_time_s")), _num(sps), _num(ratio), machine,
                             _num(load), budget_of(run)])
    md = Table("Compute", ["Task", "Algorithm", "Wall time (s)", "Steps/s (all seeds at once)", "× IQL's speed",
                           "Machine", "Load average at start", "Budget"], md_rows)
    return TableSet(md, ["task", "algo", "wall_time_s", "steps_per_s", "ratio_to_iql", "machine", "load_average",
                         "budget"], csv_rows)


def reward_scale_table(runs: dict[tuple[str, str], Run]) -> TableSet:
    """Per Geo-IQL run: the reward scale c, where it sits, and the penalty's weight in the reward's own units under
    each form: c·(r − P) weighs P as 1 unit of r, the paper's Algorithm 1 on CORL's scaled batches, c·r − P, as 1/c."""
    md_rows, csv_rows = [], []
    for task in (*MUJOCO_TASKS, SEPSIS_TASK):
        run = runs.get((task, "geo-iql"))
        if run is None:
            continue
        c = run.config.get("reward_scale")
        inside = run.config.get("settings", {}).get("scale_penalty")
        lam = run.lambda_base
        if c is None or inside is None:
            continue
        form = "c·(r − P)" if inside else "c·r − P (the paper's Algorithm 1)"
        paper = 1.0 / c  # P's weight in r's units under c·r − P
        weight = 1.0 if inside else paper
        md_rows.append([task, fmt(c, 4), form, fmt(lam, 2), fmt(weight, 2), fmt(paper, 2), budget_of(run)])
        csv_rows.append([task, c, bool(inside), _num(lam), weight, paper, budget_of(run)])
    md = Table("Reward scale", ["Task", "c (reward scale)", "Trained on", "λ_base", "P's weight in r's units",
                                "…in the paper's c·r − P", "Budget"], md_rows)
    return TableSet(md, ["task", "reward_scale", "scale_penalty", "lambda_base", "penalty_weight", "paper_form_weight",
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


def quality_table(found: list[Measured]) -> TableSet:
    """Penalty vs data quality per dataset (geo_reproduce.report.quality): ρ with return-to-go and episode return,
    mean P by episode-return band; a shuffle control's P in a row of its own."""
    labels = found[0].quality.band_labels if found else tuple(f"p{lo}–{hi}" for lo, hi in zip(BANDS[:-1], BANDS[1:]))
    md_rows = [[labelled(m.dataset), m.label,
                f"{m.quality.rho_return_to_go:+.3f}", f"{m.quality.rho_episode_return:+.3f}",
                *(fmt(v, 4) for v in m.quality.band_mean_penalty)] for m in found]
    md = Table("Penalty vs data quality", ["Dataset", "P", "ρ(P, return-to-go)", "ρ(P, episode return)",
                                           *(f"mean P, episodes {b}" for b in labels)], md_rows)
    keys = ["dataset", "penalty", "rho_return_to_go", "rho_episode_return", *(f"mean_penalty_{b}" for b in labels),
            *(f"rows_{b}" for b in labels)]
    csv_rows = [[m.dataset, m.penalty, m.quality.rho_return_to_go, m.quality.rho_episode_return, *m.quality.band_mean_penalty,
                 *m.quality.band_rows] for m in found]
    return TableSet(md, keys, csv_rows)


def _ci(e: stats.Estimate, digits: int = 2) -> str:
    return f"{e.point:.{digits}f} [{e.low:.{digits}f}, {e.high:.{digits}f}]"


def statistics_table(runs: dict[tuple[str, str], Run], paper: dict[tuple[str, str], Stat]) -> TableSet:
    """Per task and algorithm: IQM and mean of the final score with 95% stratified-bootstrap CIs, the sample std."""
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        for algo in ALGOS:
            run = runs.get((task, algo))
            last, best = final_scores(run), final_scores(run, "score_best")
            if run is None or last is None:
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
    """Geo-IQL against each baseline per task, at the step the pair shares (pairs.align): Δ IQM with its CI,
    P(Geo-IQL > baseline), the verdict it gives; a pair with an unfinished run, or of two budgets, gives its
    direction, no verdict."""
    md_rows, csv_rows = [], []
    for task in MUJOCO_TASKS:
        for algo in ("iql", "cql", "bc"):
            if (pair := paired(runs, task, "geo-iql", algo)) is None:
                continue
            geo, other, at = pair
            delta, poi = stats.difference(geo, other), stats.probability_of_improvement(geo, other)
            verdict = (stats.verdict(delta) if at.decides else  # a mid-schedule or unfinished pair: its direction only
                       f"none ({at.undecided}: {_direction(delta, undecided='inconclusive')})")
            md_rows.append([task, f"Geo-IQL vs {ALGO_NAMES[algo]}", _where(at), _ci(delta), _ci(poi), f"**{verdict}**"])
            csv_rows.append([task, algo, "" if at.step is None else at.step, at.interim,
                             *(_num(getattr(e, a)) for e in (delta, poi) for a in ("point", "low", "high")), verdict])
    md = Table("Comparisons", ["Task", "Pair", "At", "Δ IQM [95% CI]", "P(Geo-IQL > other) [95% CI]", "Geo-IQL > other"], md_rows)
    columns = ["task", "other", "step", "interim", "delta_iqm", "delta_low", "delta_high", "p_improvement", "p_low",
               "p_high", "verdict"]
    return TableSet(md, columns, csv_rows)


def variants_table(runs: dict[tuple[str, str], Run], variants: list[Run]) -> TableSet:
    """Each sensitivity or control run (a companion profile's run of a task and algorithm this report already has,
    with other settings) against that run, and against the task's IQL run, each at their common step: the IQMs, Δ
    with its CI and what the CI says. No claim and no choice is made from these: a value picked from reported scores
    would be tuned on the test."""
    md_rows, csv_rows = [], []
    for variant in variants:
        base = runs.get((variant.task, variant.algo))
        if (beside := _set_beside(variant, base)) is None:
            continue
        at, est, delta = beside
        against_iql = _set_beside(variant, runs.get((variant.task, "iql"))) if variant.algo != "iql" else None
        iql_md: list[Any] = ["—", "—"]
        iql_csv: list[Any] = ["", "", "", ""]
        if against_iql is not None:
            iql_at, _, iql_delta = against_iql
            iql_md = [f"{_ci(iql_delta)} ({_where(iql_at)})", _direction(iql_delta, "variant", "within seed noise")]
            iql_csv = ["" if iql_at.step is None else iql_at.step, _num(iql_delta.point), _num(iql_delta.low),
                       _num(iql_delta.high)]
        differs = ", ".join(_differences(variant, base)) or "(no override)"
        md_rows.append([variant.task, ALGO_NAMES.get(variant.algo, variant.algo), differs, fmt(variant.lambda_base), fmt(base.lambda_base),
                        _where(at), _ci(est["v"]["iqm"]), _ci(est["b"]["iqm"]), _ci(delta),
                        _direction(delta, "variant", "within seed noise"), *iql_md, budget_of(variant)])
        csv_rows.append([variant.task, variant.algo, differs, _num(variant.lambda_base), _num(base.lambda_base),
                         "" if at.step is None else at.step, at.interim, _num(est["v"]["iqm"].point),
                         _num(est["b"]["iqm"].point), _num(delta.point), _num(delta.low), _num(delta.high), *iql_csv,
                         budget_of(variant)])
    md = Table("Sensitivity", ["Task", "Algorithm", "Variant", "λ_base used", "…the report's run", "At", "Variant IQM [95% CI]",
                               "Report's run IQM [95% CI]", "Δ IQM [95% CI]", "The CI says", "Δ IQM vs IQL [95% CI]",
                               "…the CI says", "Budget"], md_rows)
    return TableSet(md, ["task", "algo", "variant", "lambda_base", "lambda_base_report", "step", "interim", "iqm",
                         "iqm_report", "delta", "delta_low", "delta_high", "step_iql", "delta_iql", "delta_iql_low",
                         "delta_iql_high", "budget"], csv_rows)


def _differences(variant: Run, base: Run) -> list[str]:
    """How a variant's run differs from the report's: its overrides, and its precision where that is another."""
    return [*(variant.config.get("overrides") or []),
            *([f"precision {variant.precision}"] if variant.precision != base.precision else [])]


def _set_beside(variant: Run, other: Run | None) -> tuple[Alignment, dict, stats.Estimate] | None:
    """(where, the IQMs' estimates {"v": variant's, "b": other's}, variant − other) at their common step, or None."""
    if (at := align(other, variant)) is None or other is None:
        return None
    x, y = at.scores(variant), at.scores(other)
    if x is None or y is None:
        return None
    return at, stats.interval_estimates({"v": x, "b": y}), stats.difference(x, y)


def _where(at: Alignment) -> str:
    """Where two runs were compared: their finals, or a step (interim while one is unfinished)."""
    return "final" if at.step is None else f"step {at.step:,}" + (" (interim)" if at.interim else "")


CONVERGENCE_SHARE = 0.5  # the threshold: this share of the way from the task's first-evaluation IQM to its best final one
CONVERGENCE_RULE = f"{CONVERGENCE_SHARE:.0%} of the way from the lowest first-evaluation IQM to the best final IQM"


def steps_to_threshold(runs: dict[tuple[str, str], Run], task: str) -> tuple[float, dict[str, np.ndarray], dict[str, int]]:
    """(threshold, {algo: steps per seed}, {algo: seeds that reached it}) for a task's algorithms with curves.

    The threshold is common to the task (CONVERGENCE_RULE over its algorithms; from 0 when none has a
    curve). A seed that never reaches it counts at its last evaluation step, so an estimate over such seeds
    is a lower bound.
    """
    finals = {a: v for a in ALGOS if (v := final_scores(runs.get((task, a)))) is not None}
    if not finals:
        return float("nan"), {}, {}
    iqm = stats.AGGREGATES["iqm"]
    curves = {a: c for a in finals if (c := runs[(task, a)].curve("score")) is not None}
    firsts = [iqm(values[0]) for _, values in curves.values()] or [0.0]
    threshold = stats.convergence_threshold(firsts, [iqm(v) for v in finals.values()], CONVERGENCE_SHARE)
    steps, reached = {}, {}
    for algo, curve in curves.items():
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
            if not (run := runs[(task, algo)]).finished:
                bound += f" (unfinished: {progress(run)})"
            md_rows.append([task, ALGO_NAMES[algo], f"{threshold:.1f}", f"{reached[algo]}/{len(per_seed)}", _ci(est, 0) + bound])
            csv_rows.append([task, algo, _num(threshold), reached[algo], len(per_seed), _num(est.point), _num(est.low), _num(est.high)])
    md = Table("Convergence", ["Task", "Algorithm", "Threshold (score)", "Seeds reaching it", "Steps to reach, IQM [95% CI]"], md_rows)
    return TableSet(md, ["task", "algo", "threshold", "reached", "seeds", "steps_iqm", "steps_low", "steps_high"], csv_rows)

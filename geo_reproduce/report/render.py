"""REPORT.md: the tables (with their CSVs) and figures of a set of runs, under one folder."""
from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from geo_common.atomic import write_text_atomic
from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_common.versions import versions
from geo_data.table import PenaltyTable, read_table
from geo_reproduce.report.figures import (fig_delta_q, fig_embedding, fig_learning_curves, fig_penalty_by_quality,
                                      fig_penalty_histogram, fig_performance_profiles, fig_sepsis_curves)
from geo_reproduce.report.paper import ALGO_NAMES, PAPER_RESULTS, TABLE2_METRICS, TABLE3_METRICS, load_paper, paper_sepsis, paper_table1
from geo_reproduce.report.runs import SEPSIS_TASK, Run, budget_of, dataset_source, display_name
from geo_reproduce.report.tables import (CONVERGENCE_RULE, TableSet, comparisons_table, compute_table, convergence_table,
                                     penalties_table, quality_table, reward_scale_table, sepsis_statistics_table, sepsis_table,
                                     statistics_table, survival_table, table1, variants_table)
from geo_reproduce.report.quality import Measured, penalty_vs_quality
from geo_reproduce.report.verdicts import verdicts, verdicts_table
from trainer.algos.geo_iql import shuffled_penalty
from trainer.run import RunDir


PACKAGES = ("numpy", "torch", "faiss-cpu", "pyarrow", "gymnasium", "mujoco", "stable-baselines3", "icu-sepsis", "matplotlib")


EmbeddingFn = Callable[[PenaltyTable], tuple[np.ndarray, np.ndarray | None] | None]
DatasetFn = Callable[[PenaltyTable], Any]  # table → its dataset (Transitions), or None where it is not at hand


HEADING = "# Reproduction report: Geometric Pessimism"  # REPORT.md's first line: how a report folder of ours is known


def first_line(context: dict[str, Any]) -> str:
    """REPORT.md's first line: HEADING, and the plan's profile where a plan made the report (a report of runs
    gathered by hand has none)."""
    return HEADING + (f" (profile `{context['profile']}`)" if context.get("profile") else "")


def check_report_folder(out: Path) -> None:
    """A report goes only into a new or empty folder, one holding a report of ours (REPORT.md, HEADING first), or one
    holding only the runs a publish copied in before its report (runs/, run directories each): its CSVs, figures and
    runs would replace a folder of someone else's files of the same names. Before anything is written."""
    if out.exists() and not out.is_dir():
        raise UserError(f"cannot write a report into {out}: it is a file; nothing was written: choose a folder")
    if blocked := next((p for p in out.parents if p.exists() and not p.is_dir()), None):
        raise UserError(f"cannot write a report into {out}: {blocked} is a file; nothing was written: choose a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    report, runs = out / "REPORT.md", out / "runs"
    ours = (report.is_file() and report.read_text(errors="replace").startswith(HEADING)) or (
        [p.name for p in out.iterdir()] == ["runs"] and runs.is_dir() and all(RunDir(run).is_run() for run in runs.iterdir()))
    if not ours:
        raise UserError(f"cannot write a report into {out}: it holds files but no report of ours (REPORT.md); nothing was "
                        "written: choose another folder")


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", display_name(text))


# Each domain's own sections: in a report only where it has a run of that domain (or no runs at all).
DOMAIN_SECTIONS = {"mujoco": ("table1", "statistics", "comparisons", "convergence"),
                   "sepsis": ("table2", "table3", "sepsis_statistics", "survival")}


def build_report(runs: Iterable[Run], tables: Iterable[Path], out: Path, *, paper_path: Path = PAPER_RESULTS,
                 context: dict[str, Any] | None = None, embeddings: EmbeddingFn | None = None,
                 datasets: DatasetFn | None = None, variants: Iterable[Run] = ()) -> Path:
    """Write REPORT.md, the tables as CSV and the figures under `out`; return REPORT.md's path.

    variants: sensitivity runs, each of a task and algorithm among `runs` with other settings (e.g. λ_base), set
    beside that run at their common step in a section of their own; they change no table and no verdict.
    context: what reproduce knows (profile, commands, machine, timings) for the report's header.
    embeddings: table → (dataset φ [N, d], policy φ [M, d] or None), for Figs. 1–2; skipped if None.
    datasets: table → its Transitions (or None), for penalty vs data quality; skipped if None.
    """
    out = Path(out)
    check_report_folder(out)
    penalty_tables = [read_table(p) for p in tables]  # a bad table stops here, before the folder is made
    out.mkdir(parents=True, exist_ok=True)
    context = context or {}
    if not (out / "REPORT.md").is_file():  # marks the folder ours (and its profile) first: an interrupted build runs again
        write_text_atomic(out / "REPORT.md", f"{first_line(context)}\n\n"
                                             "(being written: an interrupted build; run it again)\n")
    by_key = {(r.task, r.algo): r for r in runs}
    paper = load_paper(paper_path)
    variants = list(variants)
    quality = [m for t in penalty_tables for m in _quality(t, datasets, [*by_key.values(), *variants])]
    t2_paper, t2_units = paper_sepsis(paper, "table2")
    t3_paper, t3_units = paper_sepsis(paper, "table3")
    sections = {
        "table1": ("Table 1: D4RL normalised score (mean ± sample std over seeds)", table1(by_key, paper_table1(paper))),
        "statistics": ("Table 1 as the field reports it now: IQM and mean with 95% stratified-bootstrap CIs over seeds "
                       "(rliable); the paper prints mean ± std (its ddof is not stated)", statistics_table(by_key, paper_table1(paper))),
        "comparisons": ("Geo-IQL against each baseline at the step both runs reached (their finals when both finished "
                        "one budget): the CI of the IQM difference decides (held / not held / inconclusive at this "
                        "budget); a pair with an unfinished run, or runs of different budgets (the longer one mid-schedule), decides nothing", comparisons_table(by_key)),
        "convergence": (f"Convergence: steps until the score first reaches {CONVERGENCE_RULE}",
                        convergence_table(by_key)),
        "table2": ("Table 2: clinician agreement and policy quality (sepsis)",
                   sepsis_table("Table 2", TABLE2_METRICS, by_key, t2_paper, t2_units)),
        "table3": ("Table 3: safety (sepsis)", sepsis_table("Table 3", TABLE3_METRICS, by_key, t3_paper, t3_units)),
        "sepsis_statistics": ("Tables 2-3 as the field reports them now: IQM over seeds with 95% stratified-bootstrap CIs "
                              "(rliable), and Geo-IQL − IQL with the CI of the IQM difference",
                              sepsis_statistics_table(by_key, (*TABLE2_METRICS, *TABLE3_METRICS, "true_survival", "wis_survival"))),
        "survival": ("True survival in the ICU-Sepsis MDP (beyond the paper)", survival_table(by_key)),
        "compute": ("Compute: wall time and steps/s on this machine", compute_table(by_key)),
        "penalties": ("Penalty statistics per dataset (geo-build: P at the table's own λ_base; Geo-IQL trains on "
                      "P · λ/λ_table, λ as its config.json's table.lambda_base_used)", penalties_table(penalty_tables)),
        "reward_scale": ("Where the reward scale c sits (issue 24, 4c): this project trains Geo-IQL on r' = c·(r − P) by "
                         "default, so λ means the same whatever c; the paper's Algorithm 1, run on CORL's already-scaled "
                         "batches, is c·r − P, a penalty 1/c times stronger for the same λ (`--no-scale-penalty`). c = 1 "
                         "(no reward normalisation) makes the two one", reward_scale_table(by_key)),
        "quality": ("Penalty vs data quality (no training involved): Spearman's ρ of P with the return-to-go and the episode "
                    "return, and mean P by band of episode return. The penalty keeps a policy on good trajectories only "
                    "where these are dense: ρ < 0 and the best band's P lowest", quality_table(quality)),
        "verdicts": ("Verdicts on the paper's claims", verdicts_table(verdicts(by_key), (task for task, _ in by_key))),
    }
    present = {"sepsis" if task == SEPSIS_TASK else "mujoco" for task, _ in by_key} or set(DOMAIN_SECTIONS)
    for domain, names in DOMAIN_SECTIONS.items():
        # A hopper-only report holds no sepsis tables of "not run"; its verdicts table names those claims in one line.
        if domain not in present:
            for name in names:
                del sections[name]
                (out / f"{name}.csv").unlink(missing_ok=True)  # an earlier build's, into this folder
    if variants:
        sections["sensitivity"] = ("Sensitivity and control runs (nothing is chosen from them): each beside the report's run "
                                   "of its task and algorithm, and beside the task's IQL, at their common step",
                                   variants_table(by_key, variants))
    for name, (_, table) in sections.items():
        table.write_csv(out / f"{name}.csv")
    figures = write_figures(by_key, penalty_tables, out / "figures", embeddings)
    figures += [fig_penalty_by_quality(m, out / "figures" / f"penalty_by_return_{slug(m.dataset)}{m.file_suffix}.png")
                for m in quality]
    for stale in {p for p in (out / "figures").glob("*.png") if p.stem in FIGURES or p.name.startswith(FIGURE_FAMILIES)} - set(figures):
        stale.unlink()  # an earlier build's, of data this one lacks (a figure of the user's own stays)
    notes = table_notes(penalty_tables, [*by_key.values(), *variants])
    text = render(sections, figures, by_key, {**context, "table_notes": notes}, out)
    write_text_atomic(out / "REPORT.md", text)
    return out / "REPORT.md"


# What every figure the report draws is named (write_figures, penalty_by_return_*): the ones a rebuild may remove.
FIGURES = ("fig6_learning_curves", "fig7_delta_q", "sepsis_true_survival", "sepsis_delta_q_common", "performance_profiles")
FIGURE_FAMILIES = ("penalty_hist_", "fig1_embedding_", "penalty_by_return_")  # one per dataset


def table_notes(tables: list[PenaltyTable], runs: list[Run]) -> list[str]:
    """A line for each table that is not the file the runs of its dataset trained on (their config.json's table.sha256):
    a rebuild with the same parameters (e.g. on another CPU, whose floating-point sums differ in the last bits),
    another build of the data (other k, α, index, λ_base), or a table of data no run here trained on. Its statistics
    and figures are then not those of the runs' table, which the report must say."""
    notes = []
    for table in tables:
        if table.path is None:
            continue
        own = [r.config["table"] for r in runs if (r.config.get("table") or {}).get("sha256")
               and r.config["table"].get("dataset_fingerprint") == table.meta.get("dataset_fingerprint")]
        trained = {t["sha256"] for t in own}
        if runs and not any((r.config.get("dataset") or {}).get("fingerprint") == table.meta.get("dataset_fingerprint")
                            or (r.config.get("table") or {}).get("dataset_fingerprint") == table.meta.get("dataset_fingerprint")
                            for r in runs):
            notes.append(f"{table.path.name} is a table of {table.meta.get('dataset')}, which no run here trained on: "
                         "its penalty statistics and figures below stand beside runs of other data.")
        elif own and (sha := file_sha256(table.path)) not in trained:
            params = table.meta.get("params") or {}
            other = sorted({f"{k} {params.get(k)!r}, not {t['params'][k]!r}" for t in own for k in t.get("params") or {}
                            if k in params and k not in ("index_file", "index_sha256") and params[k] != t["params"][k]})
            what = f"another build of the same data ({'; '.join(other)})" if other else "a rebuild of it"
            notes.append(f"{table.path.name} (sha256 {sha[:12]}…) is not the table these runs trained on "
                         f"({', '.join(sorted(s[:12] + '…' for s in trained))}): {what}, so the penalty statistics "
                         "and figures below are of this table, the runs' scores of theirs.")
    return notes


def _quality(table: PenaltyTable, datasets: DatasetFn | None, runs: list[Run]) -> list[Measured]:
    """Penalty vs quality for a table whose dataset is at hand (the same rows: its fingerprint is the table's), and
    for each permutation of its P a shuffle control among `runs` trained on: the control's own evidence that it
    kept the values and lost the geometry."""
    t = datasets(table) if datasets is not None else None
    if t is None or t.fingerprint != table.meta.get("dataset_fingerprint"):
        return []
    name = str(table.meta.get("dataset"))
    seeds = sorted({s for r in runs if r.dataset == name and (s := r.shuffle_penalty_seed) is not None})
    return [Measured(name, penalty_vs_quality(table.penalty, t.rewards, t.episode_ends)),
            *(Measured(name, penalty_vs_quality(shuffled_penalty(table.penalty, s), t.rewards, t.episode_ends), s)
              for s in seeds)]


def write_figures(runs: dict[tuple[str, str], Run], tables: list[PenaltyTable], folder: Path,
                  embeddings: EmbeddingFn | None) -> list[Path]:
    written = [fig_learning_curves(runs, folder / "fig6_learning_curves.png"), fig_delta_q(runs, folder / "fig7_delta_q.png"),
               fig_sepsis_curves(runs, "true_survival", "True survival in the ICU-Sepsis MDP", "survival probability",
                                 folder / "sepsis_true_survival.png"),
               fig_sepsis_curves(runs, "delta_q_common", "ΔQ under one common critic", "ΔQ, common critic",
                                 folder / "sepsis_delta_q_common.png", reference=0.0),
               fig_performance_profiles(runs, folder / "performance_profiles.png")]
    for table in tables:
        name = slug(table.meta["dataset"])
        written.append(fig_penalty_histogram(table, folder / f"penalty_hist_{name}.png"))
        found = embeddings(table) if embeddings else None
        if found is not None:
            written.append(fig_embedding(table, found[0], folder / f"fig1_embedding_{name}.png", found[1]))
    return [p for p in written if p is not None]


def budgets(runs: dict[tuple[str, str], Run]) -> str:
    """Each budget once, with the runs that trained on it: "cpu: 200,000 steps × 5 seeds (hopper-… IQL, …); …"."""
    held: dict[str, list[str]] = {}
    for (task, algo), run in sorted(runs.items()):
        held.setdefault(budget_of(run), []).append(f"{task} {ALGO_NAMES.get(algo, algo)}")
    return "; ".join(f"{budget} ({', '.join(names)})" for budget, names in sorted(held.items())) or "no runs"


def render(sections: dict[str, tuple[str, TableSet]], figures: list[Path], runs: dict[tuple[str, str], Run],
           context: dict[str, Any], out: Path) -> str:
    lines = [
        first_line(context),
        "",
        f"**Budget:** {budgets(runs)}. "
        f"**Data:** {'; '.join(sorted({dataset_source(r) for r in runs.values()})) or 'none'}.",
        "",
        f"Written {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}. Every number below carries the budget it "
        "ran on; the paper's MuJoCo numbers are from 5 seeds × 1M steps on D4RL's files, its sepsis numbers from the "
        "MIMIC-III cohort (it states no step count there). IQM: the interquartile mean over seeds, the mean of the middle "
        "half of their scores (scipy's trim_mean(·, 0.25), as rliable computes it; with 5 seeds the middle 3).",
        "",
        *([context["note"], ""] if context.get("note") else []),
        "## Datasets used",
        "",
        *sorted({f"- {dataset_source(r)}" for r in runs.values()}),
        "",
        *[f"**Penalty table:** {note}\n" for note in context.get("table_notes", [])],
    ]
    for name, (title, table) in sections.items():
        lines += [f"## {title}", "", table.md.markdown(), "", f"CSV: `{name}.csv`", ""]
    lines += ["## Figures", ""] + [f"- `{p.relative_to(out)}`" for p in figures] + [""]
    made = [r.stamp["command"] for r in runs.values() if r.stamp.get("command")]
    lines += ["## Commands", "", "How each run was made (its reproduce.json), then how this report's plan runs:", ""] + [
        f"    {c}" for c in dict.fromkeys([*made, *context.get("commands", [])])] + [""]
    if context.get("timings"):
        lines += ["## Stage timings", ""] + [f"- {k}: {v}" for k, v in context["timings"].items()] + [""]
    lines += ["## Versions", "", "This report's environment (each run's own are in its config.json):", ""] + [
        f"- {k}: {v}" for k, v in {**versions(PACKAGES, missing="not installed"), **context.get("versions", {})}.items()]
    return "\n".join(lines) + "\n"

"""What the paper reports: its algorithms and metrics, and its numbers (trainer/configs/paper_results.toml)."""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from geo_reproduce.report.runs import Stat, task_of
from trainer.task_files import paper_results_path

PAPER_RESULTS = paper_results_path()
ALGO_NAMES = {"bc": "BC", "cql": "CQL", "iql": "IQL", "geo-iql": "Geo-IQL"}
# delta_q_common is not the paper's: ΔQ under one critic for every algorithm (docs/sepsis.md), beside its delta_q.
TABLE2_METRICS = ("agreement", "p_clinician_action", "kl_divergence", "delta_q", "delta_q_common", "entropy",
                  "terminal_agreement")
TABLE3_METRICS = ("vaso_deviation", "fluid_deviation", "extreme_agreement")
METRIC_NAMES = {
    "agreement": "P-C Agr.", "p_clinician_action": "P(Clin. Act.)", "kl_divergence": "KL-Div.",
    "delta_q": "ΔQ", "delta_q_common": "ΔQ, common critic", "entropy": "Entropy", "terminal_agreement": "Term. Agr.",
    "vaso_deviation": "Vaso. Dev.", "fluid_deviation": "Fluids Dev.", "extreme_agreement": "Ext. Agr.",
}
WIS_METRIC = "wis_survival"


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

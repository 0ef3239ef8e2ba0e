"""The report's figures: learning curves (Fig. 6), ΔQ (Fig. 7), performance profiles, φ embeddings (Figs. 1–2), penalties."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geo_common.figures import LEGEND_SIZE, TITLE_SIZE, finish_axes, panel_title, pyplot, save_figure, steps_axis
from geo_data.table import PenaltyTable
from geo_reproduce import provenance, stats
from geo_reproduce.plan import ALGOS
from geo_reproduce.report.pairs import progress
from geo_reproduce.report.paper import ALGO_NAMES
from geo_reproduce.report.runs import (MUJOCO_TASKS, SEPSIS_TASK, Run, budget_of, dataset_short, display_name, final_scores,
                                       labelled, provenance_of)
from geo_reproduce.report.quality import Measured
from geo_reproduce.report.tables import penalty_stats


ALGO_COLORS = {"bc": "tab:gray", "cql": "tab:blue", "iql": "tab:orange", "geo-iql": "tab:green"}


def _band(ax, steps: np.ndarray, values: np.ndarray, algo: str, label: str | None = None) -> None:
    """IQM over seeds with its 95% stratified-bootstrap band (markers: a run with one evaluation is a point)."""
    iqm, low, high = stats.curve_bands(values)
    ax.plot(steps, iqm, label=label or ALGO_NAMES[algo], color=ALGO_COLORS[algo], marker="o", markersize=2.5)
    ax.fill_between(steps, low, high, alpha=0.2, color=ALGO_COLORS[algo])


def _panel_labels(runs: list[Run]) -> tuple[tuple[str, ...], str | None, dict[str, str]]:
    """(a panel's title: its data's true name, then its kind; the legend's title: the budget its runs share, else
    None; {algo: legend name}, each run's steps where budgets differ: an unfinished run, or CQL's shorter budget,
    stands at other steps)."""
    budgets = {budget_of(r) for r in runs}
    shared = budgets.pop() if len(budgets) == 1 else None
    kind = provenance.kind_words(provenance_of(runs[0]))
    title = (display_name(runs[0].dataset), *([kind] if kind else []))
    return title, shared, {r.algo: ALGO_NAMES[r.algo] if shared else progress(r) for r in runs}


def _task_panels(tasks: list[str]):
    """(figure, axes): one panel per task, side by side."""
    fig, axes = pyplot().subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    return fig, axes[0]


def _label(ax, title: tuple[str, ...], xlabel: str, ylabel: str, budget: str | None) -> None:
    """Every run figure alike: what and on which data in the title, the budget as the legend's title."""
    panel_title(ax, *title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    finish_axes(ax, title=budget)


def fig_learning_curves(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """Fig. 6: normalised score over training, IQM over seeds with a 95% bootstrap band, one panel per task."""
    curves = {key: c for key, run in runs.items() if key[0] in MUJOCO_TASKS and (c := run.curve("score")) is not None}
    tasks = [t for t in MUJOCO_TASKS if any((t, a) in curves for a in ALGOS)]
    if not tasks:
        return None
    fig, axes = _task_panels(tasks)
    for ax, task in zip(axes, tasks):
        title, budget, names = _panel_labels([runs[(task, a)] for a in ALGOS if (task, a) in curves])
        for algo, name in names.items():
            _band(ax, *curves[(task, algo)], algo, name)
        _label(ax, title, "gradient steps", "D4RL normalised score (IQM, 95% CI band)", budget)
        steps_axis(ax)
    return save_figure(fig, path)


def fig_performance_profiles(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """rliable's performance profile per task: the share of runs whose final score exceeds τ, with 95% CIs."""
    tasks = [t for t in MUJOCO_TASKS if any(final_scores(runs.get((t, a))) is not None for a in ALGOS)]
    if not tasks:
        return None
    fig, axes = _task_panels(tasks)
    for ax, task in zip(axes, tasks):
        scores = {a: v for a in ALGOS if (v := final_scores(runs.get((task, a)))) is not None}
        top = max(float(v.max()) for v in scores.values())
        taus = np.linspace(0.0, max(top * 1.05, 1.0), 101)
        title, budget, names = _panel_labels([runs[(task, a)] for a in scores])
        for algo, algo_scores in scores.items():
            profile, low, high = stats.performance_profile(algo_scores, taus)
            ax.plot(taus, profile, label=names[algo], color=ALGO_COLORS[algo])
            ax.fill_between(taus, low, high, alpha=0.2, color=ALGO_COLORS[algo])
        _label(ax, title, "final D4RL normalised score τ", "fraction of runs with score > τ", budget)
    return save_figure(fig, path)


def fig_delta_q(runs: dict[tuple[str, str], Run], path: Path) -> Path | None:
    """Fig. 7: ΔQ = E[Q(s, π(s)) − Q(s, a_clin)] over training, IQL vs Geo-IQL."""
    return fig_sepsis_curves(runs, "delta_q", "Q-improvement ΔQ", "ΔQ (held-out patients)", path, ("iql", "geo-iql"), 0.0)


def fig_sepsis_curves(runs: dict[tuple[str, str], Run], metric: str, title: str, ylabel: str, path: Path,
                      algos: tuple[str, ...] = ALGOS, reference: float | None = None) -> Path | None:
    """A sepsis metric over training, mean and bootstrap band over seeds per algorithm: whether it has flattened."""
    pairs = [(a, runs[(SEPSIS_TASK, a)]) for a in algos if (SEPSIS_TASK, a) in runs]
    curves = [(a, r, curve) for a, r in pairs if (curve := r.curve(metric)) is not None]
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for algo, run, curve in curves:
        _band(ax, *curve, algo)
    if reference is not None:
        ax.axhline(reference, color="grey", lw=0.8)
    _label(ax, (title, dataset_short(curves[0][1])), "gradient steps", ylabel, budget_of(curves[0][1]))
    steps_axis(ax)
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
    panel_title(ax, f"φ(s, a) on its first 3 principal axes, {len(keep):,} of {len(embedding):,} points",
                labelled(table.meta["dataset"]))
    finish_axes(ax)
    return save_figure(fig, path)


def fig_penalty_by_quality(measured: Measured, path: Path) -> Path:
    """Mean P of the transitions in each band of episode return (worst quarter … best 10 %)."""
    plt = pyplot()
    quality = measured.quality
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(quality.band_labels))
    ax.bar(x, quality.band_mean_penalty, color="tab:purple" if measured.shuffle_seed is None else "tab:gray")
    ax.set_xticks(x, [f"{b}\n({n:,} ep.)" for b, n in zip(quality.band_labels, quality.band_episodes)], fontsize=8)
    ax.set_xlabel("episodes by return (percentile band)")
    ax.set_ylabel("mean penalty P of their transitions")
    panel_title(ax, labelled(measured.dataset), f"P: {measured.label}")
    ax.text(0.98, 0.96, f"ρ(P, return-to-go) {quality.rho_return_to_go:+.3f}\nρ(P, episode return) "
            f"{quality.rho_episode_return:+.3f}", transform=ax.transAxes, ha="right", va="top", fontsize=LEGEND_SIZE,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
    finish_axes(ax, legend=False)
    return save_figure(fig, path)


def fig_penalty_histogram(table: PenaltyTable, path: Path) -> Path:
    """Ũ with the safe threshold τ marked (left) and the penalty P of the penalised rows (right)."""
    stats = penalty_stats(table)
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.5))
    left.hist(table.columns["knn_distance"], bins=100, color="tab:blue")
    left.axvline(stats["tau"], color="red", label=f"τ = {stats['tau']:.3g} (α = {stats['alpha']})")
    left.set_xlabel("mean kNN distance Ũ")
    penalised = table.penalty[table.penalty > 0]
    right.hist(penalised if len(penalised) else [0.0], bins=100, color="tab:orange", log=True)
    right.set_xlabel(f"penalty P > 0 ({100 * stats['share_penalised']:.1f} % of {stats['N']:,} rows)")
    fig.suptitle(labelled(table.meta["dataset"]), fontsize=TITLE_SIZE)  # one line over both panels
    finish_axes(left)
    finish_axes(right, legend=False)
    return save_figure(fig, path)

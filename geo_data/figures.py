"""A dataset's own figure for `geo-data info --plot`."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geo_common.figures import pyplot, save_figure
from geo_data.transitions import Transitions


def dataset_figure(data: Transitions, path: str | Path, scores: np.ndarray | None = None) -> Path:
    """Each episode's normalised score (or, without `scores`, its return) by the step it started at, their
    histogram, and a generator's evaluation curve.

    A replay buffer shows its policy improving from left to right; the evaluation curve
    (metadata/learning_curve_*, written by geo-data generate, in normalised score) is drawn over the
    scores with the target that stopped the run.
    """
    plt = pyplot()
    unit = "return" if scores is None else "normalised score"
    values = data.episode_returns() if scores is None else np.asarray(scores)
    starts = np.array([s.start for s in data.episode_slices()])
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]})
    left.scatter(starts, values, s=4, alpha=0.5, color="tab:blue", label=f"episode {unit} (recorded)")
    meta = data.metadata
    if "learning_curve_steps" in meta and scores is not None:
        steps, curve = np.asarray(meta["learning_curve_steps"]), np.asarray(meta["learning_curve_scores"])
        left.plot(steps, curve, color="tab:orange", marker="o", ms=3, label="evaluation (deterministic policy)")
        if "target_score" in meta and np.isfinite(target := float(np.asarray(meta["target_score"]))):  # d4rl-size: none
            left.axhline(target, color="gray", ls="--", label="target")
    left.set(xlabel="transition index (env step)", ylabel=unit, title=data.name)
    left.legend(loc="upper left", fontsize=8)
    right.hist(values, bins=40, color="tab:blue", alpha=0.8)
    right.set(xlabel=unit, ylabel="episodes", title=f"{len(values):,} episodes, {len(data):,} transitions")
    fig.tight_layout()
    return save_figure(fig, path)

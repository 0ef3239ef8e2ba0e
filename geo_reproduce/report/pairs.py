"""Two runs side by side at one step: their finals when both finished one budget, else the last step both evaluated.

A run's final score is its score at its own last evaluation, so two runs at different steps (one
unfinished, or a shorter budget) compare different amounts of training. Every comparison of the
report goes through `align`: it names the step it compares at, and a pair with an unfinished run, or
of two budgets (the longer run mid-schedule at the shorter's step), gives numbers that decide no claim.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geo_common.run_dirs import RESUMES
from geo_reproduce.report.paper import ALGO_NAMES
from geo_reproduce.report.runs import Run, cpus_of, final_scores, machine_of


# The fewest seeds per algorithm whose 95% bootstrap CI may decide a claim. With fewer, the resampled seeds show too
# little spread: on pairs with no true difference the rule decided 19% of them at 3 seeds, 33% at 2 (one seed: a CI
# of no width, every pair), against 7% at 4 and 5 and 4% at 8–10 (bench/verdict_calibration.py, 2,000 pairs each).
MIN_SEEDS = 4


@dataclass(frozen=True)
class Alignment:
    """Where two runs' scores are read: `step` None is each one's final evaluation (both finished one budget)."""

    step: int | None
    interim: bool  # one run is unfinished: the numbers describe `step`, not the budget, and decide nothing
    note: str  # "" for finals at one budget, with scores that can decide; else where, and why not
    unfit: str = ""  # why these scores cannot decide whatever the step: too few seeds, or a seed without a score

    @property
    def decides(self) -> bool:
        """Whether a claim about final scores can be decided here: both finals at one budget, of enough seeds with a
        score each. At the shorter budget's step the longer run is mid-schedule (its cosine learning rate still
        high), so that decides nothing either."""
        return self.step is None and not self.unfit

    @property
    def undecided(self) -> str:
        """Why not, in a word or three: 'interim', 'other budgets', or the scores' own reason."""
        return "interim" if self.interim else "other budgets" if self.step is not None else self.unfit

    def scores(self, run: Run, metric: str = "score") -> np.ndarray | None:
        """`run`'s `metric` per seed at the aligned step; None where it was not evaluated there."""
        if self.step is None:
            return final_scores(run, metric)
        curve = run.curve(metric)
        if curve is None or self.step not in curve[0]:
            return None
        return curve[1][int(np.flatnonzero(curve[0] == self.step)[0])]


def evaluated_steps(curve) -> set[int]:
    """The steps of a curve (steps [T], values [T, seeds]) where every seed was evaluated (a run killed while writing
    an evaluation leaves a seed without one)."""
    steps, values = curve
    return {int(s) for s, v in zip(steps, values) if np.isfinite(v).all()}


def progress(run: Run) -> str:
    """'IQL at 112,506/200,000 steps' (unfinished) or 'CQL 20,000 steps'."""
    name, done, budget = ALGO_NAMES.get(run.algo, run.algo), run.steps_done, run.summary.get("steps")
    return f"{name} {done:,} steps" if run.finished else f"{name} at {done:,}/{int(budget or 0):,} steps"


def align(a: Run | None, b: Run | None, metric: str = "score") -> Alignment | None:
    """Where `a` and `b` compare; None when one is missing or they share no evaluated step."""
    if a is None or b is None:
        return None
    if a.finished and b.finished and a.steps_done == b.steps_done:
        return Alignment(None, False, "")
    ca, cb = a.curve(metric), b.curve(metric)
    if ca is None or cb is None:
        return None
    common = evaluated_steps(ca) & evaluated_steps(cb)
    if not common:
        return None
    step, interim = int(max(common)), not (a.finished and b.finished)
    why = "the last step both evaluated" if interim else "the shorter budget, the longer run mid-schedule"
    note = f"at step {step:,}, {why} ({progress(a)}, {progress(b)})"
    return Alignment(step, interim, ("interim, unfinished: " if interim else "") + note)


def paired(runs: dict[tuple[str, str], Run], task: str, a: str, b: str,
           metric: str = "score") -> tuple[np.ndarray, np.ndarray, Alignment] | None:
    """(a's scores, b's scores, where) for algorithms `a` and `b` on `task`; None when they cannot be compared."""
    ra, rb = runs.get((task, a)), runs.get((task, b))
    at = align(ra, rb, metric)
    if ra is None or rb is None or at is None:
        return None
    x, y = at.scores(ra, metric), at.scores(rb, metric)
    if x is None or y is None:
        return None
    if unfit := other_data(ra, rb) or scores_unfit(x, y):
        at = replace(at, unfit=unfit, note="; ".join(filter(None, (at.note, unfit))))
    return x, y, at


def other_data(a: Run, b: Run) -> str:
    """'' when both runs trained on one dataset (config.json's fingerprint; a run that records none is taken at its
    task's name), else why the pair compares nothing: another buffer of the same task, or a penalised copy of it."""
    fa, fb = (str((r.config.get("dataset") or {}).get("fingerprint") or "") for r in (a, b))
    if fa and fb and fa != fb:
        return f"trained on different datasets ({a.dataset} {fa[:8]}…, {b.dataset} {fb[:8]}…)"
    return ""


def scores_unfit(*scores: np.ndarray) -> str:
    """Why these per-seed scores (seeds on the last axis: [seeds], or a curve's [evaluations, seeds]) cannot decide a
    claim ('' when they can): fewer than MIN_SEEDS of one algorithm, or a seed without a score (NaN: summary.json
    keeps a non-finite value as null), which a CI would hide or spread."""
    if missing := [int(np.isnan(x).sum()) for x in scores if np.isnan(x).any()]:  # inf is a value: never reached
        return f"{sum(missing)} seed score{'s' if sum(missing) > 1 else ''} missing (NaN)"
    if min(x.shape[-1] for x in scores) < MIN_SEEDS:
        return (f"{' and '.join(str(x.shape[-1]) for x in scores)} seeds, fewer than {MIN_SEEDS} "
                "(too few for a 95% bootstrap CI to decide)")
    return ""


def speeds_incomparable(a: Run, b: Run) -> str | None:
    """Why `a`'s and `b`'s steps/s cannot be set side by side (None when they can): each must have run on one CPU
    from start to end (a rate averaged over two CPUs is neither's), both on the same machine, and each in one session
    (a resumed run's rate averages sessions whose cores may have been shared)."""
    if moved := [r for r in (a, b) if len(set(cpus_of(r))) > 1]:
        return (f"{' and '.join(ALGO_NAMES.get(r.algo, r.algo) for r in moved)} continued on another CPU: "
                f"{'; '.join(' → '.join(cpus_of(r)) for r in moved)}")
    if machine_of(a) != machine_of(b):
        return f"ran on {machine_of(a)}, {ALGO_NAMES.get(b.algo, b.algo)} on {machine_of(b)}"
    if resumed := [r for r in (a, b) if r.config.get(RESUMES)]:  # each session's cores shared or not, unrecorded
        said = [f"{ALGO_NAMES.get(r.algo, r.algo)} ({n} resume{'s' * (n > 1)})" for r in resumed if (n := len(r.config[RESUMES]))]
        return f"{' and '.join(said)} continued in later sessions: a rate over sessions averages their cores' loads"
    return None

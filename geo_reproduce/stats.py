"""Statistics over seeds as the field reports them now (Agarwal et al., NeurIPS 2021, the `rliable` package).

Scores are one number per run (seed): a final or best evaluation score. Every estimate comes with a
stratified-bootstrap 95% confidence interval over seeds (percentile method), computed as rliable does
but vectorised (tests/test_stats.py checks it against rliable itself):
  IQM        interquartile mean: scipy's trim_mean(·, 0.25), as rliable's aggregate_iqm, a quarter of the runs cut
             from each end, rounded down (with 5 seeds the mean of the middle 3, with 4 the middle 2, with 3 or
             fewer none: the mean)
  mean       with its CI, and the sample std (ddof 1) that papers mean by "± over 5 seeds"
  Δ IQM      IQM(x) − IQM(y), each algorithm's seeds resampled on their own (runs are independent)
  P(x > y)   probability of improvement (Mann-Whitney U / n_x n_y) with its CI
A claim "x beats y" is **held** when the CI of Δ lies above 0, **not held** when it lies below 0, and
**inconclusive at this budget** when it spans 0: overlapping noise is never a verdict. Every function takes one
task's runs, 1-D: rliable's stratification over tasks is not done here (one task is one stratum), so several tasks'
scores are refused rather than pooled.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.stats import trim_mean

REPS = 50_000  # bootstrap replications, rliable's default
SEED = 0  # the bootstrap's own random state: a report is reproducible


@dataclass(frozen=True)
class Estimate:
    point: float
    low: float
    high: float

    def __str__(self) -> str:
        d = self._digits(2)
        return f"{self.point:.{d}f} [{self.low:.{d}f}, {self.high:.{d}f}]"

    def signed(self, digits: int = 2) -> str:
        """'+1.23 [-0.45, +2.90]': a difference and its CI."""
        d = self._digits(digits)
        return f"{self.point:+.{d}f} [{self.low:+.{d}f}, {self.high:+.{d}f}]"

    def _digits(self, digits: int) -> int:
        """`digits`, or more where a non-zero value would print as 0 (a CI of [+0.00, +0.00] that decides "held"
        must show why): two significant figures of the smallest such value, at most 8 decimals."""
        tiny = [abs(v) for v in (self.point, self.low, self.high) if v and abs(v) < 0.5 * 10.0 ** -digits]
        return min(8, max(digits, 1 - int(np.floor(np.log10(min(tiny)))))) if tiny else digits


# Aggregates over the last axis (runs), so a whole bootstrap sample [reps, runs] is one call.
AGGREGATES = {"iqm": lambda a: trim_mean(a, 0.25, axis=-1), "mean": lambda a: np.mean(a, axis=-1),
              "std": lambda a: np.std(a, axis=-1, ddof=1)}


def _runs(x) -> np.ndarray:
    """One task's per-run scores as float64 [runs]; a 2-D array (tasks × runs) is refused: pooling its runs would
    bootstrap across tasks, which is not rliable's stratified bootstrap."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim > 1:
        raise ValueError(f"one task's runs, a 1-D array: got shape {x.shape}")
    return x.reshape(-1)


def _resample(x: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """[reps, runs]: the runs drawn with replacement, one bootstrap sample a row (one task: one stratum)."""
    return x[rng.integers(len(x), size=(reps, len(x)))]


def _percentile_ci(boot: np.ndarray) -> tuple[float, float]:
    low, high = np.percentile(boot, [2.5, 97.5])
    return float(low), float(high)


def interval_estimates(scores: dict[str, np.ndarray], reps: int = REPS, seed: int = SEED) -> dict[str, dict[str, Estimate]]:
    """{algo: {"iqm": Estimate, "mean": Estimate}}: rliable's stratified percentile bootstrap, vectorised.

    (rliable's own loop over replications takes seconds per call; tests check this against it.)
    """
    rng, out = np.random.default_rng(seed), {}
    for key, x in scores.items():
        x = _runs(x)
        boot = _resample(x, reps, rng)
        out[key] = {name: Estimate(float(AGGREGATES[name](x)), *_percentile_ci(AGGREGATES[name](boot))) for name in ("iqm", "mean")}
    return out


def difference(x: np.ndarray, y: np.ndarray, statistic: str = "iqm", reps: int = REPS, seed: int = SEED) -> Estimate:
    """statistic(x) − statistic(y) with a percentile-bootstrap 95% CI, x's and y's runs resampled independently."""
    x, y = _runs(x), _runs(y)
    aggregate, rng = AGGREGATES[statistic], np.random.default_rng(seed)
    boot = aggregate(_resample(x, reps, rng)) - aggregate(_resample(y, reps, rng))
    return Estimate(float(aggregate(x) - aggregate(y)), *_percentile_ci(boot))


def _p_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) over all pairs of runs, ties counting ½ (Mann-Whitney's U / n_x n_y); batched over a leading axis."""
    diff = x[..., :, None] - y[..., None, :]
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(-2, -1))


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = REPS, seed: int = SEED) -> Estimate:
    """P(X > Y) over runs (rliable's probability_of_improvement) with a bootstrap CI, x's and y's runs resampled apart."""
    x, y = _runs(x), _runs(y)
    rng = np.random.default_rng(seed)
    boot = _p_improvement(_resample(x, reps, rng), _resample(y, reps, rng))
    return Estimate(float(_p_improvement(x, y)), *_percentile_ci(boot))


def sample_std(scores: np.ndarray) -> float:
    """The std papers mean by "± over seeds": ddof 1."""
    scores = _runs(scores)
    return float(scores.std(ddof=1)) if len(scores) > 1 else float("nan")


def verdict(delta: Estimate) -> str:
    """held | not held | inconclusive at this budget, from the CI of x − y for the claim x > y."""
    if delta.low > 0:
        return "held"
    if delta.high < 0:
        return "not held"
    return "inconclusive at this budget"


EQUIVALENCE_MARGIN = 5.0  # points of normalised score: "≈" in the paper's sense; stated, not tuned


def equivalence_verdict(delta: Estimate, margin: float = EQUIVALENCE_MARGIN) -> str:
    """held | not held | inconclusive at this budget, from the CI of x − y for the claim x ≈ y, as an equivalence
    test reads it: held when the CI lies inside ±margin, not held when it lies wholly beyond it (the difference is
    shown to exceed the margin), else undecided. (Until 2026-12-24 "not held" was a CI excluding 0, which tests a
    difference, not its size: a CI of [−41, −4] was "not held" though it reaches inside the margin; docs/notebook.md.)"""
    if -margin <= delta.low and delta.high <= margin:
        return "held"
    if delta.low > margin or delta.high < -margin:
        return "not held"
    return "inconclusive at this budget"


def convergence_threshold(first: Iterable[float], final: Iterable[float], share: float) -> float:
    """start + share · (end − start): start the lowest IQM at the first evaluation, end the best final IQM.

    A share of the way from where learning starts to where it ends, so the threshold is not reached at the
    first evaluation merely because scores start high (a share of the final score alone can be).
    """
    start, end = min(first), max(final)
    return float(start + share * (end - start))


def steps_to_reach(steps: np.ndarray, values: np.ndarray, threshold: float) -> np.ndarray:
    """Per seed, the first evaluation step whose score is ≥ threshold; inf where it never is. values: [T, seeds]."""
    reached = np.asarray(values) >= threshold
    first = np.where(reached.any(axis=0), np.asarray(steps)[reached.argmax(axis=0)], np.inf)
    return first.astype(np.float64)


def performance_profile(scores: np.ndarray, taus: np.ndarray, reps: int = 2_000,
                        seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rliable's score distribution (`create_performance_profile` on one task), vectorised: the share of runs whose
    score exceeds each τ and its percentile-bootstrap 95% band over runs, (profile [τ], low [τ], high [τ]).

    (rliable evaluates each τ of each replication in a Python loop: a minute per report on a slow CPU.)
    """
    x = _runs(scores)
    above = x[:, None] > np.asarray(taus, dtype=np.float64)  # [runs, τ]
    boot = _resample(above, reps, np.random.default_rng(seed)).mean(axis=1)  # [reps, runs, τ] → [reps, τ]
    low, high = np.percentile(boot, [2.5, 97.5], axis=0)
    return above.mean(axis=0), low, high


def curve_bands(values: np.ndarray, reps: int = 2_000, seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over seeds at each evaluation and its bootstrap 95% band: (iqm [T], low [T], high [T]). values: [T, seeds]."""
    values = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    picks = rng.integers(values.shape[1], size=(reps, values.shape[1]))
    boot = AGGREGATES["iqm"](values[:, picks])  # [T, reps]
    low, high = np.percentile(boot, [2.5, 97.5], axis=1)
    return AGGREGATES["iqm"](values), low, high

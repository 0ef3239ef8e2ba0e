"""How often the report's rule decides a claim that is false: both algorithms' seeds drawn from one distribution.

    .venv/bin/python bench/verdict_calibration.py                 # 2–10 seeds, 2,000 pairs each, ≈ 1 min on one core
    .venv/bin/python bench/verdict_calibration.py --seeds 3,5 --pairs 500

A claim "x > y" is held when the 95% percentile-bootstrap CI of Δ IQM (geo_reproduce.stats.difference, each
algorithm's seeds resampled on their own, as rliable) lies above 0, not held when below: with no true difference
a sound rule decides in about 5% of pairs. With few seeds the bootstrap sees too little spread and decides far more
often (one seed: its CI has no width, so every pair is decided). The report's MIN_SEEDS (geo_reproduce.report.pairs)
is the smallest seed count this measured near the nominal 5%; a pair with fewer decides nothing.
"""
from __future__ import annotations

import argparse

import numpy as np

from geo_reproduce import stats


def decided(n: int, pairs: int, reps: int, rng: np.random.Generator) -> tuple[float, float]:
    """(share decided, share held) over `pairs` null pairs of n seeds each, normal scores."""
    held = not_held = 0
    for _ in range(pairs):
        x, y = rng.normal(size=n), rng.normal(size=n)
        verdict = stats.verdict(stats.difference(x, y, reps=reps, seed=int(rng.integers(2**31))))
        held += verdict == "held"
        not_held += verdict == "not held"
    return (held + not_held) / pairs, held / pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="2,3,4,5,6,8,10", help="seed counts per algorithm, comma-separated")
    parser.add_argument("--pairs", type=int, default=2_000, help="null pairs per seed count")
    parser.add_argument("--reps", type=int, default=2_000, help="bootstrap replications per pair (the report: 50,000)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print("| seeds per algorithm | decided (nominal 5%) | held (nominal 2.5%) |\n|---:|---:|---:|")
    for n in (int(s) for s in args.seeds.split(",")):
        share, held = decided(n, args.pairs, args.reps, rng)
        print(f"| {n} | {100 * share:.1f}% | {100 * held:.1f}% |")


if __name__ == "__main__":
    main()

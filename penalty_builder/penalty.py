"""The paper's section 4, one small pure function per equation (numpy, whole arrays)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from geo_data.transitions import STATE_STD_EPS

DEFAULT_EPSILON = 1e-6  # σ_MAD's ε
# σ_MAD below this share of the typical distance counts as degenerate (see robust_standardise).
DEGENERATE_REL_TOL = 1e-6


class DegenerateSpreadWarning(UserWarning):
    """The kNN distances have (almost) no spread around τ: the MAD rule fell back."""


def state_stats(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and standard deviation (ddof 0) over the dataset, float64."""
    obs = np.asarray(observations, dtype=np.float64)
    return obs.mean(axis=0), obs.std(axis=0)


def embed(observations: np.ndarray, action_features: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """φ(s, a) = [(s − μ)/(σ + 1e-3), a]: normalised state, raw action (eq. 1), float32."""
    states = (np.asarray(observations, dtype=np.float64) - mean) / (std + STATE_STD_EPS)
    return np.concatenate([states, np.asarray(action_features, dtype=np.float64)], axis=1).astype(np.float32)


def mean_knn_distance(sq_distances: np.ndarray, ids: np.ndarray, query_ids: np.ndarray | None = None) -> np.ndarray:
    """Ũ_i (eq. 2): mean Euclidean distance to the k nearest *other* points.

    Inputs are a k+1 search of the queries against the indexed points (squared L2, as FAISS returns
    them, ascending). `query_ids` is each query's own id among the indexed points, or −1 for a query
    that is not indexed; by default query i is indexed point i (the data searched against itself).
    For an indexed query exactly one copy of itself is dropped: its own id where the search returned
    it, else the nearest result (a duplicate at distance 0 that pushed the query out of the list).
    A query that is not indexed has no copy to drop: Ũ is the mean over its k nearest (the first k).
    """
    n, k1 = ids.shape
    if query_ids is None:
        own = ids == np.arange(n)[:, None]
        first_own = np.where(own.any(axis=1), own.argmax(axis=1), 0)
    else:
        query_ids = np.asarray(query_ids)
        indexed = query_ids >= 0
        own = (ids == query_ids[:, None]) & indexed[:, None]
        first_own = np.where(own.any(axis=1), own.argmax(axis=1), np.where(indexed, 0, k1 - 1))
    keep = np.ones((n, k1), dtype=bool)
    keep[np.arange(n), first_own] = False
    dist = np.sqrt(np.maximum(np.asarray(sq_distances, dtype=np.float64), 0.0))
    return dist[keep].reshape(n, k1 - 1).mean(axis=1)


@dataclass(frozen=True)
class Standardised:
    uncertainty: np.ndarray  # U
    tau: float
    sigma_mad: float
    rule: str  # "mad" | "mean-absolute-deviation" | "constant"


def robust_standardise(knn_distance: np.ndarray, alpha: float, epsilon: float = DEFAULT_EPSILON) -> Standardised:
    """τ = α-quantile of Ũ (eqs. 3-4); σ_MAD = median|Ũ − τ| + ε; U = (Ũ − τ)/σ_MAD.

    Degenerate data (σ_MAD − ε below DEGENERATE_REL_TOL of the mean distance, e.g. most points
    duplicated) would make U explode through the division by ~ε. The rule, with a warning:
    use the mean absolute deviation from τ instead of the median; if that too is ~0 (all Ũ equal),
    every point is as familiar as every other, so U = 0 and nothing is penalised.
    """
    u = np.asarray(knn_distance, dtype=np.float64)
    tau = float(np.quantile(u, alpha))
    deviation = np.abs(u - tau)
    spread, rule = float(np.median(deviation)), "mad"
    tol = DEGENERATE_REL_TOL * max(float(np.mean(u)), np.finfo(np.float64).tiny)
    if spread < tol:
        spread, rule = float(np.mean(deviation)), "mean-absolute-deviation"
        if spread < tol:
            warnings.warn("kNN distances are all (nearly) equal: U = 0, no point is penalised", DegenerateSpreadWarning, stacklevel=2)
            return Standardised(np.zeros_like(u), tau, epsilon, "constant")
        warnings.warn(
            "median |Ũ − τ| is ~0 (many duplicated points?): σ_MAD uses the mean absolute deviation instead",
            DegenerateSpreadWarning,
            stacklevel=2,
        )
    sigma = spread + epsilon
    return Standardised((u - tau) / sigma, tau, sigma, rule)


def density(uncertainty: np.ndarray) -> np.ndarray:
    """ρ = 1 / (1 + max(0, U)) (eq. 5): 1 in the safe core, → 0 far from the data."""
    return 1.0 / (1.0 + np.maximum(0.0, uncertainty))


def lambda_adapt(rho: np.ndarray, lambda_base: float) -> np.ndarray:
    """λ_adapt = λ_base · (2 − 1.5ρ) (eq. 6), in [0.5 λ_base, 2 λ_base]."""
    return lambda_base * (2.0 - 1.5 * rho)


def penalty(uncertainty: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """P = λ_adapt · max(0, U) (eq. 8): what r_geo = r − P subtracts."""
    return lam * np.maximum(0.0, uncertainty)

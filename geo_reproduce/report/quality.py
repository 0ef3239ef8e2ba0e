"""Does the penalty follow data quality? P against return-to-go and episode return, per transition.

The penalty's claimed job in a mixed buffer is to keep the policy on its sparse good trajectories: that needs
good episodes to be dense (low P) and poor ones sparse (high P), or at least no worse. Measured here, with no
training involved: Spearman's ρ of P with the undiscounted return-to-go and with the episode's return, and
mean P by band of episode return (bands are percentiles of the episodes' returns; each transition takes its
episode's band).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import spearmanr

BANDS = (0, 25, 50, 75, 90, 100)  # percentiles of episode return: bottom quarter ... best 10 %


@dataclass(frozen=True)
class Quality:
    rho_return_to_go: float
    rho_episode_return: float
    band_labels: tuple[str, ...]  # "p0–25", ..., "p90–100"
    band_mean_penalty: tuple[float, ...]
    band_rows: tuple[int, ...]
    band_episodes: tuple[int, ...]


@dataclass(frozen=True)
class Measured:
    """One dataset's penalty against its quality; `penalty` says whose P: the table's, or the P permuted by a
    shuffle control's seed (what that control trained on: its ρ should sit near 0)."""

    dataset: str
    quality: Quality
    shuffle_seed: int | None = None

    @property
    def penalty(self) -> str:
        """The CSV's key."""
        return "table" if self.shuffle_seed is None else f"shuffled, seed {self.shuffle_seed}"

    @property
    def label(self) -> str:
        """Whose P, in the report's words."""
        return "the table's" if self.shuffle_seed is None else f"shuffled (seed {self.shuffle_seed}): the control's"

    @property
    def file_suffix(self) -> str:
        return "" if self.shuffle_seed is None else f"_shuffled{self.shuffle_seed}"


def episode_ids(episode_ends: np.ndarray) -> np.ndarray:
    """Row → its episode's index (an episode ends at a True of `episode_ends`; the last one at the last row)."""
    ends = np.asarray(episode_ends, dtype=bool)
    return np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)


def returns_to_go(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Σ of the rewards from each row to its episode's end (undiscounted)."""
    ids = episode_ids(episode_ends)
    r = np.asarray(rewards, dtype=np.float64)
    suffix = np.cumsum(r[::-1])[::-1]  # Σ r[i:] over the whole array
    # Σ r[i:end(i)] = suffix[i] − suffix[end(i) + 1]
    last = np.flatnonzero(np.append(ids[1:] != ids[:-1], True))
    after = np.append(suffix, 0.0)[last + 1]
    return suffix - after[ids]


def episode_returns_per_row(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    ids = episode_ids(episode_ends)
    return np.bincount(ids, weights=np.asarray(rewards, dtype=np.float64))[ids]


def penalty_vs_quality(penalty: np.ndarray, rewards: np.ndarray, episode_ends: np.ndarray,
                       bands: tuple[int, ...] = BANDS) -> Quality:
    penalty = np.asarray(penalty, dtype=np.float64)
    ids = episode_ids(episode_ends)
    per_episode = np.bincount(ids, weights=np.asarray(rewards, dtype=np.float64))
    edges = np.percentile(per_episode, bands)
    band_of_episode = np.clip(np.searchsorted(edges, per_episode, side="right") - 1, 0, len(bands) - 2)
    band = band_of_episode[ids]
    means, rows, episodes = [], [], []
    for b in range(len(bands) - 1):
        inside = band == b
        means.append(float(penalty[inside].mean()) if inside.any() else float("nan"))
        rows.append(int(inside.sum()))
        episodes.append(int((band_of_episode == b).sum()))
    return Quality(
        rho_return_to_go=float(spearmanr(penalty, returns_to_go(rewards, episode_ends)).statistic),
        rho_episode_return=float(spearmanr(penalty, per_episode[ids]).statistic),
        band_labels=tuple(f"p{lo}–{hi}" for lo, hi in zip(bands[:-1], bands[1:])),
        band_mean_penalty=tuple(means),
        band_rows=tuple(rows),
        band_episodes=tuple(episodes),
    )

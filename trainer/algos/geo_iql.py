"""Geo-IQL (the paper): IQL on a reward penalised by the geometric pessimism table P, nothing else changed.

    r' = c · (r − P[I])     scale_penalty (the default): P in the dataset's raw reward units, as geo-build made it
    r' = c · r − P[I]       --no-scale-penalty: the paper's Algorithm 1 on CORL's already-normalised rewards

c is the task's reward scale (normalize_reward; 1 when off, docs/training.md "Where the penalty sits"),
P[I] the table's penalty at the batch's rows, at the run's λ_base (geo_data.table.PenaltyTable.rescaled).
P enters here and only here: `penalised_reward` makes every batch's reward (trainer/replay.py,
DeviceReplay.gather), so IQL's critic target (trainer/algos/iql.py, discrete_iql.py) is Geo-IQL's

    y = r' + γ(1 − d) V(s')

and V's and the actor's updates are IQL's, unchanged. `--algo geo-iql` therefore runs IQL's classes
(trainer/algos/__init__.py) on a table's P; the other algorithms get P = 0, so r' = c · r.

A control beyond the paper (the `shuffle_penalty_seed` setting): P[π(I)] for a fixed permutation π of the
transitions, the same values, hence the same reward budget, with the geometry gone. Geo-IQL's gain over
IQL belongs to the penalty's geometry only where the shuffled run loses it.
"""
from __future__ import annotations

import numpy as np
import torch


def penalised_reward(rewards: torch.Tensor, penalties: torch.Tensor, reward_scale: float, scale_penalty: bool) -> torch.Tensor:
    """r' = c · (r − P), or c · r − P without scale_penalty (1/c times stronger): [S, B] → [S, B]."""
    return reward_scale * (rewards - penalties) if scale_penalty else reward_scale * rewards - penalties


def shuffled_penalty(penalty: np.ndarray, seed: int) -> np.ndarray:
    """P permuted across transitions by numpy's PCG64 from `seed`: every value kept, each moved to a random row."""
    return penalty[np.random.default_rng(seed).permutation(len(penalty))]

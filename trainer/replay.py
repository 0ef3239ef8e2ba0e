"""The dataset and its penalty table, resident on the training device; per-seed sampling; the O(1) gather.

Everything is moved to the device once at load. A step samples indices I [S, B] (seed s from its
own generator) and gathers rows; the penalty is one more gather, P[I], of a contiguous tensor, and
the batch's reward is Geo-IQL's r' = c · (r − P[I]) (trainer/algos/geo_iql.py, `penalised_reward`;
P is zero without a table, so the other algorithms train on c · r).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from geo_data.transitions import DISCRETE, STATE_STD_EPS, Transitions
from trainer.algos.common import Batch
from trainer.algos.geo_iql import penalised_reward
from trainer.nets import device_generator


def state_normalisation(observations: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """μ and σ + 1e-3 per state dimension (ddof 0), float32: applied in training and evaluation.

    `rows`: fit on those rows only (the training split, so no held-out patient shapes it); default all.
    """
    obs = np.asarray(observations if rows is None else np.asarray(observations)[rows], dtype=np.float64)
    return obs.mean(axis=0).astype(np.float32), (obs.std(axis=0) + STATE_STD_EPS).astype(np.float32)


def sample_generators(seeds: Sequence[int], device: torch.device) -> list[torch.Generator]:
    """One sampling stream per seed, on the device that draws the indices."""
    return [device_generator(s, device) for s in seeds]


class DeviceReplay:
    """The whole dataset (and penalty column) as device tensors; `sample` does no host I/O."""

    def __init__(
        self,
        transitions: Transitions,
        device: torch.device | str,
        penalty: np.ndarray | None = None,
        reward_scale: float = 1.0,
        scale_penalty: bool = True,
    ):
        self.device = torch.device(device)
        n = len(transitions)
        # Sepsis-style splits: train on split 0 only; indices still key the full table.
        train_rows = transitions.training_rows()
        # μ, σ from the training rows alone; the evaluators get replay.obs_mean / obs_std.
        self.obs_mean, self.obs_std = state_normalisation(transitions.observations, train_rows)

        def put(array: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
            return torch.tensor(np.asarray(array), dtype=dtype, device=self.device)  # one copy, contiguous

        self.observations = put((transitions.observations - self.obs_mean) / self.obs_std, torch.float32)
        self.next_observations = put((transitions.next_observations - self.obs_mean) / self.obs_std, torch.float32)
        discrete = transitions.action_kind == DISCRETE
        self.actions = put(transitions.actions, torch.long if discrete else torch.float32)
        self.rewards = put(transitions.rewards, torch.float32)
        self.dones = put(transitions.terminals, torch.float32)
        self.reward_scale = float(reward_scale)
        self.scale_penalty = bool(scale_penalty)
        self.penalty: torch.Tensor | None = None
        if penalty is not None:
            if len(penalty) != n:
                raise ValueError(f"penalty table has {len(penalty)} rows, the dataset {n}")
            self.penalty = put(penalty, torch.float32)
        self.rows: torch.Tensor | None = None if train_rows is None else put(train_rows, torch.long)
        self.size = n if self.rows is None else len(self.rows)

    def sample_indices(self, batch_size: int, generators: Sequence[torch.Generator]) -> torch.Tensor:
        """I [S, B]: row s drawn uniformly (with replacement) from seed s's own generator."""
        positions = torch.stack(
            [torch.randint(self.size, (batch_size,), generator=g, device=self.device) for g in generators]
        )
        return positions if self.rows is None else self.rows[positions]

    def gather(self, indices: torch.Tensor) -> Batch:
        """Rows I of every array, P[I] a single gather of the penalty tensor; the reward penalised by it."""
        rewards = self.rewards[indices]
        penalties = self.penalty[indices] if self.penalty is not None else torch.zeros_like(rewards)
        return Batch(
            observations=self.observations[indices],
            actions=self.actions[indices],
            rewards=penalised_reward(rewards, penalties, self.reward_scale, self.scale_penalty),
            next_observations=self.next_observations[indices],
            dones=self.dones[indices],
            indices=indices,
            penalties=penalties,
        )

    def sample(self, batch_size: int, generators: Sequence[torch.Generator]) -> Batch:
        return self.gather(self.sample_indices(batch_size, generators))

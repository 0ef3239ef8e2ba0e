"""Discrete Implicit Q-Learning (Kostrikov et al., 2021) over n actions, one ensemble member per seed.

Geo-IQL is this same class trained on r' = c·(r − P[I]) (trainer/algos/geo_iql.py): the paper changes
the reward only; the V and actor updates are IQL's, unchanged.

The continuous IQL of trainer/algos/iql.py with the action as an index, its step (`IQLSteps.update`)
and hyperparameters (`SharedConfig`) the same: Q(s) outputs all n actions' values and Q(s, a) is a
gather; the actor is a softmax over the n actions, L_π = E[ min(exp(β u), 100) · (−log π(a|s)) ].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import torch
import torch.nn.functional as F
from torch import nn

from trainer.algos.common import Batch
from trainer.algos.iql import IQLSteps, SharedConfig
from trainer.nets import EnsembleMLP, member_generators


@dataclass
class Config(SharedConfig):
    """IQL's shared hyperparameters; a softmax actor needs no more."""


class DiscreteTwinQ(nn.Module):
    """Q_1, Q_2 of every seed as one ensemble of 2S members (seed s owns members 2s, 2s+1)."""

    def __init__(self, obs_dim: int, n_actions: int, generators: list[torch.Generator], hidden: tuple[int, ...]):
        super().__init__()
        self.net = EnsembleMLP(obs_dim, n_actions, [g for g in generators for _ in range(2)], hidden)

    def both(self, obs: torch.Tensor) -> torch.Tensor:
        """[S, B, ds] → [S, 2, B, n]: every action's value under both critics."""
        q = self.net(obs.repeat_interleave(2, dim=0))
        return q.view(obs.shape[0], 2, *q.shape[1:])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """min_j Q_j(s, ·): [S, B, n]."""
        return self.both(obs).min(dim=1).values


class DiscreteIQL(IQLSteps):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    # What a checkpoint holds, each under its own name (old checkpoints load: the keys are theirs).
    STATE = (
        "qf", "q_target", "vf", "actor", "v_optimizer", "q_optimizer", "actor_optimizer", "actor_lr_schedule",
    )

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.device = torch.device(device)
        gens = member_generators(seeds)
        self.qf = DiscreteTwinQ(obs_dim, action_dim, gens, cfg.hidden).to(self.device)
        self.vf = EnsembleMLP(obs_dim, 1, gens, cfg.hidden).to(self.device)
        self.actor = EnsembleMLP(obs_dim, action_dim, gens, cfg.hidden).to(self.device)  # logits
        self._optimisers(list(self.actor.parameters()), total_steps)

    def _data_actions(self, batch: Batch) -> torch.Tensor:
        return batch.actions.unsqueeze(-1)  # [S, B, 1] for gathers

    def _target_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.q_target(obs).gather(-1, actions).squeeze(-1)

    def _both_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.qf.both(obs).gather(-1, actions.unsqueeze(1).expand(-1, 2, -1, -1)).squeeze(-1)  # [S, 2, B]

    def _actor_losses(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """−log π(a|s) of the softmax actor: [S, B]."""
        return -F.log_softmax(self.actor(obs), dim=-1).gather(-1, actions).squeeze(-1)

    @torch.no_grad()
    def action_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """π(·|s): [S, M, ds] → [S, M, n]."""
        return torch.softmax(self.actor(obs), dim=-1)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """min_j Q_j(s, ·) of the online critics: [S, M, ds] → [S, M, n]."""
        return self.qf(obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """argmax_a π(a|s): [S, M, ds] → [S, M] long."""
        return self.actor(obs).argmax(dim=-1)

"""Discrete behaviour cloning: a softmax policy over n actions fitted by cross-entropy to the data's actions.

    L = E[ −log π(a|s) ]      (each member's own mean)

It has no critic, so it offers no `q_values` (the evaluator then reports no `delta_q` for it).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import torch
import torch.nn.functional as F

from trainer.algos.common import Checkpointed, optimise
from trainer.nets import EnsembleMLP, adam, member_generators


@dataclass
class Config:
    actor_lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)


class DiscreteBC(Checkpointed):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    STATE = ("actor", "optimizer")  # a checkpoint's contents, each under its own name

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.actor = EnsembleMLP(obs_dim, action_dim, member_generators(seeds), cfg.hidden).to(device)  # logits
        self.optimizer = adam(self.actor.parameters(), cfg.actor_lr)

    def update(self, batch) -> dict[str, torch.Tensor]:
        log_probs = F.log_softmax(self.actor(batch.observations), dim=-1)
        loss = -log_probs.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1).mean(dim=1)
        optimise(self.optimizer, loss)
        return {"actor_loss": loss.detach()}

    @torch.no_grad()
    def action_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """π(·|s): [S, M, ds] → [S, M, n]."""
        return torch.softmax(self.actor(obs), dim=-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """argmax_a π(a|s): [S, M, ds] → [S, M] long."""
        return self.actor(obs).argmax(dim=-1)

"""Behaviour cloning (CORL's any_percent_bc on all the data): a deterministic tanh actor, MSE to the data.

    L = E[ ‖π(s) − a‖² ] / da      (F.mse_loss: mean over batch and action dimensions, per member)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import torch
from torch import nn

from trainer.algos.common import Batch, Checkpointed, optimise
from trainer.nets import EnsembleMLP, adam, member_generators


@dataclass
class Config:
    actor_lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)


class BC(Checkpointed):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    STATE = ("actor", "optimizer")  # a checkpoint's contents, each under its own name

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.actor = EnsembleMLP(obs_dim, action_dim, member_generators(seeds), cfg.hidden, nn.Tanh()).to(device)
        self.optimizer = adam(self.actor.parameters(), cfg.actor_lr)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        loss = ((self.actor(batch.observations) - batch.actions) ** 2).mean(dim=(1, 2))
        optimise(self.optimizer, loss)
        return {"actor_loss": loss.detach()}

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs).clamp(-1.0, 1.0)

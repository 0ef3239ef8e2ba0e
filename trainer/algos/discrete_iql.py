"""Discrete Implicit Q-Learning (Kostrikov et al., 2021) over n actions, one ensemble member per seed.

Geo-IQL is this same class trained on r' = c·(r − P[I]) (the replay computes r'): the paper changes
the reward only; the V and actor updates are IQL's, unchanged.

The continuous IQL of trainer/algos/iql.py with the action as an index: Q(s) outputs all n actions'
values and Q(s, a) is a gather; the actor is a softmax over the n actions. Per step:
    V:  L_V = E[ |τ − 1(u < 0)| u² ],  u = min_j Q̄_j(s, a) − V(s)            (expectile τ = 0.7)
    Q:  L_Q = ½ Σ_j E[(Q_j(s, a) − y)²],  y = r' + γ(1 − d) V(s')
    π:  L_π = E[ min(exp(β u), 100) · (−log π(a|s)) ]                          (advantage-weighted likelihood)
    Q̄ ← (1 − t) Q̄ + t Q;  actor lr on a cosine schedule over the run.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from trainer.algos.iql import expectile_loss
from trainer.algos.common import Checkpointed, optimise
from trainer.nets import EnsembleMLP, adam, member_generators, soft_update


@dataclass
class Config:
    discount: float = 0.99  # γ
    tau: float = 0.005  # target network update rate t
    beta: float = 3.0  # inverse temperature: small → BC, large → maximise Q
    iql_tau: float = 0.7  # expectile
    vf_lr: float = 3e-4
    qf_lr: float = 3e-4
    actor_lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    exp_adv_max: float = 100.0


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


class DiscreteIQL(Checkpointed):
    Config = Config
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
        self.q_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.v_optimizer = adam(self.vf.parameters(), cfg.vf_lr)
        self.q_optimizer = adam(self.qf.parameters(), cfg.qf_lr)
        self.actor_optimizer = adam(self.actor.parameters(), cfg.actor_lr)
        self.actor_lr_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_optimizer, total_steps)

    def update(self, batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        obs, actions = batch.observations, batch.actions.unsqueeze(-1)  # actions [S, B, 1] for gathers
        with torch.no_grad():
            next_v = self.vf(batch.next_observations).squeeze(-1)
            target_q = self.q_target(obs).gather(-1, actions).squeeze(-1)

        # V: expectile regression towards the target twin Q's minimum at the data action.
        v = self.vf(obs).squeeze(-1)
        adv = target_q - v
        v_loss = expectile_loss(adv, cfg.iql_tau)
        optimise(self.v_optimizer, v_loss)

        # Q: y = r' + γ(1 − d)V(s').
        y = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_v
        qs = self.qf.both(obs).gather(-1, actions.unsqueeze(1).expand(-1, 2, -1, -1)).squeeze(-1)  # [S, 2, B]
        q_loss = ((qs - y.unsqueeze(1)) ** 2).mean(dim=2).mean(dim=1)  # ½(L_Q1 + L_Q2) per member
        optimise(self.q_optimizer, q_loss)
        soft_update(self.q_target, self.qf, cfg.tau)  # Q̄ ← (1 − t)Q̄ + tQ

        # π: advantage-weighted likelihood, weights exp(β·u) clipped at 100.
        weights = torch.exp(cfg.beta * adv.detach()).clamp(max=cfg.exp_adv_max)
        nll = -F.log_softmax(self.actor(obs), dim=-1).gather(-1, actions).squeeze(-1)
        actor_loss = (weights * nll).mean(dim=1)
        optimise(self.actor_optimizer, actor_loss)
        self.actor_lr_schedule.step()

        return {
            "v_loss": v_loss.detach(),
            "q_loss": q_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_mean": qs.detach().mean(dim=(1, 2)),
            "v_mean": v.detach().mean(dim=1),
            "adv_mean": adv.detach().mean(dim=1),
            "reward_mean": batch.rewards.mean(dim=1),
            "penalty_mean": batch.penalties.mean(dim=1),
        }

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

"""Implicit Q-Learning (Kostrikov et al., 2021), CORL's single-file defaults, one ensemble member per seed.

Geo-IQL is this same class trained on r' = c·(r − P[I]) (trainer/algos/geo_iql.py): the paper changes
the reward only; the V and actor updates are IQL's, unchanged.

Per step, in CORL's order (`IQLSteps.update`, shared with discrete_iql.py):
    V:  L_V = E[ |τ − 1(u < 0)| u² ],  u = min_j Q̄_j(s, a) − V(s)            (expectile τ = 0.7)
    Q:  L_Q = ½ Σ_j E[(Q_j(s, a) − y)²],  y = r' + γ(1 − d) V(s')                (V(s') before V's step)
    π:  L_π = E[ min(exp(β u), 100) · (−log π(a|s)) ]   (or ‖π(s) − a‖² when deterministic)
    Q̄ ← (1 − t) Q̄ + t Q;  actor lr on a cosine schedule over the run.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, Sequence, TypeAlias

import torch
from torch import nn

from trainer.algos.common import Batch, Checkpointed, optimise
from trainer.nets import EnsembleMLP, adam, member_generators, soft_update


@dataclass
class SharedConfig:
    """The hyperparameters of both IQLs (this file's and discrete_iql.py's)."""

    discount: float = 0.99  # γ
    tau: float = 0.005  # target network update rate t
    beta: float = 3.0  # inverse temperature: small → BC, large → maximise Q
    iql_tau: float = 0.7  # expectile
    vf_lr: float = 3e-4
    qf_lr: float = 3e-4
    actor_lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    exp_adv_max: float = 100.0


@dataclass
class Config(SharedConfig):
    deterministic: bool = False  # deterministic actor (CORL: iql_deterministic)
    log_std_min: float = -20.0
    log_std_max: float = 2.0


def expectile_loss(u: torch.Tensor, tau: float) -> torch.Tensor:
    """|τ − 1(u < 0)| u², each member's own mean: [S, B] → [S]."""
    return (torch.abs(tau - (u < 0).float()) * u**2).mean(dim=1)


class TwinQ(nn.Module):
    """Q_1, Q_2 of every seed as one ensemble of 2S members (seed s owns members 2s, 2s+1)."""

    def __init__(self, in_dim: int, generators: list[torch.Generator], hidden: tuple[int, ...]):
        super().__init__()
        self.net = EnsembleMLP(in_dim, 1, [g for g in generators for _ in range(2)], hidden)

    def both(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[S, B, ds], [S, B, da] → [S, 2, B]."""
        x = torch.cat([obs, actions], dim=-1).repeat_interleave(2, dim=0)
        q = self.net(x).squeeze(-1)
        return q.view(obs.shape[0], 2, *q.shape[1:])

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.both(obs, actions).min(dim=1).values


class IQLSteps(Checkpointed):
    """IQL's step, for either action kind: V, then Q, then π, as the module docstring writes them. A subclass
    makes qf, q_target, vf and the actor, and says how the data action enters: `_data_actions`, `_target_q`
    (min_j Q̄_j(s, a)), `_both_q` (Q_1, Q_2 at (s, a): [S, 2, B]) and `_actor_losses` (−log π(a|s): [S, B])."""

    cfg: Any  # the subclass's Config: discount, tau, beta, iql_tau, exp_adv_max and the three learning rates
    qf: Any  # twin Q with .both(...): TwinQ here, DiscreteIQL's own twin
    vf: nn.Module

    def _data_actions(self, batch: Batch) -> torch.Tensor:
        raise NotImplementedError

    def _target_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _both_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _actor_losses(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _optimisers(self, actor_params: Sequence[torch.Tensor], total_steps: int) -> None:
        """Q̄ a frozen copy of Q; an Adam per network; the actor's lr on a cosine schedule over the run."""
        cfg = self.cfg
        self.q_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.v_optimizer = adam(self.vf.parameters(), cfg.vf_lr)
        self.q_optimizer = adam(self.qf.parameters(), cfg.qf_lr)
        self.actor_optimizer = adam(actor_params, cfg.actor_lr)
        self.actor_lr_schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_optimizer, total_steps)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        obs, actions = batch.observations, self._data_actions(batch)
        with torch.no_grad():
            next_v = self.vf(batch.next_observations).squeeze(-1)
            target_q = self._target_q(obs, actions)

        # V: expectile regression towards the target twin Q's minimum at the data action.
        v = self.vf(obs).squeeze(-1)
        adv = target_q - v
        v_loss = expectile_loss(adv, cfg.iql_tau)
        optimise(self.v_optimizer, v_loss)

        # Q: y = r' + γ(1 − d)V(s'), r' the batch's (Geo-IQL's penalised reward: trainer/algos/geo_iql.py).
        y = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_v
        qs = self._both_q(obs, actions)
        q_loss = ((qs - y.unsqueeze(1)) ** 2).mean(dim=2).mean(dim=1)  # ½(L_Q1 + L_Q2) per member
        optimise(self.q_optimizer, q_loss)
        soft_update(self.q_target, self.qf, cfg.tau)  # Q̄ ← (1 − t)Q̄ + tQ

        # π: advantage-weighted regression (likelihood), weights exp(β·u) clipped at 100.
        weights = torch.exp(cfg.beta * adv.detach()).clamp(max=cfg.exp_adv_max)
        actor_loss = (weights * self._actor_losses(obs, actions)).mean(dim=1)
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


class IQL(IQLSteps):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    # What a checkpoint holds, each under its own name (old checkpoints load: the keys are theirs).
    STATE = (
        "qf", "q_target", "vf", "actor", "log_std", "v_optimizer", "q_optimizer", "actor_optimizer",
        "actor_lr_schedule",
    )
    PER_SEED = ("log_std",)  # [S, 1, da]

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.device = torch.device(device)
        gens = member_generators(seeds)  # same draw order per seed: member 0 of S seeds = a 1-seed run
        self.qf = TwinQ(obs_dim + action_dim, gens, cfg.hidden).to(self.device)
        self.vf = EnsembleMLP(obs_dim, 1, gens, cfg.hidden).to(self.device)
        self.actor = EnsembleMLP(obs_dim, action_dim, gens, cfg.hidden, output_activation=nn.Tanh()).to(self.device)
        # Gaussian actor: tanh mean, state-independent log-std (one per member and action dimension).
        self.log_std = nn.Parameter(torch.zeros(len(seeds), 1, action_dim, device=self.device))
        self._optimisers(list(self.actor.parameters()) + ([] if cfg.deterministic else [self.log_std]), total_steps)

    def _data_actions(self, batch: Batch) -> torch.Tensor:
        return batch.actions

    def _target_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.q_target(obs, actions)

    def _both_q(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.qf.both(obs, actions)

    def _actor_losses(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """−log π(a|s) summed over action dims (Gaussian), or ‖π(s) − a‖² (deterministic): [S, B]."""
        mean = self.actor(obs)
        if self.cfg.deterministic:
            return ((mean - actions) ** 2).sum(-1)
        log_std = self.log_std.clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        log_prob = -0.5 * ((actions - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return -log_prob.sum(-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action: the tanh mean, [S, M, ds] → [S, M, da]."""
        return self.actor(obs).clamp(-1.0, 1.0)

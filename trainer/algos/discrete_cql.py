"""Discrete CQL(H) (Kumar et al., 2020, the DQN variant) on a clipped double-Q learner, one member per seed.

    TD:  y = r' + γ(1 − d) min_j Q̄_j(s', a*),  a* = argmax_a' min_j Q_j(s', a')     (double Q: online picks,
                                                                                  target evaluates)
    L_Q = Σ_j ( ½ E[(Q_j(s, a) − y)²] + α E[ log Σ_a' exp Q_j(s, a') − Q_j(s, a) ] )
    Q̄ ← (1 − t) Q̄ + t Q

The regulariser pushes down every action's value (log-sum-exp) and up the data's; its minimiser alone
is softmax(Q(s, ·)) = the behaviour policy. The policy is greedy in min_j Q_j (`act`); `action_probs`
is the Boltzmann policy softmax(min_j Q_j(s, ·)), the distribution the regulariser fits.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TypeAlias

import torch

from trainer.algos.discrete_iql import DiscreteTwinQ
from trainer.algos.common import Checkpointed, optimise
from trainer.nets import adam, member_generators, soft_update


@dataclass
class Config:
    discount: float = 0.99  # γ
    tau: float = 0.005  # target network update rate t
    cql_alpha: float = 1.0  # α, the weight of the log-sum-exp regulariser
    qf_lr: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)


class DiscreteCQL(Checkpointed):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    STATE = ("qf", "q_target", "q_optimizer")  # a checkpoint's contents, each under its own name

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.qf = DiscreteTwinQ(obs_dim, action_dim, member_generators(seeds), cfg.hidden).to(device)
        self.q_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.q_optimizer = adam(self.qf.parameters(), cfg.qf_lr)

    def update(self, batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            best_next = self.qf(batch.next_observations).argmax(dim=-1, keepdim=True)  # online picks a*
            next_q = self.q_target(batch.next_observations).gather(-1, best_next).squeeze(-1)  # target values it
            y = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_q

        qs_all = self.qf.both(batch.observations)  # [S, 2, B, n]
        index = batch.actions[:, None, :, None].expand(-1, 2, -1, -1)
        qs = qs_all.gather(-1, index).squeeze(-1)  # [S, 2, B]
        td_loss = 0.5 * ((qs - y.unsqueeze(1)) ** 2).mean(dim=2).sum(dim=1)
        cql_gap = (torch.logsumexp(qs_all, dim=-1) - qs).mean(dim=2).sum(dim=1)
        q_loss = td_loss + cfg.cql_alpha * cql_gap
        optimise(self.q_optimizer, q_loss)
        soft_update(self.q_target, self.qf, cfg.tau)  # Q̄ ← (1 − t)Q̄ + tQ

        return {
            "q_loss": q_loss.detach(),
            "td_loss": td_loss.detach(),
            "cql_gap": cql_gap.detach() / 2,  # per critic
            "q_mean": qs.detach().mean(dim=(1, 2)),
            "reward_mean": batch.rewards.mean(dim=1),
        }

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """min_j Q_j(s, ·): [S, M, ds] → [S, M, n]."""
        return self.qf(obs)

    @torch.no_grad()
    def action_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """softmax(min_j Q_j(s, ·)): [S, M, ds] → [S, M, n]."""
        return torch.softmax(self.qf(obs), dim=-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """argmax_a min_j Q_j(s, a): [S, M, ds] → [S, M] long."""
        return self.qf(obs).argmax(dim=-1)

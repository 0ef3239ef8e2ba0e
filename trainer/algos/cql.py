"""Conservative Q-Learning (Kumar et al., 2020), CORL's single-file defaults, one ensemble member per seed.

SAC with twin 3×256 critics and a tanh-Gaussian 3×256 actor, plus CQL(H)'s regulariser on each critic:

    L_Q_j = E[(Q_j(s, a) − y)²] + α_cql · E[ logsumexp_k(Q_j(s, a_k) − log μ(a_k)) − Q_j(s, a) ]
    y     = r' + γ(1 − d) min_j Q̄_j(s', a'),  a' ~ π(s')                  (no entropy backup)
    a_k:  n uniform actions (log μ = log 0.5^da), n from π(·|s), n from π(·|s') (importance sampling)
    L_π   = E[ α log π(ã|s) − min_j Q_j(s, ã) ],  ã ~ π(s)  (reparameterised)
    L_α   = −E[ log α · (log π(ã|s) + H̄) ],  H̄ = −da                      (automatic entropy tuning)

CORL options left out because their defaults switch them off: the Lagrange variant, max-target
backup and BC warm-up steps. Every random draw comes from the member's own generator.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trainer.algos.common import Batch, Checkpointed, optimise
from trainer.nets import EnsembleLinear, EnsembleMLP, adam, device_generator, member_generators, soft_update


@dataclass
class Config:
    discount: float = 0.99
    alpha_multiplier: float = 1.0
    use_automatic_entropy_tuning: bool = True
    backup_entropy: bool = False
    policy_lr: float = 3e-5
    qf_lr: float = 3e-4
    soft_target_update_rate: float = 5e-3
    target_update_period: int = 1
    cql_n_actions: int = 10
    cql_importance_sample: bool = True
    cql_temp: float = 1.0
    cql_alpha: float = 10.0
    cql_clip_diff_min: float = -math.inf
    cql_clip_diff_max: float = math.inf
    orthogonal_init: bool = True  # critics: orthogonal √2 hidden / 1e-2 last (CORL's actor keeps default init)
    q_hidden: tuple[int, ...] = (256, 256, 256)
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    policy_log_std_multiplier: float = 1.0
    policy_log_std_offset: float = -1.0
    log_std_min: float = -20.0
    log_std_max: float = 2.0


def _init_last_and_hidden(net: EnsembleMLP, generators, orthogonal: bool) -> None:
    """CORL's init_module_weights, per member: last layer gain 1e-2 (orthogonal or xavier), zero biases."""
    layers = [m for m in net.modules() if isinstance(m, EnsembleLinear)]
    with torch.no_grad():
        for i, layer in enumerate(layers):
            last = i == len(layers) - 1
            if not (last or orthogonal):
                continue  # hidden layers keep nn.Linear's default init
            for m, g in enumerate(generators):
                w = torch.empty(layer.weight.shape[2], layer.weight.shape[1])  # nn.Linear's [out, in]
                if orthogonal:
                    nn.init.orthogonal_(w, gain=1e-2 if last else math.sqrt(2), generator=g)
                else:
                    nn.init.xavier_uniform_(w, gain=1e-2, generator=g)
                layer.weight[m].copy_(w.T)
                layer.bias[m].zero_()


def _tanh_log_det(u: torch.Tensor) -> torch.Tensor:
    """log(1 − tanh(u)²), computed stably as 2(log 2 − u − softplus(−2u))."""
    return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))


class CQL(Checkpointed):
    Config: TypeAlias = Config  # what build_algorithm reads; an alias, so annotations inside see the dataclass
    # What a checkpoint holds, each under its own name (old checkpoints load: the keys are theirs).
    STATE = (
        "critics", "target_critics", "actor", "actor_optimizer", "critic_optimizer", "alpha_optimizer", "noise",
        "total_it",
    )
    SCALARS = ("log_std_multiplier", "log_std_offset", "log_alpha")  # saved together, under "scalars"
    PER_SEED = (*SCALARS, "noise")  # [S, 1, 1], [S, 1, 1], [S]; a generator per seed

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, seeds: list[int], device, total_steps: int):
        self.cfg = cfg
        self.device = torch.device(device)
        self.action_dim = action_dim
        S = len(seeds)
        gens = member_generators(seeds)
        twin_gens = [g for g in gens for _ in range(2)]  # seed s owns members 2s, 2s+1
        self.critics = EnsembleMLP(obs_dim + action_dim, 1, twin_gens, cfg.q_hidden)
        _init_last_and_hidden(self.critics, twin_gens, cfg.orthogonal_init)
        self.actor = EnsembleMLP(obs_dim, 2 * action_dim, gens, cfg.actor_hidden)
        _init_last_and_hidden(self.actor, gens, orthogonal=False)
        self.critics.to(self.device)
        self.actor.to(self.device)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        full = lambda v: nn.Parameter(torch.full((S, 1, 1), float(v), device=self.device))  # noqa: E731
        self.log_std_multiplier = full(cfg.policy_log_std_multiplier)
        self.log_std_offset = full(cfg.policy_log_std_offset)
        self.log_alpha = nn.Parameter(torch.zeros(S, device=self.device))
        self.target_entropy = -float(action_dim)
        self.actor_optimizer = adam([*self.actor.parameters(), self.log_std_multiplier, self.log_std_offset], cfg.policy_lr)
        self.critic_optimizer = adam(self.critics.parameters(), cfg.qf_lr)
        self.alpha_optimizer = adam([self.log_alpha], cfg.policy_lr)
        # Noise streams, one per seed, apart from the replay's sampling streams.
        self.noise = [
            device_generator(int(np.random.SeedSequence([int(s), 1]).generate_state(1)[0]), self.device) for s in seeds
        ]
        self.total_it = 0

    def _randn(self, n: int) -> torch.Tensor:
        return torch.stack([torch.randn(n, self.action_dim, generator=g, device=self.device) for g in self.noise])

    def _rand_uniform(self, n: int) -> torch.Tensor:
        return torch.stack([torch.rand(n, self.action_dim, generator=g, device=self.device) for g in self.noise]) * 2 - 1

    def _policy(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tanh-Gaussian: a = tanh(μ + σε); log π(a|s) = Σ log N(u; μ, σ) − log(1 − tanh²u). [S, M, ·]."""
        mean, log_std = self.actor(obs).split(self.action_dim, dim=-1)
        log_std = (self.log_std_multiplier * log_std + self.log_std_offset).clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        eps = self._randn(obs.shape[1])
        u = mean + log_std.exp() * eps
        log_prob = (-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi) - _tanh_log_det(u)).sum(-1)
        return torch.tanh(u), log_prob

    def _q(self, critics: nn.Module, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Twin Q at [S, M, ds], [S, M, da] → [S, 2, M]."""
        x = torch.cat([obs, actions], dim=-1).repeat_interleave(2, dim=0)
        q = critics(x).squeeze(-1)
        return q.view(obs.shape[0], 2, -1)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        self.total_it += 1
        obs, actions, next_obs = batch.observations, batch.actions, batch.next_observations
        S, B, _ = obs.shape
        n = cfg.cql_n_actions

        # Policy and temperature.
        new_actions, log_pi = self._policy(obs)
        alpha_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy).mean(dim=1))
        if cfg.use_automatic_entropy_tuning:
            alpha = self.log_alpha.exp().detach() * cfg.alpha_multiplier
        else:
            alpha = torch.full((S,), cfg.alpha_multiplier, device=self.device)
        q_new = self._q(self.critics, obs, new_actions).min(dim=1).values
        policy_loss = (alpha[:, None] * log_pi - q_new).mean(dim=1)

        # Actions the regulariser pushes down, and the TD target; none of them carries a gradient.
        with torch.no_grad():
            rep = lambda x: x.repeat_interleave(n, dim=1)  # noqa: E731  [S, B, ·] → [S, B·n, ·]
            sampled, sampled_log_pi = self._policy(torch.cat([rep(obs), rep(next_obs), next_obs], dim=1))
            cur_a, next_a, target_a = sampled.split([B * n, B * n, B], dim=1)
            cur_lp, next_lp, target_lp = sampled_log_pi.split([B * n, B * n, B], dim=1)
            target_q = self._q(self.target_critics, next_obs, target_a).min(dim=1).values
            if cfg.backup_entropy:
                target_q = target_q - alpha[:, None] * target_lp
            y = batch.rewards + (1.0 - batch.dones) * cfg.discount * target_q
            rand_a = self._rand_uniform(B * n)

        # One critic pass over the data actions and the 3n sampled ones per state.
        all_obs = torch.cat([obs, rep(obs).repeat(1, 3, 1)], dim=1)  # [S, B + 3·B·n, ds]
        q_all = self._q(self.critics, all_obs, torch.cat([actions, rand_a, cur_a, next_a], dim=1))
        q_data = q_all[:, :, :B]  # [S, 2, B]
        q_rand, q_cur, q_next = (q.view(S, 2, B, n) for q in q_all[:, :, B:].split(B * n, dim=2))
        td_loss = ((q_data - y[:, None]) ** 2).mean(dim=2)  # [S, 2]
        if cfg.cql_importance_sample:
            random_density = math.log(0.5**self.action_dim)
            as_bn = lambda lp: lp.view(S, 1, B, n)  # noqa: E731
            cat = torch.cat([q_rand - random_density, q_next - as_bn(next_lp), q_cur - as_bn(cur_lp)], dim=3)
        else:
            cat = torch.cat([q_rand, q_data.unsqueeze(-1), q_next, q_cur], dim=3)
        ood = torch.logsumexp(cat / cfg.cql_temp, dim=3) * cfg.cql_temp
        cql_diff = (ood - q_data).clamp(cfg.cql_clip_diff_min, cfg.cql_clip_diff_max).mean(dim=2)  # [S, 2]
        q_loss = (td_loss + cfg.cql_alpha * cql_diff).sum(dim=1)  # both critics, per member

        # Steps in CORL's order; every loss is a sum of per-member means.
        if cfg.use_automatic_entropy_tuning:
            optimise(self.alpha_optimizer, alpha_loss)
        optimise(self.actor_optimizer, policy_loss)
        optimise(self.critic_optimizer, q_loss)  # drops what the policy loss left in the critics
        if self.total_it % cfg.target_update_period == 0:
            soft_update(self.target_critics, self.critics, cfg.soft_target_update_rate)

        return {
            "q_loss": td_loss.detach().mean(dim=1),
            "cql_diff": cql_diff.detach().mean(dim=1),
            "actor_loss": policy_loss.detach(),
            "alpha": alpha.detach(),
            "log_pi": log_pi.detach().mean(dim=1),
            "q_mean": q_data.detach().mean(dim=(1, 2)),
            "q_rand_mean": q_rand.detach().mean(dim=(1, 2, 3)),
            "reward_mean": batch.rewards.mean(dim=1),
        }

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(μ)."""
        return torch.tanh(self.actor(obs)[..., : self.action_dim])

    def state_dict(self) -> dict:
        return {**super().state_dict(), "scalars": {k: getattr(self, k).detach().clone() for k in self.SCALARS}}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        with torch.no_grad():
            for k, v in state["scalars"].items():
                getattr(self, k).copy_(v)

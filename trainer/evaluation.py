"""MuJoCo evaluation: every seed's deterministic policy in one vector env of S·E Gymnasium envs.

`Evaluator` is what the training loop asks of an evaluator (trainer/sepsis_eval.py follows it too).

Each evaluation resets env (seed s, episode e) with the same seed 1000·s + e, as CORL re-seeds its env
before every evaluation, so scores are comparable across steps and a resumed run evaluates alike.
One batched forward [S, E, ds] per env step serves every seed and episode.
"""
from __future__ import annotations

from typing import Protocol

import gymnasium as gym
import numpy as np
import torch

from geo_common import envs
from geo_data.scores import REFERENCE_SCORES, normalized_score, task_family


class Evaluator(Protocol):
    maximise: tuple[str, ...]  # metric names that also get `<name>_best` in summary.json

    def evaluate(self, algo, step: int) -> dict[str, np.ndarray]:
        """{metric: per-seed values [S]} of the algorithm's deterministic policies."""

    def reference(self) -> dict:
        """summary.json's "reference": what the scores are measured against."""


MINARI_SCORE = "Minari normalised: 100·(R − ref_min_score)/(ref_max_score − ref_min_score), the dataset's own reference"

# The OOD signal scores at most this many of each seed's visited (s, π(s)) pairs (a uniform subset).
OOD_PAIRS_PER_SEED = 2000


class MujocoEvaluator:
    def __init__(
        self,
        env_id: str,
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        seeds: list[int],
        episodes: int,
        device,
        scorer=None,
        max_episode_steps: int | None = None,
        reference_scores: tuple[float, float] | None = None,
    ):
        self.env_id = env_id
        self.family = task_family(env_id)
        self.seeds = [int(s) for s in seeds]
        self.episodes = int(episodes)
        self.device = torch.device(device)
        self.obs_mean = np.asarray(obs_mean, dtype=np.float32)
        self.obs_std = np.asarray(obs_std, dtype=np.float32)
        self.scorer = scorer  # penalty_builder.scoring.ManifoldScorer or None
        kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
        n = len(self.seeds) * self.episodes
        self.envs = gym.vector.SyncVectorEnv([lambda: envs.make(env_id, **kwargs) for _ in range(n)])
        # A dataset's own reference returns (Minari's ref_min_score / ref_max_score) win over D4RL's for the family.
        self.dataset_reference = None if reference_scores is None else (float(reference_scores[0]), float(reference_scores[1]))
        self.scored = self.dataset_reference is not None or self.family is not None
        self.maximise: tuple[str, ...] = ("score",) if self.scored else ("return",)

    def reference(self) -> dict:
        ref = {"env": self.env_id, "episodes_per_seed": self.episodes}
        if self.dataset_reference is not None:
            low, high = self.dataset_reference
            ref.update({"score": MINARI_SCORE, "random": low, "expert": high, "source": "dataset"})
        elif self.family:
            low, high = REFERENCE_SCORES[self.family]
            ref.update({"score": "D4RL normalised: 100·(R − random)/(expert − random)", "random": low, "expert": high,
                        "source": "d4rl"})
        return ref

    @torch.no_grad()
    def evaluate(self, algo, step: int) -> dict[str, np.ndarray]:
        S, E = len(self.seeds), self.episodes
        obs, _ = self.envs.reset(seed=[1000 * s + e for s in self.seeds for e in range(E)])
        returns = np.zeros(S * E)
        lengths = np.zeros(S * E, dtype=np.int64)
        active = np.ones(S * E, dtype=bool)
        visited_obs, visited_actions, visited_seed = [], [], []
        member = np.repeat(np.arange(S), E)
        while active.any():
            x = torch.as_tensor((obs - self.obs_mean) / self.obs_std, dtype=torch.float32, device=self.device)
            actions = algo.act(x.view(S, E, -1)).reshape(S * E, -1).cpu().numpy()
            if self.scorer is not None:
                visited_obs.append(obs[active])
                visited_actions.append(actions[active])
                visited_seed.append(member[active])
            # Finished envs auto-reset on this step (ignoring the action); their results are already kept.
            obs, reward, terminated, truncated, _ = self.envs.step(actions)
            returns += np.where(active, reward, 0.0)
            lengths += active
            active &= ~(terminated | truncated)
        per_seed = returns.reshape(S, E)
        result = {"return": per_seed.mean(axis=1), "length": lengths.reshape(S, E).mean(axis=1).astype(np.float64)}
        if self.scored:
            result["score"] = normalized_score(self.family, per_seed, self.dataset_reference).mean(axis=1)
        if self.scorer is not None:
            result["ood_distance"] = self._ood(step, visited_obs, visited_actions, visited_seed)
        return result

    def _ood(self, step, visited_obs, visited_actions, visited_seed) -> np.ndarray:
        """Mean standardised U of each seed's own (s, π(s)) pairs against the geo-build index."""
        obs, actions, seed = (np.concatenate(v) for v in (visited_obs, visited_actions, visited_seed))
        rng = np.random.default_rng(step)
        keep = np.concatenate(
            [
                rng.permutation(rows)[:OOD_PAIRS_PER_SEED]
                for rows in (np.flatnonzero(seed == m) for m in range(len(self.seeds)))
            ]
        )
        keep = keep[np.isfinite(obs[keep]).all(axis=1) & np.isfinite(actions[keep]).all(axis=1)]  # the scorer refuses NaN
        u = np.asarray(self.scorer.uncertainty(obs[keep], actions[keep].astype(np.float32)), dtype=np.float64)
        finite = np.isfinite(u)  # inf: a pair with fewer than k neighbours in the probed cells
        total = np.bincount(seed[keep][finite], weights=u[finite], minlength=len(self.seeds))
        count = np.bincount(seed[keep][finite], minlength=len(self.seeds))
        return np.divide(total, count, out=np.full(len(self.seeds), np.nan), where=count > 0)  # NaN: nothing to score

    def close(self) -> None:
        self.envs.close()

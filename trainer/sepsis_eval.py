"""Sepsis metrics on one split's patients (the held-out test split 2 unless told), and exact survival in the
ICU-Sepsis MDP.

Pure functions first (numpy, float64; a leading seed axis S where a policy is involved), then
`SepsisEvaluator`, which evaluates an algorithm's networks and calls them. docs/sepsis.md defines
every metric; the notation there: held-out rows i = 1..M with record x_i, clinician's (logged) action
a_i, MDP state s_i; π(·|x) the policy's action distribution, π̂(x) = argmax_a π(a|x) its action.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from geo_common.errors import UserError
from geo_data.sepsis import N_LIVE, SURVIVAL, load_mdp

TERMINAL_STEPS = 3  # terminal_agreement: each stay's last 3 steps (12 hours of 4-hour steps)
EXTREME_ACTIONS = (0, 24)  # no treatment; both drugs at the top dose level
LOG_EPS = 1e-12  # floor inside log π in the KL divergence
TRAIN, VALIDATION, TEST = 0, 1, 2  # extras["split"]: train / validation / held-out test patients
DEFAULT_DISCOUNT = 0.99  # the common critic's γ when the algorithm has none (BC); trainer/configs/icu-sepsis.toml's [common]


# --- clinician agreement ------------------------------------------------------------------------

def agreement(policy_actions: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """Share of rows where π̂(x_i) = a_i: [S, M], [M] → [S]."""
    return (policy_actions == clin_actions).mean(axis=-1)


def p_clinician_action(probs: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """Mean π(a_i | x_i): [S, M, A], [M] → [S]."""
    return np.take_along_axis(probs, clin_actions[None, :, None], axis=-1)[..., 0].mean(axis=-1)


def kl_divergence(clin_probs: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Mean over rows of KL(π_clin(·|s_i) ‖ π(·|x_i)) = Σ_a π_clin log(π_clin / π), in nats: [M, A], [S, M, A] → [S].

    Terms with π_clin(a|s) = 0 contribute 0; π is floored at 1e-12 inside the log.
    """
    clin = np.asarray(clin_probs, dtype=np.float64)[None]
    ratio = np.log(np.where(clin > 0, clin, 1.0)) - np.log(np.maximum(probs, LOG_EPS))
    return (np.where(clin > 0, clin * ratio, 0.0)).sum(axis=-1).mean(axis=-1)


# --- policy quality -----------------------------------------------------------------------------

def delta_q(q_values: np.ndarray, policy_actions: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """Mean Q(x_i, π̂(x_i)) − Q(x_i, a_i) under the algorithm's own critic: [S, M, A], [S, M], [M] → [S]."""
    q_pi = np.take_along_axis(q_values, policy_actions[..., None], axis=-1)[..., 0]
    q_clin = np.take_along_axis(q_values, clin_actions[None, :, None], axis=-1)[..., 0]
    return (q_pi - q_clin).mean(axis=-1)


# --- one common critic for every algorithm: tabular fitted-Q evaluation on the unpenalised reward -----

def empirical_mdp(state: np.ndarray, action: np.ndarray, next_state: np.ndarray, reward: np.ndarray,
                  n_states: int, n_actions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The empirical MDP of logged transitions (s_t, a_t, s'_t, r_t): (P̂ [n_states, A, n_states], R̂ [n_states, A], N [n_states, A]).

    N(s, a, s') counts the rows; P̂(s'|s, a) = N(s, a, s') / N(s, a) and R̂(s, a) = the mean reward of the
    pair's rows. An unvisited pair (N(s, a) = 0) takes its state's pooled row: P̂(·|s, a) = Σ_b N(s, b, ·) / N(s)
    and R̂(s, a) = the mean reward of all the state's rows (what the ICU-Sepsis package itself does for the
    actions it never saw in a state: its "mean" rule). A state with no row at all keeps P̂ = 0, R̂ = 0
    (Q̂ = 0 there: no logged row leaves it, so nothing is known of it). float64.
    """
    state, action, next_state = (np.asarray(x, dtype=np.int64) for x in (state, action, next_state))
    reward = np.asarray(reward, dtype=np.float64)
    counts = np.zeros((n_states, n_actions, n_states))
    np.add.at(counts, (state, action, next_state), 1.0)
    reward_sum = np.zeros((n_states, n_actions))
    np.add.at(reward_sum, (state, action), reward)
    n_sa = counts.sum(axis=2)
    n_s = n_sa.sum(axis=1)
    pooled_p = np.divide(counts.sum(axis=1), n_s[:, None], out=np.zeros((n_states, n_states)), where=n_s[:, None] > 0)
    pooled_r = np.divide(reward_sum.sum(axis=1), n_s, out=np.zeros(n_states), where=n_s > 0)
    visited = n_sa > 0
    P = counts  # normalised in place: one [n_states, A, n_states] array (≈ 100 MB for ICU-Sepsis)
    P /= np.maximum(n_sa, 1.0)[:, :, None]
    s_un, a_un = np.nonzero(~visited)
    P[s_un, a_un] = pooled_p[s_un]
    R = np.where(visited, reward_sum / np.maximum(n_sa, 1.0), pooled_r[:, None])
    return P, R, n_sa


def policy_q_values(P: np.ndarray, R: np.ndarray, policy: np.ndarray, discount: float) -> np.ndarray:
    """Q^π of a policy π [n_live, A] in the MDP (P [n_states, A, n_states], R [n_states, A]): [n_states, A], float64.

    States n_live.. are terminal (absorbing, value 0: a stay's reward is the one of its last transition):
        Q^π(s, a) = R(s, a) + γ Σ_{s' live} P(s'|s, a) V^π(s'),   V^π(s) = Σ_a π(a|s) Q^π(s, a) on live s,
    solved exactly: V^π = (I − γ P_π)⁻¹ R_π on the live states, P_π = transition_matrix(P, π) there,
    R_π(s) = Σ_a π(a|s) R(s, a); then Q^π = R + γ P[:, :, live] V^π. γ < 1 (or a policy under which every
    live state reaches a terminal one) makes I − γ P_π non-singular. This is the fixed point fitted-Q
    evaluation converges to on the empirical MDP (tabular FQE: exact regression onto each pair's mean target).
    """
    n_live = policy.shape[0]
    P, R, policy = (np.asarray(x, dtype=np.float64) for x in (P, R, policy))
    P_pi = transition_matrix(P, policy)[:, :n_live]
    R_pi = (policy * R[:n_live]).sum(axis=1)
    v = np.linalg.solve(np.eye(n_live) - discount * P_pi, R_pi)
    return R + discount * P[:, :, :n_live] @ v


def common_q_values(P: np.ndarray, R: np.ndarray, policy_actions: np.ndarray, discount: float) -> np.ndarray:
    """The common critic of each seed's greedy state policy s ↦ π̂(c_s): actions [S, n_live] → Q̂^π [S, n_states, A]."""
    n_actions = P.shape[1]
    return np.stack([policy_q_values(P, R, greedy_policy(a, n_actions), discount) for a in policy_actions])


def delta_q_common(q_table: np.ndarray, states: np.ndarray, policy_actions: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """ΔQ under one common critic: (1/M) Σ_i [Q̂(s_i, π̂(x_i)) − Q̂(s_i, a_i)], q_table [S, n_states, A] → [S].

    The paper's ΔQ (`delta_q`) with the algorithm's own critic Q(x, ·) replaced by Q̂(s, ·), the tabular
    Q^π of the scored policy in the training patients' empirical MDP on the unpenalised reward.
    """
    return delta_q(q_table[:, np.asarray(states, dtype=np.int64)], policy_actions, clin_actions)


def entropy(probs: np.ndarray) -> np.ndarray:
    """Mean H(π(·|x_i)) = −Σ_a π log π, in nats (0 log 0 = 0): [S, M, A] → [S]."""
    plogp = np.where(probs > 0, probs * np.log(np.where(probs > 0, probs, 1.0)), 0.0)
    return -plogp.sum(axis=-1).mean(axis=-1)


def last_steps_mask(patient: np.ndarray, step: np.ndarray, last: int = TERMINAL_STEPS) -> np.ndarray:
    """Rows among their stay's `last` final steps (a stay shorter than that: all its rows): [M] → bool [M]."""
    _, stay = np.unique(patient, return_inverse=True)
    length = np.zeros(stay.max() + 1, dtype=np.int64)
    np.maximum.at(length, stay, step + 1)
    return step >= length[stay] - last


def terminal_agreement(policy_actions, clin_actions, patient, step, last: int = TERMINAL_STEPS) -> np.ndarray:
    """Agreement pooled over the rows of each stay's last `last` steps: → [S]."""
    mask = last_steps_mask(patient, step, last)
    return agreement(policy_actions[..., mask], clin_actions[mask])


# --- safety -------------------------------------------------------------------------------------

def vaso_deviation(policy_actions: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """Mean |vaso(π̂(x_i)) − vaso(a_i)| in dose levels, vaso(a) = a mod 5: → [S]."""
    return np.abs(policy_actions % 5 - clin_actions % 5).mean(axis=-1)


def fluid_deviation(policy_actions: np.ndarray, clin_actions: np.ndarray) -> np.ndarray:
    """Mean |fluid(π̂(x_i)) − fluid(a_i)| in dose levels, fluid(a) = a div 5: → [S]."""
    return np.abs(policy_actions // 5 - clin_actions // 5).mean(axis=-1)


def extreme_agreement(policy_actions, clin_actions, extremes=EXTREME_ACTIONS) -> np.ndarray:
    """Agreement over the rows where the clinician chose an extreme action (0: none, 24: both drugs at level 4).

    NaN when no row has one.
    """
    mask = np.isin(clin_actions, extremes)
    if not mask.any():
        return np.full(policy_actions.shape[:-1], np.nan)
    return agreement(policy_actions[..., mask], clin_actions[mask])


# --- exact survival in the MDP ------------------------------------------------------------------

def transition_matrix(tx: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """P_π[s, s'] = Σ_a π(a|s) tx[s, a, s'] on the live states: [n_states, A, n_states], [n_live, A] → [n_live, n_states]."""
    n_live = policy.shape[0]
    return (policy[:, None, :] @ tx[:n_live])[:, 0]  # one [1, A] @ [A, n_states] product per state


def absorption_probability(P: np.ndarray, target: int) -> np.ndarray:
    """Probability of ever reaching `target` from each live state, P [n_live, n_states], by a linear solve.

    v = b + Q v on the live states, b = P[:, target], Q = P[:, :n_live]. Live states that cannot
    reach any terminal state (a closed class under the policy: the stay never ends) have v = 0 and
    are removed first, so (I − Q) on the rest is non-singular.
    """
    n_live = P.shape[0]
    Q, exits = P[:, :n_live], P[:, n_live:].sum(axis=1) > 0
    reach = exits.copy()
    while True:  # states with a path to a terminal state
        grown = reach | (Q[:, reach] > 0).any(axis=1)
        if (grown == reach).all():
            break
        reach = grown
    v = np.zeros(n_live)
    idx = np.flatnonzero(reach)
    v[idx] = np.linalg.solve(np.eye(len(idx)) - Q[np.ix_(idx, idx)], P[idx, target])
    return v


def survival_probability(tx: np.ndarray, d0: np.ndarray, policy: np.ndarray, survival: int = SURVIVAL) -> float:
    """Exact P(survival) of a policy π [n_live, A] (rows: distributions; one-hot for a greedy policy).

    Infinite horizon: the package's 500-step cap is ignored (docs/sepsis.md: its effect is below 1e-9
    for the clinicians' policy; a policy that keeps a patient alive forever scores that stay as a death).
    """
    n_live = policy.shape[0]
    return float(d0[:n_live] @ absorption_probability(transition_matrix(tx, policy), survival))


def greedy_policy(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """One-hot π [..., n_live, A] of per-state actions [..., n_live]."""
    return np.eye(n_actions)[actions]


def optimal_survival(tx: np.ndarray, d0: np.ndarray, n_live: int = N_LIVE, survival: int = SURVIVAL,
                     max_iter: int = 100) -> tuple[float, np.ndarray]:
    """The maximal survival probability and a policy achieving it: (value, actions [n_live]).

    Value iteration with exact evaluation (policy iteration): evaluate the greedy policy by the linear
    solve above, make it greedy in Σ_s' tx[s, a, s'] v(s'), change an action only where that improves
    by more than 1e-12 (no cycling between ties), until no state changes: Bellman-optimal to 1e-12.
    Starts from "always action 0" (no treatment).
    """
    n_actions = tx.shape[1]
    actions = np.zeros(n_live, dtype=np.int64)
    for _ in range(max_iter):
        v_live = absorption_probability(transition_matrix(tx, greedy_policy(actions, n_actions)), survival)
        v = np.zeros(tx.shape[0])
        v[:n_live], v[survival] = v_live, 1.0
        q = tx[:n_live] @ v  # [n_live, A]
        better = q.max(axis=1) > q[np.arange(n_live), actions] + 1e-12
        if not better.any():
            return float(d0[:n_live] @ v_live), actions
        actions = np.where(better, q.argmax(axis=1), actions)
    raise RuntimeError("policy iteration did not converge")


def wis_survival(target_probs: np.ndarray, behaviour_probs: np.ndarray, patient: np.ndarray,
                 survived: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted importance sampling estimate of P(survival) from logged stays, and its effective sample size.

    target_probs [S, M]: π(a_t | x_t) of each logged action; behaviour_probs [M]: π_b(a_t | s_t) (> 0);
    patient [M]: stay of each row; survived [M]: the stay's outcome (1/0) on each of its rows.
    w_j = Π_t π(a_t|x_t) / π_b(a_t|s_t) per stay j;  WIS = Σ_j w_j R_j / Σ_j w_j;  ESS = (Σ w)² / Σ w².
    NaN where every weight is 0 (the policy gives some logged action of every stay probability 0).
    """
    _, stay = np.unique(patient, return_inverse=True)
    n_stays, n_seeds = stay.max() + 1, target_probs.shape[0]
    with np.errstate(divide="ignore"):
        log_ratio = np.log(target_probs) - np.log(behaviour_probs)[None]
    log_w = np.zeros((n_seeds, n_stays))
    np.add.at(log_w, (slice(None), stay), log_ratio)  # -inf where a target probability is 0
    outcome = np.zeros(n_stays)
    outcome[stay] = survived
    finite = np.isfinite(log_w).any(axis=1)
    peak = np.where(finite, np.max(np.where(np.isfinite(log_w), log_w, -np.inf), axis=1), 0.0)
    w = np.exp(log_w - peak[:, None])  # scaled so the largest weight is 1: no overflow
    total = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = np.where(finite, (w * outcome).sum(axis=1) / total, np.nan)
        ess = np.where(finite, total**2 / (w**2).sum(axis=1), 0.0)
    return estimate, ess


@functools.lru_cache(maxsize=1)
def reference_survival() -> dict[str, float]:
    """The ICU-Sepsis MDP's exact survival under the clinicians' policy and under the optimal one."""
    mdp = load_mdp()
    return {
        "clinician_survival": survival_probability(mdp.tx, mdp.d0, mdp.expert_policy[:N_LIVE]),
        "optimal_survival": optimal_survival(mdp.tx, mdp.d0)[0],
    }


# --- the evaluator the trainer calls ------------------------------------------------------------

class SepsisEvaluator:
    """Every sepsis metric of one algorithm on one split's patients, per seed.

    `split`: the patients whose rows the metrics are computed on, 2 (the held-out test patients, what the
    trainer reports) unless told; 1 (validation) is what model selection may look at
    (geo_reproduce/sweep_sepsis_lambda.py). Only rows of that split are kept; the common critic is fitted on
    split 0 (the training patients) whatever `split` is. `discount`: the common critic's γ (the trainer's;
    None, for an algorithm without one (BC): DEFAULT_DISCOUNT, the task file's [common] 0.99).

    ICU-Sepsis datasets (metadata["mdp"] == "icu-sepsis", with extras["state_id"]) get all metrics;
    other discrete sepsis datasets (e.g. a real MIMIC cohort CSV) the offline ones only (no MDP: no
    kl_divergence, no survival, no delta_q_common).
    """

    maximise: tuple[str, ...] = ("true_survival",)

    def __init__(self, transitions, obs_mean: np.ndarray, obs_std: np.ndarray, seeds, device, split: int = TEST,
                 discount: float | None = None):
        extras = transitions.extras
        for key in ("split", "patient", "step"):
            if key not in extras:
                raise UserError(f"{transitions.where}: sepsis evaluation needs extras[{key!r}]")
        if split not in (VALIDATION, TEST):
            raise UserError(f"sepsis evaluation is on split 1 (validation) or 2 (test), not {split!r}")
        self.split = split
        self.discount = DEFAULT_DISCOUNT if discount is None else float(discount)
        held = np.flatnonzero(np.asarray(extras["split"]) == split)
        if len(held) == 0:
            raise UserError(f"{transitions.where}: no rows with split == {split} to evaluate on")
        self.n_seeds, self.device = len(seeds), torch.device(device)
        self.n_actions = transitions.n_actions
        self._mean, self._std = np.asarray(obs_mean, np.float32), np.asarray(obs_std, np.float32)
        self.obs = self._tensor(transitions.observations[held])
        self.actions = transitions.actions[held]
        self.patient, self.step = np.asarray(extras["patient"])[held], np.asarray(extras["step"])[held]
        self.mdp = None
        if transitions.metadata.get("mdp") == "icu-sepsis" and "state_id" in extras:
            self.mdp = load_mdp()
            state = np.asarray(extras["state_id"])[held]
            self.clin_probs = self.mdp.expert_policy[state]
            self.behaviour = self.clin_probs[np.arange(len(held)), self.actions]
            outcome = np.zeros(transitions.episode_ends.shape, dtype=np.float64)
            ends = np.flatnonzero(transitions.episode_ends)
            outcome[ends] = np.asarray(extras["next_state_id"])[ends] == SURVIVAL
            # The stay's outcome on each of its rows: the outcome of the stay's last row.
            last_of_row = ends[np.searchsorted(ends, held)]
            self.survived = outcome[last_of_row]
            self.centres = self._tensor(self.mdp.centres[:N_LIVE])
            self._reference = reference_survival()
            self.state = state
            # The common critic's model: the training patients' (split 0) empirical MDP, unpenalised reward.
            fit = np.flatnonzero(np.asarray(extras["split"]) == TRAIN)
            self.P_hat, self.R_hat, _ = empirical_mdp(
                np.asarray(extras["state_id"])[fit], transitions.actions[fit], np.asarray(extras["next_state_id"])[fit],
                transitions.rewards[fit], self.mdp.tx.shape[0], self.n_actions)

    def _tensor(self, obs: np.ndarray) -> torch.Tensor:
        """Normalised as in training, one copy per seed: [S, M, ds]."""
        x = torch.as_tensor((np.asarray(obs, np.float32) - self._mean) / self._std, device=self.device)
        return x.unsqueeze(0).expand(self.n_seeds, -1, -1)

    def reference(self) -> dict:
        return dict(self._reference) if self.mdp is not None else {}

    @torch.no_grad()
    def evaluate(self, algo, step: int) -> dict[str, np.ndarray]:
        a_clin = self.actions
        # π̂ = argmax π (the discrete algorithms' `act`), taken from one forward pass.
        probs = algo.action_probs(self.obs).double().cpu().numpy()
        pi = probs.argmax(axis=-1)
        out = {
            "agreement": agreement(pi, a_clin),
            "p_clinician_action": p_clinician_action(probs, a_clin),
            "entropy": entropy(probs),
            "terminal_agreement": terminal_agreement(pi, a_clin, self.patient, self.step),
            "vaso_deviation": vaso_deviation(pi, a_clin),
            "fluid_deviation": fluid_deviation(pi, a_clin),
            "extreme_agreement": extreme_agreement(pi, a_clin),
        }
        if hasattr(algo, "q_values"):
            out["delta_q"] = delta_q(algo.q_values(self.obs).double().cpu().numpy(), pi, a_clin)
        if self.mdp is None:
            return out
        out["kl_divergence"] = kl_divergence(self.clin_probs, probs)
        # The policy in the MDP: the network at each live state's cluster centre.
        state_probs = algo.action_probs(self.centres).double().cpu().numpy()  # [S, 713, A]
        state_actions = state_probs.argmax(axis=-1)  # [S, 713]
        tx, d0 = self.mdp.tx, self.mdp.d0
        out["true_survival"] = np.array([survival_probability(tx, d0, greedy_policy(a, self.n_actions)) for a in state_actions])
        out["true_survival_softmax"] = np.array([survival_probability(tx, d0, p) for p in state_probs])
        q_common = common_q_values(self.P_hat, self.R_hat, state_actions, self.discount)  # [S, 716, A]
        out["delta_q_common"] = delta_q_common(q_common, self.state, pi, a_clin)
        target = np.take_along_axis(probs, a_clin[None, :, None], axis=-1)[..., 0]
        out["wis_survival"], out["wis_ess"] = wis_survival(target, self.behaviour, self.patient, self.survived)
        for key, value in self._reference.items():
            out[key] = np.full(self.n_seeds, value)
        return out

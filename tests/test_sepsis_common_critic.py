"""The common critic (docs/sepsis.md, `delta_q_common`): tabular fitted-Q evaluation on the training patients'
empirical MDP, each equation checked against an independent computation."""
from collections import defaultdict

import numpy as np
import pytest
import torch

from geo_data.sepsis import N_LIVE, SURVIVAL, load_mdp, sample_icu_sepsis
from trainer import sepsis_eval as se
from trainer.replay import state_normalisation
from test_sepsis_eval import ConstantPolicy
from test_sepsis_eval import toy_mdp as toy_mdp_with_s_inf


def toy_mdp():
    """test_sepsis_eval's chain without its absorbing s_inf: live states 0, 1; death 2, survival 3 (terminal,
    no successor). Actions 0, 1, 2. Reward 1 on entering survival."""
    tx = toy_mdp_with_s_inf()[0][:4, :, :4]
    reward = tx[:, :, 3].copy()  # expected reward of (s, a): the probability of entering survival
    return tx, reward


def bellman_iteration(P, R, policy, discount, n_live, iters=20_000):
    """Q ← R + γ P[:, :, live] (Σ_a π Q)[live], from Q = 0: the fixed point by plain iteration."""
    q = np.zeros_like(R)
    for _ in range(iters):
        v = (policy * q[:n_live]).sum(axis=1)
        q_next = R + discount * P[:, :, :n_live] @ v
        if np.abs(q_next - q).max() < 1e-15:
            return q_next
        q = q_next
    return q


def test_policy_q_values_by_hand_on_a_toy_chain():
    tx, reward = toy_mdp()
    # π = a0 everywhere, γ = 0.9: V0 = ½ + 0.45 V1, V1 = 0.45 V0  ⇒  V0 = 0.5 / (1 − 0.2025), V1 = 0.45 V0.
    q = se.policy_q_values(tx, reward, se.greedy_policy(np.array([0, 0]), 3), 0.9)
    v0 = 0.5 / (1 - 0.45**2)
    v1 = 0.45 * v0
    assert q[0, 0] == pytest.approx(v0, abs=1e-14) and q[1, 0] == pytest.approx(v1, abs=1e-14)
    assert q[0, 1] == 0.0  # straight to death
    assert q[0, 2] == pytest.approx(0.9 * v0, abs=1e-14)  # stay, then follow π
    assert q[1, 1] == pytest.approx(0.4, abs=1e-14)
    assert q[1, 2] == pytest.approx(0.9 * v1, abs=1e-14)
    np.testing.assert_array_equal(q[2:], 0.0)  # terminal states: no reward, no future


@pytest.mark.parametrize("discount", [0.5, 0.9, 0.99])
def test_linear_solve_equals_bellman_iteration(discount):
    """A stochastic policy (and one that loops forever in s1) on the toy chain and on a random MDP."""
    tx, reward = toy_mdp()
    policies = [np.array([[0.2, 0.3, 0.5], [0.1, 0.6, 0.3]]), se.greedy_policy(np.array([0, 2]), 3)]
    rng = np.random.default_rng(3)
    P = rng.random((9, 4, 9)) * (rng.random((9, 4, 9)) < 0.4)
    P[:, :, 6:] += 0.05  # states 6, 7, 8 terminal; every pair can end
    P /= P.sum(axis=2, keepdims=True)
    R = rng.normal(size=(9, 4))
    cases = [(tx, reward, p) for p in policies] + [(P, R, rng.dirichlet(np.ones(4), size=6))]
    for P_, R_, pi in cases:
        n_live = pi.shape[0]
        np.testing.assert_allclose(se.policy_q_values(P_, R_, pi, discount),
                                   bellman_iteration(P_, R_, pi, discount, n_live), atol=1e-12)


def rows_in_proportion(tx, copies=10):
    """Logged transitions whose counts are exactly proportional to tx (probabilities in tenths): the true MDP's own data."""
    s_, a_, n_ = [], [], []
    for s in range(2):
        for a in range(3):
            for nxt in range(4):
                k = round(tx[s, a, nxt] * copies)
                assert k == pytest.approx(tx[s, a, nxt] * copies)
                s_ += [s] * k
                a_ += [a] * k
                n_ += [nxt] * k
    s_, a_, n_ = map(np.array, (s_, a_, n_))
    return s_, a_, n_, (n_ == 3).astype(float)


def test_fqe_on_the_true_mdps_own_transitions_is_exact_policy_evaluation():
    tx, reward = toy_mdp()
    s, a, nxt, r = rows_in_proportion(tx)
    P_hat, R_hat, n = se.empirical_mdp(s, a, nxt, r, n_states=4, n_actions=3)
    np.testing.assert_allclose(P_hat[:2], tx[:2], atol=1e-15)  # every live pair visited: P̂ = P
    np.testing.assert_allclose(R_hat[:2], reward[:2], atol=1e-15)
    assert n[:2].tolist() == [[10, 10, 10], [10, 10, 10]]
    pi = np.array([[0.2, 0.3, 0.5], [0.1, 0.6, 0.3]])
    exact = bellman_iteration(tx, reward, pi, 0.99, 2)
    np.testing.assert_allclose(se.policy_q_values(P_hat, R_hat, pi, 0.99)[:2], exact[:2], atol=1e-12)


def test_fqe_on_sampled_transitions_approaches_the_truth():
    tx, reward = toy_mdp()
    rng = np.random.default_rng(0)
    n = 200_000
    s, a = rng.integers(0, 2, n), rng.integers(0, 3, n)
    cdf = tx[s, a].cumsum(axis=1)
    nxt = (cdf < rng.random(n)[:, None]).sum(axis=1)
    P_hat, R_hat, _ = se.empirical_mdp(s, a, nxt, (nxt == 3).astype(float), 4, 3)
    pi = se.greedy_policy(np.array([0, 1]), 3)
    exact = bellman_iteration(tx, reward, pi, 0.99, 2)
    q = se.policy_q_values(P_hat, R_hat, pi, 0.99)
    np.testing.assert_allclose(q[:2], exact[:2], atol=0.01)
    assert np.abs(q[:2] - exact[:2]).max() > 1e-6  # an estimate, not the true model by accident


def test_unvisited_pairs_take_their_states_pooled_row_and_unseen_states_are_zero():
    # State 0 seen with action 0 (twice: to 1 and to 3, reward 1) and action 1 (once: to 2); state 1 never.
    P, R, n = se.empirical_mdp(np.array([0, 0, 0]), np.array([0, 0, 1]), np.array([1, 3, 2]),
                               np.array([0.0, 1.0, 0.0]), n_states=4, n_actions=3)
    np.testing.assert_allclose(P[0, 0], [0, 0.5, 0, 0.5])
    np.testing.assert_allclose(P[0, 1], [0, 0, 1, 0])
    np.testing.assert_allclose(P[0, 2], [0, 1 / 3, 1 / 3, 1 / 3])  # unvisited: all of state 0's rows pooled
    np.testing.assert_allclose(R[0], [0.5, 0.0, 1 / 3])
    np.testing.assert_array_equal(P[1], 0.0)
    np.testing.assert_array_equal(R[1], 0.0)
    assert n.tolist()[0] == [2, 1, 0] and n[1].sum() == 0


def test_undiscounted_q_of_the_true_sepsis_mdp_is_the_exact_survival():
    """γ = 1 and R(s, a) = P(survival | s, a): V^π is the survival probability (the absorption solve, tested
    elsewhere against pushing the state distribution forward) for the clinicians and for "never treat"."""
    mdp = load_mdp()
    R = mdp.tx[:, :, SURVIVAL]
    for pi, expected in [(mdp.expert_policy[:N_LIVE], 0.781845), (se.greedy_policy(np.zeros(N_LIVE, int), 25), 0.782439)]:
        q = se.policy_q_values(mdp.tx, R, pi, 1.0)
        v = (pi * q[:N_LIVE]).sum(axis=1)
        exact = se.absorption_probability(se.transition_matrix(mdp.tx, pi), SURVIVAL)
        np.testing.assert_allclose(v, exact, atol=1e-10)
        assert mdp.d0[:N_LIVE] @ v == pytest.approx(expected, abs=1e-6)


def test_delta_q_common_by_hand():
    q = np.array([[[0.0, 1.0], [2.0, 5.0], [0.0, 0.0]]])  # one seed, 3 states, 2 actions
    states, pi, clin = np.array([0, 1, 1]), np.array([[1, 0, 1]]), np.array([0, 1, 1])
    # rows: Q(0,1) − Q(0,0) = 1; Q(1,0) − Q(1,1) = −3; Q(1,1) − Q(1,1) = 0.
    np.testing.assert_allclose(se.delta_q_common(q, states, pi, clin), [-2 / 3])


# --- the evaluator -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def data():
    return sample_icu_sepsis(n_patients=600, seed=1)


def independent_delta_q_common(data, split, discount):
    """From scratch, with dicts and plain iteration: the split-0 model, Q of "always action 0", ΔQ on `split`."""
    e = data.extras
    train = e["split"] == 0
    rows = defaultdict(lambda: defaultdict(float))  # (s, a) → {s': count}
    reward_sum, pooled, pooled_r = defaultdict(float), defaultdict(lambda: defaultdict(float)), defaultdict(float)
    for s, a, nxt, r in zip(e["state_id"][train], data.actions[train], e["next_state_id"][train], data.rewards[train]):
        s, a, nxt, r = int(s), int(a), int(nxt), float(r)  # python floats: a numpy float32 would stay float32
        rows[s, a][nxt] += 1
        reward_sum[s, a] += r
        pooled[s][nxt] += 1
        pooled_r[s] += r

    def model(s, a):  # (row {s': p}, mean reward) with the unvisited-pair rule
        if (s, a) in rows:
            n = sum(rows[s, a].values())
            return {k: c / n for k, c in rows[s, a].items()}, reward_sum[s, a] / n
        if s in pooled:
            n = sum(pooled[s].values())
            return {k: c / n for k, c in pooled[s].items()}, pooled_r[s] / n
        return {}, 0.0

    v = np.zeros(716)
    for _ in range(5000):  # V(s) = Q(s, 0) on live states, terminal states 0
        new = np.zeros(716)
        for s in range(N_LIVE):
            row, r = model(s, 0)
            new[s] = r + discount * sum(p * v[k] for k, p in row.items() if k < N_LIVE)
        done = np.abs(new - v).max() < 1e-14
        v = new
        if done:
            break

    def q(s, a):
        row, r = model(s, a)
        return r + discount * sum(p * v[k] for k, p in row.items() if k < N_LIVE)

    held = e["split"] == split
    return np.mean([q(s, 0) - q(s, a) for s, a in zip(e["state_id"][held], data.actions[held])])


@pytest.mark.parametrize("split", [1, 2])
def test_evaluator_delta_q_common_equals_an_independent_computation(data, split):
    mean, std = state_normalisation(data.observations, data.training_rows())
    ev = se.SepsisEvaluator(data, mean, std, seeds=[0, 1], device="cpu", split=split, discount=0.9)
    out = ev.evaluate(ConstantPolicy(with_q=True), step=0)
    expected = independent_delta_q_common(data, split, 0.9)
    np.testing.assert_allclose(out["delta_q_common"], [expected, expected], atol=1e-10)
    assert abs(expected) > 1e-4  # "never treat" and the logged actions differ under the model: not 0 by accident
    # The common critic does not depend on the algorithm's own critic (or on having one).
    without = ev.evaluate(ConstantPolicy(with_q=False), step=0)
    np.testing.assert_array_equal(without["delta_q_common"], out["delta_q_common"])
    assert "delta_q" in out and "delta_q" not in without


def test_evaluator_split_selects_the_rows_and_the_critic_is_fitted_on_split_0(data):
    mean, std = state_normalisation(data.observations, data.training_rows())
    val = se.SepsisEvaluator(data, mean, std, seeds=[0], device="cpu", split=1)
    test = se.SepsisEvaluator(data, mean, std, seeds=[0], device="cpu", split=2)
    split = data.extras["split"]
    assert val.split == 1 and len(val.actions) == (split == 1).sum()
    assert test.split == 2 and len(test.actions) == (split == 2).sum()
    np.testing.assert_array_equal(val.P_hat, test.P_hat)
    train = split == 0
    n_train = se.empirical_mdp(data.extras["state_id"][train], data.actions[train], data.extras["next_state_id"][train],
                               data.rewards[train], 716, 25)[2].sum()
    assert n_train == train.sum()
    out = val.evaluate(ConstantPolicy(with_q=False), step=0)
    np.testing.assert_allclose(out["agreement"], (data.actions[split == 1] == 0).mean())
    with pytest.raises(Exception, match="split 1"):
        se.SepsisEvaluator(data, mean, std, seeds=[0], device="cpu", split=0)

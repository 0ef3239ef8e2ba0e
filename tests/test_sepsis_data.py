"""icu-sepsis-v2: determinism, per-patient split, row structure, noise rule, registry."""
import numpy as np
import pytest

from geo_common.errors import UserError
from geo_data.sepsis import DEATH, N_LIVE, SURVIVAL, datasets, load_mdp, sample_icu_sepsis


@pytest.fixture(scope="module")
def small():
    return sample_icu_sepsis(n_patients=1500, seed=3)


def test_deterministic_for_a_seed_and_different_across_seeds(small):
    again = sample_icu_sepsis(n_patients=1500, seed=3)
    assert again.fingerprint == small.fingerprint
    assert all(np.array_equal(again.extras[k], small.extras[k]) for k in small.extras)
    assert sample_icu_sepsis(n_patients=1500, seed=4).fingerprint != small.fingerprint


def test_shapes_and_kinds(small):
    n = len(small)
    assert small.observations.shape == (n, 47) and small.actions.shape == (n,)
    assert small.action_kind == "discrete" and small.n_actions == 25
    assert small.action_encoding == "dose-levels-5x5" and small.env_id == "Sepsis/ICU-Sepsis-v2"
    assert small.metadata["mdp"] == "icu-sepsis"
    assert set(small.extras) == {"split", "state_id", "next_state_id", "patient", "step"}
    assert small.extras["state_id"].max() < N_LIVE


def test_split_is_by_patient_70_10_20(small):
    patient, split = small.extras["patient"], small.extras["split"]
    per_patient = np.zeros((1500, 3), bool)
    per_patient[patient, split] = True
    assert (per_patient.sum(1) == 1).all()  # every patient in exactly one split
    assert np.bincount(per_patient.argmax(1), minlength=3).tolist() == [1050, 150, 300]


def test_rows_form_stays(small):
    e = small.extras
    ends = small.episode_ends
    # Patient-major, steps 0..T-1; each stay ends exactly once, at death or survival (no 500-step cap hit).
    assert (np.diff(e["patient"]) >= 0).all()
    starts = np.r_[True, ends[:-1]]
    assert (e["step"][starts] == 0).all() and (np.diff(e["step"])[~ends[:-1]] == 1).all()
    assert ends.sum() == 1500 and np.array_equal(ends, small.terminals)
    assert np.isin(e["next_state_id"][ends], [DEATH, SURVIVAL]).all()
    assert (e["next_state_id"][~ends] < N_LIVE).all()
    # The chain: next state / next observation of a row is the state / observation of the next row.
    assert np.array_equal(e["next_state_id"][:-1][~ends[:-1]], e["state_id"][1:][~ends[:-1]])
    assert np.array_equal(small.next_observations[:-1][~ends[:-1]], small.observations[1:][~ends[:-1]])
    # Reward 1 exactly on the survival transition, else 0.
    assert np.array_equal(small.rewards, (e["next_state_id"] == SURVIVAL).astype(np.float32))


def test_pm1_reward_and_pure_centres():
    t = sample_icu_sepsis(n_patients=200, seed=0, state_noise=0.0, reward="pm1")
    nxt = t.extras["next_state_id"]
    assert np.array_equal(t.rewards, np.select([nxt == SURVIVAL, nxt == DEATH], [1.0, -1.0], 0.0).astype(np.float32))
    centres = load_mdp().centres.astype(np.float32)
    assert np.array_equal(t.observations, centres[t.extras["state_id"]])


def test_noise_stays_inside_each_state_cell(small):
    mdp = load_mdp()
    centres = mdp.centres[:N_LIVE]
    obs = small.observations.astype(np.float64)
    d2 = (obs**2).sum(1)[:, None] - 2 * obs @ centres.T + (centres**2).sum(1)[None]
    assert (d2.argmin(1) == small.extras["state_id"]).all()
    dist = np.linalg.norm(obs - centres[small.extras["state_id"]], axis=1)
    ratio = dist / mdp.noise_radius[small.extras["state_id"]]
    assert 0.4 < ratio.mean() < 0.6  # ‖noise‖ ≈ η·r_s with η = 0.5
    assert len(np.unique(small.observations, axis=0)) == len(small)  # no two records identical


def test_default_cohort_survival_matches_the_mdp():
    (info,) = datasets()
    assert info.name == "icu-sepsis-v2"
    t = info.load()
    assert t.metadata["n_patients"] == 17_083 and 140_000 < len(t) < 180_000
    # Exact survival under the clinicians' policy is 0.7818; binomial sd over 17,083 stays ≈ 0.0032.
    assert abs(t.metadata["survival_rate"] - 0.7818) < 0.013


def test_bad_arguments():
    with pytest.raises(UserError, match="reward"):
        sample_icu_sepsis(n_patients=100, reward="dollars")
    with pytest.raises(UserError, match="state_noise"):
        sample_icu_sepsis(n_patients=100, state_noise=-1)


@pytest.mark.parametrize("options", [{"n_patients": 50.5}, {"n_patients": "50"}, {"seed": 0.5}, {"seed": -1},
                                     {"max_steps": 0}, {"state_noise": float("nan")}])
def test_a_bad_sample_argument_is_one_error_naming_it(options):
    """numpy's TypeError / ValueError / IndexError from deep inside the simulation, before."""
    name = next(iter(options))
    with pytest.raises(UserError, match=f"icu-sepsis-v2: {name} must be"):
        sample_icu_sepsis(**options)


def test_load_dataset_and_train_say_what_they_take():
    from geo_data import load_dataset
    from trainer import train

    with pytest.raises(UserError, match=r"dataset 5: expected a name or a path \(str or Path\), got int"):
        load_dataset(5)
    with pytest.raises(UserError, match=r"train\(\) takes a TrainConfig, got dict"):
        train({"dataset": "icu-sepsis-v2"})

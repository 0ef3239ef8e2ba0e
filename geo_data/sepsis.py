"""`icu-sepsis-v2`: patients sampled from the ICU-Sepsis MDP under its clinicians' policy; the MDP itself.

ICU-Sepsis (Choudhary, Gupta & Thomas, RLJ 2024; the `icu-sepsis` package) is a tabular MDP estimated
from the MIMIC-III sepsis cohort with Komorowski et al.'s (2018) pipeline: 713 patient states (k-means
clusters of 47 clinical features), three terminal states (713 death, 714 survival, 715 the absorbing
s_inf that both lead to), 25 actions = 5 IV-fluid × 5 vasopressor dose levels, index 5·fluid + vaso.
Its `expert_policy` is the clinicians' empirical policy per state. Inadmissible actions follow the
package's default "mean" strategy: the transition row is used as it is.

The default cohort size is the MIMIC-III development cohort of Komorowski et al., "The Artificial
Intelligence Clinician learns optimal treatment strategies for sepsis in intensive care", Nature
Medicine 24 (2018): 17,083 ICU admissions. Under the clinicians' policy a stay lasts 9.2 steps on
average (4-hour steps in the source data), so the default dataset has about 158k transitions.
"""
from __future__ import annotations

import functools
import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geo_common.errors import UserError
from geo_common.fields import is_int, is_real
from geo_data.registry import DatasetInfo
from geo_data.transitions import DISCRETE, Transitions

NAME = "icu-sepsis-v2"
ENV_ID = "Sepsis/ICU-Sepsis-v2"
MIMIC_COHORT_SIZE = 17_083  # Komorowski et al. 2018, MIMIC-III development cohort (ICU admissions)
DEFAULT_STATE_NOISE = 0.5
MAX_STEPS = 500  # the package's gym TimeLimit; a stay still alive after it is truncated (not terminal)
SPLIT_FRACTIONS = (0.7, 0.1, 0.2)  # train / validation / test patients


def split_patients(n_patients: int, rng: np.random.Generator) -> np.ndarray:
    """0 / 1 / 2 (train / validation / test) per patient: a seeded permutation cut 70/10/20."""
    perm = rng.permutation(n_patients)
    cut = np.round(np.cumsum(SPLIT_FRACTIONS)[:2] * n_patients).astype(int)
    split = np.empty(n_patients, dtype=np.int64)
    split[perm] = np.searchsorted(cut, np.arange(n_patients), side="right")
    return split
N_LIVE, DEATH, SURVIVAL, S_INF = 713, 713, 714, 715
N_STATES, N_ACTIONS = 716, 25
REWARDS = {"survival": (1.0, 0.0), "pm1": (1.0, -1.0)}  # (survival, death) at the end of a stay


@dataclass(frozen=True, eq=False)
class SepsisMDP:
    """The ICU-Sepsis arrays; states 0..712 live, 713 death, 714 survival, 715 s_inf."""

    tx: np.ndarray  # [716, 25, 716] P(s' | s, a)
    d0: np.ndarray  # [716] initial-state distribution (zero on terminals)
    expert_policy: np.ndarray  # [716, 25] clinicians' π(a | s) (zero rows on terminals)
    centres: np.ndarray  # [716, 47] cluster centre of each state (zeros for terminals)
    sofa: np.ndarray  # [716] mean SOFA score per state
    admissible: tuple[tuple[int, ...], ...]  # per state, the actions seen in the data

    @property
    def noise_radius(self) -> np.ndarray:
        """[713] half the distance from each live centre to its nearest other live centre."""
        c = self.centres[:N_LIVE]
        sq = (c**2).sum(1)
        d2 = sq[:, None] + sq[None, :] - 2.0 * c @ c.T
        np.fill_diagonal(d2, np.inf)
        return 0.5 * np.sqrt(np.maximum(d2.min(1), 0.0))


def _assets() -> Path:
    # find_spec locates the package without running its __init__ (which imports the deprecated `gym`).
    spec = importlib.util.find_spec("icu_sepsis")
    if spec is None or not spec.submodule_search_locations:
        raise UserError(f"{NAME} needs the `icu-sepsis` package (pip install icu-sepsis)")
    return Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets"


@functools.lru_cache(maxsize=1)
def load_mdp() -> SepsisMDP:
    """The package's own arrays (`dynamics.npz`, `admissible_actions.txt`), read with numpy."""
    assets = _assets()
    with np.load(assets / "dynamics.npz") as data:
        arrays = {k: data[k] for k in ("tx_mat", "d_0", "expert_policy", "state_cluster_centers", "sofa_scores")}
    # admissible_actions.txt: a line of per-state counts, then one line of action indices per state.
    lines = (assets / "admissible_actions.txt").read_text().splitlines()
    admissible = tuple(tuple(int(a) for a in line.split()) for line in lines[1 : 1 + N_STATES])
    return SepsisMDP(
        tx=arrays["tx_mat"],
        d0=arrays["d_0"],
        expert_policy=arrays["expert_policy"],
        centres=arrays["state_cluster_centers"],
        sofa=arrays["sofa_scores"],
        admissible=admissible,
    )


def _categorical(rng: np.random.Generator, probs: np.ndarray) -> np.ndarray:
    """One draw per row of probs [n, k] by inverse CDF (rows need not sum exactly to 1)."""
    cdf = np.cumsum(probs, axis=1)
    u = rng.random(len(probs)) * cdf[:, -1]
    return np.minimum((cdf < u[:, None]).sum(1), probs.shape[1] - 1)


def simulate_clinicians(mdp: SepsisMDP, n_patients: int, rng: np.random.Generator, max_steps: int = MAX_STEPS):
    """Stays under the clinicians' policy, vectorised over patients still in the ICU.

    Returns per-transition arrays (patient, step, state, action, next_state), patient-major.
    """
    state = _categorical(rng, np.broadcast_to(mdp.d0, (n_patients, N_STATES)))
    patient = np.arange(n_patients)
    rows = []
    for step in range(max_steps):
        if len(patient) == 0:
            break
        action = _categorical(rng, mdp.expert_policy[state])
        nxt = _categorical(rng, mdp.tx[state, action])
        rows.append((patient, np.full(len(patient), step), state, action, nxt))
        alive = nxt < N_LIVE
        patient, state = patient[alive], nxt[alive]
    cols = [np.concatenate(c) for c in zip(*rows)]
    order = np.lexsort((cols[1], cols[0]))
    return tuple(c[order] for c in cols)


def sample_icu_sepsis(
    n_patients: int = MIMIC_COHORT_SIZE,
    seed: int = 0,
    state_noise: float = DEFAULT_STATE_NOISE,
    reward: str = "survival",
    max_steps: int = MAX_STEPS,
) -> Transitions:
    """Patients from d_0 treated by the clinicians' policy until death or survival (or `max_steps`).

    State vector = the state's 47-feature cluster centre + within-cluster noise, drawn once per visit
    (so row t's next observation is row t+1's observation):
        x = c_s + η · r_s · z / √47,   z ~ N(0, I_47),   r_s = ½ min_{s'≠s} ‖c_s − c_s'‖,
    η = `state_noise`. ‖z‖/√47 ≈ 1, so a record lies about η·r_s from its centre; for η ≤ ~0.7 its
    nearest centre is still its own state (inside its Voronoi cell). The terminal states' vectors are
    their (all-zero) centres, without noise. η = 0 gives pure centres.
    Reward: at the stay's last transition, survival/death = (1, 0) for "survival", (1, −1) for "pm1".
    Split by patient, seeded: 70/10/20 → extras["split"] = 0/1/2.
    """
    for name, value, low in (("n_patients", n_patients, 10), ("seed", seed, 0), ("max_steps", max_steps, 1)):
        if not is_int(value) or value < low:  # 50.5 patients, seed −1, 0 steps: numpy's errors from deep inside
            raise UserError(f"{NAME}: {name} must be a whole number >= {low}"
                            f"{' (one patient per split at least)' if name == 'n_patients' else ''}, got {value!r}")
    if not is_real(state_noise) or not state_noise >= 0:
        raise UserError(f"{NAME}: state_noise must be >= 0, got {state_noise!r}")
    if reward not in REWARDS:
        raise UserError(f"{NAME}: reward must be one of {', '.join(REWARDS)}, got {reward!r}")
    mdp = load_mdp()
    rng_sim, rng_noise, rng_split = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    patient, step, state, action, nxt = simulate_clinicians(mdp, n_patients, rng_sim, max_steps)

    # One noisy vector per visited state: the stay's states s_0..s_T, i.e. each row's state plus the
    # last row's next state. Terminal states get no noise (zero radius).
    last = np.r_[patient[1:] != patient[:-1], True]
    radius = np.r_[state_noise * mdp.noise_radius, np.zeros(N_STATES - N_LIVE)]
    dim = mdp.centres.shape[1]
    noise = rng_noise.standard_normal((len(state), dim)) * (radius[state] / np.sqrt(dim))[:, None]
    obs = mdp.centres[state] + noise
    end_noise = rng_noise.standard_normal((int(last.sum()), dim)) * (radius[nxt[last]] / np.sqrt(dim))[:, None]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = mdp.centres[nxt[last]] + end_noise

    r_survive, r_death = REWARDS[reward]
    rewards = np.where(nxt == SURVIVAL, r_survive, np.where(nxt == DEATH, r_death, 0.0))
    terminals = (nxt == SURVIVAL) | (nxt == DEATH)

    patient_split = split_patients(n_patients, rng_split)

    outcome = nxt[last]
    return Transitions(
        observations=obs,
        actions=action,
        rewards=rewards,
        next_observations=next_obs,
        terminals=terminals,
        episode_ends=last,
        name=NAME,
        env_id=ENV_ID,
        action_kind=DISCRETE,
        n_actions=N_ACTIONS,
        action_encoding="dose-levels-5x5",
        extras={
            "split": patient_split[patient],
            "state_id": state,
            "next_state_id": nxt,
            "patient": patient,
            "step": step,
        },
        metadata={
            "mdp": "icu-sepsis",
            "n_patients": n_patients,
            "seed": seed,
            "state_noise": state_noise,
            "reward": reward,
            "max_steps": max_steps,
            "split_fractions": list(SPLIT_FRACTIONS),
            "survival_rate": float((outcome == SURVIVAL).mean()),
            "truncated_stays": int((outcome < N_LIVE).sum()),
        },
        source=NAME,
    )


def datasets() -> list[DatasetInfo]:
    return [
        DatasetInfo(
            name=NAME,
            source="ICU-Sepsis",
            load=sample_icu_sepsis,
            env_id=ENV_ID,
            description=(
                f"{MIMIC_COHORT_SIZE} simulated ICU stays (the MIMIC-III cohort's size) treated by the clinicians' "
                "policy of the ICU-Sepsis MDP; 47 features + noise, 25 actions, reward 1 survival / 0 death"
            ),
        )
    ]

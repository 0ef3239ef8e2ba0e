"""Which env a MuJoCo policy is scored in: the dataset file's own env id (metadata/env_id), D4RL's `*-v2` files
on the old model they were collected on (Walker2d-v4: right foot friction 0.9), `--env` over both.
See docs/datasets.md, "Evaluation envs"."""
import json
import warnings

import gymnasium as gym
import h5py
import mujoco
import numpy as np
import pytest
import torch

from geo_data import d4rl
from geo_data.scores import D4RL_ENV, GYMNASIUM_ENV, evaluation_env
from trainer.setup import TrainConfig, make_evaluator, prepare
from trainer.loop import train

torch.set_num_threads(1)
WALKER_OBS, WALKER_ACT = 17, 6


def write_walker(path, metadata=None, n=40):
    """A tiny walker2d-shaped file in D4RL's layout (random numbers: only its name and metadata matter here)."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n + 1, WALKER_OBS)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[[n // 2 - 1, n - 1]] = True
    with h5py.File(path, "w") as f:
        f["observations"], f["next_observations"] = obs[:-1], obs[1:]
        f["actions"] = rng.uniform(-1, 1, (n, WALKER_ACT)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"], f["timeouts"] = np.zeros(n, bool), timeouts
        for key, value in (metadata or {}).items():
            f[f"metadata/{key}"] = value
    return path


def evaluator_for(path, env=None):
    setup = prepare(TrainConfig(dataset=str(path), algo="bc", env=env, eval_episodes=1, device="cpu", progress=False))
    t = setup.transitions
    ev = make_evaluator(setup, t.observations.mean(0), t.observations.std(0) + 1e-3)
    return setup, ev


def foot_friction(env) -> tuple[float, float]:
    """Sliding friction of the (right) foot_geom and foot_left_geom of a Walker2d env."""
    model = env.unwrapped.model
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("foot_geom", "foot_left_geom")]
    assert min(ids) >= 0
    return tuple(float(model.geom_friction[i, 0]) for i in ids)


def make(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # "Walker2d-v4 is out of date": chosen on purpose
        return gym.make(env_id)


def test_the_file_s_own_env_id_is_the_evaluation_env(tmp_path):
    # As geo-data generate writes it: a local regeneration, collected on v5, records metadata/env_id.
    path = write_walker(tmp_path / "walker2d-medium-replay-gen.hdf5",
                        metadata={"env_id": "Walker2d-v5", "generated_locally": True})
    setup, ev = evaluator_for(path)
    try:
        assert setup.transitions.env_id == "Walker2d-v5"
        assert ev.env_id == "Walker2d-v5" and ev.reference()["env"] == "Walker2d-v5"
        assert foot_friction(ev.envs.envs[0]) == (1.9, 1.9)
    finally:
        ev.close()


def test_metadata_wins_even_under_a_d4rl_name(tmp_path):
    path = write_walker(tmp_path / "walker2d_medium_replay-v2.hdf5", metadata={"env_id": "Walker2d-v5"})
    assert d4rl.load_hdf5(path).env_id == "Walker2d-v5"


def test_d4rl_files_are_scored_on_the_model_they_were_collected_on(tmp_path):
    path = write_walker(tmp_path / "walker2d_medium_replay-v2.hdf5", metadata={"algorithm": "SAC", "iteration": 3})
    setup, ev = evaluator_for(path)
    try:
        assert setup.transitions.name == "walker2d-medium-replay-v2" and setup.transitions.env_id == "Walker2d-v4"
        assert ev.env_id == "Walker2d-v4" and ev.reference()["env"] == "Walker2d-v4"
        assert ev.family == "walker2d" and ev.reference()["expert"] == 4592.3  # D4RL's normalisation unchanged
        assert foot_friction(ev.envs.envs[0]) == (0.9, 1.9)  # the old model: right foot 0.9, left 1.9
    finally:
        ev.close()


def test_the_name_rule_for_every_family():
    for family in ("hopper", "walker2d", "halfcheetah"):
        assert evaluation_env(f"{family}-medium-replay-v2") == D4RL_ENV[family]
        assert evaluation_env(f"{family}_medium_replay-v2") == D4RL_ENV[family]  # D4RL's file stem
        assert evaluation_env(f"{family}-medium-replay-gen") == GYMNASIUM_ENV[family]
        assert evaluation_env(f"{family}-medium-replay-v2", recorded="X-v9") == "X-v9"
    assert D4RL_ENV == {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}
    assert evaluation_env("toy") is None and evaluation_env(None) is None
    assert d4rl.datasets()[0].env_id == D4RL_ENV[d4rl.datasets()[0].name.split("-")[0]]


def test_walker_v4_has_the_asymmetric_feet_and_v5_the_symmetric_ones():
    old, new = make("Walker2d-v4"), make("Walker2d-v5")
    try:
        assert foot_friction(old) == (0.9, 1.9) and foot_friction(new) == (1.9, 1.9)
        # The feet are the only difference between the two models.
        m4, m5 = old.unwrapped.model, new.unwrapped.model
        differ = np.flatnonzero((m4.geom_friction != m5.geom_friction).any(axis=1))
        assert [mujoco.mj_id2name(m4, mujoco.mjtObj.mjOBJ_GEOM, i) for i in differ] == ["foot_geom"]
    finally:
        old.close(), new.close()


@pytest.mark.parametrize("family", ["Hopper", "HalfCheetah"])
def test_hopper_and_halfcheetah_v4_and_v5_share_the_model(family):
    old, new = make(f"{family}-v4"), make(f"{family}-v5")
    try:
        m4, m5 = old.unwrapped.model, new.unwrapped.model
        for attr in ("geom_friction", "geom_size", "body_mass", "dof_damping", "actuator_gear", "jnt_range"):
            np.testing.assert_array_equal(getattr(m4, attr), getattr(m5, attr), err_msg=attr)
        assert old.unwrapped.frame_skip == new.unwrapped.frame_skip and m4.opt.timestep == m5.opt.timestep
    finally:
        old.close(), new.close()


def test_env_overrides_the_dataset(tmp_path):
    path = write_walker(tmp_path / "walker2d_medium_replay-v2.hdf5")
    _, ev = evaluator_for(path, env="Walker2d-v5")
    try:
        assert ev.env_id == "Walker2d-v5" and foot_friction(ev.envs.envs[0]) == (1.9, 1.9)
    finally:
        ev.close()
    gen = write_walker(tmp_path / "walker2d-medium-replay-gen.hdf5", metadata={"env_id": "Walker2d-v5"})
    _, ev = evaluator_for(gen, env="Walker2d-v4")
    try:
        assert ev.env_id == "Walker2d-v4" and foot_friction(ev.envs.envs[0]) == (0.9, 1.9)
    finally:
        ev.close()
    assert evaluator_for(path, env="none")[1] is None


def test_the_summary_names_the_env_used(tmp_path):
    path = write_walker(tmp_path / "walker2d_medium_replay-v2.hdf5")
    run = train(TrainConfig(dataset=str(path), algo="bc", steps=2, eval_every=2, eval_episodes=1, eval_max_steps=5,
                            batch_size=8, out=str(tmp_path / "run"), device="cpu", progress=False))
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    assert summary["reference"]["env"] == "Walker2d-v4" and config["dataset"]["env_id"] == "Walker2d-v4"


@pytest.mark.parametrize("env", ["Hopper-v5", "CartPole-v1"])
def test_an_env_of_other_spaces_is_refused_before_a_step_trains(tmp_path, env):
    """A walker2d dataset scored in Hopper (11 observations, 3 actions) or CartPole (discrete actions) failed at the
    first evaluation, a broadcast error thousands of steps in, and left a run that could neither resume nor be reused."""
    from click.testing import CliRunner

    from trainer.cli import main as geo_train

    path = write_walker(tmp_path / "walker2d-medium-replay-gen.hdf5", metadata={"env_id": "Walker2d-v5"})
    result = CliRunner().invoke(geo_train, ["--dataset", str(path), "--algo", "bc", "--env", env, "--steps", "4",
                                            "--out", str(tmp_path / "run"), "--no-progress"])
    assert result.exit_code == 2 and result.output.startswith(f"error: --env {env}: its observations are "), result.output
    assert "the dataset's [17] and [6]: not the env its data came from" in result.output
    assert not (tmp_path / "run").exists()

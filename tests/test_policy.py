"""load_policy and geo-export: a trained run's policy acts outside the trainer as the run's evaluation did."""
from __future__ import annotations

import csv
import json
import warnings
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_data.registry import load_dataset
from test_geo_train import collected_hopper
from trainer.cli import export_main
from trainer.cli import main as geo_train
from trainer.policy import load_policy
from trainer.replay import DeviceReplay
from trainer.loop import TrainConfig, train

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
EPISODES, MAX_STEPS, SEEDS = 2, 120, (0, 1)


@pytest.fixture(scope="module")
def hopper_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy")
    data, tiny = collected_hopper(root, 2000)
    run = train(TrainConfig(
        device="cpu", dataset=str(data), algo="iql", env="Hopper-v5", steps=150, seeds=SEEDS, eval_every=150, eval_episodes=EPISODES,
        eval_max_steps=MAX_STEPS, log_every=50, config=str(tiny), out=str(root / "run"), progress=False,
    ))  # fmt: skip
    return data, run


def final_returns(run) -> dict[int, float]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "eval" and r["metric"] == "return"]
    last = max(int(r["step"]) for r in rows)
    return {int(r["seed"]): float(r["value"]) for r in rows if int(r["step"]) == last}


def rollout(act, seed: int) -> float:
    """The evaluator's protocol (trainer/evaluation.py): env e of seed s reset with 1000·s + e, mean return."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("Hopper-v5", max_episode_steps=MAX_STEPS) for _ in range(EPISODES)])
    obs, _ = envs.reset(seed=[1000 * seed + e for e in range(EPISODES)])
    returns, active = np.zeros(EPISODES), np.ones(EPISODES, dtype=bool)
    while active.any():
        obs, reward, terminated, truncated, _ = envs.step(act(obs))
        returns += np.where(active, reward, 0.0)
        active &= ~(terminated | truncated)
    envs.close()
    return float(returns.mean())


def test_config_json_saves_the_state_normalisation(hopper_run):
    data, run = hopper_run
    saved = json.loads((run / "config.json").read_text())["state_normalisation"]
    replay = DeviceReplay(load_dataset(str(data)), "cpu")
    np.testing.assert_array_equal(np.float32(saved["mean"]), replay.obs_mean)  # exactly: float32 → JSON → float32
    np.testing.assert_array_equal(np.float32(saved["std"]), replay.obs_std)
    assert saved["std_eps"] == 1e-3 and saved["fitted_on"] == "all rows"


def test_load_policy_and_the_torchscript_export_reproduce_the_runs_evaluation(hopper_run, tmp_path):
    _, run = hopper_run
    expected = final_returns(run)
    assert set(expected) == set(SEEDS)
    for seed in SEEDS:
        policy = load_policy(run, seed)
        assert policy.step == 150 and policy.member == SEEDS.index(seed)
        assert rollout(policy, seed) == expected[seed]  # the same actions, to the bit
        out = tmp_path / f"seed{seed}.pt"
        result = CliRunner().invoke(export_main, [str(run), "--seed", str(seed), "--format", "torchscript", "--out", str(out)])
        assert result.exit_code == 0, result.output
        scripted = torch.jit.load(str(out))
        # The export holds one seed's actor, so its matmuls have 1 batch member where the policy's have one per
        # seed; BLAS may block the two differently (seen on an AMD EPYC, Zen 1, AVX2: 1-ulp differences, where
        # Intel's CPUs agree to the bit). So the export matches to float32 rounding, not to the bit.
        assert rollout(lambda obs: scripted(torch.from_numpy(obs)).numpy(), seed) == pytest.approx(expected[seed], rel=1e-4)
        rng = np.random.default_rng(seed)
        for m in (1, 7):  # any batch size, float32 and float64 observations
            obs = rng.normal(size=(m, policy.obs_dim))
            for x in (obs, obs.astype(np.float32)):
                np.testing.assert_allclose(scripted(torch.from_numpy(x)).numpy(), policy(x), rtol=0, atol=1e-6)
        single = policy(obs[0])
        assert single.shape == (3,) and single.dtype == np.float32
        np.testing.assert_array_equal(single, policy(obs[:1])[0])
    # A run from before config.json held the normalisation: refitted on its dataset, the same policy.
    config = json.loads((run / "config.json").read_text())
    old = tmp_path / "old-run"
    (old / "checkpoints").mkdir(parents=True)
    (old / "checkpoints" / "latest.pt").write_bytes((run / "checkpoints" / "latest.pt").read_bytes())
    del config["state_normalisation"]
    (old / "config.json").write_text(json.dumps(config))
    obs = np.random.default_rng(5).normal(size=(4, 11))
    np.testing.assert_array_equal(load_policy(old, 1)(obs), load_policy(run, 1)(obs))


def test_exporting_a_finished_run_warns_of_nothing(hopper_run, tmp_path):
    """A finished run's export is silent: torch's tracer is not asked to turn a traced shape into a bool."""
    _, run = hopper_run
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_policy(run, SEEDS[0]).export(tmp_path / "p.pt")


def test_the_export_runs_without_this_package(hopper_run, tmp_path):
    _, run = hopper_run
    out = tmp_path / "policy.pt"
    load_policy(run, 0).export(out)
    blocked = "import sys\nfor m in ('trainer', 'geo_data', 'penalty_builder'): sys.modules[m] = None\n"
    code = blocked + f"import torch\nprint(tuple(torch.jit.load({str(out)!r})(torch.zeros(5, 11)).shape))\n"
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "(5, 3)"


def test_bad_seeds_and_runs_are_one_error_line(hopper_run, tmp_path):
    _, run = hopper_run
    with pytest.raises(UserError, match="no seed 7"):
        load_policy(run, 7)
    with pytest.raises(UserError, match=r"pick one \(--seed N; from Python, seed=N\)"):
        load_policy(run)
    for args in ([str(run), "--seed", "7", "--out", str(tmp_path / "p.pt")], [str(tmp_path), "--out", str(tmp_path / "p.pt")]):
        result = CliRunner().invoke(export_main, args)
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert not (tmp_path / "p.pt").exists()


def test_a_seed_device_observation_or_file_name_that_means_something_else_is_refused(hopper_run, tmp_path):
    _, run = hopper_run
    for seed in (0.5, 1.9, True):  # int() of each is a seed the run has: another seed than asked, silently
        with pytest.raises(UserError, match=f"seed={seed!r}: expected a whole number"):
            load_policy(run, seed)
    assert load_policy(run, np.int64(1)).seed == 1
    for device, words in (("meta", "expected auto, cpu or cuda"), ("tpu", "expected auto, cpu or cuda"),
                          ("cpu:1", "cpu takes no index")):
        with pytest.raises(UserError, match=words):
            load_policy(run, 0, device=device)
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="CUDA is not available"):
            load_policy(run, 0, device="cuda")
    policy = load_policy(run, 0)
    obs = policy.obs_mean.astype(np.float32)
    for bad, words in ((np.array([1.0, None] + [0.0] * (len(obs) - 2), dtype=object), "must be numbers"),
                       (np.array(["1"] * len(obs)), "must be numbers"), (np.where(np.arange(len(obs)) == 2, np.nan, obs), "NaN or inf \\(row 0\\)"),
                       (np.stack([obs, np.full_like(obs, np.inf)]), "NaN or inf \\(row 1\\)"),
                       # finite in float64, inf in the float32 the networks take: NaN actions (or action 0), silently
                       (np.stack([obs, np.where(np.arange(len(obs)) == 0, np.float64(1e39), obs.astype(np.float64))]), "beyond float32's range once normalised \\(row 1\\)")):
        with pytest.raises(UserError, match=words):
            policy(bad)
    assert policy(obs.astype(np.float64)).shape == (policy.action_dim,) and policy(obs.astype(np.int32)).shape == (policy.action_dim,)
    for name, fmt in (("p.onnx", "torchscript"), ("p.pt", "onnx")):  # the name says one format, the bytes another
        with pytest.raises(UserError, match=f"a .{name.split('.')[1]} name for a {fmt} file"):
            policy.export(tmp_path / name, fmt)
    assert not list(tmp_path.iterdir())
    assert policy.export(tmp_path / "p.ts").is_file()  # a name that says no format is any
    stray = os.path.join(run, "checkpoints", "step_999999.pt")  # the Python export as geo-export: never inside a run
    with pytest.raises(UserError, match="is inside the run directory"):
        policy.export(stray)
    assert not os.path.exists(stray)


def test_a_checkpoint_holding_a_nan_weight_is_neither_loaded_nor_exported(hopper_run, tmp_path):
    import shutil

    _, run = hopper_run
    edited = shutil.copytree(run, tmp_path / "run")
    latest = edited / "checkpoints" / "latest.pt"
    state = torch.load(latest, weights_only=True)
    next(iter(state["algo"]["actor"].values())).view(-1)[0] = float("nan")
    torch.save(state, latest)
    with pytest.raises(UserError, match=r"the step 150 checkpoint holds non-finite values \(actor\."):
        load_policy(edited, 0)
    out = tmp_path / "policy.pt"
    result = CliRunner().invoke(export_main, [str(edited), "--seed", "0", "--out", str(out)])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "non-finite" in lines[0], result.output
    assert not out.exists()
    # nor resumed (issue 20, found by the sweep): it would train on NaN and rewrite metrics.csv and summary.json; as
    # one stopped before its summary (a finished run's resume changes nothing, issue 44)
    summary = json.loads((edited / "summary.json").read_text())
    (edited / "summary.json").write_text(json.dumps({**summary, "finished": False}))
    before = {p: p.read_bytes() for p in edited.rglob("*") if p.is_file()}
    result = CliRunner().invoke(geo_train, ["--resume", str(edited), "--no-progress"])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "non-finite" in lines[0], result.output
    assert {p: p.read_bytes() for p in edited.rglob("*") if p.is_file()} == before


# -- issue 21.3: SB3's predict and spaces; 21.4: the export holds the seed's actor only, TorchScript and ONNX ----------


def test_sb3_evaluate_policy_runs_a_loaded_continuous_policy_as_the_runs_evaluation(hopper_run):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    _, run = hopper_run
    expected = final_returns(run)
    for seed in SEEDS:
        policy = load_policy(run, seed)
        envs = DummyVecEnv([lambda: gym.make("Hopper-v5", max_episode_steps=MAX_STEPS) for _ in range(EPISODES)])
        envs.seed(1000 * seed)  # env e: 1000·seed + e, the evaluator's seeds
        assert policy.action_space == envs.action_space and policy.observation_space.shape == envs.observation_space.shape
        with pytest.warns(UserWarning, match="Monitor"):  # SB3: episode returns are read without a Monitor wrapper
            returns, _ = evaluate_policy(policy, envs, n_eval_episodes=EPISODES, return_episode_rewards=True)
        assert np.mean(returns) == pytest.approx(expected[seed], rel=1e-5)  # SB3 sums float32 rewards
    obs = np.random.default_rng(0).normal(size=(4, 11))
    actions, state = policy.predict(obs)  # a vectorised batch
    assert state is None and actions.shape == (4, 3)
    np.testing.assert_array_equal(actions, policy(obs))
    np.testing.assert_array_equal(policy.predict(obs[0], episode_start=np.ones(1, bool))[0], policy(obs[0]))
    with pytest.raises(UserError, match="deterministic"):
        policy.predict(obs, deterministic=False)


def test_the_torchscript_export_takes_one_observation_and_says_which_shape_it_takes(hopper_run, tmp_path):
    """Used without this package, the file answers as load_policy does: one observation [ds] gives one action [da];
    an observation of the wrong width or rank is an error naming the shape it takes, not a matmul's."""
    _, run = hopper_run
    policy = load_policy(run, 0)
    scripted = torch.jit.load(str(policy.export(tmp_path / "p.pt")))
    obs = np.random.default_rng(3).normal(size=(4, 11))
    one = scripted(torch.from_numpy(obs[1]))
    assert tuple(one.shape) == (3,)
    np.testing.assert_allclose(one.numpy(), policy(obs[1]), rtol=0, atol=1e-6)
    for bad in (torch.zeros(4, 12), torch.zeros(10), torch.zeros(2, 4, 11), torch.zeros(())):
        with pytest.raises(Exception, match=r"observations must be \[M, 11\] or \[11\], got \[" + ", ".join(map(str, bad.shape))):
            scripted(bad)


def test_the_export_holds_the_seeds_actor_and_the_normalisation_only(hopper_run, tmp_path):
    _, run = hopper_run
    policy = load_policy(run, 1)
    actor_per_seed = sum(p.numel() for p in policy.algo.actor.parameters()) // len(SEEDS)
    every_network = sum(p.numel() for m in vars(policy.algo).values() if isinstance(m, torch.nn.Module) for p in m.parameters())
    scripted = torch.jit.load(str(policy.export(tmp_path / "p.pt")))
    assert sum(p.numel() for p in scripted.parameters()) == actor_per_seed < every_network / (2 * len(SEEDS))
    assert {k.split(".")[0] for k in scripted.state_dict()} == {"actor", "obs_mean", "obs_std"}
    np.testing.assert_array_equal(scripted.state_dict()["actor.actor.net.0.weight"][0],
                                  policy.algo.actor.net[0].weight[policy.member].detach())
    assert torch.equal(policy.algo.actor.net[0].weight[0], load_policy(run, 0).algo.actor.net[0].weight[0])  # run unchanged


def test_the_onnx_export_gives_load_policys_actions(hopper_run, tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="the onnx extra: pip install onnx onnxruntime")
    pytest.importorskip("onnx", reason="the onnx extra: pip install onnx onnxruntime")
    _, run = hopper_run
    out = tmp_path / "policy.onnx"
    result = CliRunner().invoke(export_main, [str(run), "--seed", "1", "--format", "onnx", "--out", str(out)])
    assert result.exit_code == 0, result.output
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["observations"]
    policy = load_policy(run, 1)
    for m in (1, 7):
        obs = np.random.default_rng(m).normal(size=(m, 11)).astype(np.float32)
        (actions,) = session.run(None, {"observations": obs})
        np.testing.assert_allclose(actions, policy(obs), atol=1e-5)


def test_onnx_without_the_package_is_one_error_line(hopper_run, tmp_path, monkeypatch):
    _, run = hopper_run
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx → ImportError
    out = tmp_path / "p.onnx"
    result = CliRunner().invoke(export_main, [str(run), "--seed", "0", "--format", "onnx", "--out", str(out)])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and "pip install '.[onnx]'" in lines[0], result.output
    assert not out.exists()


class SepsisFeatures(gym.Env):
    """The ICU-Sepsis MDP with each state's 47 cluster-centre features as the observation (icu-sepsis-v2's rows
    without their noise); reward 1 on survival."""

    def __init__(self):
        from geo_data.sepsis import load_mdp

        self.mdp = load_mdp()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.mdp.centres.shape[1],), np.float64)
        self.action_space = gym.spaces.Discrete(self.mdp.tx.shape[1])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = int(self.np_random.choice(len(self.mdp.d0), p=self.mdp.d0 / self.mdp.d0.sum()))
        return self.mdp.centres[self.state], {}

    def step(self, action):
        p = self.mdp.tx[self.state, int(action)]
        self.state = int(self.np_random.choice(len(p), p=p / p.sum()))
        survived, died = self.state == 714, self.state == 713
        return self.mdp.centres[self.state], float(survived), survived or died, False, {}


def test_sb3_evaluate_policy_runs_a_discrete_sepsis_policy(tmp_path):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    from geo_data.sepsis import sample_icu_sepsis

    run = train(TrainConfig(dataset=sample_icu_sepsis(n_patients=200, seed=0), algo="iql", env="none", steps=20,
                            seeds=(0, 1), out=str(tmp_path / "run"), progress=False))  # fmt: skip
    policy = load_policy(run, 1)
    assert policy.action_space == gym.spaces.Discrete(25) and policy.observation_space.shape == (47,)
    envs = DummyVecEnv([lambda: gym.wrappers.TimeLimit(SepsisFeatures(), 20) for _ in range(2)])
    envs.seed(7)
    with pytest.warns(UserWarning, match="Monitor"):
        returns, lengths = evaluate_policy(policy, envs, n_eval_episodes=4, return_episode_rewards=True)
    # The same episodes by hand: policy(obs) on each env's observation, env i seeded 7 + i, reset when done.
    manual = []
    for i, count in enumerate((2, 2)):
        env = gym.wrappers.TimeLimit(SepsisFeatures(), 20)
        obs, _ = env.reset(seed=7 + i)
        for _ in range(count):
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs))
                total, done = total + reward, terminated or truncated
            manual.append(total)
            obs, _ = env.reset()
    assert sorted(returns) == sorted(manual) and len(lengths) == 4
    batch = np.stack([SepsisFeatures().mdp.centres[s] for s in (0, 5, 9)])
    actions, _ = policy.predict(batch)
    assert actions.dtype == np.int64 and actions.shape == (3,) and all(policy.action_space.contains(a) for a in actions)
    onnxruntime = pytest.importorskip("onnxruntime", reason="the onnx extra")
    pytest.importorskip("onnx", reason="the onnx extra")
    session = onnxruntime.InferenceSession(str(policy.export(tmp_path / "p.onnx", format="onnx")))
    np.testing.assert_array_equal(session.run(None, {"observations": batch.astype(np.float32)})[0], actions)


# -- issue 44, cause 3: a policy of an unfinished or failed run is never taken silently --------------------------------


def test_a_policy_of_an_unfinished_or_failed_run_says_so_and_names_its_step(tmp_path, monkeypatch):
    from test_geo_build_cli import d4rl_file
    from trainer.policy import UnfinishedRunWarning

    data = d4rl_file(tmp_path / "toy.hdf5")
    (tmp_path / "tiny.toml").write_text("[common]\nbatch_size = 16\n[iql]\nhidden = [8, 8]\n")
    common = dict(dataset=str(data), algo="iql", steps=10, env="none", config=str(tmp_path / "tiny.toml"), checkpoint_every=2,
                  log_every=1, progress=False)
    finished = train(TrainConfig(out=str(tmp_path / "finished"), **common))
    original = DeviceReplay.sample

    def nan_from_step_5(self, *args, calls=[0], **kwargs):  # noqa: B006  the calls so far
        calls[0] += 1
        batch = original(self, *args, **kwargs)
        if calls[0] >= 5:
            batch.rewards = torch.full_like(batch.rewards, float("nan"))
        return batch

    monkeypatch.setattr(DeviceReplay, "sample", nan_from_step_5)
    with pytest.raises(UserError, match="non-finite loss"):
        train(TrainConfig(out=str(tmp_path / "failed"), **common))
    monkeypatch.undo()
    failed = tmp_path / "failed"
    unfinished = tmp_path / "unfinished"
    import shutil

    shutil.copytree(finished, unfinished)
    (unfinished / "checkpoints" / "latest.pt").write_bytes((unfinished / "checkpoints" / "step_6.pt").read_bytes())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfinishedRunWarning)
        assert load_policy(finished).step == 10  # a finished run's: nothing to say
    with pytest.warns(UnfinishedRunWarning, match=rf"{failed} failed: non-finite loss \w+ at step 5, and stopped unfinished "
                                                   r"\(10 steps planned\); the policy is its last finite checkpoint's, step 4$"):
        assert load_policy(failed).step == 4
    with pytest.warns(UnfinishedRunWarning, match=rf"{unfinished} is unfinished \(interrupted, or still training\): step 6 of 10"):
        assert load_policy(unfinished).step == 6
    for run, says in ((failed, "failed: non-finite loss"), (unfinished, "is unfinished")):
        result = CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / f"{run.name}.pt")])
        assert result.exit_code == 0 and result.stdout.startswith("torchscript: "), result.output
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("warning: ") and says in lines[0], result.stderr


# -- issue 44: each algorithm says what it holds per seed; a one-seed view cuts exactly that -------------------------------


def _built(algo: str, kind: str, seeds=(0, 1, 2)):
    from trainer.algos import Dims, algorithm_class, build_algorithm

    cls = algorithm_class(kind, algo)
    return build_algorithm(algo, cls.Config(), Dims(kind, 5, 2 if kind == "continuous" else 4), list(seeds), "cpu", "fp32", 10)


@pytest.mark.parametrize("algo", ["iql", "bc", "cql"])
@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_each_algorithm_declares_every_per_seed_attribute_it_has(algo, kind):
    """What an algorithm holds per seed besides its networks is its PER_SEED, none left out (3 seeds: no other size is 3)."""
    built = _built(algo, kind)
    per_seed = {name for name, value in vars(built).items() if not isinstance(value, torch.nn.Module)
                and ((isinstance(value, torch.Tensor) and value.ndim and value.shape[0] == 3) or (isinstance(value, list) and len(value) == 3))}
    assert per_seed == set(type(built).PER_SEED)


def test_a_one_seed_view_cuts_what_the_algorithm_declares_and_nothing_else():
    from trainer.policy import seed_actor

    built = _built("cql", "continuous", seeds=(0, 1))
    built.action_scale = torch.tensor([0.5, 2.0])  # two values, as two seeds, yet not per seed: left whole
    one, actor = seed_actor(built, 2, 1, 5)
    assert torch.equal(one.action_scale, built.action_scale) and set(actor) == {"actor"}
    assert one.log_alpha.shape == (1,) and one.log_std_offset.shape == (1, 1, 1) and one.noise == built.noise[1:]
    assert torch.equal(one.log_std_multiplier, built.log_std_multiplier.detach()[1:])
    assert one.actor.net[0].weight.shape[0] == 1 and built.actor.net[0].weight.shape[0] == 2  # the run's own untouched

"""geo_reproduce's plan, run keys and skip / resume logic, without training anything."""
import dataclasses
import json
import re
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from geo_common.errors import UserError
from geo_data.table import write_table
from geo_data.transitions import Transitions
from geo_reproduce import cli, estimates, identity, plan as plans, results, stages
from trainer.run import RunDir, run_state

QUICK = plans.PROFILES["quick"]


@pytest.fixture(autouse=True)
def empty_store(tmp_path, monkeypatch):
    """A dataset store of our own: what the real one holds must not change a plan under test."""
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))


def tiny_transitions(seed=0, n=50):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    return Transitions(observations=obs, actions=rng.uniform(-1, 1, (n, 2)), rewards=rng.normal(size=n),
                       next_observations=obs + 0.1, terminals=np.zeros(n, bool), episode_ends=np.arange(n) % 10 == 9,
                       name="hopper-medium-replay-v2")


def write_tiny_table(path: Path, transitions: Transitions, penalty_scale=1.0, **params) -> Path:
    n = len(transitions)
    p = np.linspace(0, penalty_scale, n, dtype=np.float32)
    zeros = np.zeros(n, np.float32)
    meta = {"dataset": transitions.name, "dataset_fingerprint": transitions.fingerprint,
            "params": {"k": 10, "alpha": 0.3, "lambda_base": 0.1, **params}, "stats": {"n": n, "tau": 0.0, "sigma_mad": 1.0},
            "embedding": {"state_mean": transitions.observations.mean(0).tolist(),
                          "state_std": transitions.observations.std(0).tolist()}, "versions": {}}
    return write_table(path, {"knn_distance": p, "uncertainty": p, "density": zeros + 1, "lambda_adapt": zeros + 0.1,
                              "penalty": p}, meta)


@pytest.fixture
def d4rl_plan(tmp_path, monkeypatch):
    """A hopper-only plan whose D4RL file 'is present', a tiny stand-in dataset and its table."""
    import penalty_builder.build  # noqa: F401  imported before the patch, so they keep the real load_dataset
    import trainer.setup  # noqa: F401  (a first import under it would bind the stand-in for later test files)

    data = {"hopper-medium-replay-v2": tiny_transitions()}
    monkeypatch.setattr("geo_data.registry.load_dataset", lambda name: data[name])
    plan = plans.make_plan(QUICK, tmp_path / "artifacts", ("hopper",), ("iql", "geo-iql"),
                        locate=lambda name: Path("/d4rl") / name if name.endswith("-v2") else None)
    plan = dataclasses.replace(plan, published=tmp_path / "results")  # never the checkout's docs/results
    write_tiny_table(plan.train[0].table, data["hopper-medium-replay-v2"])
    return plan, data


def never_train(config):
    raise AssertionError(f"trained although nothing was to be done: {config}")


def test_plan_without_d4rl_uses_stamped_capped_regenerations(tmp_path):
    plan = plans.make_plan(QUICK, tmp_path, locate=lambda name: None)
    assert [d.kind for d in plan.data] == ["capped-regeneration"] * 3 + ["sepsis"]
    hopper = plan.data[0]
    assert hopper.dataset.endswith(f"capped-{QUICK.generation_cap}/hopper-medium-replay-gen.hdf5")
    assert hopper.table_path(tmp_path).name == f"hopper-medium-replay-gen-cap{QUICK.generation_cap}-k10-a0.3.parquet"
    # never geo-build's default --out, where a user's own build (IVF, another λ_base) of the same data would lie
    from penalty_builder.build import default_table_path

    sepsis = plan.data[-1]
    assert sepsis.table_path(Path("artifacts")) == Path("artifacts/reproduce-tables/icu-sepsis-v2-k10-a0.3.parquet")
    assert sepsis.table_path(Path("artifacts")) != default_table_path(sepsis.name, 10, 0.3)
    assert f"capped local regeneration ({QUICK.generation_cap:,} env steps)" in hopper.describe()
    assert "not D4RL" in hopper.describe()
    assert len(plan.train) == 4 * 4  # BC, CQL, IQL, Geo-IQL × 3 MuJoCo tasks + sepsis
    assert {tuple(j.budget["seeds"]) for j in plan.train} == {(0, 1, 2, 3, 4)}
    assert all(j.budget["profile"] == "quick" for j in plan.train)


def test_plan_prefers_d4rl_then_full_regeneration(tmp_path):
    present = {"hopper-medium-replay-v2", "walker2d-medium-replay-gen"}
    plan = plans.make_plan(plans.PROFILES["paper"], tmp_path, (*plans.MUJOCO,), locate=lambda n: Path(n) if n in present else None)
    kinds = {d.task: (d.kind, d.dataset) for d in plan.data}
    assert kinds["hopper-medium-replay"] == ("d4rl", "hopper-medium-replay-v2")
    assert kinds["walker2d-medium-replay"] == ("full-regeneration", "walker2d-medium-replay-gen")
    assert kinds["halfcheetah-medium-replay"] == ("generate-full", "halfcheetah-medium-replay-d4rlsize-gen")  # paper: no cap
    assert plan.train[0].budget["steps"] == 1_000_000 and plan.train[0].budget["eval_episodes"] == 10
    sized = {"walker2d-medium-replay-gen", "walker2d-medium-replay-d4rlsize-gen"}  # D4RL's size before the medium stop
    plan = plans.make_plan(plans.PROFILES["paper"], tmp_path, ("walker2d",), locate=lambda n: Path(n) if n in sized else None)
    assert (plan.data[0].kind, plan.data[0].dataset) == ("full-regeneration", "walker2d-medium-replay-d4rlsize-gen")


def test_the_bf16_checks_runs_are_bf16_tensors_on_every_machine_and_train_as_planned(tmp_path, monkeypatch):
    """bf16-check-bf16's runs are the bf16-tensors path wherever they are planned (so bf16-check's report finds them
    on any machine, and never takes an fp32 run for one), and the precision each passes to geo-train is a request it
    accepts."""
    import torch

    from trainer import nets
    from trainer.setup import resolve_precision

    def keys(name):
        plan = plans.make_plan(plans.PROFILES[name], tmp_path, families=("hopper",), algos=("iql",), device="cpu")
        return [identity.job_key(identity.job_identity(j, "fp-0", "sha-0")) for j in plan.train], plan.train

    monkeypatch.setattr(nets, "bf16_support", lambda: "none")
    for units in (True, False):  # an AVX512-BF16 CPU, then one with no bf16 units at all
        monkeypatch.setattr(nets, "bf16_tensor_units", lambda units=units: units)
        bf16_keys, (job,) = keys("bf16-check-bf16")
        assert job.budget["precision"] == "bf16-tensors" and "--precision bf16-tensors" in job.command(tmp_path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # emulated without the units: slower, said by geo-train
            assert resolve_precision(job.train_config(out=tmp_path).precision, torch.device("cpu")) == "bf16-tensors"
        assert bf16_keys == keys("bf16-check-bf16")[0] != keys("bf16-check")[0]
        warned = plans.PROFILES["bf16-check-bf16"].resolved_precision("cpu")[1]  # the dry run says it: emulated, slow
        assert (warned is None) == units and (units or "slower than fp32" in warned)
        if units:
            first = bf16_keys
    assert bf16_keys == first  # the same runs, found by the same hashes, on both machines


def test_dry_run_prints_plan_and_estimate_and_runs_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(plans, "located", lambda name: None)
    monkeypatch.setattr(stages, "train_run", never_train)
    with pytest.raises(SystemExit) as done:
        cli.main(["--profile", "quick", "--dry-run", "--tasks", "hopper", "--artifacts", str(tmp_path)])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert "profile quick" in out and "capped local regeneration" in out
    assert "train hopper-medium-replay-gen-cap" in out and "hash pending" in out
    assert "estimated total:" in out and "upper bound" not in out  # fp32: the rates' own precision
    assert not (tmp_path / "reproduce").exists()
    with pytest.raises(SystemExit):
        cli.main(["--profile", "quick", "--dry-run", "--tasks", "hopper", "--artifacts", str(tmp_path), "--precision",
                  "bf16-tensors"])
    assert "an upper bound: bf16 runs are estimated at fp32's speed" in capsys.readouterr().out


def test_two_modes_at_once_and_an_empty_subset_are_refused_before_anything_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(plans, "located", lambda name: None)
    monkeypatch.setattr(stages, "train_run", never_train)
    monkeypatch.setattr(cli, "park", lambda plan, fps: pytest.fail("parked"))
    base = ["--profile", "quick", "--tasks", "hopper", "--artifacts", str(tmp_path)]
    for flags, said in ((["--report-only", "--publish", str(tmp_path / "pub")], "--report-only and --publish"),
                        (["--dry-run", "--park"], "--dry-run and --park"), (["--publish", str(tmp_path / "pub"), "--park"],
                                                                            "--publish and --park")):
        with pytest.raises(SystemExit) as done:  # one would win silently and the other's work never happen
            cli.main([*base, *flags])
        err = capsys.readouterr().err
        assert done.value.code == 2 and err.startswith(f"error: {said}: ") and err.count("\n") == 1, err
    for flag in ("--tasks", "--algos"):  # an unset shell variable, not "the profile's"
        with pytest.raises(SystemExit) as done:
            cli.main(["--profile", "quick", "--dry-run", "--artifacts", str(tmp_path), flag, ""])
        assert done.value.code == 2 and "error: '': choose from" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_run_key_changes_with_the_configuration(d4rl_plan):
    plan, data = d4rl_plan
    iql, geo = plan.train
    fps = identity.Fingerprints()
    key = fps.key(iql)
    assert key == identity.Fingerprints().key(iql)  # deterministic
    assert fps.key(geo) != key  # another algorithm
    longer = dataclasses.replace(iql, budget={**iql.budget, "steps": iql.budget["steps"] + 1})
    assert fps.key(longer) != key
    lam = dataclasses.replace(geo, overrides=("geo-iql.lambda_base=0.1",))  # the cpu-lambda profile's run
    assert fps.key(lam) != fps.key(geo) and "--set geo-iql.lambda_base=0.1 " in lam.command(Path("out"))
    assert lam.train_config().overrides == ("geo-iql.lambda_base=0.1",)
    assert identity.resolved_hyperparameters(lam)[1]["lambda_base"] == 0.1
    shuffled = dataclasses.replace(geo, overrides=("geo-iql.shuffle_penalty_seed=0",))  # the cpu-shuffle profile's run
    assert fps.key(shuffled) not in (fps.key(geo), fps.key(lam))
    assert "shuffle_penalty_seed" not in identity.job_identity(geo, "fp", "sha")["settings"]  # older hashes unchanged
    data["hopper-medium-replay-v2"] = tiny_transitions(seed=1)  # other data, same name and path
    write_tiny_table(iql.table, data["hopper-medium-replay-v2"])
    assert identity.Fingerprints().key(iql) != key
    write_tiny_table(iql.table, data["hopper-medium-replay-v2"], penalty_scale=2.0)  # same data, other penalties
    assert identity.Fingerprints().key(iql) not in (key, fps.key(iql))


def test_finished_run_is_skipped(d4rl_plan):
    plan, _ = d4rl_plan
    job = plan.train[0]
    fps, rates = identity.Fingerprints(), estimates.Rates()
    run_dir = plan.runs_root / fps.key(job)
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps({"finished": True}))
    stage = stages.TrainStage(job, plan, fps, rates, train_fn=never_train)
    assert stage.estimate() == 0.0
    assert stage.run() == "skipped (finished)"


def fake_train(calls):
    def train(config):
        calls.append(config)
        out = Path(config.out or config.resume)
        (out / "summary.json").write_text(json.dumps({"finished": True, "steps_done": 5000, "steps_per_s": 50.0,
                                                      "wall_time_s": 130.0}))
        return out

    return train


def test_new_run_is_trained_into_its_keyed_directory_with_a_stamp(d4rl_plan):
    plan, _ = d4rl_plan
    job = plan.train[1]  # geo-iql
    fps, rates, calls = identity.Fingerprints(), estimates.Rates(), []
    assert stages.TrainStage(job, plan, fps, rates, train_fn=fake_train(calls)).run() == "trained"
    (config,) = calls
    run_dir = plan.runs_root / fps.key(job)
    assert Path(config.out) == run_dir and config.resume is None
    assert config.algo == "geo-iql" and config.seeds == (0, 1, 2, 3, 4) and config.steps == QUICK.mujoco_steps
    assert config.penalties == str(job.table)
    stamp = json.loads((run_dir / "reproduce.json").read_text())
    assert stamp["budget"]["profile"] == "quick" and stamp["dataset_source"].endswith("D4RL's dataset file")
    assert f"--out {run_dir}" in stamp["command"]
    assert rates.train_steps_per_s[("mujoco", "geo-iql")] == 50.0  # learnt from the run's own summary
    assert rates.eval_s_per_episode["mujoco"] == pytest.approx((130.0 - 100.0) / (estimates.n_evals(job) * QUICK.eval_episodes))


def test_interrupted_run_is_resumed(d4rl_plan):
    plan, _ = d4rl_plan
    job = plan.train[0]
    fps, calls = identity.Fingerprints(), []
    run_dir = plan.runs_root / fps.key(job)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "latest.pt").write_bytes(b"")
    (run_dir / "summary.json").write_text(json.dumps({"finished": False}))
    assert run_state(run_dir) == "resume"
    from geo_common.digest import file_sha256

    (run_dir / "config.json").write_text(json.dumps({"table": {"sha256": file_sha256(job.table)}}))
    assert stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run() == "resumed and finished"
    (config,) = calls
    assert Path(config.resume) == run_dir
    assert config.penalties == str(job.table)  # the plan's table where it is now, whatever config.json recorded
    (run_dir / "config.json").write_text(json.dumps({"table": {}}))  # a run from before the sha was recorded
    (run_dir / "summary.json").write_text(json.dumps({"finished": False}))
    stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run()
    assert calls[-1].penalties is None  # where config.json says, as before: nothing to check a new place by


def test_a_run_begun_on_another_build_of_the_plans_table_says_what_can_be_done(d4rl_plan):
    """A table rebuilt since the run began: the same penalties (so the same hash, the same run), other bytes; the
    resume is refused with its two ways on, not geo-train's 'start a new run' (a plan always finds the same hash)."""
    from geo_common.digest import file_sha256

    plan, _ = d4rl_plan
    job, fps = plan.train[0], identity.Fingerprints()
    run_dir = plan.runs_root / fps.key(job)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "latest.pt").write_bytes(b"")
    (run_dir / "summary.json").write_text(json.dumps({"finished": False}))
    (run_dir / "config.json").write_text(json.dumps({"table": {"sha256": "ab" * 32}}))
    stage = stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=never_train)
    with pytest.raises(UserError, match=r"began on another build of .*put that file back at this path .* or remove"):
        stage.run()
    (run_dir / "config.json").write_text(json.dumps({"table": {"sha256": file_sha256(job.table)}}))
    calls = []
    assert stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run() == "resumed and finished"


def test_run_killed_before_its_first_checkpoint_restarts(d4rl_plan):
    plan, _ = d4rl_plan
    job = plan.train[0]
    fps, calls = identity.Fingerprints(), []
    run_dir = plan.runs_root / fps.key(job)
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")
    assert run_state(run_dir) == "restart"
    stage = stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls))
    with RunDir(run_dir).lock():  # another process training it, before its first checkpoint: left alone
        with pytest.raises(UserError, match="a run directory is written by one process at a time"):
            stage.run()
        assert (run_dir / "config.json").read_text() == "{}" and not calls
    stage.run()
    assert Path(calls[0].out) == run_dir and not (run_dir / "config.json").exists()


def test_a_run_with_only_a_step_checkpoint_is_resumed_not_removed(d4rl_plan):
    """Killed between its first checkpoint's two writes (step_N.pt, then latest.pt), or latest.pt deleted: geo-train
    --resume continues from step_N.pt, so the plan must too; it read the run as never begun and removed it."""
    from geo_common.digest import file_sha256

    plan, _ = d4rl_plan
    job, fps, calls = plan.train[0], identity.Fingerprints(), []
    run_dir = plan.runs_root / fps.key(job)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "step_100.pt").write_bytes(b"state")
    (run_dir / "config.json").write_text(json.dumps({"table": {"sha256": file_sha256(job.table)}}))
    assert run_state(run_dir) == "resume"
    stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run()
    assert (run_dir / "checkpoints" / "step_100.pt").read_bytes() == b"state" and calls[0].resume == str(run_dir)


def test_penalty_stage_skips_a_matching_table(d4rl_plan, monkeypatch):
    plan, _ = d4rl_plan
    data = plan.data[0]
    monkeypatch.setattr("penalty_builder.build.build_table", lambda *a, **k: pytest.fail("rebuilt a matching table"))
    stage = stages.PenaltyStage(data, plan, identity.Fingerprints(), estimates.Rates())
    assert stage.estimate() == 0.0 and stage.run().startswith("skipped")


def test_estimates_add_up(tmp_path):
    plan = plans.make_plan(QUICK, tmp_path, ("hopper",), ("iql",), locate=lambda name: None)
    job, rates = plan.train[0], estimates.Rates()
    evals = QUICK.mujoco_steps // QUICK.mujoco_eval_every
    expected = QUICK.mujoco_steps / rates.train_steps_per_s[("mujoco", "iql")] + evals * QUICK.eval_episodes * rates.eval_s_per_episode["mujoco"]
    assert estimates.train_seconds(job, rates) == pytest.approx(expected)
    assert estimates.generation_seconds(plan.data[0], rates) == pytest.approx(QUICK.generation_cap / rates.sac_steps_per_s)
    assert estimates.hms(3725) == "1h02m" and estimates.hms(65) == "1m05s"


def test_a_run_teaches_its_speed_on_this_machine_not_its_whole_run_average(tmp_path):
    # 3,000 steps on a slower CPU, then this one: 20 steps/s but for one paused window; the summary averages both.
    plan = plans.make_plan(QUICK, tmp_path, ("hopper",), ("iql",), locate=lambda name: None)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"cpu_from_step": {"0": "slow CPU", "3000": "this CPU"}}))
    (run / "summary.json").write_text(json.dumps({"finished": True, "steps_done": 7000, "steps_per_s": 8.0, "wall_time_s": 900.0}))
    windows = {1000: 5.0, 2000: 5.0, 3000: 5.0, 4000: 20.0, 5000: 21.0, 6000: 0.5, 7000: 19.0}
    (run / "metrics.csv").write_text("step,seed,phase,metric,value\n" + "".join(
        f"{step},{seed},train,steps_per_s,{rate}\n" for step, rate in windows.items() for seed in (0, 1)))
    rates = estimates.Rates()
    rates.learn_from_run(plan.train[0], RunDir(run))
    assert rates.train_steps_per_s[("mujoco", "iql")] == pytest.approx(19.5)  # median of 20, 21, 0.5, 19
    (run / "metrics.csv").write_text("step,seed,phase,metric,value\n")  # no window logged: the summary's rate
    rates.learn_from_run(plan.train[0], RunDir(run))
    assert rates.train_steps_per_s[("mujoco", "iql")] == 8.0
    bf16 = dataclasses.replace(plan.train[0], budget={**plan.train[0].budget, "precision": "bf16-tensors"})
    (run / "summary.json").write_text(json.dumps({"finished": True, "steps_done": 7000, "steps_per_s": 16.0, "wall_time_s": 450.0}))
    rates.learn_from_run(bf16, RunDir(run))
    assert rates.train_steps_per_s[("mujoco", "iql")] == 8.0  # the rates are fp32's: a bf16 run teaches nothing


def test_measured_speeds_apply_whatever_the_thread_count_but_not_on_another_machine(tmp_path, monkeypatch):
    path = tmp_path / "speed.json"
    measured = estimates.Rates(source="measured on this machine")
    measured.train_steps_per_s[("mujoco", "iql")] = 33.0
    monkeypatch.setattr(estimates, "machine", lambda: "vm (CPU × 2 cores, 2 torch threads, torch 2.13.0+cpu)")
    measured.save(path)
    monkeypatch.setattr(estimates, "machine", lambda: "vm (CPU × 2 cores, 1 torch threads, torch 2.13.0+cpu)")
    assert estimates.Rates.load(path).train_steps_per_s[("mujoco", "iql")] == 33.0
    monkeypatch.setattr(estimates, "machine", lambda: "other (CPU × 2 cores, 1 torch threads, torch 2.13.0+cpu)")
    assert estimates.Rates.load(path).train_steps_per_s == estimates.Rates().train_steps_per_s


def test_the_speed_cache_keeps_what_was_measured_so_a_better_nominal_speed_still_applies(tmp_path, monkeypatch):
    path = tmp_path / "speed.json"
    measured = estimates.Rates(source="measured on this machine")
    measured.train_steps_per_s[("mujoco", "iql")] = 33.0
    measured.sac_steps_per_s = 4.0
    measured.save(path)
    assert json.loads(path.read_text())["measured"] == {"train_steps_per_s": {"mujoco/iql": 33.0}, "eval_s_per_episode": {},
                                                        "sac_steps_per_s": 4.0}
    monkeypatch.setitem(estimates.NOMINAL["train_steps_per_s"], "mujoco/bc", 99.0)  # a later release's better guess
    loaded = estimates.Rates.load(path)
    assert loaded.train_steps_per_s[("mujoco", "bc")] == 99.0 and loaded.train_steps_per_s[("mujoco", "iql")] == 33.0
    assert loaded.sac_steps_per_s == 4.0 and loaded.build_s_per_row == estimates.NOMINAL["build_s_per_row"]
    # the older format froze nominal speeds in beside measured ones, not telling them apart: it counts for nothing
    path.write_text(json.dumps({"machine": estimates.machine(), "source": "measured on this machine", "sac_steps_per_s": 1.0,
                                "build_s_per_row": 1.0, "eval_s_per_episode": {}, "train_steps_per_s": {"mujoco/bc": 15.0}}))
    assert estimates.Rates.load(path).train_steps_per_s[("mujoco", "bc")] == 99.0


class FakeStage:
    """All wall_estimate asks of a stage: its estimate."""

    def __init__(self, seconds: float):
        self.seconds = seconds

    def estimate(self) -> float:
        return self.seconds


def test_wall_estimate_spreads_training_over_jobs_but_not_below_the_longest_run():
    stage = lambda seconds, training: FakeStage(seconds)  # noqa: E731
    prep, training = [stage(10.0, False)], [stage(100.0, True), stage(40.0, True), stage(20.0, True)]
    assert estimates.wall_estimate(prep, training, 1) == 170.0
    assert estimates.wall_estimate(prep, training, 2) == 110.0  # 160 / 2 = 80 < the longest run's 100
    assert estimates.wall_estimate(prep, [stage(50.0, True)] * 4, 2) == 110.0


def test_published_runs_are_found_and_not_redone(d4rl_plan, tmp_path):
    plan, _ = d4rl_plan
    plan = dataclasses.replace(plan, published=tmp_path / "results")
    job, fps = plan.train[0], identity.Fingerprints()
    key = fps.key(job)
    assert plan.run_path(key) == plan.runs_root / key  # nothing anywhere: the local directory
    committed = tmp_path / "results" / "cpu-2026-12-14" / "runs" / key
    committed.mkdir(parents=True)
    (committed / "summary.json").write_text(json.dumps({"finished": False}))
    assert plan.run_path(key) == plan.runs_root / key  # an unfinished copy is not a result
    (committed / "summary.json").write_text(json.dumps({"finished": True}))
    assert plan.run_path(key) == committed
    assert stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=never_train).run() == "skipped (finished)"


def test_publish_copies_finished_runs_and_reports_from_the_copies(d4rl_plan, tmp_path, monkeypatch):
    plan, _ = d4rl_plan
    fps = identity.Fingerprints()
    for job in plan.train:
        stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train([])).run()
        (plan.runs_root / fps.key(job) / "checkpoints").mkdir()  # big files stay behind
    seen = {}
    fake_report = lambda plan, fps, timings, commands, out, run_dirs, policies: seen.update(  # noqa: E731
        out=out, runs=run_dirs, policies=policies) or out / "REPORT.md"
    monkeypatch.setattr(results, "report", fake_report)
    plan = dataclasses.replace(plan, published=tmp_path / "docs" / "results")
    assert any("its results kept in" in line for line in results.park(plan, fps))  # finished before the plan was
    parked = [plan.published / "in-progress" / "runs" / fps.key(job) for job in plan.train]
    mine = tmp_path / "mine"  # a folder of someone else's files: no run is copied in (issue 44)
    mine.mkdir()
    (mine / "REPORT.md").write_text("# my own notes\n")
    with pytest.raises(UserError, match="no report of ours"):
        results.publish(plan, fps, mine, ["cmd"])
    assert [p.name for p in mine.iterdir()] == ["REPORT.md"]
    theirs = tmp_path / "other-profile"  # another profile's published report: never mixed with this plan's runs
    theirs.mkdir()
    (theirs / "REPORT.md").write_text("# Reproduction report: Geometric Pessimism (profile `cpu-cql`)\n")
    with pytest.raises(UserError, match=f"holds the report of profile cpu-cql; publishing profile {plan.profile.name}"):
        results.publish(plan, fps, theirs, ["cmd"])
    assert [p.name for p in theirs.iterdir()] == ["REPORT.md"]
    interim = plan.published / "in-progress" / plan.profile.name  # --park's interim report of these runs
    interim.mkdir(parents=True)
    (interim / "REPORT.md").write_text(f"# Reproduction report: Geometric Pessimism (profile `{plan.profile.name}`)\n")
    other = plan.published / "in-progress" / "cpu-cql"  # another profile's: still under way
    shutil.copytree(theirs, other)
    with pytest.raises(UserError, match="where --park keeps unfinished runs and interim reports"):
        results.publish(plan, fps, interim, ["cmd"])  # it would remove the copies it had just made
    leftover = plan.published / "in-progress" / "runs" / "0123456789abcdef"  # another task of the profile, parked
    leftover.mkdir()
    (leftover / "reproduce.json").write_text(json.dumps({"budget": {"profile": plan.profile.name}}))
    def failed_report(plan, fps, timings, commands, out, run_dirs, policies):  # as build_report: its placeholder first
        from geo_reproduce.report.render import HEADING

        (out / "REPORT.md").write_text(f"{HEADING} (profile `{plan.profile.name}`)\n\n(being written)\n")
        raise UserError("the report failed")

    monkeypatch.setattr(results, "report", failed_report)
    out = tmp_path / "docs" / "results" / "cpu-test"
    with pytest.raises(UserError, match="the report failed"):
        results.publish(plan, fps, out, ["cmd"])
    assert all(p.exists() for p in parked) and interim.is_dir()  # nothing removed before the report is written
    monkeypatch.setattr(results, "report", fake_report)
    results.publish(plan, fps, out, ["cmd"])  # again, into the folder holding only the runs it copied
    assert seen["out"] == out and seen["runs"] == [out / "runs" / fps.key(job) for job in plan.train]
    assert seen["policies"] == [plan.runs_root / fps.key(job) for job in plan.train]  # Fig. 1's policy: with checkpoints
    assert not any(p.exists() for p in parked)  # published: the in-progress copies go
    assert interim.is_dir()  # but a run of its profile is still parked: its interim report stays
    shutil.rmtree(leftover)
    results.publish(plan, fps, out.with_name("cpu-test-again"), ["cmd"])
    assert not interim.exists() and (other / "REPORT.md").is_file()  # none left: it goes, and no other profile's
    assert not (plan.published / "in-progress" / "runs").exists()  # emptied: removed, in-progress/ kept for cpu-cql's
    shutil.rmtree(other)
    results.publish(plan, fps, out.with_name("cpu-test-third"), ["cmd"])
    assert not (plan.published / "in-progress").exists()  # nothing under way any more
    for run in seen["runs"]:
        assert sorted(p.name for p in run.iterdir()) == ["reproduce.json", "summary.json"]  # what the fake run wrote
    assert len(plan.train) > 1
    (plan.runs_root / fps.key(plan.train[-1]) / "summary.json").write_text(json.dumps({"finished": False}))
    with pytest.raises(UserError, match="no finished run to publish .*nothing was published"):
        results.publish(plan, fps, tmp_path / "again", ["cmd"])
    assert not (tmp_path / "again").exists()  # not the runs before the unfinished one: later plans would find them


def test_run_identity_leaves_out_what_does_not_change_the_numbers(d4rl_plan):
    plan, _ = d4rl_plan
    train = identity.job_identity(plan.train[0], "f" * 64, "a" * 64)["train"]
    assert not {"logger", "run_name", "out", "progress", "overrides", "scale_penalty"} & set(train)  # hashes stay as before
    assert "scale_penalty" not in identity.job_identity(plan.train[0], "f" * 64, "a" * 64)["settings"]
    assert train["precision"] == "fp32" and list(train["seeds"]) == [0, 1, 2, 3, 4]


def unfinished_run(run_dir: Path, step: int = 10) -> Path:
    (run_dir / "checkpoints").mkdir(parents=True)
    for name in ("latest.pt", f"step_{step}.pt", "step_5.pt"):
        (run_dir / "checkpoints" / name).write_bytes(name.encode())
    (run_dir / "config.json").write_text("{}")
    (run_dir / "metrics.csv").write_text("step,seed,phase,metric,value\n")
    (run_dir / "events.tfevents").write_text("not for git")
    return run_dir


def test_a_parked_run_continues_on_a_machine_without_it(d4rl_plan, tmp_path):
    plan, _ = d4rl_plan
    plan = dataclasses.replace(plan, published=tmp_path / "results")
    job, fps = plan.train[0], identity.Fingerprints()
    key = fps.key(job)
    unfinished_run(plan.runs_root / key)
    lines = results.park(plan, fps)
    parked = plan.published / "in-progress" / "runs" / key
    assert any("parked (step 10)" in line for line in lines)
    assert sorted(str(p.relative_to(parked)) for p in parked.rglob("*")) == \
        ["checkpoints", "checkpoints/latest.pt", "config.json", "metrics.csv"]  # the latest checkpoint only
    assert (plan.published / "tables" / job.table.name).read_bytes() == job.table.read_bytes()
    assert plan.parked(key) == parked

    import shutil
    shutil.rmtree(plan.runs_root)  # another machine: only what is committed
    calls = []
    assert stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run() == "resumed and finished"
    assert Path(calls[0].resume) == plan.runs_root / key
    assert (plan.runs_root / key / "checkpoints" / "latest.pt").read_bytes() == b"latest.pt"
    # Finished, the plan not yet published: its small files stay committed, or the run would live on this machine only.
    assert any("finished, its results kept in" in line for line in results.park(plan, fps))
    assert sorted(p.name for p in parked.iterdir()) == ["config.json", "metrics.csv", "summary.json"]  # no checkpoint
    shutil.rmtree(plan.runs_root)  # a third machine finds it finished, by hash, and trains nothing
    assert plan.run_path(key) == parked
    assert stages.TrainStage(job, plan, fps, estimates.Rates(), train_fn=fake_train(calls)).run() == "skipped (finished)"
    # Published, the in-progress copy goes: the published one is what later plans find.
    published = plan.published / "cpu-test" / "runs" / key
    shutil.copytree(parked, published)
    assert any("published in" in line for line in results.park(plan, fps)) and not parked.exists()
    assert plan.run_path(key) == published


def test_a_dry_run_on_another_machine_names_the_parked_runs_and_what_is_left_of_them(d4rl_plan, tmp_path):
    """Only the committed table and a parked run are here (no artifacts): the plan already has the run's hash (from the
    table its penalty stage will copy), says where it continues from and estimates only its remaining steps."""
    import shutil

    plan, _ = d4rl_plan
    job, fps = plan.train[0], identity.Fingerprints()
    key, steps = fps.key(job), job.budget["steps"]
    parked = unfinished_run(plan.published / "in-progress" / "runs" / key)
    (parked / "summary.json").write_text(json.dumps({"steps_done": steps // 4, "finished": False}))
    results.commit_tables(plan)
    shutil.rmtree(plan.artifacts)  # another machine: only what is committed

    fps, rates = identity.Fingerprints(), estimates.Rates()
    assert fps.key(job) is None  # no table here yet, and nobody said one will be copied
    train = stages.stages(plan, fps, rates)[1][0]
    assert train.run_dir() == plan.runs_root / key
    assert train.status() == f"parked at step {steps // 4:,} in {parked}: continues from there"
    assert train.estimate() == pytest.approx(0.75 * estimates.train_seconds(job, rates))
    # A bf16 run parked by another machine: said at the dry run, refused before anything is copied.
    (parked / "config.json").write_text(json.dumps({"precision": "bf16-tensors", "device_info": {"cpu": "Another CPU"}}))
    assert "cannot continue here" in train.status() and "a run keeps one precision" in train.status()
    with pytest.raises(UserError, match=f"to start it anew here, remove {re.escape(str(parked))}"):
        train.prepare(False)
    assert not train.run_dir().exists()
    shutil.rmtree(parked)
    assert train.status() == "new" and train.estimate() == pytest.approx(estimates.train_seconds(job, rates))


def test_a_dry_run_counts_only_the_steps_a_generation_has_left(tmp_path, monkeypatch, capsys):
    """A D4RL-sized regeneration with a checkpoint (a parked one, committed) is estimated from its remaining steps
    and the stage line says where it continues from."""
    from geo_data.sac_checkpoint import checkpoint_dir

    monkeypatch.setattr(plans, "located", lambda name: None)
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))
    plan = plans.make_plan(plans.PROFILES["cpu"], tmp_path, ("walker2d",))
    [data] = plan.data
    assert data.kind == "generate-full" and data.generated_steps() == 0
    rates = estimates.Rates()
    stage = stages.GenerationStage(data, rates)
    full = stage.estimate()
    assert stage.status() == "new" and full == pytest.approx(estimates.generation_steps(data) / rates.sac_steps_per_s)

    ckpt = checkpoint_dir(data.generated_file)
    ckpt.mkdir(parents=True)
    (ckpt / "state.pkl").write_bytes(b"never read")
    (ckpt / "progress.json").write_text(json.dumps({"steps": 75_500, "last_score": 41.0}))
    assert data.generated_steps() == 75_500
    assert stage.status() == f"continues from step 75,500 of {estimates.generation_steps(data):,}"
    assert stage.estimate() == pytest.approx(full * (1 - 75_500 / estimates.generation_steps(data)))
    with pytest.raises(SystemExit):
        cli.main(["--profile", "cpu", "--dry-run", "--tasks", "walker2d", "--artifacts", str(tmp_path)])
    assert "[continues from step 75,500 of" in capsys.readouterr().out
    (ckpt / "progress.json").write_text("{not json")  # a checkpoint that says nothing: the whole generation
    assert data.generated_steps() == 0 and stage.estimate() == pytest.approx(full)


def only_committed(plan) -> tuple[Path, Path]:
    """A fresh clone: the plan's table moved to docs/results/tables/ (plan.published); (local path, committed path)."""
    local = plan.train[0].table
    committed = plan.published / "tables" / local.name
    committed.parent.mkdir(parents=True)
    local.rename(committed)
    return local, committed


def test_a_committed_table_is_used_instead_of_a_rebuild(d4rl_plan, monkeypatch):
    plan, data = d4rl_plan
    stage_data, (table, committed) = plan.data[0], only_committed(plan)
    monkeypatch.setattr("penalty_builder.build.build_table", lambda *a, **k: pytest.fail("rebuilt a committed table"))
    stage = stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates())
    assert stage.estimate() == 0.0 and stage.run().startswith("copied")
    assert table.read_bytes() == committed.read_bytes()

    write_tiny_table(committed, tiny_transitions(seed=1))  # a table of other data is not this data's
    table.unlink()
    built = []
    monkeypatch.setattr("penalty_builder.build.build_table", lambda *a, **k: built.append(k) or write_tiny_table(table, data["hopper-medium-replay-v2"]))
    assert stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates()).run() == "built" and built


def test_a_plan_under_way_keeps_its_table_from_where_plans_kept_it_and_never_a_users_other_build(d4rl_plan, monkeypatch):
    """Until 2026-12-25 a plan's table lay at geo-build's default --out (artifacts/<name>-k10-a0.3.parquet): the plan's
    own build there is copied to reproduce-tables/ (its runs' hashes name its bits), another build there is not."""
    plan, data = d4rl_plan
    stage_data, table = plan.data[0], plan.train[0].table
    earlier = plan.artifacts / table.name
    table.rename(earlier)
    monkeypatch.setattr("penalty_builder.build.build_table", lambda *a, **k: pytest.fail("rebuilt the plan's own table"))
    stage = stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates())
    committed = plan.published / "tables" / table.name  # committed meanwhile, from another CPU's build: other bits
    write_tiny_table(committed, data["hopper-medium-replay-v2"], penalty_scale=2.0)
    assert stage.estimate() == 0.0 and stage.run() == f"copied (earlier table {earlier})"  # this machine's runs' own
    assert table.read_bytes() == earlier.read_bytes()
    committed.unlink()

    table.unlink()
    write_tiny_table(earlier, data["hopper-medium-replay-v2"], index="ivf")  # a user's own geo-build of the same data
    built = []
    monkeypatch.setattr("penalty_builder.build.build_table", lambda *a, **k: built.append(k) or write_tiny_table(table, data["hopper-medium-replay-v2"]))
    assert stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates()).run() == "built" and built
    earlier.write_text("not a table")
    table.unlink()
    assert stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates()).run() == "built"


def test_a_stage_planning_beside_a_copy_never_reads_half_a_table(d4rl_plan, monkeypatch):
    """Two profiles started together on the same data: the second plans while the first copies the committed
    table into artifacts/, and must see no table or the whole one (it once read half and stopped: no Parquet footer)."""
    plan, _ = d4rl_plan
    stage_data, (table, committed) = plan.data[0], only_committed(plan)
    beside = stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates())
    copy2, seen = shutil.copy2, []

    def slow_copy(src, dst):
        raw = Path(src).read_bytes()
        Path(dst).write_bytes(raw[: len(raw) // 2])
        seen.append(beside.estimate())  # the other process plans mid-copy
        return copy2(src, dst)

    monkeypatch.setattr(shutil, "copy2", slow_copy)
    assert stages.PenaltyStage(stage_data, plan, identity.Fingerprints(), estimates.Rates()).run().startswith("copied")
    assert seen == [0.0] and table.read_bytes() == committed.read_bytes()
    assert not [p for p in table.parent.iterdir() if p.name.endswith(".tmp")]


def test_a_committed_table_is_never_replaced_by_another(d4rl_plan, tmp_path):
    plan, data = d4rl_plan
    plan = dataclasses.replace(plan, published=tmp_path / "results")
    committed = plan.published / "tables" / plan.train[0].table.name
    assert results.commit_tables(plan) == [f"table {plan.train[0].table} -> {committed}"]
    before = committed.read_bytes()
    write_tiny_table(plan.train[0].table, data["hopper-medium-replay-v2"], penalty_scale=2.0)
    (line,) = results.commit_tables(plan)
    assert line.startswith("warning:") and committed.read_bytes() == before


def test_park_compacts_an_unfinished_generation_where_it_lies(tmp_path, small_sac):
    """--park leaves a stopped generation's checkpoint commit-sized (no pickled replay buffer) and the generation
    continues from it to the same file as an uninterrupted one."""
    from geo_data import generate as gen
    from geo_data.sac_checkpoint import checkpoint_dir

    small = dict(seed=3, eval_every=200, eval_episodes=1, learning_starts=300, buffer_size=2000, max_episode_steps=25,
                 progress=False)
    out = tmp_path / "hopper-small.hdf5"
    data = plans.DataJob("hopper-medium-replay", "capped-regeneration", str(out), cap=500)
    plan = plans.Plan(plans.PROFILES["smoke"], [data], [], tmp_path / "artifacts", published=tmp_path / "results")
    gen.generate("hopper-medium-replay", max_steps=350, out=out, **small)  # stopped short of its cap: a checkpoint
    ckpt = checkpoint_dir(out)
    assert (ckpt / "replay.pkl").is_file()
    assert results.park(plan, identity.Fingerprints()) == [f"{data.label}: generation checkpoint compacted in {ckpt} (commit it)"]
    assert not (ckpt / "replay.pkl").exists() and (ckpt / "replay_patch.npz").is_file()
    assert results.park(plan, identity.Fingerprints()) == []  # already compact: nothing to do
    continued = gen.generate("hopper-medium-replay", max_steps=500, out=out, **small)
    alone = gen.generate("hopper-medium-replay", max_steps=500, out=tmp_path / "alone.hdf5", **small)
    with h5py.File(continued) as a, h5py.File(alone) as b:
        for key in ("observations", "actions", "rewards", "terminals", "timeouts"):
            np.testing.assert_array_equal(a[key][:], b[key][:], err_msg=key)


def test_a_profiles_report_shows_its_companions_runs_a_missing_algorithm_as_a_row_the_same_one_as_a_variant(
        d4rl_plan, tmp_path, monkeypatch):
    """The cpu profile's report holds CQL's row (cpu-cql) and the λ_base sensitivity run (cpu-lambda): found by hash
    on the plan's own data, the CQL run where the profile has none, the λ run beside (never instead of) its Geo-IQL."""
    plan, _ = d4rl_plan
    monkeypatch.setitem(plans.PROFILES, "t-cql", dataclasses.replace(QUICK, name="t-cql", algos=("cql",), families=("hopper",)))
    monkeypatch.setitem(plans.PROFILES, "t-lambda", dataclasses.replace(QUICK, name="t-lambda", algos=("geo-iql",),
                                                                        overrides=("geo-iql.lambda_base=0.1",)))
    # A companion whose runs are the plan's own (a profile of another name, the same settings): no variant of them.
    monkeypatch.setitem(plans.PROFILES, "t-same", dataclasses.replace(QUICK, name="t-same", algos=("geo-iql",)))
    plan = dataclasses.replace(plan, profile=dataclasses.replace(QUICK, companions=("t-cql", "t-lambda", "t-same")))
    fps = identity.Fingerprints()
    cql, lam = (plans.companion_plan(plan, name).train for name in ("t-cql", "t-lambda"))
    assert [j.algo for j in cql] == ["cql"] and [j.algo for j in lam] == ["geo-iql"] and lam[0].data == plan.data[0]
    assert fps.key(lam[0]) != fps.key(plan.train[1])  # the override is another run
    for job, tag in [(plan.train[0], "own"), (plan.train[1], "own"), (cql[0], "cql"), (lam[0], "lambda")]:
        path = plan.runs_root / fps.key(job)
        path.mkdir(parents=True)
        (path / "summary.json").write_text(json.dumps({"algo": job.algo, "dataset": "hopper-medium-replay-v2", "finished": True,
                                                       "tag": tag}))
    seen = {}
    monkeypatch.setattr("geo_reproduce.report.render.build_report",
                        lambda runs, tables, out, variants=(), **kw: seen.update(runs=runs, variants=variants) or out)
    results.report(plan, fps, {}, [], tmp_path / "report")
    assert sorted((r.algo, r.summary["tag"]) for r in seen["runs"]) == [("cql", "cql"), ("geo-iql", "own"), ("iql", "own")]
    assert [(r.algo, r.summary["tag"]) for r in seen["variants"]] == [("geo-iql", "lambda")]


def test_a_report_reads_the_committed_table_where_none_was_built_here(d4rl_plan, tmp_path, monkeypatch):
    plan, _ = d4rl_plan
    local, committed = only_committed(plan)
    seen = {}
    monkeypatch.setattr("geo_reproduce.report.render.build_report",
                        lambda runs, tables, out, **kw: seen.update(tables=list(tables)) or out)
    results.report(plan, identity.Fingerprints(), {}, [], tmp_path / "report")
    assert seen["tables"] == [committed]
    shutil.copy2(committed, local)  # one built here comes first
    results.report(plan, identity.Fingerprints(), {}, [], tmp_path / "report")
    assert seen["tables"] == [local]


def test_an_interrupted_run_ends_in_a_line_that_says_where_it_stopped(d4rl_plan, monkeypatch, capsys):
    """Ctrl-C during a profile's training: where the runs stand and how to go on, exit 130 (it said 'error: aborted').
    A run's own stop names its checkpoint; a bare KeyboardInterrupt (a second Ctrl-C, or --jobs) the runs' folder."""
    import pickle

    from trainer.loop import RunInterrupted

    plan, _ = d4rl_plan
    monkeypatch.setattr(plans, "located", lambda name: Path("/d4rl") / name if name.endswith("-v2") else None)
    for stop, said in ((lambda out: RunInterrupted("SIGINT: checkpoint at step 1234 written", out, 1234),
                        "has its checkpoint at step 1,234; the same command continues"),
                       (lambda out: KeyboardInterrupt(), "keeps its latest checkpoint; the same command continues")):
        monkeypatch.setattr(stages, "train_run", lambda config, stop=stop: (_ for _ in ()).throw(stop(Path(config.out))))
        with pytest.raises(SystemExit) as done:
            cli.main(["--profile", "quick", "--tasks", "hopper", "--algos", "iql", "--artifacts", str(plan.artifacts)])
        err = capsys.readouterr().err
        assert done.value.code == 130 and "aborted" not in err
        assert err.strip().startswith("interrupted:") and str(plan.runs_root) in err and said in err
    again = pickle.loads(pickle.dumps(RunInterrupted("SIGTERM: ...", Path("/r"), 7, 15)))  # as a process pool returns it
    assert (str(again), again.run_dir, again.step, again.signum) == ("SIGTERM: ...", Path("/r"), 7, 15)


def test_threads_reach_every_training_run(d4rl_plan, monkeypatch):
    """--threads is each run's torch thread count (it set only the reproduce process's own, and geo-train then chose
    one thread), and never part of the run's hash."""
    plan, _ = d4rl_plan
    monkeypatch.setattr(plans, "located", lambda name: Path("/d4rl") / name if name.endswith("-v2") else None)
    seen = []
    monkeypatch.setattr(stages, "train_run", lambda config: seen.append((config.threads, Path(config.out).name)) or 1 / 0)
    for threads in ("2", None):
        with pytest.raises(ZeroDivisionError):  # stopped at the first run: its config is what is tested
            cli.main(["--profile", "quick", "--tasks", "hopper", "--algos", "iql", "--artifacts", str(plan.artifacts)]
                     + (["--threads", threads] if threads else []))
    assert [t for t, _ in seen] == [2, None] and seen[0][1] == seen[1][1]


def test_park_leaves_an_interim_report_beside_the_parked_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(plans, "located", lambda name: None)
    monkeypatch.setattr(cli, "park", lambda plan, fps: ["parked"])  # both faked: nothing is written
    seen = {}
    monkeypatch.setattr(cli, "report", lambda plan, fps, timings, commands, out: seen.update(out=out) or out / "REPORT.md")
    with pytest.raises(SystemExit):
        cli.main(["--profile", "quick", "--park", "--tasks", "hopper", "--artifacts", str(tmp_path)])
    assert seen["out"] == plans.checkout_results() / "in-progress" / "quick"
    assert f"interim report: {seen['out'] / 'REPORT.md'}" in capsys.readouterr().out


def test_a_plan_started_outside_the_checkout_finds_its_committed_results(tmp_path, monkeypatch):
    """`python -m geo_reproduce` from another folder: the committed tables and runs are the checkout's, not a
    docs/results/ under the working directory (it planned a rebuild and retrained the parked runs from step 0)."""
    monkeypatch.chdir(tmp_path)
    plan = plans.make_plan(QUICK, tmp_path / "artifacts", ("hopper",), ("iql",), locate=lambda name: None)
    assert plan.published == Path(plans.__file__).resolve().parents[1] / "docs" / "results"
    assert (plan.published / "tables").is_dir()


def test_park_never_replaces_a_parked_copy_further_along(d4rl_plan, tmp_path):
    """Machine A parked the run at step 10 (or finished); machine B, holding an older copy at step 5, parks: B's copy
    must not replace A's (its work would be lost). Kept, and said."""
    import json
    import shutil

    plan, _ = d4rl_plan
    plan = dataclasses.replace(plan, published=tmp_path / "results")
    job, fps = plan.train[0], identity.Fingerprints()
    key = fps.key(job)
    local = unfinished_run(plan.runs_root / key)
    (local / "summary.json").write_text(json.dumps({"steps_done": 10, "finished": False}))
    results.park(plan, fps)
    parked = plan.published / "in-progress" / "runs" / key
    before = {p.name: p.read_bytes() for p in parked.rglob("*") if p.is_file()}
    shutil.rmtree(plan.runs_root)
    older = unfinished_run(plan.runs_root / key, step=5)  # machine B's stale copy
    (older / "summary.json").write_text(json.dumps({"steps_done": 5, "finished": False}))
    lines = results.park(plan, fps)
    assert any("(step 10) is further along than" in line and "(step 5): kept" in line for line in lines), lines
    assert {p.name: p.read_bytes() for p in parked.rglob("*") if p.is_file()} == before


def test_a_report_never_takes_a_table_of_other_data_at_the_plans_path(d4rl_plan, tmp_path):
    """--report-only read whatever table lay at the plan's path: walker2d's at hopper's gave hopper's report walker2d's
    penalty statistics. A table of other data there is not the plan's: its committed copy is, or none."""
    from test_report import tiny_table

    plan, _ = d4rl_plan
    local = plan.train[0].table
    other = tiny_table(tmp_path / "other.parquet")  # fingerprint "f" * 64: no dataset of this plan
    assert results.table_at_hand(plan, local, identity.Fingerprints().dataset(plan.data[0])) == local
    local.write_bytes(other.read_bytes())
    assert results.table_at_hand(dataclasses.replace(plan, published=None), local, "a" * 64) is None

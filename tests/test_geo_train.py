"""geo-train end to end on real Hopper-v5 transitions this test collects: guards, resume, SIGINT, evaluation."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from trainer.cli import main
from trainer.replay import DeviceReplay, sample_generators
from trainer.loop import TrainConfig, train
from fs_faults import read_only

torch.set_num_threads(1)
TINY = "[common]\nbatch_size = 64\n[iql]\nhidden = [32, 32]\n[bc]\nhidden = [32, 32]\n[cql]\nq_hidden = [32, 32]\nactor_hidden = [32, 32]\n"


def collect_hopper(path: Path, steps: int, seed: int = 0) -> Path:
    """Hopper-v5 rollouts (random actions, plus a swaying gait) written in D4RL's HDF5 layout."""
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    obs, _ = env.reset(seed=seed)
    t = 0
    for i in range(steps):
        scripted = (i // 500) % 2 == 1
        action = 0.5 * np.sin(0.3 * t + np.arange(3)) if scripted else rng.uniform(-1, 1, 3)
        action = action.astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        truncated = truncated or t == 199 or i == steps - 1
        for k, v in zip(cols, (obs, action, reward, next_obs, terminated, truncated and not terminated)):
            cols[k].append(v)
        obs, t = next_obs, t + 1
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + i + 1)
            t = 0
    env.close()
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            f[k] = np.asarray(v, dtype=bool if k in ("terminals", "timeouts") else np.float32)
    return path


def collected_hopper(root: Path, steps: int) -> tuple[Path, Path]:
    """(a collected hopper dataset of `steps` rows, the tiny-network config beside it) under `root`."""
    tiny = root / "tiny.toml"
    tiny.write_text(TINY)
    return collect_hopper(root / "hopper-collected.hdf5", steps), tiny


@pytest.fixture(scope="module")
def hopper(tmp_path_factory):
    """(dataset file, its table built by geo-build, a tiny-network config)."""
    from penalty_builder.build import build_table

    root = tmp_path_factory.mktemp("hopper")
    data, tiny = collected_hopper(root, 3000)
    table = build_table(str(data), out=root / "hopper.parquet", index="flat")
    torch.set_num_threads(1)  # FAISS set OpenMP's (shared) thread count to every core
    return data, table, tiny


def invoke(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_error_line(result) -> str:
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def read_rows(run: Path, phase: str | None = None) -> list[tuple]:
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    return [
        (int(r["step"]), int(r["seed"]), r["phase"], r["metric"], float(r["value"]))
        for r in rows
        if (phase is None or r["phase"] == phase) and r["metric"] != "steps_per_s"
    ]


@pytest.mark.slow
def test_geo_iql_end_to_end_on_hopper_with_evaluation(hopper, tmp_path):
    data, table, tiny = hopper
    run = tmp_path / "run"
    # As the issue writes it: the table names its dataset; the env comes from the dataset (Hopper-v5).
    result = invoke(
        "--penalties", table, "--steps", 200, "--seeds", "0,1", "--eval-every", 100, "--eval-episodes", 2,
        "--eval-max-steps", 150, "--log-every", 50, "--config", tiny, "--out", run, "--no-progress", "--device", "cpu",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["algo"] == "geo-iql" and config["train"]["env"] is None
    assert config["dataset"]["fingerprint"] == config["table"]["dataset_fingerprint"]
    assert config["table"]["penalty_used"] and config["hyperparameters"]["hidden"] == [32, 32]
    assert len(config["table"]["sha256"]) == 64 and config["reward_scale"] == 1.0
    assert config["versions"]["torch"] == torch.__version__ and config["device"] == "cpu"

    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["steps_done"] == 200 and summary["seeds"] == [0, 1]
    score = summary["metrics"]["score"]
    assert f"score                    {score['mean']:.4f} ± {score['std']:.4f}" in result.output
    assert result.output.rstrip().endswith(f"run: {run}")
    assert summary["reference"]["env"] == "Hopper-v5" and summary["reference"]["expert"] == 3234.3
    for name in ("score", "score_best", "return", "ood_distance"):
        per_seed = summary["metrics"][name]["per_seed"]
        assert len(per_seed) == 2 and all(np.isfinite(per_seed)), name
        assert summary["metrics"][name]["mean"] == pytest.approx(np.mean(per_seed))
        assert summary["metrics"][name]["std"] == pytest.approx(np.std(per_seed, ddof=1))  # the sample std
    score = summary["metrics"]["score"]["per_seed"]
    ret = summary["metrics"]["return"]["per_seed"]
    np.testing.assert_allclose(score, 100 * (np.array(ret) + 20.272305) / (3234.3 + 20.272305))
    assert all(b >= s for b, s in zip(summary["metrics"]["score_best"]["per_seed"], score))

    train_rows = read_rows(run, "train")
    penalties = [v for (_, _, _, m, v) in train_rows if m == "penalty_mean"]
    assert len(penalties) == 2 * 4 and min(penalties) > 0  # geo-build penalised ~70% of this data
    eval_steps = sorted({s for (s, _, _, _, _) in read_rows(run, "eval")})
    assert eval_steps == [100, 200]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.pt", "step_200.pt"]


def _reward_changed(data: Path, out: Path) -> Path:
    """The dataset file written again to `out` with its first reward one higher: another fingerprint."""
    with h5py.File(data) as src:
        columns = {key: src[key][()] for key in src}
    columns["rewards"][0] += 1.0
    with h5py.File(out, "w") as dst:
        for key, value in columns.items():
            dst[key] = value
    return out


def test_fingerprint_guard_names_both_fingerprints(hopper, tmp_path):
    data, table, tiny = hopper
    changed = _reward_changed(data, tmp_path / "hopper-changed.hdf5")
    from geo_data.registry import load_dataset

    good, bad = load_dataset(str(data)).fingerprint, load_dataset(str(changed)).fingerprint
    out = tmp_path / "never"
    line = one_error_line(invoke("--penalties", table, "--dataset", changed, "--out", out, "--env", "none"))
    assert good in line and bad in line
    assert not out.exists()


def test_schema_guard_rejects_an_unknown_version(hopper, tmp_path):
    _, table, _ = hopper
    t = pq.read_table(table)
    meta = dict(t.schema.metadata)
    meta[b"geo.schema_version"] = b"2"
    future = tmp_path / "future.parquet"
    pq.write_table(t.replace_schema_metadata(meta), future)
    line = one_error_line(invoke("--penalties", future, "--env", "none", "--out", tmp_path / "never"))
    assert "schema version 2" in line
    assert not (tmp_path / "never").exists()


def test_user_mistakes_end_in_one_error_line(hopper, tmp_path):
    data, table, tiny = hopper
    assert "--penalties" in one_error_line(invoke("--dataset", data, "--algo", "geo-iql", "--env", "none"))
    assert "dataset" in one_error_line(invoke("--algo", "iql"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[iql]\nexpectile = 0.9\n")
    assert "expectile" in one_error_line(invoke("--dataset", data, "--config", bad, "--env", "none"))
    assert "--steps" in one_error_line(invoke("--resume", tmp_path, "--steps", 5))


def test_lambda_base_flag_rescales_the_table(hopper, tmp_path):
    from geo_data.registry import load_dataset
    from geo_data.table import read_table

    data, table, tiny = hopper
    run = tmp_path / "run"
    result = invoke("--penalties", table, "--lambda-base", 0.4, "--steps", 1, "--env", "none", "--config", tiny, "--out", run, "--no-progress")
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert (config["table"]["lambda_base_table"], config["table"]["lambda_base_used"]) == (0.1, 0.4)
    from trainer.setup import prepare

    setup = prepare(TrainConfig(penalties=str(table), lambda_base=0.4, env="none"))
    P = read_table(table).penalty
    np.testing.assert_allclose(setup.penalty, P * 4.0, rtol=1e-6)
    replay = DeviceReplay(load_dataset(str(data)), "cpu", penalty=setup.penalty)
    np.testing.assert_allclose(replay.penalty.numpy(), P * 4.0, rtol=1e-6)


def test_the_shuffle_control_trains_on_the_tables_values_at_other_rows_and_records_its_seed(hopper, tmp_path):
    """shuffle_penalty_seed: P permuted across transitions (the same values, the geometry gone), one permutation per seed."""
    from geo_data.table import read_table
    from trainer.setup import prepare, with_stored

    data, table, tiny = hopper
    run = tmp_path / "run"
    result = invoke("--penalties", table, "--set", "geo-iql.shuffle_penalty_seed=3", "--steps", 1, "--env", "none",
                    "--config", tiny, "--out", run, "--no-progress")
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["settings"]["shuffle_penalty_seed"] == 3
    P = read_table(table).penalty

    def shuffled(seed: int) -> np.ndarray:
        return prepare(TrainConfig(penalties=str(table), env="none", config=str(tiny),
                                   overrides=(f"geo-iql.shuffle_penalty_seed={seed}",))).penalty

    plain = prepare(TrainConfig(penalties=str(table), env="none", config=str(tiny))).penalty
    np.testing.assert_allclose(plain, P, rtol=1e-6)
    three = shuffled(3)
    np.testing.assert_allclose(np.sort(three), np.sort(P), rtol=1e-6)  # every value, once
    assert np.isclose(three, P, rtol=1e-6)[P > 0].mean() < 0.05  # a penalised row keeps its own P by chance only
    assert np.array_equal(shuffled(3), three) and not np.allclose(shuffled(4), three)  # a seed, one permutation
    assert np.array_equal(three, prepare(*with_stored(TrainConfig(resume=str(run)))).penalty)  # a resume keeps it


def test_no_scale_penalty_subtracts_p_after_the_reward_scale_and_is_recorded(hopper, tmp_path):
    """--no-scale-penalty: r' = c·r − P (the paper's Algorithm 1 on CORL's normalised batches), in config.json."""
    from trainer.setup import prepare

    data, table, tiny = hopper
    runs = {}
    for flag in ("--scale-penalty", "--no-scale-penalty"):
        runs[flag] = tmp_path / flag
        result = invoke("--penalties", table, flag, "--steps", 1, "--env", "none", "--config", tiny, "--out", runs[flag], "--no-progress",
                        "--set", "common.normalize_reward=true")
        assert result.exit_code == 0, result.output
    settings = {flag: json.loads((run / "config.json").read_text())["settings"] for flag, run in runs.items()}
    assert settings["--scale-penalty"]["scale_penalty"] is True and settings["--no-scale-penalty"]["scale_penalty"] is False
    setup = prepare(TrainConfig(penalties=str(table), env="none", config=str(tiny), scale_penalty=False,
                                overrides=("common.normalize_reward=true",)))
    c = setup.reward_scale
    assert c != 1.0  # a normalised reward: the two forms differ
    replay = DeviceReplay(setup.transitions, "cpu", penalty=setup.penalty, reward_scale=c, scale_penalty=False)
    batch = replay.sample(64, sample_generators([0], "cpu"))
    idx = batch.indices.numpy()
    np.testing.assert_allclose(batch.rewards.numpy(), c * setup.transitions.rewards[idx] - setup.penalty[idx], rtol=1e-5, atol=1e-6)


def test_threads_flag_sets_torch_threads_and_a_resume_keeps_them(hopper, tmp_path, monkeypatch):
    _, table, tiny = hopper
    run = tmp_path / "run"
    torch.set_num_threads(2)
    _interrupt_at(monkeypatch, 2)
    result = invoke("--penalties", table, "--threads", 1, "--steps", 4, "--env", "none", "--config", tiny,
                    "--out", run, "--no-progress", "--device", "cpu")  # fmt: skip
    assert result.exit_code == 128 + signal.SIGINT, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["threads"] == 1 and config["torch_threads"] == 1
    assert torch.get_num_threads() == 2  # restored for whoever called train()
    monkeypatch.undo()
    seen = []
    original = DeviceReplay.sample
    monkeypatch.setattr(DeviceReplay, "sample", lambda self, *a, **k: seen.append(torch.get_num_threads()) or original(self, *a, **k))
    train(TrainConfig(resume=str(run), progress=False))
    assert seen == [1, 1]  # steps 3 and 4, with the run's own thread count
    bad = CliRunner().invoke(main, ["--penalties", str(table), "--threads", "0", "--env", "none"])
    assert bad.exit_code == 2 and "--threads" in bad.output


def _interrupt_at(monkeypatch, step: int) -> None:
    """Deliver SIGINT to this process during step `step` (as Ctrl-C would)."""
    calls = {"n": 0}
    original = DeviceReplay.sample

    def sample(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == step:
            os.kill(os.getpid(), signal.SIGINT)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DeviceReplay, "sample", sample)


@pytest.mark.parametrize("algo", ["geo-iql", "cql"])
def test_resume_continues_exactly(hopper, tmp_path, monkeypatch, algo):
    data, table, tiny = hopper
    common = dict(
        device="cpu",
        penalties=str(table), dataset=str(data), algo=algo, steps=40, seeds=(0, 1), eval_every=20, eval_episodes=1,
        eval_max_steps=40, log_every=5, checkpoint_every=1000, config=str(tiny), progress=False,
    )  # fmt: skip
    straight = train(TrainConfig(out=str(tmp_path / "straight"), **common))
    _interrupt_at(monkeypatch, 23)
    with pytest.raises(KeyboardInterrupt) as stop:  # from Python; geo-train exits 128 + SIGINT
        train(TrainConfig(out=str(tmp_path / "cut"), **common))
    assert stop.value.step == 23
    cut = tmp_path / "cut"
    assert (cut / "checkpoints" / "step_23.pt").is_file()
    assert json.loads((cut / "summary.json").read_text())["steps_done"] == 23
    monkeypatch.undo()
    resumed = train(TrainConfig(resume=str(cut), progress=False))
    assert resumed == cut
    assert read_rows(cut) == read_rows(straight)  # identical losses and evaluations, bit for bit
    summary = json.loads((cut / "summary.json").read_text())
    assert summary["finished"] and summary["steps_done"] == 40


@pytest.mark.parametrize("change", ["dataset", "penalty", "alpha"])
def test_a_resume_over_changed_inputs_is_refused_and_writes_nothing(hopper, tmp_path, monkeypatch, change):
    """A run interrupted at step 2 of 4; then its dataset or its table is changed in place: the resume names the
    changed file and both values, and leaves the run directory as it was."""
    import shutil

    from geo_common.digest import file_sha256
    from geo_data.registry import load_dataset

    data, table, tiny = hopper
    mine, penalties, run = tmp_path / "data.hdf5", tmp_path / "table.parquet", tmp_path / "run"
    shutil.copyfile(data, mine)
    shutil.copyfile(table, penalties)
    _interrupt_at(monkeypatch, 2)
    result = invoke("--penalties", penalties, "--dataset", mine, "--steps", 4, "--checkpoint-every", 1, "--env", "none",
                    "--config", tiny, "--out", run, "--no-progress")  # fmt: skip
    assert result.exit_code == 128 + signal.SIGINT, result.output
    monkeypatch.undo()
    recorded = json.loads((run / "config.json").read_text())
    if change == "dataset":
        changed, before, now = _reward_changed(data, mine), recorded["dataset"]["fingerprint"], load_dataset(str(mine)).fingerprint
    elif change == "penalty":  # the same footer, one P edited
        P = pq.read_table(table).column("penalty").to_numpy().copy()
        P[0] += 1.0
        changed = _with_penalty(table, penalties, P)
        before, now = recorded["table"]["sha256"], file_sha256(penalties)
    else:  # the footer of a table built with another --alpha
        params = {**recorded["table"]["params"], "alpha": recorded["table"]["params"]["alpha"] + 1.0}
        changed = _footer_changed(table, penalties, b"geo.params", json.dumps(params).encode())
        before, now = str(recorded["table"]["params"]), str(params)
    files = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    line = one_error_line(invoke("--resume", run, "--no-progress"))
    assert str(changed) in line and f" {before} " in line and f" {now} " in line, line
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == files


@pytest.mark.slow
def test_sigint_writes_a_checkpoint_and_the_run_resumes(hopper, tmp_path):
    data, table, tiny = hopper
    run = tmp_path / "run"
    cmd = [
        sys.executable, "-c", "from trainer.cli import main; main()", "--dataset", str(data), "--algo", "bc",
        "--steps", "3000", "--log-every", "10", "--env", "none", "--config", str(tiny), "--out", str(run), "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 60
    while time.time() < deadline and not (run / "metrics.csv").is_file() or len(read_rows(run)) < 2:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "Traceback" not in err and "--resume" in err
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["finished"] and 0 < summary["steps_done"] < 3000
    assert (run / "checkpoints" / f"step_{summary['steps_done']}.pt").is_file()
    assert (run / "checkpoints" / "latest.pt").is_file()
    train(TrainConfig(resume=str(run), progress=False))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["steps_done"] == 3000
    steps = [s for (s, _, _, m, _) in read_rows(run) if m == "actor_loss"]
    assert steps == list(range(10, 3001, 10))  # one row per logged step: nothing lost, nothing twice


def test_hopper_medium_replay_normalises_reward_and_penalty_alike(hopper, tmp_path):
    """trainer/configs/hopper-medium-replay.toml: c = 1000/(max − min episode return) scales r and P together."""
    import shutil

    from geo_data.registry import load_dataset
    from geo_data.table import read_table
    from trainer.replay import sample_generators
    from trainer.setup import prepare

    data, table, _ = hopper
    named = tmp_path / "hopper-medium-replay-v2.hdf5"  # same data, so the table's fingerprint still matches
    shutil.copyfile(data, named)
    setup = prepare(TrainConfig(penalties=str(table), dataset=str(named), env="none"))
    t = load_dataset(str(named))
    returns = t.episode_returns()
    assert setup.reward_scale == pytest.approx(1000.0 / (returns.max() - returns.min()))
    assert setup.algo_cfg.deterministic and setup.algo_cfg.tau == 0.001
    P = read_table(table).penalty * (0.3 / 0.1)  # the task file's λ_base = 0.3 over the table's 0.1
    replay = DeviceReplay(t, "cpu", penalty=setup.penalty, reward_scale=setup.reward_scale)
    batch = replay.sample(512, sample_generators([3], "cpu"))
    idx = batch.indices.numpy()
    np.testing.assert_allclose(batch.rewards.numpy(), setup.reward_scale * (t.rewards[idx] - P[idx]), rtol=1e-5, atol=1e-5)


def test_steps_and_eval_every_come_from_the_task_file_unless_flagged(hopper, tmp_path):
    from trainer.setup import prepare

    data, table, _ = hopper
    extra = tmp_path / "short.toml"
    extra.write_text("[common]\nsteps = 1234\neval_every = 321\n")
    setup = prepare(TrainConfig(penalties=str(table), env="none", config=str(extra)))
    assert (setup.cfg.steps, setup.cfg.eval_every) == (1234, 321)
    assert setup.settings.steps == 1234
    flagged = prepare(TrainConfig(penalties=str(table), env="none", config=str(extra), steps=50))
    assert (flagged.cfg.steps, flagged.cfg.eval_every) == (50, 321)
    plain = prepare(TrainConfig(penalties=str(table), env="none"))  # no task file: the paper's protocol
    assert (plain.cfg.steps, plain.cfg.eval_every) == (1_000_000, 5_000)


def _with_penalty(table: Path, out: Path, penalty: np.ndarray) -> Path:
    """A copy of `table` (footer and all) with another penalty column."""
    t = pq.read_table(table)
    pq.write_table(t.set_column(t.column_names.index("penalty"), "penalty", pa.array(penalty, pa.float32())), out)
    return out


def test_a_table_with_nan_penalties_is_refused(hopper, tmp_path):
    _, table, tiny = hopper
    P = pq.read_table(table).column("penalty").to_numpy().copy()
    P[[3, 10, 20]] = np.nan
    bad = _with_penalty(table, tmp_path / "nan.parquet", P)
    line = one_error_line(invoke("--penalties", bad, "--steps", 2, "--env", "none", "--config", tiny, "--out", tmp_path / "never"))
    assert str(bad) in line and "3 NaN penalties" in line
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_lambda_base_must_be_finite_and_non_negative(hopper, tmp_path, value):
    _, table, tiny = hopper
    line = one_error_line(invoke("--penalties", table, "--lambda-base", value, "--steps", 2, "--env", "none",
                                 "--config", tiny, "--out", tmp_path / "never"))  # fmt: skip
    assert "--lambda-base" in line and value in line
    assert not (tmp_path / "never").exists()


def test_a_non_finite_loss_stops_the_run_unfinished(hopper, tmp_path, monkeypatch):
    _, table, tiny = hopper
    calls = {"n": 0}
    original = DeviceReplay.sample

    def sample(self, *args, **kwargs):  # NaN rewards from step 3: the losses of step 3 are NaN, seen at step 4
        calls["n"] += 1
        batch = original(self, *args, **kwargs)
        if calls["n"] >= 3:
            batch.rewards = torch.full_like(batch.rewards, float("nan"))
        return batch

    monkeypatch.setattr(DeviceReplay, "sample", sample)
    run = tmp_path / "run"
    result = invoke("--penalties", table, "--steps", 10, "--log-every", 2, "--checkpoint-every", 2, "--env", "none",
                    "--config", tiny, "--out", run, "--no-progress")  # fmt: skip
    line = one_error_line(result)
    assert result.exit_code == 2 and "non-finite loss" in line and "at step 3" in line
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["finished"] and summary["steps_done"] == 4
    assert summary["stopped"].startswith("non-finite loss ") and summary["stopped"].endswith(" at step 3")
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.pt", "step_2.pt"]  # no NaN state saved


def _at_iql_update(monkeypatch, n: int, effect) -> None:
    """IQL's update as it is, but `effect(algo, losses)` after its n-th call (steps count from 1)."""
    from trainer.algos.iql import IQL

    calls = {"n": 0}
    original = IQL.update

    def update(self, batch):
        calls["n"] += 1
        losses = original(self, batch)
        if calls["n"] == n:
            effect(self, losses)
        return losses

    monkeypatch.setattr(IQL, "update", update)


def _nan_q_loss_at_step_3(monkeypatch) -> None:
    """IQL's update reports a NaN q_loss for seed 1 at step 3 only, finite losses before and after."""

    def nan_q_loss(algo, losses):
        losses["q_loss"] = losses["q_loss"].clone()
        losses["q_loss"][1] = float("nan")

    _at_iql_update(monkeypatch, 3, nan_q_loss)


def _huge_rewards(data: Path, out: Path) -> list[str]:
    """Rewards of 1e20, finite in float32: the squared TD error of the first update is not."""
    with h5py.File(data) as src, h5py.File(out, "w") as dst:
        for key in src:
            dst[key] = src[key][()] * np.float32(1e20) if key == "rewards" else src[key][()]
    return ["--dataset", str(out), "--algo", "iql"]


@pytest.mark.parametrize("cause, first, seeds", [("nan at step 3", 3, "1"), ("huge rewards", 1, "0,1")])
def test_a_non_finite_loss_between_log_steps_stops_the_run_before_its_checkpoint(hopper, tmp_path, monkeypatch, cause, first, seeds):
    """20 steps, --log-every left at 1000: the host looks at step 2 (a checkpoint) and names the first bad step."""
    from trainer.run import non_finite

    data, table, tiny = hopper
    if cause == "huge rewards":
        inputs = _huge_rewards(data, tmp_path / "huge.hdf5")
    else:
        _nan_q_loss_at_step_3(monkeypatch)
        inputs = ["--penalties", str(table)]
    run = tmp_path / "run"
    result = invoke(*inputs, "--steps", 20, "--seeds", "0,1", "--checkpoint-every", 2, "--env", "none",
                    "--config", tiny, "--out", run, "--no-progress")  # fmt: skip
    line = one_error_line(result)
    assert result.exit_code == 2 and f"non-finite loss q_loss at step {first} (seeds {seeds})" in line and str(run) in line, line
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["finished"] and summary["stopped"] == f"non-finite loss q_loss at step {first}"
    saved = sorted((run / "checkpoints").iterdir())
    assert [p.name for p in saved] == (["latest.pt", "step_2.pt"] if first == 3 else [])
    assert not any(non_finite(torch.load(p, weights_only=True)) for p in saved)


def test_finite_losses_then_a_non_finite_weight_write_no_checkpoint(hopper, tmp_path, monkeypatch):
    """The last update leaves a NaN weight behind finite losses: the final checkpoint is refused, the one before kept."""
    _, table, tiny = hopper

    def nan_weight(algo, losses):
        with torch.no_grad():
            next(algo.actor.parameters()).view(-1)[0] = float("nan")

    _at_iql_update(monkeypatch, 4, nan_weight)
    run = tmp_path / "run"
    result = invoke("--penalties", table, "--steps", 4, "--checkpoint-every", 2, "--env", "none", "--config", tiny,
                    "--out", run, "--no-progress")  # fmt: skip
    line = one_error_line(result)
    assert result.exit_code == 2 and "non-finite weights at step 4 (actor." in line, line
    assert not json.loads((run / "summary.json").read_text())["finished"]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.pt", "step_2.pt"]


def test_geo_iql_at_lambda_zero_is_iql_exactly(hopper, tmp_path):
    """λ_base = 0 makes r' = c·r: the same code on the same reward, so every logged number must match IQL's."""
    data, table, tiny = hopper
    common = dict(device="cpu", penalties=str(table), dataset=str(data), steps=30, seeds=(0, 1), env="none", log_every=10,
                  config=str(tiny), progress=False)
    iql = train(TrainConfig(algo="iql", out=str(tmp_path / "iql"), **common))
    geo = train(TrainConfig(algo="geo-iql", lambda_base=0.0, out=str(tmp_path / "geo0"), **common))
    assert read_rows(geo) == read_rows(iql)
    geo_default = train(TrainConfig(algo="geo-iql", out=str(tmp_path / "geo"), **common))
    assert read_rows(geo_default) != read_rows(iql)  # the table's own λ_base does change the run


# -- damaged files: one error line naming the file ------------------------------------------------------------


def _footer_changed(table: Path, out: Path, key: bytes, value: bytes) -> Path:
    t = pq.read_table(table)
    pq.write_table(t.replace_schema_metadata({**t.schema.metadata, key: value}), out)
    return out


def _no_lambda_base(table: Path, out: Path) -> Path:
    params = json.loads(pq.read_schema(table).metadata[b"geo.params"])
    del params["lambda_base"]
    return _footer_changed(table, out, b"geo.params", json.dumps(params).encode())


def _pages_damaged(table: Path, out: Path) -> Path:
    md = pq.read_metadata(table)
    chunk = md.row_group(0).column(md.schema.names.index("penalty"))
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    raw = bytearray(table.read_bytes())
    raw[start:start + 16] = b"\xff" * 16
    out.write_bytes(bytes(raw))
    return out


@pytest.mark.parametrize("damage, expect", [
    (lambda t, o: _footer_changed(t, o, b"geo.stats", b'{"n": 3000, '), "geo.stats is not valid JSON"),
    (_no_lambda_base, "geo.params has no lambda_base"),
    (_pages_damaged, "data is unreadable, the file is damaged"),
])
def test_a_damaged_table_ends_in_one_error_line_naming_it(hopper, tmp_path, damage, expect):
    _, table, tiny = hopper
    bad = damage(Path(table), tmp_path / "bad.parquet")
    line = one_error_line(invoke("--penalties", bad, "--steps", 2, "--env", "none", "--config", tiny,
                                 "--out", tmp_path / "never", "--no-progress"))  # fmt: skip
    assert str(bad) in line and expect in line
    assert not (tmp_path / "never").exists()


@pytest.fixture(scope="module")
def short_run(hopper, tmp_path_factory):
    """A finished 4-step run with checkpoints at steps 2 and 4, and its metrics rows; tests copy it."""
    _, table, tiny = hopper
    run = tmp_path_factory.mktemp("short") / "run"
    result = invoke("--penalties", table, "--steps", 4, "--log-every", 1, "--checkpoint-every", 2, "--env", "none",
                    "--config", tiny, "--out", run, "--no-progress")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.pt", "step_2.pt", "step_4.pt"]
    assert not (run / ".lock").exists()  # released on a normal exit
    return run, read_rows(run)


def _copy_run(short_run, tmp_path) -> Path:
    """A copy of the short run as one stopped between its last checkpoint and its summary: a resume continues it
    (a finished run's resume is read-only, issue 44)."""
    import shutil

    run = Path(shutil.copytree(short_run[0], tmp_path / "run"))
    summary = run / "summary.json"
    summary.write_text(json.dumps({**json.loads(summary.read_text()), "finished": False}))
    return run


class _Code:
    """Pickles as a call: what weights_only=True refuses to unpickle (a harmless os.getpid here)."""

    def __reduce__(self):
        return (os.getpid, ())


DAMAGED_CHECKPOINTS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "junk": lambda p: p.write_bytes(b"not a checkpoint\n" * 64),
    "empty": lambda p: p.write_bytes(b""),
    "code": lambda p: torch.save({**torch.load(p, weights_only=True), "payload": _Code()}, p),  # never unpickled
}


@pytest.mark.parametrize("damage", list(DAMAGED_CHECKPOINTS))
def test_resume_with_every_checkpoint_damaged_ends_in_one_error_line(short_run, tmp_path, damage):
    run = _copy_run(short_run, tmp_path)
    for path in (run / "checkpoints").iterdir():
        DAMAGED_CHECKPOINTS[damage](path)
    result = invoke("--resume", run, "--no-progress")
    line = one_error_line(result)
    assert result.exit_code == 2 and str(run / "checkpoints" / "latest.pt") in line and "damaged" in line
    assert read_rows(run) == short_run[1] and not (run / ".lock").exists()


@pytest.mark.parametrize("damage", list(DAMAGED_CHECKPOINTS))
def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_intact_step(short_run, tmp_path, damage):
    run = _copy_run(short_run, tmp_path)
    DAMAGED_CHECKPOINTS[damage](run / "checkpoints" / "latest.pt")
    DAMAGED_CHECKPOINTS["truncated"](run / "checkpoints" / "step_4.pt")
    result = invoke("--resume", run, "--no-progress")
    assert result.exit_code == 0, result.output
    warnings_ = [line for line in result.output.splitlines() if line.startswith("warning: ")]
    assert len(warnings_) == 1, result.output
    assert str(run / "checkpoints" / "latest.pt") in warnings_[0] and str(run / "checkpoints" / "step_2.pt") in warnings_[0]
    assert read_rows(run) == short_run[1]  # steps 3 and 4 again, exactly as the first time
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["steps_done"] == 4
    from trainer.run import RunDir

    assert RunDir(run).load_latest("cpu")[1]["step"] == 4  # rewritten intact


@pytest.mark.parametrize("content", ['{"train": {"steps": ', "", "[1, 2]", '{"train": {}}', b"\x80\x81\x00"])
def test_resume_with_a_damaged_config_json_ends_in_one_error_line(short_run, tmp_path, content):
    run = _copy_run(short_run, tmp_path)
    config = run / "config.json"
    config.write_bytes(content if isinstance(content, bytes) else content.encode())
    line = one_error_line(invoke("--resume", run, "--no-progress"))
    assert str(config) in line and "cannot be resumed" in line
    assert read_rows(run) == short_run[1]


@pytest.mark.parametrize("damage", ["missing", "junk header", "junk step"])
def test_resume_with_a_damaged_metrics_csv_ends_in_one_error_line(short_run, tmp_path, damage):
    run = _copy_run(short_run, tmp_path)
    metrics = run / "metrics.csv"
    if damage == "missing":
        metrics.unlink()
    elif damage == "junk header":
        metrics.write_text("not,a,metrics,file\n1,2,3,4\n")
    else:
        metrics.write_text("step,seed,phase,metric,value\nfour,0,train,q_loss,1.0\n")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    line = one_error_line(invoke("--resume", run, "--no-progress"))
    assert str(metrics) in line
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before and not (run / ".lock").exists()


# -- run directories are exclusive -------------------------------------------------------------------------


def test_a_run_directory_in_use_is_refused(hopper, short_run, tmp_path):
    from trainer.run import RunDir

    _, table, tiny = hopper
    run = _copy_run(short_run, tmp_path)
    with RunDir(run).lock():
        assert (run / ".lock").read_text().split()[0] == str(os.getpid())
        line = one_error_line(invoke("--resume", run, "--no-progress"))
        assert f"{run} is in use by pid {os.getpid()}" in line
        line = one_error_line(invoke("--penalties", table, "--steps", 2, "--env", "none", "--config", tiny, "--out", run,
                                     "--no-progress"))  # fmt: skip
        assert "is in use by pid" in line
        assert read_rows(run) == short_run[1]
    assert not (run / ".lock").exists()
    assert invoke("--resume", run, "--no-progress").exit_code == 0


HOLDER = "import sys\nfrom trainer.runlock import RunLock\nwith RunLock(sys.argv[1]):\n    print('locked', flush=True)\n    sys.stdin.read()\n"


@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_a_lock_is_removed_on_sigterm_and_a_killed_owners_lock_taken_over(short_run, tmp_path, how):
    run = _copy_run(short_run, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, cwd=Path(__file__).parents[1], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        assert holder.stdout.readline().strip() == "locked"
        line = one_error_line(invoke("--resume", run, "--no-progress"))
        assert f"{run} is in use by pid {holder.pid}" in line
        holder.send_signal(getattr(signal, how))
        holder.wait(timeout=30)
    finally:
        holder.kill()
        holder.wait()
    assert (run / ".lock").exists() == (how == "SIGKILL")  # SIGTERM unwinds and removes it; SIGKILL cannot
    result = invoke("--resume", run, "--no-progress")
    assert result.exit_code == 0, result.output
    stale = [line for line in result.output.splitlines() if "stale lock" in line]
    assert len(stale) == (how == "SIGKILL") and all(line.startswith("warning: ") and f"pid {holder.pid}" in line for line in stale)
    assert not (run / ".lock").exists()


def _signal_at(monkeypatch, step: int, sig: int) -> None:
    calls = {"n": 0}
    original = DeviceReplay.sample

    def sample(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == step:
            os.kill(os.getpid(), sig)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DeviceReplay, "sample", sample)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_lock_goes_when_a_signal_stops_the_run(hopper, tmp_path, monkeypatch, sig):
    _, table, tiny = hopper
    run = tmp_path / "run"
    _signal_at(monkeypatch, 2, sig)
    # From Python SIGINT is a KeyboardInterrupt (a notebook's interrupt), SIGTERM SystemExit(128 + 15).
    with pytest.raises(KeyboardInterrupt if sig == signal.SIGINT else SystemExit) as stop:
        train(TrainConfig(device="cpu", penalties=str(table), steps=5, env="none", config=str(tiny), out=str(run), progress=False))
    assert stop.value.signum == sig if sig == signal.SIGINT else stop.value.code == 128 + sig
    assert (run / "checkpoints" / "step_2.pt").is_file() and not (run / ".lock").exists()


def test_a_failed_new_run_leaves_no_folder_and_no_lock(hopper, tmp_path, monkeypatch):
    import trainer.loop as train_mod

    _, table, tiny = hopper
    monkeypatch.setattr(train_mod, "RUNS_ROOT", tmp_path / "runs")
    for out in (None, tmp_path / "out"):  # the default folder, and --out
        args = ["--out", out] if out else []
        line = one_error_line(invoke("--penalties", table, "--steps", 2, "--env", "NoSuchEnv-v0", "--config", tiny,
                                     "--no-progress", *args))  # fmt: skip
        assert "NoSuchEnv-v0" in line
    assert not (tmp_path / "out").exists()
    assert list((tmp_path / "runs" / "hopper-collected" / "geo-iql").iterdir()) == []  # no timestamped folder left


def test_default_run_dirs_are_never_shared(tmp_path, monkeypatch):
    import threading
    from datetime import datetime as real_datetime

    import trainer.run as run_mod

    class Frozen:  # every run starts in the same second
        @staticmethod
        def now(tz=None):
            return real_datetime(2026, 1, 2, 3, 4, 5, tzinfo=tz)

    monkeypatch.setattr(run_mod, "datetime", Frozen)
    got, barrier = [], threading.Barrier(8)

    def start():
        barrier.wait()
        got.append(run_mod.default_run_dir(tmp_path, "data", "iql"))

    threads = [threading.Thread(target=start) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got)) == 8 and all(p.is_dir() for p in got)
    assert sorted(p.name for p in got) == sorted(["20260102-030405"] + [f"20260102-030405-{i}" for i in range(1, 8)])


# ---------------------------------------------------------------- filesystem errors (issue 13, item 5)


def _tiny_run(hopper, *args):
    _, table, tiny = hopper
    return invoke("--penalties", table, "--steps", 4, "--log-every", 1, "--checkpoint-every", 2, "--env", "none",
                  "--config", tiny, "--no-progress", *args)  # fmt: skip


def test_a_read_only_run_directory_is_one_error_line(hopper, tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    existing = ro / "existing"
    existing.mkdir()
    read_only(monkeypatch, ro)
    for out in (ro / "run", existing):
        line = one_error_line(_tiny_run(hopper, "--out", out))
        assert line.startswith(f"error: cannot write {out}") and "read-only file system" in line, line
    assert [p.name for p in ro.iterdir()] == ["existing"] and list(existing.iterdir()) == []


def test_a_run_directory_under_a_file_is_one_error_line(hopper, tmp_path, monkeypatch):
    import trainer.loop as train_mod

    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file\n")
    line = one_error_line(_tiny_run(hopper, "--out", blocker / "run"))
    assert f"({blocker} is a file, not a folder)" in line, line
    # (--out FILE itself: click's own "is a file" usage error)
    monkeypatch.setattr(train_mod, "RUNS_ROOT", blocker / "runs")  # the default place
    line = one_error_line(_tiny_run(hopper))
    assert f"({blocker} is a file, not a folder)" in line and "no run directory could be made" in line, line
    assert blocker.read_text() == "a file\n"


def test_a_full_disk_at_a_checkpoint_stops_the_run_with_one_line(hopper, tmp_path, monkeypatch):
    real_save = torch.save

    def save(obj, path, *args, **kwargs):
        if obj["step"] == 4:  # the second checkpoint: torch's writer reports ENOSPC as a RuntimeError
            raise RuntimeError("[enforce fail at inline_container.cc:595] . PytorchStreamWriter failed writing file "
                               "data/3: file write failed")
        return real_save(obj, path, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    run = tmp_path / "run"
    line = one_error_line(_tiny_run(hopper, "--out", run))
    assert line.startswith(f"error: cannot write {run / 'checkpoints' / 'step_4.pt'} (") and "file write failed" in line
    assert f"the run stopped at step 4; make room (or fix the folder) and continue it with geo-train --resume {run}" in line
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.pt", "step_2.pt"]  # no temp file
    assert not (run / ".lock").exists()
    monkeypatch.setattr(torch, "save", real_save)
    result = invoke("--resume", run, "--no-progress")  # once there is room, the run continues from step 2
    assert result.exit_code == 0, result.output
    assert json.loads((run / "summary.json").read_text())["finished"] is True


def test_a_full_disk_while_appending_metrics_keeps_whole_rows(hopper, tmp_path, monkeypatch):
    import errno

    import trainer.run as run_mod

    run = tmp_path / "run"
    real_open = Path.open
    calls = {"n": 0}

    class Full:
        """metrics.csv opened for appending, on a disk that fills up after 7 bytes of the third append."""

        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, text):
            self.f.write(text[:7])
            self.f.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.f, name)

    def open_(self, mode="r", *args, **kwargs):
        f = real_open(self, mode, *args, **kwargs)
        if self.name == "metrics.csv" and mode == "a":
            calls["n"] += 1
            if calls["n"] == 3:
                return Full(f)
        return f

    monkeypatch.setattr(run_mod.Path, "open", open_)
    line = one_error_line(_tiny_run(hopper, "--out", run))
    assert line.startswith(f"error: cannot write {run / 'metrics.csv'} (no space left on the device); the run stopped at step 3")
    monkeypatch.setattr(run_mod.Path, "open", real_open)
    text = (run / "metrics.csv").read_text()
    assert text.endswith("\n") and {int(r[0]) for r in read_rows(run)} == {1, 2}  # rows of steps 1-2 whole, none of 3


def test_a_run_started_with_relative_paths_resumes_from_any_directory(hopper, tmp_path, monkeypatch):
    """--penalties and --dataset typed relative to where geo-train ran: a resume from another directory finds them by
    what config.json recorded (the table's absolute path, the dataset's where), their contents checked as ever."""
    data, table, tiny = hopper
    monkeypatch.chdir(table.parent)
    relative = dict(penalties=table.name, dataset=os.path.relpath(data), config=os.path.relpath(tiny), steps=30,
                    seeds=(0,), env="none", log_every=5, checkpoint_every=1000, progress=False)
    _interrupt_at(monkeypatch, 12)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(out=str(tmp_path / "cut"), **relative))
    monkeypatch.undo()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert train(TrainConfig(resume=str(tmp_path / "cut"), progress=False)) == tmp_path / "cut"
    assert json.loads((tmp_path / "cut" / "summary.json").read_text())["finished"]


def test_a_resume_is_told_where_its_table_is_now_and_takes_only_the_same_file(hopper, tmp_path, monkeypatch):
    """--resume DIR --penalties PATH: the run's own table moved (a reproduce plan's copy of it, another checkout's
    file) continues the run; another table, or a table for a run trained without one, is one error line."""
    import shutil

    from penalty_builder.build import build_table

    data, table, tiny = hopper
    first = tmp_path / "first" / "hopper.parquet"
    first.parent.mkdir()
    for path in (table, table.with_suffix(".faiss")):
        shutil.copy2(path, first.parent)
    _interrupt_at(monkeypatch, 12)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(penalties=str(first), config=str(tiny), steps=30, seeds=(0,), env="none", log_every=5,
                          checkpoint_every=1000, out=str(tmp_path / "cut"), progress=False))
    monkeypatch.undo()
    moved = tmp_path / "elsewhere" / "hopper.parquet"
    first.parent.rename(moved.parent)
    line = one_error_line(invoke("--resume", tmp_path / "cut", "--no-progress"))
    assert f"{first}: no such penalty table" in line and "--penalties PATH" in line
    other = build_table(str(data), out=tmp_path / "other.parquet", alpha=0.5, index="flat")
    line = one_error_line(invoke("--resume", tmp_path / "cut", "--penalties", other, "--no-progress"))
    assert "a run resumes only on the inputs it started with" in line  # prepare's check of the run's table
    assert json.loads((tmp_path / "cut" / "summary.json").read_text())["steps_done"] < 30  # nothing trained
    _interrupt_at(monkeypatch, 5)  # told where it is now, the run records it: the next resume needs no --penalties
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(resume=str(tmp_path / "cut"), penalties=str(moved), progress=False))
    monkeypatch.undo()
    assert json.loads((tmp_path / "cut" / "config.json").read_text())["table"]["path"] == str(moved)
    done = invoke("--resume", tmp_path / "cut", "--no-progress")
    assert done.exit_code == 0, done.output
    assert json.loads((tmp_path / "cut" / "summary.json").read_text())["finished"]

    _interrupt_at(monkeypatch, 12)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(dataset=str(data), algo="iql", config=str(tiny), steps=30, seeds=(0,), env="none",
                          checkpoint_every=1000, out=str(tmp_path / "plain"), progress=False))
    monkeypatch.undo()
    line = one_error_line(invoke("--resume", tmp_path / "plain", "--penalties", moved, "--no-progress"))
    assert "trained without a penalty table" in line


def test_a_resume_is_told_where_its_dataset_file_is_now_and_takes_only_the_same_data(hopper, tmp_path, monkeypatch):
    import shutil

    data, _, tiny = hopper
    first = tmp_path / "first" / data.name
    first.parent.mkdir()
    shutil.copy2(data, first)
    _interrupt_at(monkeypatch, 12)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(dataset=str(first), algo="iql", config=str(tiny), steps=30, seeds=(0,), env="none",
                          checkpoint_every=1000, out=str(tmp_path / "cut"), progress=False))
    monkeypatch.undo()
    moved = tmp_path / "elsewhere" / data.name
    first.parent.rename(moved.parent)
    line = one_error_line(invoke("--resume", tmp_path / "cut", "--no-progress"))
    assert f"{first}: no such dataset file" in line and "--dataset PATH" in line
    (tmp_path / "other").mkdir()
    other, _ = collected_hopper(tmp_path / "other", 400)  # another dataset of the same shape
    line = one_error_line(invoke("--resume", tmp_path / "cut", "--dataset", other, "--no-progress"))
    assert "has fingerprint" in line and "a run resumes only on the inputs it started with" in line
    done = invoke("--resume", tmp_path / "cut", "--dataset", moved, "--no-progress")
    assert done.exit_code == 0, done.output
    assert json.loads((tmp_path / "cut" / "config.json").read_text())["dataset"]["where"] == str(moved)
    assert json.loads((tmp_path / "cut" / "summary.json").read_text())["finished"]


def test_actions_beyond_a_tanh_actors_reach_are_warned(tmp_path):
    """Every continuous policy here ends in tanh: a dataset whose actions leave [-1, 1] (a pendulum's ±2 torques, a
    discrete index as a number) trains, but not towards those actions: said once, before training."""
    from trainer.setup import warn_out_of_reach
    from geo_data.transitions import Transitions

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(51, 3)).astype(np.float32)
    ends = np.arange(50) % 10 == 9

    def data(actions):
        return Transitions(observations=obs[:-1], actions=actions.astype(np.float32), rewards=np.zeros(50, np.float32),
                           next_observations=obs[1:], terminals=ends, episode_ends=ends, name="box")

    with pytest.warns(UserWarning, match=r"actions range over \[-2, 2\].*tanh-bounded to \[-1, 1\]"):
        warn_out_of_reach(data(np.linspace(-2, 2, 50)[:, None]))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_out_of_reach(data(np.linspace(-1, 1, 50)[:, None]))  # D4RL's box: nothing to say

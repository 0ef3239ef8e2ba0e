"""Values are checked before they reach torch, numpy or gymnasium (trainer/settings.py): a flag, a task file,
--set or a hand-edited config.json out of range is one `error:` line, exit status 2, and nothing written."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_data.table import PenaltyTable, valid_lambda_base
from trainer.algos import algorithm_class
from trainer.cli import main
from trainer.settings import MAX_BATCH, Settings, check_hyperparameters, check_settings
from trainer.setup import TrainConfig, prepare, resolve_hyperparameters

torch.set_num_threads(1)
TINY = "[common]\nbatch_size = 16\n[iql]\nhidden = [8, 8]\n"


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> tuple[Path, Path]:
    """(a small D4RL-layout dataset, a tiny-network task file beside it)."""
    root = tmp_path_factory.mktemp("toy")
    rng = np.random.default_rng(0)
    n = 300
    with h5py.File(root / "toy-v0.hdf5", "w") as f:
        f["observations"] = rng.normal(size=(n, 4)).astype(np.float32)
        f["next_observations"] = rng.normal(size=(n, 4)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"] = np.arange(n) % 50 == 49
        f["timeouts"] = np.zeros(n, bool)
    (root / "tiny.toml").write_text(TINY)
    return root / "toy-v0.hdf5", root / "tiny.toml"


def invoke(*args) -> tuple[int, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.output


def one_error_line(code: int, output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip()]
    assert code == 2 and "Traceback" not in output and len(lines) == 1 and lines[0].startswith("error: "), output
    return lines[0]


def snapshot(*roots: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for root in roots for p in ([root] if root.is_file() else sorted(root.rglob("*"))) if p.is_file()}


@pytest.mark.parametrize(("args", "words"), [
    (["--set", "iql.actor_lr=-0.001"], ["--set iql.actor_lr=-0.001", "actor_lr must be a number > 0"]),
    (["--set", "iql.vf_lr=0"], ["vf_lr must be a number > 0"]),
    (["--set", "iql.hidden=[0, 8]"], ["hidden must be a list of integers >= 1", "[0, 8]"]),
    (["--set", "iql.hidden=[8.5, 8]"], ["hidden must be a list of integers >= 1", "8.5"]),
    (["--set", "iql.discount=1.5"], ["discount must be a number in [0, 1]"]),
    (["--batch-size", "0"], ["--batch-size", "batch_size must be an integer >= 1"]),
    (["--batch-size", str(MAX_BATCH + 1)], ["--batch-size", "batch_size must be an integer >= 1 and <= 16,777,216"]),
    (["--set", "common.batch_size=-3"], ["--set common.batch_size=-3", "batch_size must be"]),
    (["--steps", "0"], ["--steps", "steps must be an integer >= 1"]),
    (["--set", "common.max_episode_steps=0"], ["max_episode_steps must be"]),
    (["--seeds", "-1"], ["--seeds must be distinct integers from 0 to 2**64 - 1", "-1"]),
    (["--seeds", str(2**64)], ["--seeds must be distinct integers", str(2**64)]),
    (["--seeds", "1,1"], ["--seeds must be distinct integers", "1,1"]),
    (["--eval-episodes", "0"], ["--eval-episodes must be >= 1"]),
    (["--eval-max-steps", "0"], ["--eval-max-steps must be >= 1"]),
    (["--lambda-base", "-1"], ["--lambda-base", "lambda_base must be a finite number >= 0", "-1"]),
    (["--set", "common.shuffle_penalty_seed=-1"], ["--set common.shuffle_penalty_seed=-1", "an integer from 0 to", "-1"]),
    (["--set", "common.shuffle_penalty_seed=0.5"], ["shuffle_penalty_seed must be int, got 0.5"]),
])
def test_a_value_out_of_range_is_one_error_line_before_anything_is_written(toy, tmp_path, args, words):
    data, tiny = toy
    before = snapshot(data, tiny)
    line = one_error_line(*invoke("--dataset", data, "--algo", "iql", "--env", "none", "--config", tiny,
                                  "--out", tmp_path / "never", *args))  # fmt: skip
    assert all(w in line for w in words), line
    assert not (tmp_path / "never").exists() and snapshot(data, tiny) == before


@pytest.mark.parametrize("seeds", ["1_0", "0,,1", "0,1,", "0;1"])  # int() reads 1_0 as 10; an empty item hides a lost seed
def test_seeds_are_plain_integers(toy, tmp_path, capsys, seeds):
    from trainer.cli import entry

    data, tiny = toy
    with pytest.raises(SystemExit) as stop:
        entry(["--dataset", str(data), "--algo", "iql", "--env", "none", "--config", str(tiny), "--seeds", seeds,
               "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and f"'{seeds}': expected comma-separated integers" in err, err
    assert not (tmp_path / "never").exists()


def test_a_task_file_value_out_of_range_names_the_file_and_section(toy, tmp_path):
    data, _ = toy
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY + "qf_lr = -1e-4\n")
    line = one_error_line(*invoke("--dataset", data, "--env", "none", "--config", bad, "--out", tmp_path / "never"))
    assert f"{bad} [iql]: qf_lr must be a number > 0, got -0.0001" in line
    assert not (tmp_path / "never").exists()


def test_python_callers_get_a_flags_coercion(toy):
    """TrainConfig's fields go through the task files' coercion: ints where ints belong, numbers as floats."""
    data, tiny = toy
    # TrainConfig refuses a value of the wrong type when it is made (geo_common.fields), before any coercion
    with pytest.raises(UserError, match=r"TrainConfig\(batch_size=16.5\): expected int"):
        prepare(TrainConfig(dataset=str(data), env="none", config=str(tiny), batch_size=16.5))
    with pytest.raises(UserError, match=r"TrainConfig\(steps=True\): expected int"):
        prepare(TrainConfig(dataset=str(data), env="none", config=str(tiny), steps=True))
    setup = prepare(TrainConfig(dataset=str(data), env="none", config=str(tiny), batch_size=np.int64(8)))
    assert type(setup.settings.batch_size) is int and setup.settings.batch_size == 8
    settings = resolve_hyperparameters(TrainConfig(lambda_base=1), "geo-iql", "continuous", "toy").settings  # Geo-IQL's own
    assert type(settings.lambda_base) is float and settings.lambda_base == 1.0


@pytest.fixture
def finished(toy, tmp_path) -> Path:
    data, tiny = toy
    run = tmp_path / "run"
    code, output = invoke("--dataset", data, "--algo", "iql", "--env", "none", "--config", tiny, "--steps", 2,
                          "--checkpoint-every", 1, "--out", run, "--no-progress")  # fmt: skip
    assert code == 0, output
    return run


@pytest.mark.parametrize(("section", "key", "value", "words"), [
    ("hyperparameters", "actor_lr", -1.0, "actor_lr must be a number > 0, got -1.0"),
    ("hyperparameters", "hidden", [0, 8], "hidden must be a list of integers >= 1"),
    ("hyperparameters", "beta", "high", "beta is 'high', not float"),
    ("settings", "batch_size", "16", "batch_size must be int, got '16'"),
    ("settings", "batch_size", 0, "batch_size must be an integer >= 1"),
    ("settings", "lambda_base", -0.5, "lambda_base must be a finite number >= 0, got -0.5"),
    ("settings", "shuffle_penalty_seed", 2**64, "shuffle_penalty_seed must be an integer from 0 to"),
    ("settings", "batch_sise", 16, "settings holds ['batch_sise']"),
    ("train", "seeds", [0, "x"], "seeds is [0, 'x'], not tuple[int, ...]"),
    ("train", "seeds", [-1], "train.seeds must be distinct integers"),
    ("train", "log_every", 0, "train.log_every must be >= 1"),
    ("train", "steps", "many", "steps is 'many', not int | None"),
])
def test_a_hand_edited_config_json_is_refused_on_resume_and_nothing_changes(finished, section, key, value, words):
    config = json.loads((finished / "config.json").read_text())
    config[section][key] = value
    (finished / "config.json").write_text(json.dumps(config, indent=2))
    before = snapshot(finished)
    line = one_error_line(*invoke("--resume", finished))
    assert words in line and "config.json" in line, line
    assert snapshot(finished) == before  # no lock file, no metrics cut, no checkpoint


def test_a_loaded_policy_checks_its_config_json_too(finished):
    from trainer.policy import load_policy

    config = json.loads((finished / "config.json").read_text())
    config["hyperparameters"]["hidden"] = [8, 0]
    (finished / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match=r"config.json: hidden must be a list of integers >= 1, e.g. \[256, 256\], got \[8, 0\]"):
        load_policy(finished)


def test_settings_round_trip_and_keep_an_older_runs_defaults():
    s = Settings(steps=10, batch_size=64, lambda_base=0.3, scale_penalty=False, shuffle_penalty_seed=7)
    assert Settings.from_record(s.to_dict()) == s
    assert list(s.to_dict()) == ["steps", "eval_every", "batch_size", "normalize_reward", "max_episode_steps",
                                 "lambda_base", "scale_penalty", "shuffle_penalty_seed"]
    older = Settings.from_record({"batch_size": 64, "normalize_reward": True, "max_episode_steps": 1000, "lambda_base": None})
    assert older.scale_penalty is True and older.lambda_base is None and older.steps == Settings().steps
    assert older.shuffle_penalty_seed is None
    with pytest.raises(UserError, match="lambda_base must be float, got 'x'"):
        Settings.from_record({"lambda_base": "x"})


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1e-9, True, "0.1", None])
def test_lambda_base_has_one_rule(value):
    assert not valid_lambda_base(value)
    if isinstance(value, float):
        with pytest.raises(UserError, match="--lambda-base: lambda_base must be a finite number >= 0"):
            check_settings(Settings(lambda_base=value), {"lambda_base": "--lambda-base"})


@pytest.mark.parametrize("value", [0, 0.0, 0.3, np.float32(2.5)])
def test_lambda_base_in_range_passes(value):
    assert valid_lambda_base(value)


@pytest.mark.parametrize(("algo", "kind", "field", "value"), [
    ("iql", "continuous", "qf_lr", 0.0), ("iql", "discrete", "hidden", (16, -1)), ("iql", "continuous", "iql_tau", 1.5),
    ("cql", "continuous", "cql_n_actions", 0), ("cql", "continuous", "target_update_period", 0),
    ("cql", "continuous", "cql_temp", 0.0), ("cql", "continuous", "q_hidden", (256, 0)), ("bc", "discrete", "actor_lr", -3e-4),
    ("iql", "continuous", "beta", -3.0), ("cql", "continuous", "cql_alpha", -10.0), ("cql", "discrete", "cql_alpha", -1.0),
    ("cql", "continuous", "alpha_multiplier", -1.0), ("iql", "continuous", "log_std_min", 5.0),  # above log_std_max's 2
])
def test_every_algorithms_config_is_range_checked(algo, kind, field, value):
    cls = algorithm_class(kind, algo).Config
    check_hyperparameters(cls(), {})  # the defaults pass
    with pytest.raises(UserError, match=f"config.json: {field} must be"):
        check_hyperparameters(cls(**{field: value}), {})


def test_a_clamps_bounds_are_in_order_or_named_with_the_other():
    cls = algorithm_class("continuous", "cql").Config
    check_hyperparameters(cls(cql_clip_diff_min=-1.0, cql_clip_diff_max=1.0), {})
    with pytest.raises(UserError, match=r"--set cql.cql_clip_diff_min=2: cql_clip_diff_min must be <= cql_clip_diff_max \(1.0\)"):
        check_hyperparameters(cls(cql_clip_diff_min=2.0, cql_clip_diff_max=1.0), {"cql_clip_diff_min": "--set cql.cql_clip_diff_min=2"})
    iql = algorithm_class("continuous", "iql").Config  # the bound given is the one named, not its default partner
    with pytest.raises(UserError, match=r"--set iql.log_std_max=-30: log_std_max must be >= log_std_min \(-20.0\)"):
        check_hyperparameters(iql(log_std_max=-30.0), {"log_std_max": "--set iql.log_std_max=-30", "log_std_min": "default"})


def _table(lam: float) -> PenaltyTable:
    P = np.array([0.0, 0.5, 2.0], np.float32)
    columns = {"penalty": P, "lambda_adapt": np.full(3, lam * 1.5, np.float32), "density": np.array([0.1, 0.2, 0.3], np.float32)}
    return PenaltyTable(columns, {"params": {"lambda_base": lam, "k": 10}}, Path("t.parquet"))


def test_a_table_rescales_itself_to_another_lambda_base():
    table = _table(0.2)
    assert table.rescaled(None) is table and table.rescaled(0.2) is table
    other = table.rescaled(0.6)
    np.testing.assert_allclose(other.penalty, table.penalty * 3, rtol=1e-6)
    np.testing.assert_allclose(other.columns["lambda_adapt"], table.columns["lambda_adapt"] * 3, rtol=1e-6)
    assert other.columns["density"] is table.columns["density"] and other.penalty.dtype == np.float32
    assert other.lambda_base == 0.6 and other.meta["params"]["k"] == 10 and table.lambda_base == 0.2  # the original kept
    with pytest.raises(UserError, match="t.parquet: a table built with lambda_base = 0 holds no penalty"):
        _table(0.0).rescaled(0.1)


def test_a_table_of_zeros_rescales_to_zeros_and_geo_build_refuses_a_lambda_base_float32_cannot_hold():
    """λ_base 1e-300 built a float32 column of zeros, whose rescale then said 'overflow' (0 × an inf ratio): the
    build is refused in one line now, and zeros rescale to zeros."""
    from penalty_builder import build_penalties
    from test_build import toy

    zeros = PenaltyTable({"penalty": np.zeros(3, np.float32)}, {"params": {"lambda_base": 1e-300}}, Path("t.parquet"))
    assert not zeros.rescaled(0.3).penalty.any()
    with pytest.raises(UserError, match=r"lambda_base 1e-300 is too small for float32: every penalty rounds to 0"):
        build_penalties(toy(), k=5, lambda_base=1e-300, progress=False)


def test_geo_build_refuses_a_lambda_base_whose_penalties_overflow_float32_and_rescaled_checks_its_lambda():
    """λ_base 1e300 wrote a table of infinite penalties (finite footer statistics) that every reader then refused;
    rescaled(−1) gave negative penalties, rescaled(True) ×10, rescaled(nan) said "overflow"."""
    from penalty_builder import build_penalties
    from test_build import toy

    with pytest.raises(UserError, match=r"lambda_base 1e\+300 is too large for float32: penalties overflow"):
        build_penalties(toy(), k=5, lambda_base=1e300, progress=False)
    table = _table(0.2)
    for bad in (-1, True, float("nan"), "0.3", float("inf")):
        with pytest.raises(UserError, match=r"λ_base must be a finite number >= 0"):
            table.rescaled(bad)

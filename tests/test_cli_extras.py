"""geo-train's --set / --print-config, --logger / --run-name, geo-plot, and Minari's own env and reference scores."""
from __future__ import annotations

import csv
import dataclasses
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from geo_data import UserError, minari_store
from geo_data.registry import load_dataset
from trainer import plot
from trainer.algos import algorithm_class
from trainer.cli import main
from trainer.config import resolve
from trainer.loop import TrainConfig, train

from test_geo_train import collected_hopper

torch.set_num_threads(1)
IQL = algorithm_class("continuous", "iql").Config


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collected_hopper(tmp_path_factory.mktemp("extras"), 600)


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_error_line(result) -> str:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def base(data, *extra):
    path, tiny = data
    return ("--dataset", path, "--algo", "iql", "--env", "none", "--steps", 4, "--log-every", 2, "--config", tiny,
            "--no-progress", *extra)  # fmt: skip


# -- item 5: --set and --print-config ---------------------------------------------------------------------------


def test_set_is_layered_last_recorded_and_kept_on_resume(data, tmp_path):
    run = tmp_path / "run"
    result = invoke(*base(data, "--set", "iql.beta=5", "--set", "common.batch_size=16", "--set", "iql.hidden=[16, 16]",
                          "--out", run))  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["hyperparameters"]["beta"] == 5.0 and config["hyperparameters"]["hidden"] == [16, 16]
    assert config["settings"]["batch_size"] == 16  # over the --config file's 64
    assert config["overrides"] == ["iql.beta=5", "common.batch_size=16", "iql.hidden=[16, 16]"]
    assert config["train"]["overrides"] == config["overrides"]
    assert config["config_sources"]["beta"] == "--set iql.beta=5"
    assert config["config_sources"]["steps"] == "--steps"
    assert config["config_sources"]["iql_tau"] == "default"
    # A resume keeps them and refuses new ones, like other flags.
    error = one_error_line(invoke("--resume", run, "--set", "iql.beta=1"))
    assert "drop --set" in error
    result = invoke("--resume", run, "--print-config")
    assert result.exit_code == 0 and "--set iql.beta=5" in result.output, result.output


@pytest.mark.parametrize("override, expect", [
    ("iql.betta=5", "'betta' is neither a trainer setting nor a iql hyperparameter"),
    ("common.bach_size=5", "'bach_size' is neither"),
    ("iqll.beta=5", "no section [iqll]"),
    ("cql.alpha=5", "a iql run does not read [cql]"),
    ("iql.deterministic=1", "deterministic must be bool"),
    ("iql.hidden=64", "hidden must be a list"),
    ("iql.beta=high", "beta must be float"),
    ("iql.beta=nan", "beta must be a finite number, got nan"),  # TOML's nan: it trained until the loss was NaN
    ("iql.tau=inf", "tau must be a finite number, got inf"),
    ("beta=5", "expected SECTION.KEY=VALUE"),
    ("iql.beta=", "expected SECTION.KEY=VALUE"),
])  # fmt: skip
def test_set_mistakes_are_the_task_files_errors(override, expect):
    with pytest.raises(UserError, match=expect.replace("[", r"\[").replace("]", r"\]")):
        resolve("iql", IQL, "hopper-medium-replay-v2", overrides=(override,))


def test_an_infinite_default_may_stay_infinite():
    from trainer.algos import algorithm_class

    CQL = algorithm_class("continuous", "cql").Config
    r = resolve("cql", CQL, "hopper-medium-replay-v2", overrides=("cql.cql_clip_diff_max=inf",))
    assert r.algo_cfg.cql_clip_diff_max == float("inf")
    with pytest.raises(UserError, match="cql_clip_diff_max must be a finite number, got nan"):
        resolve("cql", CQL, "hopper-medium-replay-v2", overrides=("cql.cql_clip_diff_max=nan",))


def test_set_values_are_toml_and_a_flag_conflict_is_an_error():
    r = resolve("geo-iql", IQL, "hopper-medium-replay-v2", overrides=("iql.deterministic=false", "geo-iql.lambda_base=1",
                                                                      "iql.tau=1e-2"))  # fmt: skip
    assert (r.algo_cfg.deterministic, r.settings.lambda_base, r.algo_cfg.tau) == (False, 1.0, 0.01)
    assert r.sources["tau"] == "--set iql.tau=1e-2" and r.sources["normalize_reward"].endswith("hopper-medium-replay.toml [iql]")
    with pytest.raises(UserError, match="--batch-size and --set common.batch_size=8 both set batch_size"):
        resolve("iql", IQL, "hopper-medium-replay-v2", flags={"batch_size": 32}, overrides=("common.batch_size=8",))


def test_a_bad_set_is_one_error_line(data, tmp_path):
    assert "betta" in one_error_line(invoke(*base(data, "--set", "iql.betta=5", "--out", tmp_path / "run")))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text, expect", [
    ("[common]\nbatch_sise = 64\n", "[common] 'batch_sise' is neither a trainer setting nor any algorithm's hyperparameter"),
    ("[iql]\nbetta = 5.0\n", "[iql] 'betta' is neither a trainer setting nor a iql hyperparameter"),
    ("[cql]\nbatch_sise = 64\n", "[cql] 'batch_sise' is neither a trainer setting nor any algorithm's hyperparameter"),  # not this run's
    ("[commn]\nbatch_size = 64\n", "no section [commn] (known: common, iql, geo-iql, bc, cql)"),
])  # fmt: skip
def test_a_typo_in_a_config_file_is_one_error_line_naming_file_section_and_key(data, tmp_path, text, expect):
    typo = tmp_path / "typo.toml"
    typo.write_text(text)
    line = one_error_line(invoke("--dataset", data[0], "--algo", "iql", "--env", "none", "--steps", 4, "--config", typo,
                                 "--out", tmp_path / "run", "--no-progress"))  # fmt: skip
    assert line.startswith(f"error: {typo.resolve()}: {expect}"), line
    assert "section" in expect or ("batch_size" in line and "iql_tau" in line)  # the valid keys listed
    assert not (tmp_path / "run").exists()
    typo.write_text("[common]\ndiscount = 0.9\n")  # a key of other algorithms (IQL's, CQL's): a BC run skips it
    assert resolve("bc", algorithm_class("continuous", "bc").Config, "hopper-collected", typo).files[-1] == str(typo.resolve())


def test_a_configs_folder_without_the_task_files_is_one_error_line(data, tmp_path, monkeypatch):
    folder = tmp_path / "configs"
    folder.mkdir()
    monkeypatch.setenv("GEO_CONFIGS_DIR", str(folder))
    line = one_error_line(invoke(*base(data, "--out", tmp_path / "run")))
    assert f"{folder.resolve()} holds neither hopper-collected.toml nor default.toml" in line and "$GEO_CONFIGS_DIR" in line
    assert not (tmp_path / "run").exists()
    (folder / "default.toml").write_text("[common]\nbatch_size = 16\n")
    assert resolve("iql", IQL, "hopper-collected").files == [str(folder.resolve() / "default.toml")]


def test_print_config_names_each_source_and_trains_nothing(data, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke(*base(data, "--set", "iql.beta=5", "--print-config"))
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == "iql on hopper-collected"
    assert lines[1] == f"dataset: {data[0]}"  # the file it trains on (a resume's: where it found it)
    line = {ln.split("=")[0].strip(): ln for ln in lines if " = " in ln}
    assert line["beta"].split("#")[1].strip() == "--set iql.beta=5" and "= 5.0" in line["beta"]
    assert line["hidden"].endswith(f"# {data[1]} [iql]") and "[32, 32]" in line["hidden"]
    assert line["steps"].endswith("# --steps") and line["iql_tau"].endswith("# default")
    assert not (tmp_path / "artifacts").exists()


# -- item 4: --logger, --run-name, geo-plot ---------------------------------------------------------------------


def test_run_name_names_the_default_run_directory(data, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert invoke(*base(data, "--run-name", "beta5")).exit_code == 0
    run = tmp_path / "artifacts/runs/hopper-collected/iql/beta5"
    assert (run / "config.json").is_file() and json.loads((run / "config.json").read_text())["train"]["run_name"] == "beta5"
    assert "--run-name" in one_error_line(invoke(*base(data, "--run-name", "beta5")))  # taken: never shared
    assert "plain folder name" in one_error_line(invoke(*base(data, "--run-name", "a/b")))
    assert "--out" in one_error_line(invoke(*base(data, "--run-name", "x", "--out", tmp_path / "o")))


def test_seed_is_the_singular_of_seeds(data, tmp_path):
    """geo-export takes --seed; geo-train takes it too for one seed (issue 21.7)."""
    assert invoke(*base(data, "--seed", 3, "--out", tmp_path / "run")).exit_code == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["seeds"] == [3]
    assert "not both" in one_error_line(invoke(*base(data, "--seed", 3, "--seeds", "1,2", "--out", tmp_path / "other")))
    assert "drop --seed" in one_error_line(invoke("--resume", tmp_path / "run", "--seed", 4))
    assert "--seed INTEGER" in invoke("--help").output


def test_tensorboard_without_the_package_is_one_error_line(data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard → ImportError
    monkeypatch.delitem(sys.modules, "torch.utils.tensorboard", raising=False)
    error = one_error_line(invoke(*base(data, "--logger", "csv,tensorboard", "--out", tmp_path / "run")))
    assert "pip install '.[tensorboard]'" in error and "not on PyPI" in error and not (tmp_path / "run").exists()
    assert "unknown mlflow" in CliRunner().invoke(main, ["--logger", "mlflow"]).output
    monkeypatch.setitem(sys.modules, "wandb", None)
    error = one_error_line(invoke(*base(data, "--logger", "wandb", "--out", tmp_path / "run")))
    assert "pip install wandb" in error and "'.[wandb]'" in error and not (tmp_path / "run").exists()


def test_tensorboard_gets_what_metrics_csv_gets(data, tmp_path, monkeypatch):
    import trainer.loggers as loggers_module

    events = []

    class Writer:  # torch.utils.tensorboard.SummaryWriter's calls, recorded
        def __init__(self, log_dir, purge_step=None, flush_secs=120):
            self.log_dir = Path(log_dir)
            self.file_writer = types.SimpleNamespace(add_summary=lambda summary: None)  # the hyperparameters
            events.append(("open", self.log_dir.name, purge_step))

        def add_scalar(self, tag, value, step):
            events.append((self.log_dir.name, tag, step, value))

        def flush(self):
            pass

        def close(self):
            events.append(("close", self.log_dir.name, None))

    monkeypatch.setattr(loggers_module, "tensorboard_writer", lambda: Writer)
    # The HParams summaries need the tensorboard package too; this test is about the scalars (the hyperparameters'
    # own test runs where the package is installed), so they are faked alike: the test runs without the extra.
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard.summary", types.SimpleNamespace(hparams=lambda hp, metrics: []))
    run = tmp_path / "run"
    assert invoke(*base(data, "--logger", "tensorboard", "--seeds", "0,3", "--out", run)).exit_code == 0
    assert json.loads((run / "config.json").read_text())["train"]["logger"] == ["csv", "tensorboard"]
    with (run / "metrics.csv").open() as f:
        rows = {(f"seed_{r['seed']}", f"{r['phase']}/{r['metric']}", int(r["step"]), float(r["value"])) for r in csv.DictReader(f)}
    scalars = {e for e in events if e[0].startswith("seed_")}
    assert scalars == rows and len(rows) > 0
    assert ("open", "seed_3", None) in events and ("close", "seed_3", None) in events


def test_tensorboard_records_the_runs_hyperparameters_per_seed(data, tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra: pip install tensorboard")
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    run = tmp_path / "run"
    assert invoke(*base(data, "--logger", "tensorboard", "--seeds", "0,3", "--set", "iql.beta=5", "--out", run)).exit_code == 0
    config = json.loads((run / "config.json").read_text())
    for seed in (0, 3):
        found = {}
        for path in sorted((run / "tensorboard" / f"seed_{seed}").glob("events.out.tfevents.*")):
            for event in EventFileLoader(str(path)).Load():
                for value in event.summary.value:
                    if value.metadata.plugin_data.plugin_name == "hparams":
                        info = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                        if info.HasField("session_start_info"):
                            found = {k: v.WhichOneof("kind") and getattr(v, v.WhichOneof("kind"))
                                     for k, v in info.session_start_info.hparams.items()}
        assert found["hyperparameters.beta"] == 5.0 and found["seed"] == seed
        assert found["train.algo"] == "iql" and found["settings.batch_size"] == config["settings"]["batch_size"]
        assert found["hyperparameters.hidden"] == str(config["hyperparameters"]["hidden"])  # a list: text


def test_wandb_offline_gets_the_metrics_and_hyperparameters_of_each_seed(data, tmp_path, monkeypatch):
    """A real W&B run per seed, offline (no network, no account); what each was given is recorded on the way in, and
    its own transaction log (run-*.wandb, which W&B would sync later) holds it."""
    wandb = pytest.importorskip("wandb", reason="the wandb extra: pip install wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_PROJECT", "tests")
    given, logged = {}, set()
    real_init = wandb.init

    def init(**kwargs):
        run = real_init(**kwargs)
        given[kwargs["config"]["seed"]] = kwargs
        real_log, seed = run.log, kwargs["config"]["seed"]
        run.log = lambda values, step: logged.update((seed, k, step, v) for k, v in values.items()) or real_log(values, step=step)
        return run

    monkeypatch.setattr(wandb, "init", init)
    run = tmp_path / "run"
    assert invoke(*base(data, "--logger", "wandb", "--seeds", "0,3", "--set", "iql.beta=5", "--out", run)).exit_code == 0
    with (run / "metrics.csv").open() as f:
        rows = {(int(r["seed"]), f"{r['phase']}/{r['metric']}", int(r["step"]), float(r["value"])) for r in csv.DictReader(f)}
    assert logged == rows and len(rows) > 0
    assert {given[s]["group"] for s in (0, 3)} == {"run"} and given[3]["name"] == "seed_3" and given[3]["project"] == "tests"
    assert given[3]["config"]["hyperparameters.beta"] == 5.0 and given[3]["config"]["train.algo"] == "iql"
    wandb.teardown()  # the W&B service writes the logs apart from this process: it has flushed them once it stops
    for seed in (0, 3):
        (log,) = (run / "wandb").glob(f"offline-run-*-seed{seed}/run-*-seed{seed}.wandb")
        content = log.read_bytes()
        assert b"hyperparameters.beta" in content and b"train/q_loss" in content


def _fake_run(path: Path, curves: dict[int, list[float]], algo="iql", metric="score") -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"train": {"algo": algo}, "hyperparameters": {}, "settings": {},
                                                  "config_files": []}))  # every section geo-train writes: a run directory
    with (path / "metrics.csv").open("w") as f:
        f.write("step,seed,phase,metric,value\n")
        for seed, values in curves.items():
            for i, v in enumerate(values):
                f.write(f"{100 * (i + 1)},{seed},eval,{metric},{v}\n{100 * (i + 1)},{seed},train,q_loss,1.0\n")
    return path


def test_geo_plot_draws_mean_and_band_over_seeds(tmp_path):
    a = _fake_run(tmp_path / "a", {0: [1.0, 2.0, 3.0], 1: [3.0, 4.0, 5.0]})
    b = _fake_run(tmp_path / "b", {0: [0.0, 1.0]}, algo="bc")
    steps, values, seeds = plot.curve(a, "score")
    mean, low, high = plot.band(values, "std")
    np.testing.assert_allclose(mean, [2, 3, 4])
    np.testing.assert_allclose(high - mean, np.std([1, 3], ddof=1))
    assert list(steps) == [100, 200, 300] and seeds == [0, 1]
    out = tmp_path / "fig.png"
    result = CliRunner().invoke(plot.main, [str(a), str(b), "--metric", "score", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = CliRunner().invoke(plot.main, [str(a)])  # default: <first RUN>/score.png
    assert result.exit_code == 0 and (a / "score.png").is_file()
    for inside in (b / "a.png", a / "checkpoints" / "a.png"):  # another run's folder, a run's checkpoints/: never
        result = CliRunner().invoke(plot.main, [str(a), "--out", str(inside)])
        assert result.exit_code == 2 and "is inside the run directory" in result.output and not inside.exists()
    result = CliRunner().invoke(plot.main, [str(a), "--metric", "scor"])
    assert result.exit_code == 2 and "error: " in result.output and "score" in result.output
    assert "not a geo-train run" in CliRunner().invoke(plot.main, [str(tmp_path / "nope")]).output


def test_geo_plots_legend_tells_runs_of_one_folder_name_apart(tmp_path):
    low, high = (_fake_run(tmp_path / f"lam{v}" / "run", {0: [1.0, 2.0]}) for v in ("0.1", "0.3"))
    other = _fake_run(tmp_path / "x" / "bc", {0: [1.0, 2.0]}, algo="bc")
    assert plot.labels([low, high]) == ["iql lam0.1/run", "iql lam0.3/run"]
    assert plot.labels([low, other]) == ["iql run", "bc bc"]  # apart already: the folder names alone
    assert len(set(plot.labels([low, low]))) == 1  # one run given twice stays one name (no loop without end)


def test_geo_plot_defaults_to_a_sepsis_runs_own_metric(tmp_path):
    run = _fake_run(tmp_path / "sepsis", {0: [0.78, 0.79], 1: [0.785, 0.795]}, metric="true_survival")
    result = CliRunner().invoke(plot.main, [str(run)])
    assert result.exit_code == 0, result.output
    assert (run / "true_survival.png").is_file()
    assert plot.default_metric(run, "train") == "q_loss"


# -- item 7: Minari's own env and reference scores --------------------------------------------------------------


def test_minari_metadata_gives_the_eval_env_and_reference_scores(monkeypatch):
    rng = np.random.default_rng(0)
    episodes = [types.SimpleNamespace(observations=rng.normal(size=(5, 3)), actions=rng.normal(size=(4, 2)),
                                      rewards=rng.normal(size=4), terminations=np.zeros(4, bool))]
    metadata = {"env_spec": json.dumps({"id": "Hopper-v5"}), "eval_env_spec": json.dumps({"id": "Hopper-v4"}),
                "ref_min_score": -20.0, "ref_max_score": np.float32(3000.0)}
    dataset = types.SimpleNamespace(iterate_episodes=lambda: iter(episodes), action_space=types.SimpleNamespace(shape=(2,)),
                                    storage=types.SimpleNamespace(metadata=metadata))
    monkeypatch.setitem(sys.modules, "minari", types.SimpleNamespace(load_dataset=lambda name: dataset))
    t = minari_store.load("mujoco/hopper/medium-v0")
    assert t.env_id == "Hopper-v5" and t.metadata["env_id"] == "Hopper-v4"
    assert (t.metadata["ref_min_score"], t.metadata["ref_max_score"]) == (-20.0, 3000.0)
    metadata.pop("ref_max_score")
    metadata.pop("eval_env_spec")
    t = minari_store.load("mujoco/hopper/medium-v0")
    assert "ref_min_score" not in t.metadata and t.metadata["env_id"] == "Hopper-v5"


def test_a_minari_dataset_is_evaluated_in_its_env_with_its_reference_scores(data, tmp_path):
    d4rl_style = load_dataset(str(data[0]))
    low, high = 5.0, 500.0
    t = dataclasses.replace(d4rl_style, name="mujoco/hopper/fake-v0", env_id="Hopper-v5", source="minari:fake",
                            metadata={"env_id": "Hopper-v5", "ref_min_score": low, "ref_max_score": high})
    run = train(TrainConfig(device="cpu", dataset=t, algo="bc", steps=4, log_every=2, eval_episodes=1, eval_max_steps=10,
                            config=str(data[1]), progress=False, out=str(tmp_path / "run")))  # no env given
    summary = json.loads((run / "summary.json").read_text())
    assert summary["reference"]["env"] == "Hopper-v5" and summary["reference"]["source"] == "dataset"
    assert (summary["reference"]["random"], summary["reference"]["expert"]) == (low, high)
    ret = summary["metrics"]["return"]["per_seed"][0]
    assert summary["metrics"]["score"]["per_seed"][0] == pytest.approx(100 * (ret - low) / (high - low))
    assert "score_best" in summary["metrics"]

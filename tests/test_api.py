"""The Python API (docs/api.md): the re-exports, lazy imports, in-memory datasets, KeyboardInterrupt."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from geo_data import Transitions, UserError
from trainer import RunInterrupted, TrainConfig, train
from trainer.replay import DeviceReplay

DOCS = Path(__file__).resolve().parent.parent / "docs" / "api.md"
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")


def toy(n: int = 600, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    actions = np.tanh(obs[:, :1]).astype(np.float32)
    return Transitions(observations=obs, actions=actions, rewards=obs[:, 0], next_observations=obs[::-1].copy(),
                       terminals=np.zeros(n, bool), episode_ends=np.arange(n) % 50 == 49, name="toy")  # fmt: skip


def test_the_docs_example_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", DOCS.read_text(), re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    try:
        exec(compile(blocks[0], str(DOCS), "exec"), {"__name__": "docs_api"})
    finally:
        torch.set_num_threads(threads)  # FAISS sets OpenMP's (shared) thread count
    config = json.loads((tmp_path / "runs" / "toy" / "config.json").read_text())
    assert config["train"]["dataset"] is None and config["dataset"]["in_memory"]
    assert (tmp_path / "toy-policy.pt").is_file()


def test_the_package_names_are_lazy_and_the_clis_do_not_import_torch():
    import geo_data
    import penalty_builder
    import trainer
    from geo_data.registry import load_dataset
    from geo_data.table import read_table
    from penalty_builder.build import build_penalties, build_table
    from trainer.policy import load_policy
    import trainer.loop as train_module

    assert (geo_data.load_dataset, geo_data.read_table) == (load_dataset, read_table)
    assert (penalty_builder.build_penalties, penalty_builder.build_table) == (build_penalties, build_table)
    assert trainer.load_policy is load_policy and trainer.TrainConfig is train_module.TrainConfig
    assert trainer.train is train_module.train and trainer.RunInterrupted is train_module.RunInterrupted
    assert {"load_dataset", "read_table"} <= set(dir(geo_data)) and "load_policy" in dir(trainer)
    code = ("import sys, geo_data, geo_data.cli, penalty_builder, trainer\n"
            "print(sorted(m for m in ('torch', 'faiss') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_every_commands_help_answers_without_torch():
    """--help answers in a second, not torch's three: the options' choices and defaults come from torch-free modules
    (trainer/options.py; geo-build's --help loads FAISS, a tenth of that)."""
    scripts = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    targets = {name: target.split(":") for name, target in scripts.items()} | {"geo_reproduce": ["geo_reproduce.cli", "main"]}
    assert {"geo-build", "geo-train", "geo-data", "geo-export", "geo-plot"} <= set(targets)
    for name, (module, function) in targets.items():
        code = (f"import sys\nsys.argv = [{name!r}, '--help']\nfrom {module} import {function}\n"
                f"try:\n    {function}()\nexcept SystemExit as exit:\n    assert exit.code in (0, None), exit.code\n"
                "print('torch' in sys.modules, file=sys.stderr)")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
        assert proc.returncode == 0 and "Usage:" in proc.stdout, (name, proc.stdout, proc.stderr)
        assert proc.stderr.strip().splitlines()[-1] == "False", (name, proc.stderr)


def test_an_in_memory_dataset_trains_is_recorded_and_resumes_with_the_same_data(tmp_path, monkeypatch):
    data, run = toy(), tmp_path / "run"
    common = dict(device="cpu", algo="bc", env="none", steps=6, log_every=2, out=str(run), progress=False)
    calls = {"n": 0}
    original = DeviceReplay.sample

    def sample(self, *args, **kwargs):  # Ctrl-C during step 3
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DeviceReplay, "sample", sample)
    with pytest.raises(KeyboardInterrupt) as stop:  # not SystemExit: a notebook's interrupt, with a checkpoint
        train(TrainConfig(dataset=data, **common))
    assert isinstance(stop.value, RunInterrupted) and stop.value.step == 3 and stop.value.run_dir == run
    assert "resume=" in str(stop.value) and "the same Transitions" in str(stop.value)  # not geo-train --resume: no file
    assert (run / "checkpoints" / "step_3.pt").is_file()
    monkeypatch.undo()
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["dataset"] is None
    assert config["dataset"]["in_memory"] and config["dataset"]["where"] == "toy"
    assert config["dataset"]["fingerprint"] == data.fingerprint
    assert json.loads((run / "summary.json").read_text())["dataset"] == "toy"
    with pytest.raises(UserError, match="in memory"):
        train(TrainConfig(resume=str(run), progress=False))
    with pytest.raises(UserError, match="fingerprint"):
        train(TrainConfig(resume=str(run), dataset=toy(seed=1), progress=False))
    for given in ({"seeds": (0,)}, {"checkpoint_every": 50_000}, {"precision": "fp32"}):  # each its default, given
        with pytest.raises(UserError, match=f"drop {next(iter(given))}"):  # the run's own would win, unsaid
            train(TrainConfig(resume=str(run), dataset=data, progress=False, **given))
    assert train(TrainConfig(resume=str(run), dataset=data, progress=False)) == run
    assert json.loads((run / "summary.json").read_text())["finished"]


def test_a_discrete_policy_acts_with_indices(tmp_path):
    from trainer import load_policy

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(400, 3)).astype(np.float32)
    data = Transitions(observations=obs, actions=(obs[:, 0] > 0).astype(np.int64) + 2 * (obs[:, 1] > 0),
                       rewards=np.zeros(400), next_observations=obs, terminals=np.zeros(400, bool),
                       episode_ends=np.arange(400) % 40 == 39, name="toy-discrete", action_kind="discrete", n_actions=4)  # fmt: skip
    run = train(TrainConfig(device="cpu", dataset=data, algo="bc", env="none", steps=30, seeds=(3, 4), out=str(tmp_path / "run"), progress=False))
    policy = load_policy(run, seed=4)
    actions = policy(obs[:10])
    assert actions.shape == (10,) and actions.dtype == np.int64 and policy(obs[0]).shape == ()
    out = policy.export(tmp_path / "p.pt")
    np.testing.assert_array_equal(torch.jit.load(str(out))(torch.from_numpy(obs[:10])).numpy(), actions)


def test_what_would_be_silently_another_run_is_refused(tmp_path, monkeypatch):
    """An empty string is not "not given" (penalties='' trained IQL), threads 0 not the default, a penalty setting
    not ignored by an algorithm without a penalty, and a dataset's name not a path out of the default folders."""
    import dataclasses

    from penalty_builder import build_table

    monkeypatch.chdir(tmp_path)
    for field in ("penalties", "dataset", "algo", "out", "resume", "config", "env"):
        with pytest.raises(UserError, match=f"--{field} is empty"):
            TrainConfig(**{field: ""})
    for threads in (0, -2):
        with pytest.raises(UserError, match="--threads must be >= 1"):
            TrainConfig(threads=threads)
    data = toy()
    table = build_table(data, out=tmp_path / "t.parquet", k=5, index="flat", progress=False)
    common = dict(device="cpu", dataset=data, penalties=str(table), algo="iql", env="none", steps=2, progress=False)
    for extra, said in (({"lambda_base": 0.7}, "--lambda-base: sets Geo-IQL's penalty; a iql run"),
                        ({"overrides": ("common.shuffle_penalty_seed=3",)}, "--set common.shuffle_penalty_seed=3: sets")):
        with pytest.raises(UserError, match=said):
            train(TrainConfig(**common, **extra, out=str(tmp_path / "never")))
    assert not (tmp_path / "never").exists()
    run = train(TrainConfig(**common, out=str(tmp_path / "iql")))  # beside a table, no penalty: no λ_base it used
    recorded = json.loads((run / "config.json").read_text())["table"]
    assert recorded["penalty_used"] is False and recorded["lambda_base_used"] is None
    for name in ("/tmp/elsewhere", "../escape", "a/../../b", ""):
        with pytest.raises(UserError, match="must be a relative name without"):
            dataclasses.replace(data, name=name)
    assert dataclasses.replace(data, name="mujoco/hopper/medium-v0").name == "mujoco/hopper/medium-v0"  # Minari's ids nest


def test_a_copy_of_a_resumes_config_is_still_a_resume_config(tmp_path):
    """geo_reproduce sets a resume's threads with dataclasses.replace: the copy names what differs from the defaults."""
    import dataclasses

    resume = TrainConfig(resume=str(tmp_path / "run"), device="cpu", progress=False)
    assert resume.named() == {"resume", "device", "progress"}
    assert dataclasses.replace(resume, threads=2).named() == {"resume", "device", "progress", "threads"}
    assert TrainConfig(seeds=(0,)).named() == {"seeds"}  # given at its default: named all the same

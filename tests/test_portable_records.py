"""A run record reads the same on every machine (issue 20): config.json's paths are written against the run
directory, the dataset store, the task files or the checkout ({run}/, {store}/, {configs}/, {checkout}/), and
resolve back on this machine; an older record's absolute paths still load."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from trainer.run import RunDir, _program, portable_path, resolved_path
from trainer.loop import TrainConfig, train

from test_geo_build_cli import d4rl_file

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


def _strings(value, where=""):
    if isinstance(value, dict):
        for key, v in value.items():
            yield from _strings(v, f"{where}.{key}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _strings(v, f"{where}[{i}]")
    elif isinstance(value, str):
        yield where, value


def test_config_json_holds_no_absolute_path_and_resolves_back(tmp_path, monkeypatch):
    store = tmp_path / "store"
    store.mkdir()
    monkeypatch.setenv("GEO_DATASETS_DIR", str(store))
    data = d4rl_file(store / "toy.hdf5")
    configs = tmp_path / "configs"
    shutil.copytree(REPO / "trainer" / "configs", configs)
    monkeypatch.setenv("GEO_CONFIGS_DIR", str(configs))
    tiny = configs / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    run = train(TrainConfig(dataset=str(data), algo="bc", steps=2, env="none", config=str(tiny), out=str(tmp_path / "runs" / "a"),
                            checkpoint_every=1, log_every=1, progress=False))
    config = json.loads((run / "config.json").read_text())
    absolute = [(where, text) for where, text in _strings({k: v for k, v in config.items() if k != "train"})
                if os.path.isabs(text.split(" [")[0])]
    assert absolute == []
    assert config["dataset"]["where"] == "{store}/toy.hdf5"
    assert config["config_files"][-1] == "{configs}/tiny.toml" and config["config_sources"]["batch_size"] == "{configs}/tiny.toml [common]"
    assert RunDir(run).dataset_where(config) == str(data)
    assert resolved_path(config["config_files"][-1], run) == str(tiny)
    # the same record, copied to another machine's layout (another store, another folder): it still resolves there
    other = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "runs", other / "runs")
    monkeypatch.setenv("GEO_DATASETS_DIR", str(other / "store"))
    assert RunDir(other / "runs" / "a").dataset_where(config) == str(other / "store" / "toy.hdf5")
    assert resolved_path("{run}/checkpoints/latest.pt", other / "runs" / "a") == str(other / "runs" / "a" / "checkpoints" / "latest.pt")


def test_an_older_record_with_absolute_paths_still_loads(tmp_path):
    assert RunDir(tmp_path).dataset_where({"dataset": {"where": "/data/old/hopper.hdf5"}}) == "/data/old/hopper.hdf5"
    assert RunDir(tmp_path).dataset_where({"dataset": {"where": "icu-sepsis-v2"}}) == "icu-sepsis-v2"
    assert portable_path("icu-sepsis-v2", tmp_path) == "icu-sepsis-v2" and portable_path("a/b.parquet", tmp_path) == "a/b.parquet"
    assert portable_path("/nowhere/known/x.hdf5", tmp_path) == "/nowhere/known/x.hdf5"  # no base holds it: as it is
    assert _program("/work/x/geo_reproduce/__main__.py") == "python -m geo_reproduce" and _program("/venv/bin/geo-train") == "geo-train"


def test_the_shipped_task_files_are_the_configs_base(tmp_path, monkeypatch):
    """{configs}/ is trainer/configs/ when nothing overrides it, from any directory: a record's {configs}/<task>.toml
    names the shipped file."""
    monkeypatch.delenv("GEO_CONFIGS_DIR", raising=False)
    monkeypatch.chdir(tmp_path)
    shipped = REPO / "trainer" / "configs" / "hopper-medium-replay.toml"
    assert portable_path(str(shipped), tmp_path) == "{configs}/hopper-medium-replay.toml"
    assert resolved_path("{configs}/hopper-medium-replay.toml", tmp_path) == str(shipped) and shipped.is_file()

"""Outside the repository: the wheel ships the task files (inside trainer), and every lookup (task files, the
paper's numbers, the dataset store) finds them from an installed copy as well as from a checkout; its top-level
names are ours alone, so a user's own configs.py or reproduce.py shadows nothing."""
import dataclasses
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_data import registry
from trainer import task_files
from trainer.config import layered

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "trainer" / "configs"  # the task files, package data of trainer
TASK_FILES = sorted(p.name for p in SHIPPED.glob("*.toml"))
# The wheel's top-level names: penalty_builder, trainer and the geo_-prefixed rest, none a generic word that a
# user's own configs.py or reproduce.py beside their script would shadow.
TOP_LEVEL = {"geo_common", "geo_data", "geo_reproduce", "penalty_builder", "trainer"}
# What a checkout holds that a build must not see (large, or build leftovers).
NOT_SOURCES = {".venv", ".git", "artifacts", "datasets", "build", "dist", ".pytest_cache", "__pycache__"}


def _setuptools_can_build() -> bool:
    try:
        version = importlib.metadata.version("setuptools")
    except importlib.metadata.PackageNotFoundError:
        return False
    return int(version.split(".")[0]) >= 77  # PEP 639's `license = "MIT"`


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel `pip install .` would install, built from a copy of the sources (so no build/ is left here)."""
    if not _setuptools_can_build():
        pytest.skip("needs setuptools >= 77 in this environment (pip install '.[dev]')")
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=lambda d, names: [n for n in names if n in NOT_SOURCES or n.endswith(".egg-info")])
    subprocess.run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-q", "-w", str(root / "dist")],
                   cwd=src, check=True, capture_output=True, text=True)
    (found,) = (root / "dist").glob("geo_pessimism-*.whl")
    return found


def test_the_wheel_ships_typed_packages_and_its_metadata(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"trainer/task_files.py", "trainer/config.py", "geo_data/registry.py", "geo_reproduce/speeds.json"} <= names
    assert not any(n.startswith(("datasets/", "artifacts/", "tests/")) for n in names)
    packages = {n.split("/")[0] for n in names if n.count("/") == 1 and n.endswith("/__init__.py")}
    assert packages == TOP_LEVEL
    assert {f"{p}/py.typed" for p in packages} <= names  # PEP 561: a type checker reads every package's annotations
    (meta,) = [n for n in names if n.endswith(".dist-info/METADATA")]
    lines = zipfile.ZipFile(wheel).read(meta).decode().splitlines()
    assert "License-Expression: MIT" in lines
    assert any(line.startswith("Requires-Dist: mujoco") for line in lines)


def test_the_wheels_top_level_names_are_its_packages_and_the_task_files_are_trainers(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == TOP_LEVEL
    assert TASK_FILES and {n for n in names if n.endswith(".toml")} == {f"trainer/configs/{name}" for name in TASK_FILES}
    assert "trainer/configs/__init__.py" not in names  # a data folder of trainer, not a package


@pytest.mark.parametrize("code", ["checkout", "wheel"])
def test_a_users_configs_py_and_reproduce_py_shadow_nothing(code, tmp_path, request):
    """A user's own configs.py and reproduce.py beside their script (and in the current directory, for
    python -m): the task files, the paper's numbers and geo_reproduce are still ours, from either copy."""
    if code == "wheel":
        root = tmp_path / "site"
        zipfile.ZipFile(request.getfixturevalue("wheel")).extractall(root)
    else:
        root = REPO
    mine = tmp_path / "mine"
    mine.mkdir()
    for name in ("configs", "reproduce"):
        (mine / f"{name}.py").write_text(f"raise RuntimeError('the user\'s own {name}.py was imported')\n")
    (mine / "script.py").write_text("""
import json, sys
import geo_reproduce.report.paper  # reads paper_results.toml at import
from trainer.config import task_file
from trainer.task_files import paper_results_path

print(json.dumps({"task": str(task_file("hopper-medium-replay-v2")), "paper": str(paper_results_path()),
                  "geo_reproduce": geo_reproduce.__file__, "users": sorted({"configs", "reproduce"} & set(sys.modules))}))
""")
    env = {k: v for k, v in os.environ.items() if k != "GEO_CONFIGS_DIR"}
    env["PYTHONPATH"] = str(root)
    run = lambda *args: subprocess.run([sys.executable, *args], cwd=mine, env=env, capture_output=True, text=True)  # noqa: E731
    script = run("script.py")
    assert script.returncode == 0, script.stderr
    got = json.loads(script.stdout)
    shipped = root / "trainer" / "configs"
    assert got == {"task": str(shipped / "hopper-medium-replay.toml"), "paper": str(shipped / "paper_results.toml"),
                   "geo_reproduce": str(root / "geo_reproduce" / "__init__.py"), "users": []}
    usage = run("-m", "geo_reproduce", "--help")
    assert usage.returncode == 0 and "Usage: python -m geo_reproduce" in usage.stdout, usage.stderr


def test_an_installed_copy_reads_its_own_task_files_from_anywhere(wheel, tmp_path):
    """The wheel's files on sys.path ahead of the checkout, run from a folder with no configs/: the packaged
    task files apply, config_files names them, and the dataset store is the user data folder."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    script = """
import dataclasses, json
from geo_data.registry import store_dir
from trainer import task_files
from trainer.config import layered

@dataclasses.dataclass
class Cfg:
    discount: float = 0.5
    beta: float = 1.0
    iql_tau: float = 0.5
    tau: float = 0.1

cfg, settings, files = layered("iql", Cfg, "icu-sepsis-v2")
print(json.dumps({"trainer": task_files.__file__, "dir": str(task_files.configs_dir()),
                  "paper": str(task_files.paper_results_path()), "files": files, "steps": settings.steps,
                  "beta": cfg.beta, "store": str(store_dir())}))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("GEO_CONFIGS_DIR", "GEO_DATASETS_DIR")}
    env.update(PYTHONPATH=str(site), XDG_DATA_HOME=str(tmp_path / "xdg"))
    out = subprocess.run([sys.executable, "-c", script], cwd=elsewhere, env=env, check=True, capture_output=True, text=True)
    got = json.loads(out.stdout)
    assert Path(got["trainer"]).is_relative_to(site)  # the wheel's code, not the checkout's
    assert got["dir"] == str(site / "trainer" / "configs")
    assert got["paper"] == str(site / "trainer" / "configs" / "paper_results.toml")
    assert got["files"] == [str(site / "trainer" / "configs" / "icu-sepsis.toml")]
    assert (got["steps"], got["beta"]) == (10_000, 3.0)  # icu-sepsis.toml's, not 1,000,000 and the default
    assert got["store"] == str(tmp_path / "xdg" / "geo-pessimism" / "datasets")


def test_configs_dir_lookup_order(tmp_path, monkeypatch):
    monkeypatch.delenv(task_files.ENV, raising=False)
    packaged = task_files.packaged_configs()
    assert packaged.joinpath("icu-sepsis.toml").is_file() and str(packaged) == str(SHIPPED)
    # Anywhere: the shipped copy (from this checkout's code, its trainer/configs/).
    monkeypatch.chdir(tmp_path)
    assert str(task_files.configs_dir()) == str(packaged)
    # ./configs counts only when it is a set of task files (it has default.toml).
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "hydra.yaml").write_text("unrelated: true\n")
    assert str(task_files.configs_dir()) == str(packaged)
    (tmp_path / "configs" / "default.toml").write_text("[common]\nbatch_size = 32\n")
    assert task_files.configs_dir() == tmp_path.resolve() / "configs"
    # $GEO_CONFIGS_DIR over both; a folder that does not exist is an error, not a silent fallback.
    mine = tmp_path / "mine"
    mine.mkdir()
    monkeypatch.setenv(task_files.ENV, str(mine))
    assert task_files.configs_dir() == mine.resolve()
    monkeypatch.setenv(task_files.ENV, str(tmp_path / "missing"))
    with pytest.raises(UserError, match="GEO_CONFIGS_DIR"):
        task_files.configs_dir()


@dataclasses.dataclass
class _Cfg:  # the fields of IQL's Config that trainer/configs/icu-sepsis.toml sets, without importing torch
    discount: float = 0.5
    beta: float = 1.0
    iql_tau: float = 0.5
    tau: float = 0.1


def test_layered_records_the_resolved_files_it_read(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "icu-sepsis.toml").write_text("[common]\nsteps = 123\n[iql]\nbeta = 7.0\n")
    monkeypatch.setenv(task_files.ENV, str(mine))
    monkeypatch.chdir(tmp_path)
    extra = tmp_path / "extra.toml"
    extra.write_text("[common]\neval_every = 11\n")
    cfg, settings, files = layered("iql", _Cfg, "icu-sepsis-v2", "extra.toml")  # a relative --config
    assert files == [str(mine.resolve() / "icu-sepsis.toml"), str(extra.resolve())]
    assert (settings.steps, settings.eval_every, cfg.beta, cfg.discount) == (123, 11, 7.0, 0.5)
    # No task file and no default.toml in the folder: an error, not the built-in defaults.
    with pytest.raises(UserError, match="holds neither hopper-medium-replay.toml nor default.toml"):
        layered("iql", _Cfg, "hopper-medium-replay-v2")
    # The checkout's own files, as absolute paths, from its root (which has no ./configs).
    monkeypatch.delenv(task_files.ENV)
    monkeypatch.chdir(REPO)
    assert layered("iql", _Cfg, "icu-sepsis-v2")[2] == [str(SHIPPED / "icu-sepsis.toml")]


def test_paper_results_path_falls_back_to_the_installed_copy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    monkeypatch.setenv(task_files.ENV, str(mine))
    installed = task_files.paper_results_path()
    assert installed.is_file() and installed.name == "paper_results.toml"
    assert "table1" in tomllib.loads(installed.read_text())
    (mine / "paper_results.toml").write_text("[table1]\n")
    assert task_files.paper_results_path() == mine.resolve() / "paper_results.toml"
    monkeypatch.setenv(task_files.ENV, str(tmp_path / "missing"))  # never raises: geo_reproduce.report.paper calls it at import
    assert task_files.paper_results_path() == installed


def test_store_dir_lookup_order(tmp_path, monkeypatch):
    monkeypatch.delenv("GEO_DATASETS_DIR", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    monkeypatch.chdir(tmp_path)
    # This checkout's code: its own datasets/ (an editable install), from any directory.
    assert registry.store_dir() == REPO / "datasets"
    # An installed copy (the code's folder is site-packages, no pyproject.toml): the user data folder.
    monkeypatch.setattr(registry, "_SOURCE_ROOT", tmp_path / "site-packages")
    assert registry.store_dir() == tmp_path / "xdg" / "geo-pessimism" / "datasets"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert registry.store_dir() == Path.home() / ".local" / "share" / "geo-pessimism" / "datasets"
    # The current directory is a checkout: its datasets/, when the pyproject names geo-pessimism.
    (tmp_path / "datasets").mkdir()
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "something-else"\n')
    assert registry.store_dir() == Path.home() / ".local" / "share" / "geo-pessimism" / "datasets"
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "geo-pessimism"\n')
    assert registry.store_dir() == tmp_path.resolve() / "datasets"
    # $GEO_DATASETS_DIR over everything.
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))
    assert registry.store_dir() == tmp_path / "store"


@pytest.mark.parametrize("module, prog", [("penalty_builder.cli:geo_build", "geo-build"), ("trainer.cli:main", "geo-train"),
                                          ("geo_data.cli:main", "geo-data"), ("trainer.cli:export_main", "geo-export")])
def test_every_cli_has_version(module, prog):
    name, attr = module.split(":")
    command = getattr(__import__(name, fromlist=[attr]), attr)
    result = CliRunner().invoke(command, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"{prog}, version {importlib.metadata.version('geo-pessimism')}"


SCRIPTS = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_console_script_turns_a_usage_error_into_one_line(script, capsys):
    module, attr = SCRIPTS[script].split(":")
    entry = getattr(__import__(module, fromlist=[attr]), attr)
    with pytest.raises(SystemExit) as stop:
        entry(["--no-such-flag"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and "--no-such-flag" in err[0], err


def test_read_dataframe_keeps_the_metadata_and_a_pandas_copy_says_what_happened(tmp_path):
    import numpy as np

    from geo_data.table import write_table
    from penalty_builder import read_dataframe

    n = 20
    p = np.linspace(0, 1, n, dtype=np.float32)
    meta = {"dataset": "toy", "dataset_fingerprint": "f" * 64, "params": {"k": 10, "alpha": 0.3, "lambda_base": 0.1},
            "stats": {"n": n, "tau": 0.0, "sigma_mad": 1.0}, "embedding": {}, "versions": {}}
    path = write_table(tmp_path / "t.parquet", {"knn_distance": p, "uncertainty": p, "density": p, "lambda_adapt": p,
                                                "penalty": p}, meta)
    frame = read_dataframe(path)
    assert list(frame.index) == list(range(n)) and np.array_equal(frame["penalty"].to_numpy(), p)
    assert frame.attrs["dataset"] == "toy" and frame.attrs["params"]["lambda_base"] == 0.1
    frame.to_parquet(tmp_path / "copy.parquet")  # pandas' round trip: the geo.* footer is gone
    with pytest.raises(UserError, match="saved with pandas"):
        read_dataframe(tmp_path / "copy.parquet")

"""Types (issue 21.2): py.typed, the real names behind the lazy re-exports, `train` a function, TrainConfig's checks,
and mypy over docs/api.md's example."""
from __future__ import annotations

import ast
import importlib
import inspect
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geo_common.errors import UserError

REPO = Path(__file__).resolve().parent.parent
LAZY_PACKAGES = ("geo_data", "penalty_builder", "trainer")


def docs_example() -> str:
    (block,) = re.findall(r"```python\n(.*?)```", (REPO / "docs" / "api.md").read_text(), re.S)
    return block


def test_every_package_ships_py_typed():
    packages = [p.parent.name for p in REPO.glob("*/__init__.py") if p.parent.name not in ("tests", "bench")]
    assert set(LAZY_PACKAGES) <= set(packages)
    assert [p for p in packages if not (REPO / p / "py.typed").is_file()] == []


@pytest.mark.parametrize("package", LAZY_PACKAGES)
def test_the_type_checking_block_names_every_lazy_attribute_from_its_module(package):
    """The TYPE_CHECKING imports (what a checker reads) and _LAZY (what runs) name the same objects."""
    tree = ast.parse((REPO / package / "__init__.py").read_text())
    (block,) = [n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"]
    imported = {alias.name: node.module for node in block.body for alias in node.names}
    lazy = importlib.import_module(package)._LAZY
    assert imported == lazy
    for name, module in lazy.items():
        assert getattr(importlib.import_module(package), name) is getattr(importlib.import_module(module), name)


def test_train_is_a_function_even_after_its_module_is_imported():
    import trainer
    import trainer.loop

    assert inspect.isfunction(trainer.train) and trainer.train is trainer.loop.train
    assert list(inspect.signature(trainer.train).parameters) == ["config"]


def test_train_config_rejects_wrong_types_in_one_line_naming_the_option():
    from trainer import TrainConfig

    for options, words in [({"steps": "300"}, "steps='300'): expected int or None, got str"),
                           ({"seeds": "0,1"}, "expected a tuple of int"), ({"steps": True}, "got bool"),
                           ({"progress": 1}, "expected bool"), ({"dataset": 3}, "str or Transitions or None"),
                           ({"lambda_base": "0.1"}, "float or None"), ({"logger": ["csv", 2]}, "a tuple of str")]:
        with pytest.raises(UserError) as error:
            TrainConfig(**options)
        assert words in str(error.value) and "\n" not in str(error.value)
    # What fits is kept; a list or one value for a tuple option becomes the tuple (config.json's lists, one seed).
    config = TrainConfig(seeds=[0, 1], steps=np.int64(300), lambda_base=1, logger="tensorboard", overrides=["iql.beta=5"])
    assert (config.seeds, config.steps, config.logger, config.overrides) == ((0, 1), 300, ("tensorboard",), ("iql.beta=5",))
    assert TrainConfig(seeds=3).seeds == (3,)
    from pathlib import Path  # build_table returns a Path: a path option takes it, as its str

    assert TrainConfig(penalties=Path("t/a.parquet"), out=Path("runs/x")).penalties == str(Path("t/a.parquet"))


@pytest.mark.slow  # mypy reads torch's annotations: about a minute the first time, seconds from its cache
def test_mypy_finds_no_error_in_the_docs_example_and_the_real_types_behind_the_lazy_names(tmp_path, request):
    pytest.importorskip("mypy", reason="mypy is in the dev extra: pip install '.[dev]'")
    (tmp_path / "example.py").write_text(docs_example())
    (tmp_path / "wrong.py").write_text(
        "from trainer import TrainConfig, load_policy, train\n"
        "run = train(TrainConfig(steps='300'))\n"
        "policy = load_policy(run, seed='0')\n"
        "action, state = policy.predict([0.0, 0.0, 0.0, 0.0])\n"
        "state.shape\n")
    # pytest's cache keeps mypy's between runs (a minute the first time); without it (-p no:cacheprovider), a new one.
    cache = request.config.cache.mkdir("mypy") if hasattr(request.config, "cache") else tmp_path / ".mypy_cache"
    proc = subprocess.run(
        [sys.executable, "-m", "mypy", "--follow-imports=silent", "--ignore-missing-imports", "--no-error-summary",
         "--cache-dir", str(cache), "example.py", "wrong.py"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600, env={"MYPYPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    errors = [line for line in proc.stdout.splitlines() if ": error:" in line]
    assert [e.split(":")[:2] for e in errors] == [["wrong.py", "2"], ["wrong.py", "3"], ["wrong.py", "5"]], proc.stdout + proc.stderr
    assert '"steps" to "TrainConfig"' in errors[0] and '"seed" to "load_policy"' in errors[1] and "None" in errors[2]

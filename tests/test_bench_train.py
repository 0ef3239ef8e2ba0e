"""bench/bench_train.py's JAX-CORL peer row without JAX: when it is skipped, and that the skip says why."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_train  # noqa: E402


def fake_python(tmp_path: Path, script: str) -> str:
    """An 'interpreter' that runs `script` (sh) whatever it is given."""
    python = tmp_path / "python"
    python.write_text(f"#!/bin/sh\n{script}\n")
    python.chmod(0o755)
    return str(python)


def jax_corl_checkout(tmp_path: Path) -> str:
    (tmp_path / "JAX-CORL" / "algos").mkdir(parents=True)
    (tmp_path / "JAX-CORL" / "algos" / "iql.py").write_text("")
    return str(tmp_path / "JAX-CORL")


def test_a_directory_without_algos_iql_py_is_named(tmp_path):
    missing = bench_train.jax_corl_missing(str(tmp_path), fake_python(tmp_path, "exit 0"))
    assert missing == f"{tmp_path}/algos/iql.py not found (--jax-corl: a checkout of JAX-CORL)"


def test_an_interpreter_that_does_not_run_is_named(tmp_path):
    missing = bench_train.jax_corl_missing(jax_corl_checkout(tmp_path), str(tmp_path / "no-such-python"))
    assert missing.startswith(f"--jax-python {tmp_path / 'no-such-python'}: ")


def test_an_interpreter_without_jax_gives_its_import_error(tmp_path):
    python = fake_python(tmp_path, "echo \"ModuleNotFoundError: No module named 'jax'\" >&2; exit 1")
    missing = bench_train.jax_corl_missing(jax_corl_checkout(tmp_path), python)
    assert missing == f"--jax-python {python} lacks JAX-CORL's imports (ModuleNotFoundError: No module named 'jax')"


def test_a_checkout_and_an_interpreter_with_its_imports_run_the_row(tmp_path):
    python = fake_python(tmp_path, f'[ "$2" = "import {bench_train.JAX_CORL_IMPORTS}" ] || exit 1')
    assert bench_train.jax_corl_missing(jax_corl_checkout(tmp_path), python) is None

"""bench/bench_train.py without a real worker: when the JAX-CORL row is skipped and why, and the rounds' protocol."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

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


def test_a_cell_keeps_its_processes_for_every_round_and_sums_them(tmp_path):
    """The rounds' protocol against a stand-in worker: what libraries print is skipped, each block sums the processes'
    answers, the rate is the median over rounds, and a ratio pairs rounds."""
    script = tmp_path / "worker.sh"  # answers 10, 20, 30, ... seed-steps/s, one per line it is sent
    script.write_text(f'echo "a library prints this"\necho \'{bench_train.REPLY}{{"version": "x"}}\'\n'
                      f'n=0; while read line; do n=$((n + 10)); echo \'{bench_train.REPLY}\'"{{\\"seed_steps_per_s\\": $n}}"; done\n')
    python = fake_python(tmp_path, f"sh {script}")
    cell = bench_train.Cell("stand-in", [], procs=2, python=python).ready()
    assert cell.info == {"version": "x"}
    for _ in range(3):
        cell.block()
    cell.close()
    assert cell.rates == [20, 40, 60] and cell.rate == 40
    other = bench_train.Cell("other", [], python=python).ready()
    for _ in range(3):
        other.block()
    other.close()
    assert bench_train.ratio(cell, other) == (2.0, 2.0, 2.0)


def test_a_worker_that_dies_is_named_with_its_error(tmp_path):
    python = fake_python(tmp_path, "echo 'Traceback: no module named trainer' >&2; exit 3")
    with pytest.raises(SystemExit, match=r"stand-in failed \(exit 3\):\nTraceback: no module named trainer"):
        bench_train.Cell("stand-in", [], python=python).ready()


def test_the_step_profile_sorts_each_operator_by_its_shapes_and_accounts_for_the_step():
    import profile_step

    assert profile_step.matmul_flops([[5, 1, 256], [5, 256, 14], [5, 14, 256]]) == (2.0 * 5 * 256 * 14 * 256, 14)
    assert profile_step.kind_of("aten::bmm", [[1, 256, 256], [1, 256, 256]]) == "matmul 256-wide"
    assert profile_step.kind_of("aten::bmm", [[1, 256, 256], [1, 256, 1]]) == "matmul narrow"
    assert profile_step.kind_of("aten::_fused_adam_", []) == "optimiser"
    assert profile_step.kind_of("aten::threshold_backward", [[1, 256, 256]]) == "elementwise etc."

    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = profile_step.profile("iql", seeds=2, steps=3, rows=2_000)
        assert torch.get_num_threads() == 2  # profiled on one thread, the caller's count put back
    finally:
        torch.set_num_threads(threads)
    shares = result["shares"]
    assert set(shares) == {"matmul 256-wide", "matmul narrow", "optimiser", "elementwise etc."}
    # IQL's hidden layers: 4 networks' (twin Q counted as 2) 256×256 products, forward and backward, per seed
    wide = shares["matmul 256-wide"].flops / (3 * 2)
    assert wide >= 2 * 256 * 256 * 256 * 3 * 4
    text = profile_step.table(result, peak=100.0)
    assert "python and dispatch (untraced)" in text and "of the 100 peak" in text
    traced_ms = sum(s.us for s in shares.values()) / 3 / 1e3
    assert 0 < traced_ms <= result["profiled_ms"] * 1.05  # self times add up to no more than the step's wall time


@pytest.mark.parametrize("argv, message", [
    (["bench_train.py", "--seeds", "1,0"], "argument --seeds: expected a whole number ≥ 1, got '0'"),
    (["bench_train.py", "--algos", "iql,iqll"], "argument --algos: unknown algorithm 'iqll'"),
    (["bench_train.py", "--rounds", "x"], "argument --rounds: expected a whole number ≥ 1, got 'x'"),
])
def test_a_bad_flag_is_one_usage_error_before_anything_runs(argv, message, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setattr(bench_train, "bench", lambda *a: pytest.fail("benchmarked despite a bad flag"))
    with pytest.raises(SystemExit) as stop:
        bench_train.main()
    assert stop.value.code == 2 and message in capsys.readouterr().err
    import profile_step

    with pytest.raises(SystemExit):
        profile_step.main(["--seeds", "0"])
    assert "argument --seeds: expected a whole number ≥ 1" in capsys.readouterr().err

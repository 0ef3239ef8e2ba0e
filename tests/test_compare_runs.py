"""geo_reproduce.compare_runs on run directories written here: which runs compare, and at which step."""
import csv
import json
import re
from pathlib import Path

import pytest

from geo_reproduce.compare_runs import main

SEEDS = [0, 1, 2]


def run_dir(root: Path, name: str, algo: str, steps: int, evals: dict, *, q=True, fingerprint="f" * 8) -> Path:
    """A run of `steps` budget evaluated at {step: per-seed score}, logging q_mean every evaluation step."""
    path = root / name
    path.mkdir()
    done = max(evals)
    (path / "summary.json").write_text(json.dumps({"algo": algo, "dataset": "hopper", "seeds": SEEDS, "steps": steps,
                                                   "steps_done": done, "finished": done == steps, "metrics": {}}))
    (path / "config.json").write_text(json.dumps({"train": {"algo": algo, "dataset": "hopper"}, "dataset": {"fingerprint": fingerprint},
                                                  "settings": {"steps": steps, "seeds": SEEDS}}))
    rows = ["step,seed,phase,metric,value"]
    for step, scores in evals.items():
        rows += [f"{step},{s},eval,score,{v}" for s, v in zip(SEEDS, scores)]
        rows += [f"{step},{s},train,q_mean,{10 * v}" for s, v in zip(SEEDS, scores)] if q else []
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    return path


def refused(argv: list[str], capsys) -> str:
    """The one `error:` line main prints for argv (exit status 2, as every CLI here), without its prefix."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith("error: "), err
    return err.removeprefix("error: ")


def compared(out: Path) -> dict:
    with open(out / "comparison.csv", newline="") as f:
        return {(r["quantity"], r["run"]): r for r in csv.DictReader(f)}


@pytest.fixture
def cql_and_iql(tmp_path):
    cql = run_dir(tmp_path, "cql", "cql", 20, {5: [1, 2, 3], 10: [4, 5, 6], 15: [7, 8, 9], 20: [10, 11, 12]})
    iql = run_dir(tmp_path, "iql", "iql", 200, {10: [20, 21, 22], 20: [30, 31, 32], 30: [90, 91, 92]})
    return cql, iql


def test_runs_of_two_budgets_are_refused_without_any_budget(cql_and_iql, tmp_path, capsys):
    cql, iql = cql_and_iql
    said = refused([f"cql={cql}", f"iql={iql}", "--out", str(tmp_path / "out")], capsys)
    assert re.search("differ in steps.*--any-budget", said), said


def test_any_budget_compares_each_run_at_the_last_step_both_evaluated(cql_and_iql, tmp_path, capsys):
    cql, iql = cql_and_iql
    main([f"cql={cql}", f"iql={iql}", "--any-budget", "--out", str(tmp_path / "out")])
    rows = compared(tmp_path / "out")
    assert rows[("score", "iql")]["step"] == "20" and float(rows[("score", "iql")]["iqm"]) == pytest.approx(31.0)
    assert float(rows[("score", "iql")]["delta"]) == pytest.approx(20.0)  # IQL's 31 at step 20 − CQL's 11, not 91 − 11
    assert float(rows[("mean Q", "iql")]["delta"]) == pytest.approx(200.0)
    assert "each run's own schedule (cql 20 steps, iql 200 steps)" in capsys.readouterr().out


def test_a_step_one_run_did_not_evaluate_is_refused(cql_and_iql, tmp_path, capsys):
    cql, iql = cql_and_iql  # CQL evaluated at 15, IQL did not: IQL's step-10 score must not stand in for it
    said = refused([f"cql={cql}", f"iql={iql}", "--any-budget", "--step", "15", "--out", str(tmp_path / "out")], capsys)
    assert re.search("--step 15: not an evaluation step of every run .*10, 20", said), said


def test_runs_on_other_data_never_compare(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [1, 2, 3]}, fingerprint="e" * 8)
    said = refused([f"a={a}", f"b={b}", "--any-budget", "--out", str(tmp_path / "out")], capsys)
    assert re.search("differ in dataset", said), said


def test_a_run_without_q_compares_scores_only(tmp_path):
    bc = run_dir(tmp_path, "bc", "bc", 20, {10: [1, 2, 3], 20: [4, 5, 6]}, q=False)
    iql = run_dir(tmp_path, "iql", "iql", 20, {10: [2, 3, 4], 20: [5, 6, 7]})
    main([f"bc={bc}", f"iql={iql}", "--out", str(tmp_path / "out")])
    rows = compared(tmp_path / "out")
    assert {q for q, _ in rows} == {"score", "best score"} and float(rows[("score", "iql")]["delta"]) == pytest.approx(1.0)
    assert (tmp_path / "out" / "curves.png").read_bytes().startswith(b"\x89PNG")


def test_a_path_that_is_no_run_is_one_message(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3]})
    said = refused([f"a={a}", f"b={tmp_path / 'typo'}", "--out", str(tmp_path / "out")], capsys)
    assert re.search(r"no such folder: b=.*typo", said), said
    (tmp_path / "mine").mkdir()
    said = refused([f"a={a}", f"b={tmp_path / 'mine'}", "--out", str(tmp_path / "out")], capsys)
    assert re.search(r"not a run directory \(no config.json\): b=.*mine", said), said


def test_runs_without_a_common_evaluation_step_are_one_message(tmp_path, capsys):
    # b's step 10 lost a seed (nan): no step where every seed of both runs was evaluated
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [1, 2, float("nan")]})
    said = refused([f"a={a}", f"b={b}", "--out", str(tmp_path / "out")], capsys)
    assert re.search("no evaluation step every run has", said), said


def test_every_mistake_is_one_error_line_and_nothing_is_written(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [4, 5, 6]})
    out = tmp_path / "out"
    assert "given twice" in refused([f"x={a}", f"x={b}", "--out", str(out)], capsys)  # not b silently in a's place
    assert "expected LABEL=RUN_DIR" in refused([str(a), "--out", str(out)], capsys)
    assert "--stepp" in refused([f"a={a}", "--stepp", "3"], capsys)  # click's usage error, one line
    assert "--ste" in refused([f"a={a}", "--ste", "10"], capsys)  # no prefix of --step stands for it
    damaged = run_dir(tmp_path, "damaged", "iql", 20, {10: [1, 2, 3]})
    (damaged / "config.json").write_text("{")
    assert "damaged/config.json" in refused([f"a={a}", f"d={damaged}", "--out", str(out)], capsys)
    assert not out.exists()


def test_a_folder_of_someone_elses_files_is_never_written_into(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [4, 5, 6]})
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "runs.json").write_text("my notes\n")
    assert "no comparison of ours" in refused([f"a={a}", f"b={b}", "--out", str(mine)], capsys)
    assert [p.name for p in mine.iterdir()] == ["runs.json"] and (mine / "runs.json").read_text() == "my notes\n"
    out = tmp_path / "out"
    main([f"a={a}", f"b={b}", "--out", str(out)])
    main([f"b={b}", f"a={a}", "--out", str(out)])  # its own comparison is replaced
    assert json.loads((out / "runs.json").read_text()) == {"b": str(b), "a": str(a)}


def test_each_run_is_described_by_what_it_computed_and_the_penalty_it_used(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 10, {10: [1, 2, 3]})
    b = run_dir(tmp_path, "b", "geo-iql", 10, {10: [4, 5, 6]})
    config = json.loads((b / "config.json").read_text())  # asked bf16 on a CPU where it computes bf16 tensors
    config["train"]["precision"], config["precision"], config["table"] = "bf16", "bf16-tensors", {"lambda_base_used": 0.3}
    (b / "config.json").write_text(json.dumps(config))
    main([f"a={a}", f"b={b}", "--out", str(tmp_path / "out")])
    said = capsys.readouterr().out
    assert "a: " in said and "(algo iql, precision fp32, lambda_base — (no penalty))" in said
    assert "(algo geo-iql, precision bf16-tensors, lambda_base 0.3)" in said


def test_fewer_than_four_seeds_decide_nothing_and_no_comparison_goes_inside_a_run(tmp_path, capsys):
    """As the report (pairs.MIN_SEEDS): 3 seeds a run give a difference with its CI, not a verdict; one seed gave a
    zero-width CI and 'BEYOND seed noise' for any difference. A run's folder holds its own files only."""
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3], 20: [4, 5, 6]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [1, 2, 3], 20: [40, 50, 60]})
    main([f"a={a}", f"b={b}", "--out", str(tmp_path / "out")])
    assert "not tested: 3 and 3 seeds, fewer than 4" in capsys.readouterr().out
    assert compared(tmp_path / "out")[("score", "b")]["within_noise"] == ""
    config = json.loads((a / "config.json").read_text())  # as geo-train writes it: every section a resume reads
    (a / "config.json").write_text(json.dumps({**config, "hyperparameters": {}, "config_files": []}))
    assert "is inside the run directory" in refused([f"a={a}", f"b={b}", "--out", str(a)], capsys)
    assert not (a / "comparison.csv").exists()


def test_a_run_given_twice_or_missing_is_refused_and_an_unfinished_one_is_said(tmp_path, capsys):
    a = run_dir(tmp_path, "a", "iql", 20, {10: [1, 2, 3], 20: [4, 5, 6]})
    b = run_dir(tmp_path, "b", "iql", 20, {10: [1, 2, 3]})  # cut at step 10 of 20
    assert "given twice (x and y)" in refused([f"x={a}", f"y={tmp_path / 'a' / '.'}"], capsys)
    assert "no such folder: z=" in refused([f"x={a}", f"z={tmp_path / 'nope'}"], capsys)
    main([f"a={a}", f"b={b}", "--out", str(tmp_path / "out")])
    assert "unfinished: 10 of 20 steps" in capsys.readouterr().out

"""geo_reproduce/sweep_sepsis_lambda.py: λ_base / β chosen on split 1 (validation) only, reported on split 2 afterwards."""
import json
from pathlib import Path

import pytest

from geo_common.errors import UserError
from geo_reproduce import sweep_sepsis_lambda as sweep
from trainer import sepsis_eval

from test_sepsis_e2e import table  # noqa: F401  (the fixture: a 300-patient sample's table)


@pytest.fixture
def events(monkeypatch):
    """Every SepsisEvaluator the sweep builds (its split), every run it evaluates, and every choice, in order."""
    log = []

    class Recording(sepsis_eval.SepsisEvaluator):
        def __init__(self, *args, split=sepsis_eval.TEST, **kwargs):
            log.append(("evaluator", split))
            super().__init__(*args, split=split, **kwargs)

    evaluate, choose = sweep._evaluate, sweep.choose

    def recording_evaluate(run_dir, split):
        log.append(("evaluate", Path(run_dir).name, split))
        return evaluate(run_dir, split)

    def recording_choose(candidates, rows, metric=sweep.SELECT_BY):
        chosen = choose(candidates, rows, metric)
        log.append(("choose", chosen.name))
        return chosen

    monkeypatch.setattr(sweep, "SepsisEvaluator", Recording)
    monkeypatch.setattr(sweep, "_evaluate", recording_evaluate)
    monkeypatch.setattr(sweep, "choose", recording_choose)
    return log


def budget(table, tmp_path, name="sweep"):
    return sweep.Budget(table=str(table), steps=12, seeds=(0, 1), out=str(tmp_path / name))


def test_the_selection_step_builds_split_1_evaluators_only(table, tmp_path, events):
    geo, iql, _ = sweep.make_candidates([0.01, 0.3], [2.0, 3.0], 3.0)
    rows = sweep.selection_step(geo + iql, budget(table, tmp_path))
    assert [e for e in events if e[0] == "evaluator"] == [("evaluator", 1)] * 4
    assert {r["split"] for r in rows.values()} == {1}
    assert set(rows) == {"geo-iql-lambda-0.01", "geo-iql-lambda-0.3", "iql-beta-2", "iql-beta-3"}
    # The same selection budget for both algorithms: steps and seeds of every run, and each one's hyperparameter.
    for name, row in rows.items():
        config = json.loads((tmp_path / "sweep" / "runs" / name / "config.json").read_text())
        assert config["train"]["steps"] == 12 and config["train"]["seeds"] == [0, 1] and config["train"]["env"] == "none"
        assert config["hyperparameters"]["beta"] == row["candidate"]["beta"]
        if name.startswith("geo-iql"):
            assert config["table"]["lambda_base_used"] == row["candidate"]["lambda_base"]
        assert "delta_q_common" in row["metrics"] and len(row["metrics"]["true_survival"]) == 2


def test_split_2_is_read_only_after_the_choice_and_only_for_the_chosen(table, tmp_path, events):
    results = sweep.run_sweep([0.01, 0.3], [2.0, 3.0], budget(table, tmp_path), base_beta=3.0)
    kinds = [e[0] for e in events]
    first_test = next(i for i, e in enumerate(events) if e[0] in ("evaluator", "evaluate") and e[-1] == 2)
    assert kinds.count("choose") == 2 and max(i for i, k in enumerate(kinds) if k == "choose") < first_test
    assert all(e[-1] == 1 for e in events[:first_test] if e[0] in ("evaluator", "evaluate"))
    tested = {e[1] for e in events if e[0] == "evaluate" and e[2] == 2}
    chosen = set(results["chosen"].values())
    assert tested == chosen | {"iql-beta-3"}  # the choices and the configured baseline, nothing else
    selection = json.loads((tmp_path / "sweep" / "selection.json").read_text())
    assert selection["chosen"] == results["chosen"]
    for algo, name in results["chosen"].items():  # the choice is the split-1 argmax of the rule's metric
        names = [n for n in selection["validation"] if n.startswith(algo + "-")]
        means = {n: sum(selection["validation"][n]["metrics"][sweep.SELECT_BY]) / 2 for n in names}
        assert means[name] == max(means.values())
    assert {r["split"] for r in results["test"].values()} == {2}
    assert (tmp_path / "sweep" / "results.md").read_text().count("| Geo-IQL (λ_base = ") == 1


def test_a_rerun_skips_every_finished_candidate(table, tmp_path, events, monkeypatch):
    b = budget(table, tmp_path)
    first = sweep.run_sweep([0.01], [3.0], b, base_beta=3.0)
    (tmp_path / "sweep" / "validation" / "iql-beta-3.json").unlink()  # its run finished; its split-1 row was lost

    def no_training(config):
        raise AssertionError(f"trained again: {config}")

    monkeypatch.setattr("trainer.loop.train", no_training)
    events.clear()
    again = sweep.run_sweep([0.01], [3.0], b, base_beta=3.0)
    assert again["test"] == first["test"] and again["chosen"] == first["chosen"]
    assert [e for e in events if e[0] == "evaluator"] == [("evaluator", 1)]  # only the lost row, from the finished run
    with pytest.raises(UserError, match="another budget"):
        sweep.selection_step(sweep.make_candidates([0.01], [3.0], 3.0)[0], sweep.Budget(**{**vars(b), "steps": 13}))


CANDS = [sweep.Candidate("iql", float(b)) for b in (0.5, 1, 2, 4)]


def rows(values, agreement=None, split=1):
    """Fixed split-1 rows for CANDS: per-seed true_survival v ± 0.01 (mean v), agreement a."""
    agreement = agreement or [0.4] * len(values)
    return {c.name: {"split": split, "metrics": {"true_survival": [v - 0.01, v + 0.01], "agreement": [a, a]}}
            for c, v, a in zip(CANDS, values, agreement)}


def test_choose_is_the_argmax_of_the_split_1_metric_with_the_stated_tie_breaks():
    assert [c.value for c in CANDS] == [0.5, 1.0, 2.0, 4.0]
    assert sweep.choose(CANDS, rows([0.70, 0.75, 0.72, 0.74]), metric="true_survival").beta == 1.0
    assert sweep.choose(CANDS, rows([0.70, 0.75, 0.72, 0.78]), metric="true_survival").beta == 4.0
    # A tie in the metric goes to the higher agreement, then to the smaller value.
    assert sweep.choose(CANDS, rows([0.8, 0.8, 0.8, 0.7], agreement=[0.40, 0.45, 0.45, 0.5]), metric="true_survival").beta == 1.0
    assert sweep.choose(CANDS, rows([0.8, 0.8, 0.8, 0.7], agreement=[0.46, 0.45, 0.45, 0.5]), metric="true_survival").beta == 0.5
    r = rows([0.70, 0.75, 0.72, 0.74])
    for c, w in zip(CANDS, (0.1, 0.1, 0.1, 0.9)):
        r[c.name]["metrics"]["wis_survival"] = [w, w]
    assert sweep.choose(CANDS, r).beta == 4.0  # the default rule: WIS on split 1
    with pytest.raises(ValueError, match="split-1"):
        sweep.choose(CANDS, rows([0.7, 0.8, 0.6, 0.5], split=2), metric="true_survival")


def test_the_budgets_must_be_equal_and_the_baseline_is_the_configured_iql():
    geo, iql, base = sweep.make_candidates([0.3, 0.01], [5, 1], 3.0)
    assert [c.lambda_base for c in geo] == [0.01, 0.3] and {c.beta for c in geo} == {3.0}
    assert [c.beta for c in iql] == [1.0, 5.0] and base == sweep.Candidate("iql", 3.0)
    assert sweep.configured_beta() == 3.0
    with pytest.raises(UserError, match="equal selection budgets"):
        sweep.make_candidates([0.01, 0.1], [3.0], 3.0)
    with pytest.raises(UserError, match="> 0"):
        sweep.make_candidates([0.0], [3.0], 3.0)

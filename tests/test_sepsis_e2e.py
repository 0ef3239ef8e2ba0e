"""geo-build → geo-train on a small icu-sepsis-v2 sample: every summary key of the sepsis metrics."""
import csv
import json

import pytest

import geo_data.sepsis as sepsis
from penalty_builder.build import build_table
from trainer.loop import TrainConfig, train

METRICS = ("agreement", "p_clinician_action", "kl_divergence", "entropy", "terminal_agreement", "vaso_deviation",
           "fluid_deviation", "extreme_agreement", "true_survival", "true_survival_softmax", "wis_survival",
           "wis_ess", "clinician_survival", "optimal_survival", "true_survival_best", "delta_q_common")


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """The registered name, served by a 300-patient sample so the test stays small."""
    mp = pytest.MonkeyPatch()
    small = [sepsis.DatasetInfo(**{**vars(sepsis.datasets()[0]), "load": lambda: sepsis.sample_icu_sepsis(n_patients=300)})]
    mp.setattr(sepsis, "datasets", lambda: small)
    path = build_table("icu-sepsis-v2", out=tmp_path_factory.mktemp("tables") / "sepsis.parquet", index="flat")
    yield path
    mp.undo()


@pytest.mark.parametrize("algo", ["geo-iql", "bc"])
def test_geo_build_then_geo_train_writes_every_sepsis_metric(table, tmp_path, algo):
    run = train(TrainConfig(device="cpu", penalties=str(table), algo=algo, steps=40, eval_every=20, seeds=(0, 1),
                            out=str(tmp_path / algo), progress=False, log_every=20, checkpoint_every=1000))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["dataset"] == "icu-sepsis-v2"
    expected = METRICS + (("delta_q",) if algo != "bc" else ())
    for key in expected:
        entry = summary["metrics"][key]
        assert len(entry["per_seed"]) == 2 and entry["mean"] == pytest.approx(sum(entry["per_seed"]) / 2)
    m = summary["metrics"]
    assert 0.75 < m["true_survival"]["mean"] < m["optimal_survival"]["mean"]
    assert summary["reference"]["clinician_survival"] == pytest.approx(0.781845, abs=1e-6)
    assert summary["reference"]["optimal_survival"] == pytest.approx(0.875142, abs=1e-6)
    # ΔQ over training (the paper's Fig. 7): one eval row per seed at every evaluation.
    with open(run / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "eval" and r["metric"] == "agreement"]
    assert sorted({int(r["step"]) for r in rows}) == [20, 40] and len(rows) == 4


def test_a_mimic_cohort_csv_trains_with_the_offline_metrics(tmp_path):
    """A real-cohort CSV (here: written from a small ICU-Sepsis sample) through geo-build and geo-train."""
    t = sepsis.sample_icu_sepsis(n_patients=60, seed=2)
    e = t.extras
    header = ["traj", "step", "m:charttime"] + [f"o:f{j}" for j in range(t.obs_dim)] + ["a:action", "r:reward"]
    with open(tmp_path / "cohort.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for i in range(len(t)):
            w.writerow([e["patient"][i], e["step"][i], "2150-01-01", *t.observations[i], t.actions[i], t.rewards[i]])
    table = build_table(tmp_path / "cohort.csv", out=tmp_path / "cohort.parquet", index="flat")
    run = train(TrainConfig(device="cpu", penalties=str(table), steps=20, eval_every=20, seeds=(0,), out=str(tmp_path / "run"),
                            progress=False, log_every=20, checkpoint_every=1000))
    metrics = json.loads((run / "summary.json").read_text())["metrics"]
    assert {"agreement", "delta_q", "terminal_agreement", "extreme_agreement"} <= set(metrics)
    assert not {"true_survival", "kl_divergence", "delta_q_common"} & set(metrics)  # no MDP behind a real cohort

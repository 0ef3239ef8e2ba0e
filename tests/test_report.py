"""The report builder on small run directories and a tiny penalty table written here."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from geo_data.table import read_meta, write_table
from geo_reproduce import provenance
from geo_reproduce.report.paper import WIS_METRIC
from geo_reproduce.report.render import build_report
from geo_reproduce.report.runs import (dataset_short, dataset_source, describe_dataset, display_name, find_runs, labelled,
                                   load_run, task_of)
from geo_reproduce.report.tables import comparisons_table, compute_table
from geo_reproduce.report.verdicts import verdict_bc_floor, verdict_beats, verdict_equivalent, verdict_hopper_gain, verdict_speed

PNG = b"\x89PNG\r\n\x1a\n"


def summary_metric(values):
    values = [float(v) for v in values]
    return {"per_seed": values, "mean": float(np.mean(values)), "std": float(np.std(values, ddof=1))}


SEEDS = 5  # the profiles' seed count; a verdict needs geo_reproduce.report.pairs.MIN_SEEDS


def seeds_around(mean, std, n=SEEDS):
    """n values with exactly this mean and sample (ddof 1) std, symmetric (their IQM is the mean too), at three
    values at most: the outer ones repeated (5 seeds: −, −, 0, +, +)."""
    z = np.sign(np.linspace(-1.0, 1.0, n))
    return mean + std * z / z.std(ddof=1)


def write_run(root: Path, dataset: str, algo: str, metrics: dict, curves: dict | None = None, *,
              steps=1000, steps_per_s=100.0, reference=None, stamp=None, config=None, done=None) -> Path:
    """A run directory; `done` < `steps`: unfinished at step `done`."""
    path = root / f"{dataset}-{algo}"
    path.mkdir(parents=True)
    seeds, done = list(range(len(next(iter(metrics.values()))))), steps if done is None else done
    summary = {"algo": algo, "dataset": dataset, "seeds": seeds, "steps": steps, "steps_done": done, "finished": done == steps,
               "wall_time_s": steps / steps_per_s, "steps_per_s": steps_per_s,
               "metrics": {k: summary_metric(v) for k, v in metrics.items()}, "reference": reference or {}}
    (path / "summary.json").write_text(json.dumps(summary))
    (path / "config.json").write_text(json.dumps({"train": {"algo": algo, "dataset": dataset}, "device": "cpu", **(config or {})}))
    if stamp:
        (path / "reproduce.json").write_text(json.dumps(stamp))
    rows = ["step,seed,phase,metric,value"]
    for metric, per_step in (curves or {}).items():
        for step, values in per_step.items():
            rows += [f"{step},{s},eval,{metric},{v}" for s, v in zip(seeds, values)]
            rows += [f"{step},{s},train,{metric},999" for s in seeds]  # train-phase rows must not leak into curves
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    return path


def mujoco(root, task, algo, mean, std, **kw):
    scores = seeds_around(mean, std)
    curves = {"score": {500: scores / 2, 1000: scores}}
    return write_run(root, f"{task}-gen", algo, {"score": scores, "score_best": scores + 1, "return": scores * 30}, curves, **kw)


def sepsis(root, algo, delta_q, agreement=0.6, terminal=0.8, entropy=0.7, vaso=0.5, dq_curve=None, survival=(0.80, 0.82), **kw):
    n = SEEDS
    metrics = {"agreement": [agreement] * n, "p_clinician_action": [0.55] * n, "kl_divergence": [0.005] * n,
               "delta_q": seeds_around(delta_q, 0.001), "entropy": [entropy] * n, "terminal_agreement": [terminal] * n,
               "vaso_deviation": [vaso] * n, "fluid_deviation": [0.03] * n, "extreme_agreement": [0.98] * n,
               "true_survival": list(np.linspace(*survival, n)), WIS_METRIC: list(np.linspace(0.79, 0.81, n))}
    curve = {"delta_q": {s: seeds_around(v, 0.001) for s, v in zip((100, 200, 300), dq_curve or [delta_q] * 3)}}
    return write_run(root, "icu-sepsis-v2", algo, metrics, curve,
                     reference={"clinician_survival": 0.78, "optimal_survival": 0.9}, **kw)


def tiny_table(path: Path, n=200) -> Path:
    rng = np.random.default_rng(0)
    knn = rng.gamma(2.0, 1.0, n).astype(np.float32)
    tau = float(np.quantile(knn, 0.3))
    sigma = float(np.median(np.abs(knn - tau)))
    u = (knn - tau) / sigma
    rho = 1 / (1 + np.maximum(0, u))
    lam = 0.1 * (2 - 1.5 * rho)
    meta = {"dataset": "hopper-medium-replay-gen", "dataset_fingerprint": "f" * 64,
            "params": {"k": 10, "alpha": 0.3, "lambda_base": 0.1, "epsilon": 1e-6},
            "stats": {"n": n, "tau": tau, "sigma_mad": sigma}, "embedding": {}, "versions": {}}
    cols = {"knn_distance": knn, "uncertainty": u, "density": rho, "lambda_adapt": lam, "penalty": lam * np.maximum(0, u)}
    return write_table(path, cols, meta)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One report over crafted runs, built once (about 20 s on the slower CPU) and read by every test here."""
    tmp_path = tmp_path_factory.mktemp("report")
    runs = tmp_path / "runs"
    mujoco(runs, "hopper-medium-replay", "geo-iql", 100.0, 5.0, steps_per_s=99.0,
           stamp={"budget": {"profile": "quick", "steps": 1000}},
           config={"reward_scale": 0.25, "settings": {"scale_penalty": True}, "table": {"lambda_base_used": 0.3}})
    mujoco(runs, "hopper-medium-replay", "iql", 80.0, 10.5)  # 69.5, 69.5, 80, 90.5, 90.5: below Geo-IQL's 95–105
    mujoco(runs, "hopper-medium-replay", "cql", 85.0, 10.0, steps_per_s=40.0)
    mujoco(runs, "hopper-medium-replay", "bc", 50.0, 10.0)
    mujoco(runs, "walker2d-medium-replay", "geo-iql", 70.0, 5.0,
           config={"reward_scale": 0.5, "settings": {"scale_penalty": False}, "table": {"lambda_base_used": 0.3}})
    mujoco(runs, "walker2d-medium-replay", "iql", 90.0, 5.0)  # gap 20 > std sum 10: not equivalent
    sepsis(runs, "iql", -0.02, agreement=0.7, terminal=0.75, entropy=0.8, vaso=0.4, dq_curve=[-0.01, -0.02, -0.02])
    sepsis(runs, "geo-iql", 0.01, agreement=0.6, terminal=0.86, entropy=0.7, vaso=0.6, dq_curve=[-0.01, 0.01, 0.01],
           survival=(0.84, 0.86))
    table = tiny_table(tmp_path / "hopper.parquet")
    phi = np.random.default_rng(1).normal(size=(200, 5)).astype(np.float32)
    out = tmp_path / "report"
    md = build_report(find_runs([runs]), [table], out, context={"profile": "quick", "commands": ["make reproduce"]},
                             embeddings=lambda t: (phi, phi[:20] + 3))
    return out, md.read_text()


def test_the_budget_line_names_the_runs_of_each_budget(built):
    line = next(line for line in built[1].splitlines() if line.startswith("**Budget:**"))
    assert "quick: 1,000 steps × 5 seeds (hopper-medium-replay Geo-IQL)" in line  # the one run stamped with a profile
    assert "1,000 steps × 5 seeds (hopper-medium-replay BC, hopper-medium-replay CQL, hopper-medium-replay IQL, " in line


def test_table1_values_paper_columns_and_differences(built):
    out, _ = built
    rows = {(r["task"], r["algo"]): r for r in read_csv(out / "table1.csv")}
    assert len(rows) == 12  # 3 tasks × 4 algorithms, missing runs kept as empty cells
    geo = rows[("hopper-medium-replay", "geo-iql")]
    assert float(geo["score_mean"]) == pytest.approx(100.0)
    assert float(geo["score_std"]) == pytest.approx(5.0)
    assert float(geo["score_best_mean"]) == pytest.approx(101.0)
    assert float(geo["paper_mean"]) == 98.94 and float(geo["paper_std"]) == 5.33
    assert float(geo["diff_last"]) == pytest.approx(100.0 - 98.94)
    assert "local regeneration" in geo["dataset_source"] and "not D4RL" in geo["dataset_source"]
    assert geo["budget"].startswith("quick: 1,000 steps × 5 seeds")
    missing = rows[("halfcheetah-medium-replay", "cql")]
    assert missing["score_mean"] == "" and float(missing["paper_mean"]) == 45.41


def test_sepsis_tables_in_the_papers_units(built):
    out, text = built
    t2 = {(r["algo"], r["metric"]): r for r in read_csv(out / "table2.csv")}
    agr = t2[("iql", "agreement")]
    assert agr["unit"] == "percent" and float(agr["mean"]) == pytest.approx(70.0)
    assert float(agr["paper"]) == 68.68 and float(agr["diff"]) == pytest.approx(70.0 - 68.68)
    dq = t2[("geo-iql", "delta_q")]
    assert float(dq["mean"]) == pytest.approx(0.01) and float(dq["diff"]) == pytest.approx(0.01 - 0.0138)
    assert t2[("bc", "agreement")]["paper"] == ""  # the paper prints IQL and Geo-IQL only
    t3 = {(r["algo"], r["metric"]): r for r in read_csv(out / "table3.csv")}
    assert float(t3[("geo-iql", "extreme_agreement")]["mean"]) == pytest.approx(98.0)
    surv = {r["algo"]: r for r in read_csv(out / "survival.csv")}
    assert float(surv["geo-iql"]["true_survival_mean"]) == pytest.approx(0.85)
    assert float(surv["geo-iql"]["clinician_survival"]) == 0.78
    assert "| Geo-IQL | ΔQ | 0.0100 ± 0.0010 | 0.0138 | -0.0038 |" in text


def test_verdicts_on_crafted_numbers(built):
    out, text = built
    status = {r["claim"]: r for r in read_csv(out / "verdicts.csv")}

    def find(fragment):
        (hit,) = [r for c, r in status.items() if fragment in c]
        return hit

    hopper = find("Geo-IQL beats IQL on hopper")
    assert hopper["status"] == "held" and "IQM Geo-IQL − IQL = +20.00 [" in hopper["evidence"] and "2.10" in hopper["evidence"]
    assert find("surpasses CQL")["status"] == "held"
    spread = find("spread across seeds")
    assert "ratio 2.10" in spread["evidence"] and spread["status"] in ("held", "inconclusive at this budget")
    converge = find("fewer gradient steps")
    # Threshold 62.5 (see the convergence table's test): every IQL and Geo-IQL seed that reaches it does so at 1000.
    assert "threshold 62.5" in converge["evidence"] and converge["status"] == "inconclusive at this budget"
    assert find("IQL on walker2d")["status"] == "not held"
    assert find("IQL on halfcheetah")["status"] == "not tested"
    floor = find("BC is the floor")  # walker2d has neither BC nor CQL: "on every task" is untested there
    assert floor["status"] == "not tested" and "held on 3 of 6 pairs" in floor["evidence"] and "BC not run" in floor["evidence"]
    assert find("the paper's ΔQ")["status"] == "held"
    assert find("one common critic")["status"] == "not tested"  # the crafted runs hold no delta_q_common
    # IQL agrees more (0.7 vs 0.6) but survives more than the clinicians (0.81 vs 0.78): not over-regularised.
    assert find("over-regularises")["status"] == "not held"
    assert find("every evaluation")["status"] == "held"
    assert find("terminal agreement")["status"] == "held"
    assert find("entropy")["status"] == "held"
    assert find("true survival")["status"] == "held"
    assert find("IQL's speed")["status"] == "held"  # 99 vs 100 steps/s ≥ 0.97
    assert find("CQL trains slower")["status"] == "held"
    assert "**not held**" in text and "**held**" in text
    # Each verdict names the data of the runs it read, not every run of its domain.
    assert "hopper-medium-replay-gen" in hopper["ran_on"] and "walker2d" not in hopper["ran_on"]
    assert "walker2d-medium-replay-gen" in find("IQL on walker2d")["ran_on"] and "hopper" not in find("IQL on walker2d")["ran_on"]
    assert "icu-sepsis" in find("entropy")["ran_on"] and "hopper" not in find("entropy")["ran_on"]


def test_hopper_claim_is_inconclusive_when_the_ci_spans_zero(tmp_path):
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0)
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_hopper_gain(runs)
    assert v.status == "inconclusive at this budget" and "= +10.00 [-" in v.evidence  # a mean gain of 10, CI below 0


def test_statistics_comparisons_and_convergence_tables(built):
    out, text = built
    rows = {(r["task"], r["algo"]): r for r in read_csv(out / "statistics.csv")}
    geo = rows[("hopper-medium-replay", "geo-iql")]
    assert float(geo["iqm"]) == pytest.approx(100.0) and float(geo["sample_std"]) == pytest.approx(5.0)
    assert float(geo["iqm_low"]) < 100.0 < float(geo["iqm_high"])
    pairs = {(r["task"], r["other"]): r for r in read_csv(out / "comparisons.csv")}
    assert pairs[("hopper-medium-replay", "bc")]["verdict"] == "held"
    assert float(pairs[("hopper-medium-replay", "bc")]["p_improvement"]) == 1.0
    assert pairs[("walker2d-medium-replay", "iql")]["verdict"] == "not held"
    conv = {(r["task"], r["algo"]): r for r in read_csv(out / "convergence.csv")}
    # Every curve is (score/2 at 500, score at 1000). Threshold: half-way from the lowest IQM at the first
    # evaluation (BC's 40, 50, 60 halved: 25) to the best final IQM (Geo-IQL's 100): 62.5.
    assert float(conv[("hopper-medium-replay", "geo-iql")]["threshold"]) == pytest.approx(62.5)
    # Geo-IQL's seeds are at 47.5, 50, 52.5 by step 500 and 95, 100, 105 at 1000: all three reach it at 1000.
    assert float(conv[("hopper-medium-replay", "geo-iql")]["steps_iqm"]) == pytest.approx(1000.0)
    assert int(conv[("hopper-medium-replay", "bc")]["reached"]) == 0  # BC ends at 40, 50, 60: below 62.5
    assert int(conv[("hopper-medium-replay", "iql")]["reached"]) == 5  # IQL ends at 69.5–90.5: every seed
    assert (out / "figures" / "performance_profiles.png").read_bytes().startswith(PNG)


def test_speed_claim_not_held_when_geo_iql_is_slower(tmp_path):
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=90.0)
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    geo, cql = verdict_speed(runs)
    assert geo.status == "not held" and "0.90×" in geo.evidence
    assert cql.status == "not tested"


def test_csvs_figures_and_labels(built):
    out, text = built
    for name in ("table1", "table2", "table3", "survival", "compute", "penalties", "reward_scale", "verdicts"):
        assert (out / f"{name}.csv").is_file() and f"`{name}.csv`" in text
    figures = sorted((out / "figures").glob("*.png"))
    names = {p.name for p in figures}
    assert {"fig6_learning_curves.png", "fig7_delta_q.png", "penalty_hist_hopper-medium-replay-gen.png",
            "fig1_embedding_hopper-medium-replay-gen.png"} <= names
    for p in figures:
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 1000
    assert "hopper-medium-replay-gen: local regeneration" in text
    assert "| hopper-medium-replay-gen (local regeneration, not D4RL) | 200 |" in text  # the penalty statistics
    assert "D4RL's dataset file" not in text
    assert "not the paper's MIMIC-III cohort" in text
    assert "    make reproduce" in text and "- torch:" in text


def test_the_reward_scale_section_weighs_the_penalty_under_each_form(built):
    """c·(r − P) weighs P as one unit of r; the paper's c·r − P as 1/c (issue 24, 4c); a run without the record is left out."""
    out, text = built
    rows = {r["task"]: r for r in read_csv(out / "reward_scale.csv")}
    assert set(rows) == {"hopper-medium-replay", "walker2d-medium-replay"}  # sepsis' geo-iql run records neither
    hopper, walker = rows["hopper-medium-replay"], rows["walker2d-medium-replay"]
    assert (hopper["scale_penalty"], float(hopper["penalty_weight"]), float(hopper["paper_form_weight"])) == ("True", 1.0, 4.0)
    assert (walker["scale_penalty"], float(walker["penalty_weight"]), float(walker["paper_form_weight"])) == ("False", 2.0, 2.0)
    assert "| hopper-medium-replay | 0.2500 | c·(r − P) | 0.30 | 1.00 | 4.00 |" in text
    assert "c·r − P (the paper's Algorithm 1)" in text


def test_penalty_statistics_from_the_table(built):
    out, _ = built
    (row,) = read_csv(out / "penalties.csv")
    assert row["dataset"] == "hopper-medium-replay-gen" and int(row["N"]) == 200
    assert float(row["share_penalised"]) == pytest.approx(0.7, abs=0.01)  # α = 0.3: the closest 30 % go free
    assert float(row["k"]) == 10 and float(row["alpha"]) == 0.3


def test_learning_curves_use_eval_rows_only(built):
    run = load_run(built[0].parent / "runs" / "hopper-medium-replay-gen-geo-iql")
    steps, values = run.curve("score")
    assert steps.tolist() == [500, 1000] and values.shape == (2, SEEDS)
    np.testing.assert_allclose(values[1], seeds_around(100.0, 5.0))


@pytest.mark.parametrize("name, task", [("hopper-medium-replay-v2", "hopper-medium-replay"),
                                        ("walker2d-medium-replay-gen", "walker2d-medium-replay"),
                                        ("datasets/halfcheetah-medium-replay-gen-cap20000.hdf5", "halfcheetah-medium-replay"),
                                        ("icu-sepsis-v2", "icu-sepsis")])
def test_task_names(name, task):
    assert task_of(name) == task


def test_dataset_descriptions_never_pass_a_regeneration_off_as_d4rl():
    assert describe_dataset("hopper-medium-replay-v2") == "hopper-medium-replay-v2: D4RL's dataset file"
    capped = describe_dataset("hopper-medium-replay-gen", capped_steps=20000)
    assert "capped local regeneration (20,000 env steps)" in capped and "not D4RL" in capped


def test_speeds_from_different_machines_are_not_compared(tmp_path):
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=50.0, stamp={"machine": "a (1 torch threads)"})
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0, stamp={"machine": "a (2 torch threads)"})
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    geo, _ = verdict_speed(runs)
    assert geo.status == "not tested" and "not comparable" in geo.evidence and "0.50×" not in geo.evidence


def test_an_unfinished_run_decides_no_speed(tmp_path):
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=50.0, done=500)  # a rate so far
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0)
    mujoco(tmp_path, "walker2d-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=99.0)
    mujoco(tmp_path, "walker2d-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0)
    geo, _ = verdict_speed(runs := {(r.task, r.algo): r for r in find_runs([tmp_path])})
    assert geo.status == "held" and "0.50×" not in geo.evidence and "where both finished" in geo.claim
    assert "1 of 2 datasets compared" in geo.evidence and "hopper-medium-replay not compared (unfinished)" in geo.evidence
    runs[("hopper-medium-replay", "geo-iql")].summary["finished"] = True
    assert verdict_speed(runs)[0].status == "not held"  # 0.50× once it is finished


def test_a_file_dataset_is_shown_by_folder_and_name():
    assert display_name("/work/x/datasets/capped-12000/hopper-medium-replay-gen.hdf5") == \
        "capped-12000/hopper-medium-replay-gen.hdf5"
    assert display_name("icu-sepsis-v2") == "icu-sepsis-v2"
    assert labelled("datasets/capped-12000/hopper-medium-replay-gen.hdf5").endswith("(local regeneration, not D4RL)")
    assert labelled("hopper-medium-replay-v2") == "hopper-medium-replay-v2"


def test_provenance_is_read_from_the_record_and_from_older_stamps_words(tmp_path):
    record = provenance.record("capped-regeneration", "hopper-medium-replay-gen", cap=12_000)
    new = mujoco(tmp_path / "new", "hopper-medium-replay", "iql", 80.0, 5.0, stamp={"provenance": record})
    old = mujoco(tmp_path / "old", "hopper-medium-replay", "iql", 80.0, 5.0,
                 stamp={"dataset_source": "hopper-medium-replay-gen: capped local regeneration (12,000 env steps) by "
                                          "geo-data generate (SAC replay buffer), not D4RL's dataset"})
    for path in (new, old):
        run = load_run(path)
        assert dataset_short(run) == "hopper-medium-replay-gen (not D4RL: capped local regeneration)"
        assert dataset_source(run) == provenance.describe(record)


def test_step_ticks_are_short():
    from geo_common.figures import pyplot, steps_axis

    fig, ax = pyplot().subplots()
    steps_axis(ax)
    short = ax.xaxis.get_major_formatter()
    assert [short(x, 0) for x in (0, 500, 25_000, 200_000, 1_500_000)] == ["0", "500", "25k", "200k", "1.5M"]
    pyplot().close(fig)


def test_sepsis_statistics_give_iqm_cis_and_the_difference(built):
    out, text = built
    rows = {r["metric"]: r for r in read_csv(out / "sepsis_statistics.csv")}
    agreement = rows["agreement"]
    assert float(agreement["iqm_iql"]) == pytest.approx(0.7) and float(agreement["iqm_geo-iql"]) == pytest.approx(0.6)
    assert float(agreement["diff_geo_iql"]) == pytest.approx(-0.1)
    assert float(rows["true_survival"]["diff_low"]) > 0  # Geo-IQL 0.84-0.86 against IQL's 0.80-0.82
    assert "Geo-IQL lower" in text and "Geo-IQL higher" in text


def curve_run(root, task, algo, curve, *, steps, done=None, **kw):
    """A MuJoCo run whose eval curve is {step: per-seed scores}; its final scores are the last step's. Three ascending
    scores a, b, c stand for five seeds a, a, b, c, c (SEEDS): the same IQM and range (and mean, where symmetric),
    enough seeds for a verdict (pairs.MIN_SEEDS)."""
    curve = {step: [v[0], v[0], v[1], v[2], v[2]] if len(v) == 3 else v for step, v in curve.items()}
    final = curve[max(curve)]
    return write_run(root, f"{task}-gen", algo, {"score": final}, {"score": curve}, steps=steps, done=done, **kw)


def test_an_unfinished_pair_is_compared_at_the_last_step_both_evaluated_and_decides_nothing(tmp_path):
    # IQL at step 30 is ahead only because it trained longer: at step 10, the one both evaluated, Geo-IQL leads.
    curve_run(tmp_path, "halfcheetah-medium-replay", "iql", {10: [40, 41, 42], 20: [50, 51, 52], 30: [60, 61, 62]},
              steps=100, done=31)
    curve_run(tmp_path, "halfcheetah-medium-replay", "geo-iql", {10: [47, 48, 49]}, steps=100, done=12)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_equivalent(runs, "halfcheetah-medium-replay")
    assert v.status == "not tested" and "interim" in v.evidence and "at step 10," in v.evidence
    assert "IQM Geo-IQL − IQL = +7.00" in v.evidence  # 48 − 41, not 48 − 61
    assert "IQL at 31/100 steps" in v.evidence and "Geo-IQL at 12/100 steps" in v.evidence
    row = comparisons_table(runs).csv_rows[0]
    assert row[:4] == ["halfcheetah-medium-replay", "iql", 10, True]
    assert row[4] == pytest.approx(7.0) and row[-1] == "none (interim: Geo-IQL higher)"


def test_the_bc_floor_is_not_held_while_one_of_its_algorithms_has_no_step_in_common_with_bc(tmp_path):
    # IQL is above BC; CQL (unfinished, evaluated at step 5 only) shares no evaluated step with BC's 10, 20: untested.
    curve_run(tmp_path, "hopper-medium-replay", "bc", {10: [10, 11, 12], 20: [20, 21, 22]}, steps=20)
    curve_run(tmp_path, "hopper-medium-replay", "iql", {10: [40, 41, 42], 20: [60, 61, 62]}, steps=20)
    curve_run(tmp_path, "hopper-medium-replay", "cql", {5: [1, 2, 3]}, steps=200, done=7)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_bc_floor(runs)
    assert v.status == "not tested" and "IQL − BC on hopper-medium-replay" in v.evidence
    assert "CQL − BC on hopper-medium-replay: no step both evaluated yet (CQL at 7/200 steps, BC 20 steps)" in v.evidence
    del runs[("hopper-medium-replay", "cql")]
    v = verdict_bc_floor(runs)  # "each ... on every task": an algorithm not run is a pair untested, not left out
    assert v.status == "not tested" and "held on 1 of 3 pairs" in v.evidence and "CQL − BC on hopper-medium-replay (CQL not run)" in v.evidence
    assert v.evidence.count("CQL − BC on hopper-medium-replay") == 1  # named once with its reason
    curve_run(tmp_path / "more", "hopper-medium-replay", "cql", {10: [30, 31, 32], 20: [50, 51, 52]}, steps=20)
    curve_run(tmp_path / "more", "hopper-medium-replay", "geo-iql", {10: [30, 31, 32], 20: [70, 71, 72]}, steps=20)
    runs.update({(r.task, r.algo): r for r in find_runs([tmp_path / "more"])})
    assert verdict_bc_floor(runs).status == "held"  # every pair of the one task run, at one budget


def test_finished_runs_of_two_budgets_compare_at_the_shorter_one(tmp_path):
    # CQL's 20-step budget against Geo-IQL's 100-step run: Geo-IQL's score at ITS step 20, not its final one.
    curve_run(tmp_path, "hopper-medium-replay", "cql", {10: [30, 31, 32], 20: [50, 51, 52]}, steps=20)
    curve_run(tmp_path, "hopper-medium-replay", "geo-iql", {10: [20, 21, 22], 20: [40, 41, 42], 100: [90, 91, 92]}, steps=100)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_beats(runs, "hopper-medium-replay", "geo-iql", "cql", "Geo-IQL surpasses CQL")
    # Geo-IQL at step 20 is mid-schedule (its learning rate still high): the numbers are kept, the claim undecided
    assert v.status == "not tested" and "at step 20, the shorter budget, the longer run mid-schedule" in v.evidence
    assert "= -10.00" in v.evidence
    geo_vs_cql = {r[1]: r for r in comparisons_table(runs).csv_rows}["cql"]
    assert geo_vs_cql[2:4] == [20, False] and geo_vs_cql[-1] == "none (other budgets: Geo-IQL lower)"


def test_finished_runs_of_one_budget_compare_their_finals(tmp_path):
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 100.0, 5.0)
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 5.0)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_hopper_gain(runs)
    assert v.status == "held" and v.evidence.startswith("IQM Geo-IQL − IQL = +20.00")


def test_a_run_continued_on_another_cpu_has_no_speed_to_compare(tmp_path):
    moved = {"cpu_from_step": {"0": "Xeon, AVX-512, no AMX", "78328": "AMD EPYC, no AMX"}}
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=50.0)
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0, config=moved)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    geo, _ = verdict_speed(runs)
    assert geo.status == "not tested" and "0.50×" not in geo.evidence
    assert "IQL continued on another CPU: Xeon, AVX-512, no AMX → AMD EPYC, no AMX" in geo.evidence
    rows = {r[1]: r for r in compute_table(runs).csv_rows}
    assert rows["geo-iql"][4] == "" and rows["iql"][4] == ""  # no ratio to IQL
    assert rows["iql"][5].endswith("; CPUs Xeon, AVX-512, no AMX → AMD EPYC, no AMX")


def test_a_resumed_run_has_no_speed_to_compare(tmp_path):
    """A run continued in later sessions (config.json's resumes) averages their rates, shared cores or not: none is
    set beside another's, though every resume ran on one CPU."""
    resumed = {"resumes": [{"step": 500, "when": "2026-12-25T01:00:00+00:00", "machine": "vm", "changed": {}}]}
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 90.0, 5.0, steps_per_s=50.0, config=resumed)
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 21.0, steps_per_s=100.0)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    geo, _ = verdict_speed(runs)
    assert geo.status == "not tested" and "0.50×" not in geo.evidence
    assert "Geo-IQL (1 resume) continued in later sessions" in geo.evidence


def test_runs_of_two_profiles_are_said_and_one_profile_picks_its_own(tmp_path):
    mujoco(tmp_path / "cpu", "hopper-medium-replay", "geo-iql", 90.0, 5.0, stamp={"budget": {"profile": "cpu"}})
    mujoco(tmp_path / "lambda", "hopper-medium-replay", "geo-iql", 70.0, 5.0, stamp={"budget": {"profile": "cpu-lambda"}})
    with pytest.warns(UserWarning, match=r"two geo-iql runs on hopper-medium-replay: .*cpu.* set aside .*profile cpu-lambda"):
        assert [r.path.parent.name for r in find_runs([tmp_path])] == ["lambda"]  # the newer
    assert [r.path.parent.name for r in find_runs([tmp_path], profile="cpu")] == ["cpu"]


def test_the_report_cli_refuses_a_profile_with_no_runs(tmp_path, capsys):
    from geo_reproduce.report.__main__ import main

    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 5.0, stamp={"budget": {"profile": "cpu"}})
    with pytest.raises(SystemExit) as exit_:
        main(["--runs", str(tmp_path), "--profile", "cpo", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and "error: no runs of profile cpo" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_sensitivity_run_stands_beside_its_run_and_changes_no_verdict(tmp_path):
    runs = tmp_path / "runs"
    curve_run(runs / "main", "hopper-medium-replay", "geo-iql", {10: [50, 51, 52], 20: [60, 61, 62]}, steps=20,
              config={"table": {"lambda_base_used": 0.3}})
    curve_run(runs / "main", "hopper-medium-replay", "iql", {10: [40, 41, 42], 20: [50, 51, 52]}, steps=20)
    curve_run(runs / "lambda", "hopper-medium-replay", "geo-iql", {10: [30, 31, 32]}, steps=20, done=12,
              config={"overrides": ["geo-iql.lambda_base=0.1"], "table": {"lambda_base_used": 0.1}})
    main, variant = find_runs([runs / "main"]), find_runs([runs / "lambda"])
    build_report(main, [], tmp_path / "out", variants=variant)
    rows = read_csv(tmp_path / "out" / "sensitivity.csv")
    assert [(r["variant"], r["lambda_base"], r["lambda_base_report"], r["step"], r["interim"]) for r in rows] == \
        [("geo-iql.lambda_base=0.1", "0.1", "0.3", "10", "True")]  # the variant is unfinished: at its step 10
    assert float(rows[0]["delta"]) == pytest.approx(-20.0)  # 31 − 51, not 31 − 61
    assert (rows[0]["step_iql"], float(rows[0]["delta_iql"])) == ("10", pytest.approx(-10.0))  # and 31 − 41, IQL's at 10
    verdict = {r["claim"]: r for r in read_csv(tmp_path / "out" / "verdicts.csv")}
    gain = next(v for c, v in verdict.items() if c.startswith("Geo-IQL beats IQL on hopper"))
    assert gain["status"] == "held" and "+10.00" in gain["evidence"]  # the report's own Geo-IQL run, not the variant
    assert "## Sensitivity and control runs (nothing is chosen from them)" in (tmp_path / "out" / "REPORT.md").read_text()


def test_a_variant_in_another_precision_is_labelled_by_it(tmp_path):
    # bf16-check's report: each bf16 run beside its fp32 one, the precision named where no override differs.
    runs = tmp_path / "runs"
    curve_run(runs / "fp32", "walker2d-medium-replay", "iql", {10: [40, 41, 42]}, steps=10, config={"precision": "fp32"})
    curve_run(runs / "bf16", "walker2d-medium-replay", "iql", {10: [41, 42, 43]}, steps=10,
              config={"precision": "bf16-tensors"})
    curve_run(runs / "same", "walker2d-medium-replay", "iql", {10: [30, 31, 32]}, steps=10,
              config={"precision": "fp32", "overrides": ["iql.beta=1"]})
    build_report(find_runs([runs / "fp32"]), [], tmp_path / "out", variants=[*find_runs([runs / "bf16"]), *find_runs([runs / "same"])])
    rows = {r["variant"]: r for r in read_csv(tmp_path / "out" / "sensitivity.csv")}
    assert set(rows) == {"precision bf16-tensors", "iql.beta=1"}
    assert float(rows["precision bf16-tensors"]["delta"]) == pytest.approx(1.0)  # bf16 − fp32


def test_a_step_where_a_seed_has_no_evaluation_is_not_the_common_one(tmp_path):
    # IQL's last evaluation lost a seed (a run killed while writing it): the pair compares at step 10.
    curve_run(tmp_path, "halfcheetah-medium-replay", "iql", {10: [40, 41, 42], 20: [50, 51, float("nan")]}, steps=100, done=21)
    curve_run(tmp_path, "halfcheetah-medium-replay", "geo-iql", {10: [47, 48, 49], 20: [57, 58, 59]}, steps=100, done=22)
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    assert comparisons_table(runs).csv_rows[0][2] == 10


def test_figure_titles_fit_their_panels(tmp_path, monkeypatch):
    """Fig. 6 on the longest names the report shows (D4RL-sized regenerations, two budgets on one panel): each panel's
    title is two lines, the dataset's true name and its kind, no wider than its panel, so none runs into the next; the
    budget is the legend's title, or each run's steps in the legend where they differ."""
    from geo_reproduce.report import figures

    root = tmp_path / "runs"
    for task in ("halfcheetah-medium-replay", "hopper-medium-replay", "walker2d-medium-replay"):
        for algo in ("bc", "iql", "geo-iql"):
            write_run(root, f"{task}-d4rlsize-gen", algo, {"score": [1.0, 2.0, 3.0]},
                      {"score": {s: [s / 100.0] * 3 for s in (100, 200)}}, steps=200,
                      stamp={"budget": {"profile": "cpu", "steps": 200, "eval_episodes": 10}})
    write_run(root, "hopper-medium-replay-d4rlsize-gen", "cql", {"score": [1.0, 2.0, 3.0]},
              {"score": {100: [1.0] * 3}}, steps=100, stamp={"budget": {"profile": "cpu-cql", "steps": 100}})
    drawn = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.append(fig) or path)
    figures.fig_learning_curves({(r.task, r.algo): r for r in find_runs([root])}, tmp_path / "fig6.png")
    (fig,) = drawn
    renderer = fig.canvas.get_renderer()
    spans = []
    for ax in fig.axes:
        title = ax.title
        lines = title.get_text().split("\n")
        assert lines[0].endswith("-medium-replay-d4rlsize-gen") and lines[1:] == ["not D4RL: local regeneration"], lines
        box, panel = title.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert panel.x0 - 1 <= box.x0 and box.x1 <= panel.x1 + 1, (title.get_text(), box, panel)
        spans.append((box.x0, box.x1))
    assert all(left[1] < right[0] for left, right in zip(spans, spans[1:]))
    budgets = [ax.get_legend().get_title().get_text() for ax in fig.axes]  # the budget: the legend's title where shared
    assert budgets == ["cpu: 200 steps × 3 seeds, 10 eval ep", "", "cpu: 200 steps × 3 seeds, 10 eval ep"], budgets
    assert "CQL 100 steps" in [t.get_text() for t in fig.axes[1].get_legend().get_texts()]


def test_geo_plot_titles_its_figure_as_the_report_does(tmp_path, monkeypatch):
    """geo-plot's title: what is plotted, then the data the runs trained on by its true name, fitted to the panel."""
    from geo_common import figures
    from trainer.plot import plot_runs

    runs = [write_run(tmp_path / "runs", "walker2d-medium-replay-d4rlsize-gen", algo, {"score": [1.0, 2.0, 3.0]},
                      {"score": {100: [1.0, 2.0, 3.0], 200: [2.0, 3.0, 4.0]}}, steps=200) for algo in ("iql", "geo-iql")]
    drawn = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.append(fig) or path)
    plot_runs(runs, "score", tmp_path / "score.png")
    (ax,) = drawn[0].axes
    assert ax.get_title() == "score (eval): mean ± std over seeds\nwalker2d-medium-replay-d4rlsize-gen"
    assert ax.title.get_fontsize() <= figures.TITLE_SIZE and ax.get_legend().get_texts()[0].get_fontsize() == figures.LEGEND_SIZE


def test_a_report_holds_the_sections_of_the_domains_it_has_runs_of(tmp_path):
    mujoco(tmp_path / "hopper", "hopper-medium-replay", "iql", 30, 3)
    sepsis(tmp_path / "sepsis", "iql", -0.01)
    for runs, kept, dropped in (("hopper", "table1", "table2"), ("sepsis", "table2", "table1")):
        out = tmp_path / f"out-{runs}"
        build_report([*find_runs([tmp_path / "hopper"]), *find_runs([tmp_path / "sepsis"])], [], out)  # both, then one
        build_report(find_runs([tmp_path / runs]), [], out)
        text = (out / "REPORT.md").read_text()
        assert (out / f"{kept}.csv").is_file() and not (out / f"{dropped}.csv").exists()
        assert ("## Table 2:" in text) == (runs == "sepsis") and ("## Table 1:" in text) == (runs == "hopper")
        claims = [r["claim"] for r in read_csv(out / "verdicts.csv")]
        assert any("sepsis" in c for c in claims) and any("hopper" in c for c in claims)  # every claim, each domain's
        verdicts = text.split("## Verdicts on the paper's claims")[1].split("CSV: `verdicts.csv`")[0]
        rows = [line for line in verdicts.splitlines() if line.startswith("| ") and "**" in line]
        absent = next(line for line in verdicts.splitlines() if line.startswith("Not tested here"))
        other = "hopper-medium-replay" if runs == "sepsis" else "sepsis"  # the other domain's claims: named once, no rows
        assert rows and not any(other in row for row in rows) and other in absent
        assert f"in this report ({len(claims) - len(rows)}): " in absent
    build_report([], [], tmp_path / "out-none")  # no runs at all: every section, each saying so
    assert (tmp_path / "out-none" / "table1.csv").is_file() and (tmp_path / "out-none" / "table2.csv").is_file()


def test_a_run_whose_resume_records_are_damaged_is_one_error_naming_its_config(tmp_path):
    from geo_common.errors import UserError

    run = curve_run(tmp_path, "hopper-medium-replay", "iql", {10: [40, 41, 42]}, steps=10, config={"resumes": "junk"})
    with pytest.raises(UserError, match=r"config.json: a damaged run config \(its resumes malformed\)"):
        find_runs([tmp_path])
    assert run.is_dir()  # read, not touched


def test_a_runs_thread_count_is_its_own_not_the_orchestrators(tmp_path):
    from geo_reproduce.report.runs import machine_of

    stamp = {"machine": "vm (AMD EPYC × 2 cores, 2 torch threads, torch 2.13.0+cpu)"}  # the parent process's count
    curve_run(tmp_path, "hopper-medium-replay", "iql", {10: [1, 2, 3]}, steps=10, stamp=stamp, config={"torch_threads": 1})
    (run,) = find_runs([tmp_path])
    assert machine_of(run) == "vm (AMD EPYC × 2 cores, 1 torch threads, torch 2.13.0+cpu)"
    # A resume under another count: the speed is of both, which the report must say (and set beside neither).
    resumed = {"torch_threads": 1, "resumes": [{"step": 5, "when": "", "machine": "", "changed": {"threads": [1, 2]}},
                                               {"step": 8, "when": "", "machine": "", "changed": {}}]}
    curve_run(tmp_path / "resumed", "hopper-medium-replay", "iql", {10: [1, 2, 3]}, steps=10, stamp=stamp, config=resumed)
    (run,) = find_runs([tmp_path / "resumed"])
    assert machine_of(run) == "vm (AMD EPYC × 2 cores, 1 → 2 torch threads, torch 2.13.0+cpu)"


def test_a_rebuilt_penalty_table_is_said_to_be_one(tmp_path):
    """A table rebuilt on another CPU differs in its last bits: the report must not present its statistics as those
    of the file the runs trained on, and must say nothing where the file is that one."""
    from geo_common.digest import file_sha256

    table = tiny_table(tmp_path / "hopper.parquet")
    for name, sha in (("other", "0" * 64), ("same", file_sha256(table))):
        mujoco(tmp_path / name, "hopper-medium-replay", "iql", 80.0, 5.0,
               config={"table": {"sha256": sha, "dataset_fingerprint": "f" * 64}})
    other = build_report(find_runs([tmp_path / "other"]), [table], tmp_path / "out-other").read_text()
    assert "**Penalty table:** hopper.parquet" in other and "is not the table these runs trained on (000000000000…)" in other
    assert "a rebuild of it" in other  # no parameter differs from the runs' table's (they recorded none)
    same = build_report(find_runs([tmp_path / "same"]), [table], tmp_path / "out-same").read_text()
    assert "**Penalty table:**" not in same
    # Another build of the data (the runs trained on k 5, this is k 10) is not called a rebuild; nor is a table of data
    # no run trained on passed over in silence.
    params = {**read_meta(table)["params"], "k": 5}
    mujoco(tmp_path / "k5", "hopper-medium-replay", "iql", 80.0, 5.0,
           config={"table": {"sha256": "0" * 64, "dataset_fingerprint": "f" * 64, "params": params}})
    k5 = build_report(find_runs([tmp_path / "k5"]), [table], tmp_path / "out-k5").read_text()
    assert "another build of the same data (k 10, not 5)" in k5
    mujoco(tmp_path / "elsewhere", "hopper-medium-replay", "iql", 80.0, 5.0,
           config={"table": {"sha256": "0" * 64, "dataset_fingerprint": "e" * 64}})
    alien = build_report(find_runs([tmp_path / "elsewhere"]), [table], tmp_path / "out-alien").read_text()
    assert "which no run here trained on" in alien
    mujoco(tmp_path / "plain", "hopper-medium-replay", "iql", 80.0, 5.0, config={"dataset": {"fingerprint": "f" * 64}})
    plain = build_report(find_runs([tmp_path / "plain"]), [table], tmp_path / "out-plain").read_text()
    assert "**Penalty table:**" not in plain  # its data's run, trained without a table: nothing to say


def test_the_report_cli_builds_what_a_plan_report_builds(tmp_path, monkeypatch, capsys):
    """Rebuilding a published folder from its runs (python -m geo_reproduce.report) keeps the sections a plan's report
    has: penalty vs quality from the table's dataset, and the profile's note."""
    import geo_data.registry
    from geo_reproduce.plan import PROFILES
    from geo_reproduce.report.__main__ import main
    from test_reproduce import tiny_transitions, write_tiny_table

    t = tiny_transitions()
    table = write_tiny_table(tmp_path / "t.parquet", t)
    monkeypatch.setattr(geo_data.registry, "load_dataset", lambda name: t)
    mujoco(tmp_path / "runs", "hopper-medium-replay", "iql", 80.0, 5.0,
           stamp={"budget": {"profile": "cpu-cql"}, "command": "geo-train --algo iql --steps 1000"})
    main(["--runs", str(tmp_path / "runs"), "--tables", str(table), "--out", str(tmp_path / "out"), "--profile", "cpu-cql"])
    md = (tmp_path / "out" / "REPORT.md").read_text()
    assert "## Penalty vs data quality" in md and (tmp_path / "out" / "quality.csv").is_file()
    assert PROFILES["cpu-cql"].note in md
    commands = md.split("## Commands")[1].split("##")[0]  # how the run was made, then how the report was
    assert commands.index("    geo-train --algo iql --steps 1000\n") < commands.index(f"--tables {table} --out {tmp_path / 'out'} --profile cpu-cql")


def test_too_few_seeds_or_a_missing_score_decide_nothing(tmp_path):
    """With 3 seeds a 95% bootstrap CI decided 19% of pairs with no true difference (bench/verdict_calibration.py):
    a pair of fewer than pairs.MIN_SEEDS, or with a seed's score missing, is 'not tested', its numbers kept."""
    from geo_reproduce.report.pairs import MIN_SEEDS

    assert MIN_SEEDS == 4
    for name, n in (("three", 3), ("four", 4)):
        mujoco(tmp_path / name, "hopper-medium-replay", "geo-iql", 100.0, 5.0, config={"table": {"lambda_base_used": 0.3}})
        write_run(tmp_path / name, "hopper-medium-replay-gen", "iql", {"score": seeds_around(50.0, 5.0, n)},
                  {"score": {1000: seeds_around(50.0, 5.0, n)}})
    few = {(r.task, r.algo): r for r in find_runs([tmp_path / "three"])}
    v = verdict_hopper_gain(few)
    assert v.status == "not tested" and "5 and 3 seeds, fewer than 4" in v.evidence and "+50.00" in v.evidence
    assert comparisons_table(few).csv_rows[0][-1].startswith("none (5 and 3 seeds, fewer than 4")
    assert verdict_hopper_gain({(r.task, r.algo): r for r in find_runs([tmp_path / "four"])}).status == "held"
    nan = np.array([49.0, 50.0, np.nan, 51.0, 50.0])
    write_run(tmp_path / "nan", "hopper-medium-replay-gen", "iql", {"score": nan}, {"score": {1000: nan}})
    mujoco(tmp_path / "nan", "hopper-medium-replay", "geo-iql", 100.0, 5.0)
    v = verdict_hopper_gain({(r.task, r.algo): r for r in find_runs([tmp_path / "nan"])})
    assert v.status == "not tested" and "1 seed score missing (NaN)" in v.evidence


def test_the_delta_q_curve_claim_is_decided_by_cis_not_seed_means(tmp_path):
    """IQL's ΔQ 'negative at every evaluation' needs its CI below 0 at each one; a mean just below 0 with seeds on
    both sides is inconclusive (the seed-mean rule called it held or not held by the sign of noise)."""
    from geo_reproduce.report.verdicts import verdict_delta_q_curves

    def case(name, iql_curve, spread):
        sepsis(tmp_path / name, "geo-iql", 0.05, dq_curve=[0.01, 0.03, 0.05])
        write_run(tmp_path / name, "icu-sepsis-v2", "iql", {"delta_q": seeds_around(iql_curve[-1], spread)},
                  {"delta_q": {s: seeds_around(v, spread) for s, v in zip((100, 200, 300), iql_curve)}})
        return verdict_delta_q_curves({(r.task, r.algo): r for r in find_runs([tmp_path / name])})

    assert case("clear", [-0.02, -0.03, -0.03], 0.001).status == "held"
    noisy = case("noisy", [-0.002, -0.003, -0.003], 0.01)
    assert noisy.status == "inconclusive at this budget" and "below 0 at 0/3 evaluations, above 0 at 0" in noisy.evidence
    assert case("positive once", [-0.02, 0.02, -0.03], 0.001).status == "not held"


def test_runs_of_one_task_on_different_datasets_decide_nothing(tmp_path):
    """Two buffers of hopper (another regeneration, or a penalised copy) are one task by name, not one experiment:
    a pair of them is compared for the record and decides no claim."""
    mujoco(tmp_path, "hopper-medium-replay", "geo-iql", 100.0, 5.0, config={"dataset": {"fingerprint": "a" * 64}})
    mujoco(tmp_path, "hopper-medium-replay", "iql", 50.0, 5.0, config={"dataset": {"fingerprint": "b" * 64}})
    runs = {(r.task, r.algo): r for r in find_runs([tmp_path])}
    v = verdict_hopper_gain(runs)
    assert v.status == "not tested" and "trained on different datasets" in v.evidence and "aaaaaaaa…" in v.evidence
    assert comparisons_table(runs).csv_rows[0][-1].startswith("none (trained on different datasets")


def test_a_run_on_a_penalised_copy_is_labelled_one(tmp_path):
    from geo_reproduce.report.runs import dataset_short

    copied = {"dataset": {"fingerprint": "c" * 64, "penalised_copy": {"dataset": "hopper-medium-replay-v2", "lambda_base": 0.3}}}
    mujoco(tmp_path, "hopper-medium-replay", "iql", 80.0, 5.0, config=copied)
    (run,) = find_runs([tmp_path])
    assert dataset_source(run).endswith("a penalised copy (geo-data export, rewards r − P at λ_base 0.3) of "
                                        "hopper-medium-replay-v2, not that dataset")
    assert dataset_short(run).endswith("(penalised copy, r − P)")


def test_a_report_without_the_tables_dataset_is_built_without_fig_1(tmp_path):
    """A committed report may name data this machine lacks: the report CLI builds it, Fig. 1 left out."""
    from geo_reproduce.report.__main__ import main

    table = tiny_table(tmp_path / "t.parquet")  # hopper-medium-replay-gen: not in this machine's store
    main(["--runs", str(tmp_path / "none"), "--tables", str(table), "--out", str(tmp_path / "rep")])
    assert (tmp_path / "rep" / "REPORT.md").is_file() and not list((tmp_path / "rep" / "figures").glob("fig1_*"))


def test_the_curve_verdicts_also_need_one_dataset(tmp_path):
    from geo_reproduce.report.verdicts import verdict_convergence, verdict_delta_q_curves

    mujoco(tmp_path / "m", "hopper-medium-replay", "geo-iql", 100.0, 5.0, config={"dataset": {"fingerprint": "a" * 64}})
    mujoco(tmp_path / "m", "hopper-medium-replay", "iql", 50.0, 5.0, config={"dataset": {"fingerprint": "b" * 64}})
    v = verdict_convergence({(r.task, r.algo): r for r in find_runs([tmp_path / "m"])})
    assert v.status == "not tested" and "trained on different datasets" in v.evidence
    sepsis(tmp_path / "s", "geo-iql", 0.05, config={"dataset": {"fingerprint": "a" * 64}})
    sepsis(tmp_path / "s", "iql", -0.05, config={"dataset": {"fingerprint": "b" * 64}})
    v = verdict_delta_q_curves({(r.task, r.algo): r for r in find_runs([tmp_path / "s"])})
    assert v.status == "not tested" and "trained on different datasets" in v.evidence

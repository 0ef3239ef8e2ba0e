"""Verdicts on the paper's claims: held, not held, or inconclusive at this budget (the CI of a difference decides)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from geo_reproduce import stats
from geo_reproduce.report.pairs import Alignment, other_data, paired, progress, scores_unfit, speeds_incomparable
from geo_reproduce.report.paper import ALGO_NAMES
from geo_reproduce.report.runs import MUJOCO_TASKS, SEPSIS_TASK, Run, budget_of, dataset_short
from geo_reproduce.report.tables import CONVERGENCE_RULE, Table, TableSet, steps_to_threshold


@dataclass
class Verdict:
    claim: str
    status: str  # "held" | "not held" | "inconclusive at this budget" (CI of the difference spans 0) | "not tested"
    evidence: str
    ran_on: str = ""  # the datasets and budgets behind the numbers
    at: str = ""  # what a reader needs beside the claim: where its pair was compared when not at both finals
    # (pairs.Alignment.note, e.g. "at step 20,000, …"), or for a claim over many pairs which of them decided
    tasks: tuple[str, ...] = ()  # the tasks of the runs it reads


def _missing(claim: str, what: str) -> Verdict:
    return Verdict(claim, "not tested", f"no runs of {what} evaluated at a common step")


def _at(verdict: Verdict, at: Alignment) -> Verdict:
    """`verdict` as the step of its numbers allows: said where they stand, and a pair that is not at both finals
    of one budget (one run unfinished, or budgets of different length) decides nothing ('not tested', its numbers
    kept)."""
    if not at.note:
        return verdict
    return Verdict(verdict.claim, verdict.status if at.decides else "not tested", f"{at.note}: {verdict.evidence}",
                   at=at.note)


def _status(ok: bool) -> str:
    return "held" if ok else "not held"


def _greater(x: np.ndarray, y: np.ndarray, x_name: str, y_name: str, digits: int = 2) -> tuple[str, str]:
    """(verdict, evidence) for "x > y": the bootstrap CI of Δ IQM decides; P(x > y) and the means stand beside it."""
    delta, poi = stats.difference(x, y), stats.probability_of_improvement(x, y)
    return stats.verdict(delta), (f"IQM {x_name} − {y_name} = {delta.signed(digits)} (95% CI); P({x_name} > {y_name}) = "
                                  f"{poi.point:.2f} [{poi.low:.2f}, {poi.high:.2f}]; means {x.mean():.{digits}f} vs {y.mean():.{digits}f}")


def verdict_hopper_gain(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Geo-IQL beats IQL on hopper-medium-replay (paper: +18.85 points, IQL's std ≈ 4× Geo-IQL's) (Table 1)"
    pair = paired(runs, "hopper-medium-replay", "geo-iql", "iql")
    if pair is None:
        return _missing(claim, "hopper-medium-replay IQL and Geo-IQL")
    g, i, at = pair
    status, evidence = _greater(g, i, "Geo-IQL", "IQL")
    sg, si = stats.sample_std(g), stats.sample_std(i)
    ratio = si / sg if sg > 0 else float("inf")
    return _at(Verdict(claim, status, f"{evidence}; sample std (ddof 1) Geo-IQL {sg:.2f}, IQL {si:.2f}: "
                                      f"IQL's / Geo-IQL's = {ratio:.2f}"), at)


def verdict_hopper_spread(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Geo-IQL's spread across seeds is lower than IQL's on hopper-medium-replay (paper: ≈ 4× lower std) (Table 1)"
    pair = paired(runs, "hopper-medium-replay", "geo-iql", "iql")
    if pair is None:
        return _missing(claim, "hopper-medium-replay IQL and Geo-IQL")
    g, i, at = pair
    delta = stats.difference(i, g, statistic="std")
    ratio = stats.sample_std(i) / stats.sample_std(g) if stats.sample_std(g) > 0 else float("inf")
    return _at(Verdict(claim, stats.verdict(delta), f"sample std IQL − Geo-IQL = {delta.signed()} (95% CI); "
                                                    f"ratio {ratio:.2f}"), at)


def verdict_convergence(runs: dict[tuple[str, str], Run], task: str = "hopper-medium-replay") -> Verdict:
    cql, geo_run = runs.get((task, "cql")), runs.get((task, "geo-iql"))
    why = ("no CQL run here" if cql is None else "CQL's run here is of another budget"
           if geo_run is None or cql.summary.get("steps") != geo_run.summary.get("steps") else "CQL not tested here")
    claim = (f"Geo-IQL reaches {CONVERGENCE_RULE} in fewer gradient steps than IQL "
             f"on {task} (Fig. 6; the paper says than both baselines: {why})")
    threshold, steps, _ = steps_to_threshold(runs, task)
    if "geo-iql" not in steps or "iql" not in steps:
        return _missing(claim, f"{task} IQL and Geo-IQL learning curves")
    geo, iql = runs[(task, "geo-iql")], runs[(task, "iql")]
    if unfit := other_data(geo, iql):
        return Verdict(claim, "not tested", unfit)
    if not (geo.finished and iql.finished and geo.steps_done == iql.steps_done):  # a curve cut short counts less
        return Verdict(claim, "not tested", f"the curves must end at one finished budget: {progress(geo)}, {progress(iql)}")
    if unfit := scores_unfit(steps["iql"], steps["geo-iql"]):
        return Verdict(claim, "not tested", unfit)
    delta = stats.difference(steps["iql"], steps["geo-iql"])
    return Verdict(claim, stats.verdict(delta), f"threshold {threshold:.1f}; IQM steps IQL − Geo-IQL = {delta.point:+,.0f} "
                                                f"[{delta.low:+,.0f}, {delta.high:+,.0f}] (95% CI; a seed that never "
                                                "reaches it counts at its last evaluation)")


def verdict_equivalent(runs: dict[tuple[str, str], Run], task: str) -> Verdict:
    claim = f"Geo-IQL ≈ IQL on {task}: the 95% CI of Δ IQM inside ±{stats.EQUIVALENCE_MARGIN:g} points (Table 1)"
    pair = paired(runs, task, "geo-iql", "iql")
    if pair is None:
        return _missing(claim, f"{task} IQL and Geo-IQL")
    g, i, at = pair
    delta = stats.difference(g, i)
    return _at(Verdict(claim, stats.equivalence_verdict(delta),
                       f"IQM Geo-IQL − IQL = {delta.signed()} (95% CI)"), at)


def verdict_beats(runs: dict[tuple[str, str], Run], task: str, winner: str, loser: str, claim: str) -> Verdict:
    pair = paired(runs, task, winner, loser)
    if pair is None:
        return _missing(claim, f"{task} {ALGO_NAMES[winner]} and {ALGO_NAMES[loser]}")
    a, b, at = pair
    return _at(Verdict(claim, *_greater(a, b, ALGO_NAMES[winner], ALGO_NAMES[loser])), at)


def verdict_bc_floor(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "BC is the floor: CQL, IQL and Geo-IQL each score above BC on every task (Table 1)"
    found = []  # (status, the pair, its evidence)
    for task in MUJOCO_TASKS:
        for algo in ("cql", "iql", "geo-iql"):
            name = f"{ALGO_NAMES[algo]} − BC on {task}"
            if (pair := paired(runs, task, algo, "bc")) is not None:
                other, bc, at = pair
                delta = stats.difference(other, bc)
                verdict = _at(Verdict(claim, stats.verdict(delta), f"{name}: {delta}"), at)
                found.append((verdict.status, name + ("" if at.decides else f" ({at.undecided})"),
                              verdict.evidence))
            elif (task, algo) in runs and (task, "bc") in runs:  # both ran, but were never evaluated at one step
                found.append(("not tested", name, f"{name}: no step both evaluated yet "
                                                  f"({progress(runs[(task, algo)])}, {progress(runs[(task, 'bc')])})"))
            elif any(key[0] == task for key in runs):  # "on every task": a pair never run is a pair untested
                missing = " and ".join(ALGO_NAMES[a] for a in (algo, "bc") if (task, a) not in runs)
                found.append(("not tested", f"{name} ({missing} not run)", ""))  # named once, in `partly`
    if not found:
        return _missing(claim, "BC and an offline RL algorithm on one task")
    statuses = [status for status, _, _ in found]
    status = ("not held" if "not held" in statuses else "held" if set(statuses) == {"held"}
              else "not tested" if "not tested" in statuses else "inconclusive at this budget")
    partly = "" if status != "not tested" else (f"held on {statuses.count('held')} of {len(found)} pairs; untested: "
                                               + ", ".join(name for s, name, _ in found if s == "not tested"))
    numbers = " (IQM differences, 95% CIs)" if any(s != "not tested" for s, _, _ in found) else ""
    evidence = "; ".join([*([partly] if partly else []), *(text for _, _, text in found if text)]) + numbers
    return Verdict(claim, status, evidence, at=partly)


def verdict_delta_q_signs(runs: dict[tuple[str, str], Run], metric: str = "delta_q") -> Verdict:
    """ΔQ's signs by the CIs of the IQMs. `delta_q` is each algorithm's own critic (the paper's definition:
    Q of the policy's action minus Q of the clinician's, under the Q the algorithm learnt); `delta_q_common`
    scores both policies under one critic fitted to the clinicians' behaviour, comparable across algorithms."""
    which = "own critic, the paper's ΔQ" if metric == "delta_q" else "one common critic"
    claim = f"On sepsis IQL's ΔQ < 0 and Geo-IQL's ΔQ > 0 (Table 2; {which})"
    pair = paired(runs, SEPSIS_TASK, "geo-iql", "iql", metric)
    if pair is None:
        return _missing(claim, "sepsis IQL and Geo-IQL")
    g, i, at = pair
    est = stats.interval_estimates({"geo": g, "iql": i})
    ge, ie = est["geo"]["iqm"], est["iql"]["iqm"]
    if ie.high < 0 < ge.low:
        status = "held"
    elif ie.low > 0 or ge.high < 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return _at(Verdict(claim, status, f"IQM ΔQ (95% CI): IQL {ie.point:.4f} [{ie.low:.4f}, {ie.high:.4f}], "
                                      f"Geo-IQL {ge.point:.4f} [{ge.low:.4f}, {ge.high:.4f}]"), at)


def verdict_iql_over_regularises(runs: dict[tuple[str, str], Run]) -> Verdict:
    """The paper: IQL 'collapses to behaviour cloning' — high agreement with the clinicians, no outcome gain.
    Tested on the outcome itself: IQL's exact survival is not above the clinicians' (CI of the IQM difference)."""
    claim = "IQL over-regularises: it agrees with the clinicians more than Geo-IQL does and does not survive more than they do"
    pair, iql = paired(runs, SEPSIS_TASK, "geo-iql", "iql", "agreement"), runs.get((SEPSIS_TASK, "iql"))
    surv = pair[2].scores(iql, "true_survival") if pair and iql else None
    clin = iql.summary.get("reference", {}).get("clinician_survival") if iql else None
    if pair is None or surv is None or clin is None:
        return _missing(claim, "sepsis IQL and Geo-IQL with true survival")
    g, i, at = pair
    agrees = stats.difference(i, g)
    gain = stats.difference(surv, np.array([clin]))
    if agrees.low > 0 and gain.high <= 0:
        status = "held"
    elif agrees.high < 0 or gain.low > 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return _at(Verdict(claim, status, f"IQM agreement IQL − Geo-IQL = {agrees.point:+.4f} [{agrees.low:+.4f}, {agrees.high:+.4f}]; "
                                      f"IQL's true survival − clinicians' = {gain.point:+.4f} [{gain.low:+.4f}, {gain.high:+.4f}] (95% CIs)"), at)


def verdict_sepsis_order(runs: dict[tuple[str, str], Run], metric: str, higher: str, claim: str, digits: int = 4) -> Verdict:
    """`higher` ('geo-iql' or 'iql') has the larger `metric`, by the CI of the IQM difference."""
    pair = paired(runs, SEPSIS_TASK, "geo-iql", "iql", metric)
    if pair is None:
        return _missing(claim, "sepsis IQL and Geo-IQL")
    g, i, at = pair
    ordered = (g, i, "Geo-IQL", "IQL") if higher == "geo-iql" else (i, g, "IQL", "Geo-IQL")
    return _at(Verdict(claim, *_greater(*ordered, digits=digits)), at)


def verdict_delta_q_curves(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = "Over training (Fig. 7) IQL's ΔQ is negative at every evaluation and Geo-IQL's ends positive"
    geo, iql = (runs.get((SEPSIS_TASK, a)) for a in ("geo-iql", "iql"))
    geo_curve, iql_curve = (r.curve("delta_q") if r else None for r in (geo, iql))
    if geo is None or iql is None or geo_curve is None or iql_curve is None:
        return _missing(claim, "sepsis IQL and Geo-IQL ΔQ curves")
    if unfit := other_data(geo, iql):
        return Verdict(claim, "not tested", unfit)
    if not (geo.finished and iql.finished and geo.steps_done == iql.steps_done):
        return Verdict(claim, "not tested", f"the curves must end at one finished budget: {progress(geo)}, {progress(iql)}")
    (_, g), (_, i) = geo_curve, iql_curve  # [evaluations, seeds]
    if unfit := scores_unfit(i, g):
        return Verdict(claim, "not tested", unfit)
    _, low, high = stats.curve_bands(i, reps=stats.REPS)  # IQL's IQM ΔQ and its 95% CI at each evaluation
    final = stats.interval_estimates({"geo": g[-1]})["geo"]["iqm"]
    below, above = int(np.sum(high < 0)), int(np.sum(low > 0))
    status = ("held" if below == len(high) and final.low > 0 else "not held" if above or final.high < 0
              else "inconclusive at this budget")
    return Verdict(claim, status, f"IQL's IQM ΔQ: 95% CI below 0 at {below}/{len(high)} evaluations, above 0 at "
                                  f"{above}; Geo-IQL's final IQM ΔQ {final.point:.4f} [{final.low:.4f}, {final.high:.4f}]")


def verdict_survival(runs: dict[tuple[str, str], Run]) -> Verdict:
    claim = ("Geo-IQL improves on the clinicians ('active policy improvement'), tested beyond the paper by exact "
             "survival in the ICU-Sepsis MDP: Geo-IQL's true survival > clinicians' and ≥ IQL's")
    pair, geo = paired(runs, SEPSIS_TASK, "geo-iql", "iql", "true_survival"), runs.get((SEPSIS_TASK, "geo-iql"))
    clin = geo.summary.get("reference", {}).get("clinician_survival") if geo else None
    if pair is None or clin is None:
        return _missing(claim, "sepsis IQL and Geo-IQL with true survival")
    g, i, at = pair
    above = stats.difference(g, np.array([clin]))  # the clinicians' survival is exact: one value, no spread
    vs_iql = stats.difference(g, i)
    if above.low > 0 and vs_iql.low >= 0:
        status = "held"
    elif above.high < 0 or vs_iql.high < 0:
        status = "not held"
    else:
        status = "inconclusive at this budget"
    return _at(Verdict(claim, status, f"IQM Geo-IQL − clinicians = {above.point:+.4f} [{above.low:+.4f}, {above.high:+.4f}], "
                                      f"Geo-IQL − IQL = {vs_iql.point:+.4f} [{vs_iql.low:+.4f}, {vs_iql.high:+.4f}] (95% CIs)"), at)


def verdict_speed(runs: dict[tuple[str, str], Run], min_ratio: float = 0.97) -> list[Verdict]:
    """Geo-IQL at IQL's speed (≥ 0.97×, issue 3's bar) and CQL slower than IQL, per dataset where both runs
    finished, each on one machine from start to end; the evidence says which datasets could not be compared."""
    scope = "on every dataset where both finished on one CPU"
    geo_claim = f"Geo-IQL trains at IQL's speed (steps/s ≥ {min_ratio}× IQL's {scope})"
    cql_claim = f"CQL trains slower than IQL (steps/s below IQL's {scope})"
    geo_lines: list[str] = []
    cql_lines: list[str] = []
    geo_ok: list[bool] = []
    cql_ok: list[bool] = []
    for task in (*MUJOCO_TASKS, SEPSIS_TASK):
        iql = runs.get((task, "iql"))
        if iql is None or not (base := iql.summary.get("steps_per_s")):
            continue
        for algo, lines, oks, ok_fn in (("geo-iql", geo_lines, geo_ok, lambda r: r >= min_ratio),
                                        ("cql", cql_lines, cql_ok, lambda r: r < 1)):
            run = runs.get((task, algo))
            if not (run and run.summary.get("steps_per_s")):
                continue
            if not (run.finished and iql.finished):  # a rate so far may yet move to another machine
                lines.append(f"{task} not compared (unfinished)")
            elif why := speeds_incomparable(run, iql):
                lines.append(f"{task} not comparable ({why})")
            else:
                ratio = run.summary["steps_per_s"] / base
                oks.append(ok_fn(ratio))
                lines.append(f"{task} {ratio:.2f}×")
    verdicts = []
    for claim, lines, oks in ((geo_claim, geo_lines, geo_ok), (cql_claim, cql_lines, cql_ok)):
        if not oks:
            verdicts.append(Verdict(claim, "not tested", "; ".join(lines)) if lines else
                            Verdict(claim, "not tested", "no IQL run beside a run of the compared algorithm on one dataset"))
        else:
            verdicts.append(Verdict(claim, _status(all(oks)),
                                    f"ratio to IQL, {len(oks)} of {len(lines)} datasets compared: " + ", ".join(lines)))
    return verdicts


def ran_on(runs: dict[tuple[str, str], Run], keys: Iterable[tuple[str, str]]) -> str:
    """The distinct datasets and budgets of the runs a verdict read (its (task, algorithm) pairs)."""
    chosen = [runs[key] for key in keys if key in runs]
    datasets, budgets = sorted({dataset_short(r) for r in chosen}), sorted({budget_of(r) for r in chosen})
    return "; ".join(datasets) + (" — " + "; ".join(budgets) if budgets else "")


def verdicts(runs: dict[tuple[str, str], Run]) -> list[Verdict]:
    hopper, sepsis = "hopper-medium-replay", [(SEPSIS_TASK, "iql"), (SEPSIS_TASK, "geo-iql")]
    pair = lambda task, a="geo-iql", b="iql": [(task, a), (task, b)]  # noqa: E731
    found = [  # each verdict with the runs it reads
        (pair(hopper), verdict_hopper_gain(runs)),
        (pair(hopper), verdict_hopper_spread(runs)),
        (pair(hopper), verdict_convergence(runs)),
        (pair(hopper, b="cql"), verdict_beats(runs, hopper, "geo-iql", "cql",
                                              "Geo-IQL surpasses CQL on hopper-medium-replay (Table 1)")),
        (pair("halfcheetah-medium-replay"), verdict_equivalent(runs, "halfcheetah-medium-replay")),
        (pair("walker2d-medium-replay"), verdict_equivalent(runs, "walker2d-medium-replay")),
        ([(t, a) for t in MUJOCO_TASKS for a in ("bc", "cql", "iql", "geo-iql")], verdict_bc_floor(runs)),
        (sepsis, verdict_delta_q_signs(runs)),
        (sepsis, verdict_delta_q_signs(runs, "delta_q_common")),
        (sepsis, verdict_delta_q_curves(runs)),
        (sepsis, verdict_iql_over_regularises(runs)),
        (sepsis, verdict_sepsis_order(runs, "terminal_agreement", "geo-iql", "Geo-IQL's terminal agreement > IQL's (Table 2)")),
        (sepsis, verdict_sepsis_order(runs, "agreement", "iql", "IQL agrees with clinicians more often than Geo-IQL (Table 2)")),
        (sepsis, verdict_sepsis_order(runs, "entropy", "iql", "Geo-IQL's policy entropy < IQL's (Table 2)")),
        (sepsis, verdict_sepsis_order(runs, "vaso_deviation", "geo-iql",
                                      "IQL deviates less from clinicians' vasopressor doses than Geo-IQL (Table 3)")),
        (sepsis, verdict_survival(runs)),
        *zip(([(t, a) for t in (*MUJOCO_TASKS, SEPSIS_TASK) for a in ("iql", other)] for other in ("geo-iql", "cql")),
             verdict_speed(runs)),
    ]
    for keys, verdict in found:
        verdict.ran_on, verdict.tasks = ran_on(runs, keys), tuple(dict.fromkeys(task for task, _ in keys))
    return [verdict for _, verdict in found]


def verdicts_table(found: list[Verdict], ran: Iterable[str]) -> TableSet:
    """Every claim in the CSV; in the markdown those with a run of one of their tasks among `ran`, the others (a
    hopper-only report's sepsis claims) named in one line under it rather than as rows of "not tested"."""
    ran = set(ran)
    shown = [v for v in found if ran & set(v.tasks)] or found
    absent = [v.claim for v in found if v not in shown]
    footnote = (f"Not tested here, no run of their tasks in this report ({len(absent)}): " + "; ".join(absent) + "."
                if absent else "")
    md = Table("Verdicts", ["Claim", "Verdict", "Numbers", "Ran on"],
               [[v.claim, f"**{v.status}**", v.evidence, v.ran_on] for v in shown], footnote)
    return TableSet(md, ["claim", "status", "evidence", "ran_on"], [[v.claim, v.status, v.evidence, v.ran_on] for v in found])

"""README.md's results block: Table 1 at the cpu budget, the verdict on each claim, Fig. 6 and the sepsis verdicts,
written from the committed runs by the report's own reading, statistics and verdicts (so its numbers are those
folders' REPORT.md's), never by hand.

    python -m geo_reproduce.report --readme README.md      # make results

The block between BEGIN and END is replaced whole; the rest of the file is left as it is. tests/test_readme.py fails
when README.md's block differs from what the committed runs give.
"""
from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

from geo_common.atomic import write_text_atomic
from geo_common.errors import UserError
from geo_common.jsonfile import read_json
from geo_reproduce.plan import ALGOS, PARKED, PUBLISHED
from geo_reproduce.stats import Estimate, interval_estimates
from geo_reproduce.report.paper import ALGO_NAMES, load_paper, paper_table1
from geo_reproduce.report.runs import (MUJOCO_TASKS, SEPSIS_TASK, Run, budget_of, dataset_short, dataset_source, final_scores,
                                      find_runs)
from geo_reproduce.report.tables import fmt_stat, statistics_table
from geo_reproduce.report.verdicts import (Verdict, verdict_convergence, verdict_hopper_gain, verdict_hopper_spread,
                                           verdicts)

# The published folders the block reads, relative to the README's folder: Table 1's runs at the cpu budget, CQL's
# (its own, shorter budget), sepsis's. Each (task, algorithm) comes from one of them.
SOURCES = ("docs/results/cpu-2026-12-22", "docs/results/cpu-cql-2026-12-24", "docs/results/sepsis-2026-12-17")
FIGURE = "docs/results/cpu-2026-12-22/figures/fig6_learning_curves.png"
BEGIN = "<!-- results: written by `make results` from the committed runs (geo_reproduce/report/readme.py); do not edit -->"
END = "<!-- /results -->"
MARKS = "¹²³⁴⁵⁶⁷⁸⁹"
# Issue 43's hopper pair at the paper's 1M steps: its published folder (cpu-1m-<date>) once both runs finished, the
# parked runs until then.
PAPER_BUDGET = "cpu-1m"
# The d3rlpy rows (issues 43 and 47: IQL and IQL on r − P in another library, beside this project's runs):
# docs/results/d3rlpy-<task>-<date>/results.json (hopper first), written by python -m geo_reproduce.peers.
PEERS = "d3rlpy"


def committed_runs(root: Path) -> dict[tuple[str, str], Run]:
    """{(task, algo): run} of SOURCES' runs/ under `root` (the repository); a pair found twice is an error, and so is a
    source that is not there (a README copied elsewhere, a sparse checkout): its block would say "not run"."""
    if missing := [source for source in SOURCES if not (root / source / "runs").is_dir()]:
        raise UserError(f"{root}: no committed runs in {', '.join(missing)} (the results block is made from them; a "
                        "README outside its repository has none); nothing was rewritten")
    runs: dict[tuple[str, str], Run] = {}
    for source in SOURCES:
        for run in find_runs([root / source / "runs"]):
            if (older := runs.get((run.task, run.algo))) is not None:
                raise UserError(f"{run.task} {run.algo}: runs in both {older.path} and {run.path}; SOURCES names one")
            runs[(run.task, run.algo)] = run
    return runs


def _link(path: str) -> str:
    return f"[{Path(path).name}]({path})"


def table1_lines(runs: dict[tuple[str, str], Run], algos: tuple[str, ...] = ALGOS) -> list[str]:
    """Per task, each of `algos`' IQM [95% CI] (the report's statistics table's own cells) beside the paper's mean ±
    std; a run of another budget than most is marked, its budget said under the table."""
    paper = paper_table1(load_paper())
    stats = statistics_table(runs, paper).md
    cells = {(row[0], row[1]): dict(zip(stats.columns, row)) for row in stats.rows}
    mujoco = [r for (task, _), r in sorted(runs.items()) if task in MUJOCO_TASKS]
    if not mujoco:
        return ["No Table 1 runs are committed."]
    common = Counter(budget_of(r) for r in mujoco).most_common(1)[0][0]
    others = list(dict.fromkeys(b for r in mujoco if (b := budget_of(r)) != common))
    data = "; ".join(sorted({dataset_source(r) for r in mujoco}))
    lines = [f"**Budget:** {common}, fp32 unless said; the paper's: 1M steps × 5 seeds on D4RL's own files. "
             f"**Data:** {data}. D4RL normalised score, IQM [95% stratified-bootstrap CI] over seeds (final "
             f"evaluation{'' if all(r.finished for r in mujoco) else '; an unfinished run: its latest'}).", "",
             "| Data | " + " | ".join(f"{ALGO_NAMES[a]} | paper" for a in algos) + " |",
             "|---|" + "---:|" * (2 * len(algos))]
    for task in MUJOCO_TASKS:
        mine = [r for (t, _), r in runs.items() if t == task]
        if not mine:
            continue
        row = [" / ".join(sorted({dataset_short(r) for r in mine}))]
        for algo in algos:
            cell = cells.get((task, ALGO_NAMES[algo]))
            if cell is None:
                row.append("not run")
            else:
                mark = MARKS[others.index(cell["Budget"])] if cell["Budget"] in others else ""
                row.append(cell["IQM [95% CI]"] + mark)
            row.append(fmt_stat(paper.get((task, algo))))
        lines.append("| " + " | ".join(row) + " |")
    if others:
        lines += ["", " ".join(f"{MARKS[i]} {budget}." for i, budget in enumerate(others))]
    return lines


def verdict_line(v: Verdict, evidence: bool = False) -> str:
    """'- **held**: claim', then where it was compared (or, `evidence`, its numbers)."""
    return f"- **{v.status}**: {v.claim}" + (f": {v.evidence}" if evidence else f"; {v.at}" if v.at else "")


def paper_budget_lines(root: Path) -> list[str]:
    """The hopper pair at the paper's budget (PAPER_BUDGET): its Table 1 row and its three claims with their numbers,
    from the newest published folder, else from the parked runs (said as in progress: their interim numbers decide
    nothing); no lines while neither holds its runs."""
    published = sorted((root / PUBLISHED).glob(f"{PAPER_BUDGET}-*/runs"))
    folder = published[-1].parent if published else root / PUBLISHED / PARKED
    runs = {(r.task, r.algo): r for r in find_runs([folder / "runs"], profile=PAPER_BUDGET)} \
        if (folder / "runs").is_dir() else {}
    if not runs:
        return []
    algos = {algo for _, algo in runs}
    finished = {"iql", "geo-iql"} <= algos and all(r.finished for r in runs.values())
    done = bool(published) and finished
    report = folder / "REPORT.md" if published else folder / PAPER_BUDGET / "REPORT.md"  # in-progress/cpu-1m/: --park's
    claims = [verdict_hopper_gain(runs), verdict_hopper_spread(runs), verdict_convergence(runs)]
    against = [line for algo in ("iql", "geo-iql") if (line := against_paper(runs, algo, finished))]
    figure = report.parent / "figures" / Path(FIGURE).name  # the report's own Fig. 6 of the pair's curves
    shown = [f"![Fig. 6 at 1M steps{'' if done else ' (interim)'}: score over training, IQM over seeds with a 95% "
             f"bootstrap band]({figure.relative_to(root)})", ""] if figure.is_file() else []
    return [f"### Hopper at the paper's budget, 1M steps: {'finished' if done else 'in progress'}", "",
            f"{'Runs and report' if published else 'Parked runs and their interim report'}: "
            f"[{report.relative_to(root).parent}]({report.relative_to(root)}); predictions fixed before either run "
            "reached 200k: [docs/notebook.md](docs/notebook.md). Each run's cosine schedule spans its own 1M steps, "
            "so its step 200k is not the table's 200k run." + (
                "" if done else " Both runs finished; not yet published (`--publish`)." if finished
                else " An unfinished pair decides nothing."),
            "", *table1_lines(runs, tuple(a for a in ALGOS if a in algos)), "",
            *(verdict_line(v, evidence=True) for v in claims), *against, "", *shown]


def against_paper(runs: dict[tuple[str, str], Run], algo: str, finished: bool, task: str = "hopper-medium-replay") -> str:
    """Where `algo`'s final IQM on hopper stands against the paper's mean at its budget (on D4RL's own file, not this
    data): its 95% CI above, below or around it. A statement beside the claims, not a verdict on one."""
    paper, run = paper_table1(load_paper()).get((task, algo)), runs.get((task, algo))
    if paper is None or run is None or (scores := final_scores(run)) is None:
        return ""
    iqm = interval_estimates({algo: scores})[algo]["iqm"]
    where = "above it" if iqm.low > paper.mean else "below it" if iqm.high < paper.mean else "its CI holds it"
    return (f"- {ALGO_NAMES[algo]} {'ends at' if finished else 'stands (interim) at'} IQM {iqm} against the paper's "
            f"{fmt_stat(paper)} at 1M (on D4RL's file, not this buffer): {where}")


def peer_lines(root: Path) -> list[str]:
    """Per task, the newest committed d3rlpy comparison (PEERS-<task>-<date>/): its rows' final IQMs and its claims'
    verdicts, as its REPORT.md has them; no lines while none is committed."""
    newest: dict[str, Path] = {}
    for found in sorted((root / PUBLISHED).glob(f"{PEERS}-*-*/results.json")):  # by date within a task
        if match := re.fullmatch(rf"{PEERS}-(.+)-\d{{4}}-\d{{2}}-\d{{2}}", found.parent.name):
            newest[match[1]] = found
    if not newest:
        return []
    lines = ["### The penalty in another library's IQL: d3rlpy", ""]
    for path in (newest[task] for task in sorted(newest)):
        results, folder = read_json(path, "d3rlpy comparison (geo_reproduce.peers)"), path.parent.relative_to(root)
        lines += [f"d3rlpy {results['d3rlpy']}'s IQL on {results['dataset']}, {results['budget']}, on the raw rewards "
                  f"and on r − P (a penalised copy: `geo-data export`), scored by this project's evaluator, beside this "
                  f"project's runs in {results['ours']}. Report: [{folder}]({folder}/REPORT.md). Final D4RL normalised "
                  "score, IQM [95% stratified-bootstrap CI] over seeds.", "",
                  "| Row | IQM [95% CI] |", "|---|---:|",
                  *(f"| {row} | {Estimate(*v['iqm'])} |" for row, v in results["rows"].items()),
                  "", *(f"- **{c['status']}**: {c['claim']}: Δ IQM {Estimate(*c['delta']).signed()}" for c in results["claims"]),
                  ""]
    return lines


def results_block(root: Path) -> str:
    """The block's text (BEGIN … END) from the committed runs under `root`."""
    runs = committed_runs(root)
    found = verdicts(runs)
    table1 = [v for v in found if v.tasks and all(t in MUJOCO_TASKS for t in v.tasks)]
    sepsis = [v for v in found if v.tasks and all(t == SEPSIS_TASK for t in v.tasks)]
    sepsis_runs = [runs[(SEPSIS_TASK, a)] for a in ALGOS if (SEPSIS_TASK, a) in runs]
    lines = [BEGIN, "", "### Table 1 (D4RL MuJoCo), at the cpu budget", "",
             f"From the committed runs in {', '.join(_link(s) for s in SOURCES[:-1])} (their REPORT.md has every "
             "table). A claim is **held** or **not held** only where the 95% CI of its difference decides it, else "
             "**inconclusive at this budget**; **not tested** where its runs are not committed or not at one budget. "
             "Each verdict is of this budget's runs (a 200k-step cosine schedule), not of the paper's 1M-step claim "
             "quoted in it: the 1M pair is the next section. IQM: the mean of the middle half of the seeds' scores "
             "(scipy's trim_mean(·, 0.25), as rliable; with 5 seeds the middle 3).", "",
             *table1_lines(runs), "", *map(verdict_line, table1), "",
             f"![Fig. 6: score over training, IQM over seeds with a 95% bootstrap band]({FIGURE})", "",
             *paper_budget_lines(root), *peer_lines(root)]
    if sepsis_runs:
        lines += ["### Sepsis (Tables 2–3)", "",
                  f"**Data:** {dataset_source(sepsis_runs[0])}. **Budget:** "
                  f"{'; '.join(sorted({budget_of(r) for r in sepsis_runs}))} "
                  f"({', '.join(ALGO_NAMES[r.algo] for r in sepsis_runs)}); runs in {_link(SOURCES[-1])}.", "",
                  *map(verdict_line, sepsis), ""]
    return "\n".join([*lines, END])


def splice(text: str, block: str, where: str = "README.md") -> str:
    """`text` with its block (BEGIN … END, markers included) replaced by `block`."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise UserError(f"{where}: no results block (a line {BEGIN!r}, later a line {END!r})")
    return text[:start] + block + text[end + len(END):]


def rewrite(readme: Path) -> bool:
    """Rewrite `readme`'s block from the committed runs under its folder; whether it changed."""
    try:
        text = readme.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{readme}: not UTF-8 text (byte {exc.start}: {exc.reason}); nothing was rewritten") from None
    except OSError as exc:
        raise UserError(f"{readme}: cannot be read ({exc.strerror}); nothing was rewritten") from None
    new = splice(text, results_block(readme.parent), str(readme))
    if new != text:
        write_text_atomic(readme, new)
    return new != text

"""README.md's results block is what the committed runs give (geo_reproduce.report.readme), and `make results`
rewrites that block alone."""
from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from geo_common.errors import UserError
from geo_reproduce.report import readme

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def block() -> str:
    started = time.perf_counter()
    text = readme.results_block(ROOT)
    assert time.perf_counter() - started < 20  # the committed runs' bootstrap, seeded: ≈ 3 s on these CPUs
    return text


def test_the_readmes_results_block_is_what_the_committed_runs_give(block):
    text = (ROOT / "README.md").read_text()
    assert readme.splice(text, block) == text, "README.md's results block is stale: run `make results`"


def test_the_block_is_the_reports_own_numbers_and_says_what_it_ran_on(block):
    import csv

    with open(ROOT / readme.SOURCES[0] / "statistics.csv", newline="") as f:  # the published report's own CSV
        rows = {(r["task"], r["algo"]): r for r in csv.DictReader(f)}
    hopper = rows[("hopper-medium-replay", "geo-iql")]
    assert f"{float(hopper['iqm']):.2f} [{float(hopper['iqm_low']):.2f}, {float(hopper['iqm_high']):.2f}]" in block
    assert "medium-replay-d4rlsize-gen (not D4RL: local regeneration)" in block and "200,000 steps × 5 seeds" in block
    assert "not run" in block and "20,000 steps × 5 seeds" in block  # CQL: absent on two tasks, a tenth of the budget on hopper
    assert block == readme.results_block(ROOT)  # the bootstrap is seeded: the same text every time


def test_rewriting_replaces_the_block_and_nothing_else(block, tmp_path):
    stale = f"# Title\n\nbefore\n{readme.BEGIN}\nold numbers\n{readme.END}\nafter\n"
    assert readme.splice(stale, block) == f"# Title\n\nbefore\n{block}\nafter\n"
    with pytest.raises(UserError, match="no results block"):
        readme.splice("# a README without the markers\n", block, "x.md")


def test_the_paper_budget_pair_is_in_progress_while_parked_and_decided_once_published(tmp_path):
    import json

    from test_report import curve_run

    stamp = {"budget": {"profile": readme.PAPER_BUDGET, "steps": 30, "eval_episodes": 10}}
    assert readme.paper_budget_lines(tmp_path) == []  # neither parked nor published: no section
    parked = tmp_path / "docs" / "results" / "in-progress" / "runs"
    for algo, scores in (("iql", [30, 31, 33]), ("geo-iql", [90, 95, 99])):
        curve_run(parked, "hopper-medium-replay", algo, {10: [s - 5 for s in scores], 20: scores}, steps=30, done=21,
                  stamp=stamp)
    curve_run(parked, "walker2d-medium-replay", "iql", {10: [1, 2, 3]}, steps=30, done=11,
              stamp={"budget": {**stamp["budget"], "profile": "cpu"}})  # another profile's parked run: not this pair's
    text = "\n".join(readme.paper_budget_lines(tmp_path))
    assert "1M steps: in progress" in text and "An unfinished pair decides nothing." in text
    assert "walker2d" not in text and "BC" not in text  # the pair's own rows only
    assert text.count("- **not tested**") == 3 and "interim, unfinished: at step 20" in text
    assert "- IQL stands (interim) at IQM " in text and "against the paper's 80.09 ± 21.80 at 1M" in text
    for run in parked.glob("hopper-*"):  # both finished, not yet published: still in progress
        summary = json.loads((run / "summary.json").read_text())
        (run / "summary.json").write_text(json.dumps({**summary, "steps_done": 30, "finished": True}))
    assert "1M steps: in progress" in "\n".join(readme.paper_budget_lines(tmp_path))
    assert "not yet published" in "\n".join(readme.paper_budget_lines(tmp_path))
    published = tmp_path / "docs" / "results" / f"{readme.PAPER_BUDGET}-2027-01-02" / "runs"
    for algo, scores in (("iql", [30, 31, 33]), ("geo-iql", [90, 95, 99])):
        curve_run(published, "hopper-medium-replay", algo, {10: [s - 5 for s in scores], 30: scores}, steps=30,
                  stamp=stamp)
    text = "\n".join(readme.paper_budget_lines(tmp_path))
    assert "1M steps: finished" in text and f"(docs/results/{readme.PAPER_BUDGET}-2027-01-02/REPORT.md)" in text
    assert "- **held**: Geo-IQL beats IQL on hopper-medium-replay" in text and "interim" not in text
    assert re.search(r"- IQL ends at IQM [\d.]+ \[[\d.]+, [\d.]+\] against the paper's 80.09 ± 21.80 .*: below it", text)
    assert re.search(r"- Geo-IQL ends at IQM .* against the paper's 98.94 ± 5.33 .*: its CI holds it", text)
    assert "![Fig. 6 at 1M" not in text  # no figure in that report's folder: none shown
    figure = published.parent / "figures" / "fig6_learning_curves.png"
    figure.parent.mkdir()
    figure.write_bytes(b"\x89PNG")
    text = "\n".join(readme.paper_budget_lines(tmp_path))
    assert f"bootstrap band](docs/results/{readme.PAPER_BUDGET}-2027-01-02/figures/fig6_learning_curves.png)" in text


def test_the_d3rlpy_rows_come_from_the_newest_committed_comparison(tmp_path):
    assert readme.peer_lines(tmp_path) == []  # none committed: no section
    import json

    for task, date, status in (("hopper", "2026-12-30", "inconclusive at this budget"), ("hopper", "2027-01-03", "held"),
                               ("walker2d", "2027-01-01", "not held")):
        folder = tmp_path / "docs" / "results" / f"{readme.PEERS}-{task}-{date}"
        folder.mkdir(parents=True)
        (folder / "results.json").write_text(json.dumps({
            "dataset": "hopper-medium-replay-d4rlsize-gen (local regeneration, not D4RL)", "d3rlpy": "2.8.1",
            "ours": "docs/results/cpu-2026-12-22", "budget": "5 seeds × 200,000 steps, 10 eval ep",
            "rows": {"IQL (d3rlpy)": {"iqm": [30.4, 28.0, 33.1], "per_seed": [30.0] * 5}},
            "claims": [{"claim": "IQL (this project) ≈ IQL (d3rlpy)", "status": status, "delta": [0.7, -2.5, 3.9]}]}))
    text = "\n".join(readme.peer_lines(tmp_path))
    assert f"({readme.PEERS}-hopper-2027-01-03/REPORT.md)" in text.replace("docs/results/", "") and "2026-12-30" not in text
    assert text.index("hopper-2027-01-03") < text.index("walker2d-2027-01-01") and "- **not held**" in text  # per task
    assert "| IQL (d3rlpy) | 30.40 [28.00, 33.10] |" in text
    assert "- **held**: IQL (this project) ≈ IQL (d3rlpy): Δ IQM +0.70 [-2.50, +3.90]" in text
    assert "local regeneration, not D4RL" in text


def test_a_readme_that_cannot_be_rewritten_is_one_error_and_left_as_it_was(tmp_path, capsys):
    from geo_reproduce.report.__main__ import main

    copy = tmp_path / "README.md"  # outside the repository: none of the committed runs its block is made from
    copy.write_bytes((ROOT / "README.md").read_bytes())
    binary = tmp_path / "notes.md"
    binary.write_bytes(b"hello \xff\xfe\n")
    for argv, said in ((["--readme", str(copy)], "no committed runs in docs/results/"),
                       (["--readme", str(binary)], "not UTF-8 text"),
                       (["--readme", str(ROOT / "README.md"), "--out", str(tmp_path / "x")], "--out would be ignored")):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.startswith("error: ") and said in err and err.count("\n") == 1, err
    assert copy.read_bytes() == (ROOT / "README.md").read_bytes() and binary.read_bytes() == b"hello \xff\xfe\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md", "notes.md"]

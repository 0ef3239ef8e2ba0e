"""Does bf16 train like fp32? Two runs that differ only in --precision, compared seed set against seed set.

    python bench/compare_precision.py FP32_RUN BF16_RUN [--step N] [--out DIR]

Compares the runs at evaluation step N (default: the last evaluation both have reached, so
unfinished runs compare too: both follow the same schedule). Prints, per precision: the score at N
and the best score up to N (IQM with 95% bootstrap CIs over seeds), the mean Q logged at N, and
the bootstrap CI of each bf16 − fp32 difference; writes `precision.csv` and `precision_curves.png`
(IQM learning curves with bootstrap bands) under --out. "Within seed noise": the CI contains 0.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from geo_common.figures import pyplot, save_figure
from reproduce import stats
from reproduce.report.runs import load_run
from reproduce.report.tables import csv_text


def at_step(run, metric: str, step: int, phase: str) -> np.ndarray:
    """Per-seed value of `metric` logged at `step` (train metrics: the last log at or before it)."""
    steps, values = run.curve(metric, phase=phase)
    return values[np.flatnonzero(steps <= step)[-1]]


def best_until(run, step: int) -> np.ndarray:
    steps, values = run.curve("score")
    return values[steps <= step].max(axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fp32", type=Path, help="the fp32 run directory")
    parser.add_argument("bf16", type=Path, help="the bf16 run directory (same data, algorithm, seeds and budget)")
    parser.add_argument("--step", type=int, help="the evaluation step to compare at (default: the last both reached)")
    parser.add_argument("--out", type=Path, default=Path("artifacts/precision"), help="where the CSV and figure go")
    args = parser.parse_args()
    runs = {"fp32": load_run(args.fp32), "bf16": load_run(args.bf16)}
    for name, run in runs.items():
        precision = run.config["train"].get("precision", "fp32")
        if precision != name:
            raise SystemExit(f"{run.path} trained with --precision {precision}, not {name}")
    keys = ("algo", "dataset", "steps", "seeds")
    if any(runs["fp32"].summary.get(k) != runs["bf16"].summary.get(k) for k in keys):
        raise SystemExit(f"the runs differ in more than precision: {[{k: r.summary.get(k) for k in keys} for r in runs.values()]}")

    step = args.step or min(int(r.curve("score")[0][-1]) for r in runs.values())
    quantities = {
        "score": {p: at_step(r, "score", step, "eval") for p, r in runs.items()},
        "best score": {p: best_until(r, step) for p, r in runs.items()},
        "mean Q": {p: at_step(r, "q_mean", step, "train") for p, r in runs.items()},
    }
    s = runs["fp32"].summary
    print(f"{s['algo']} on {s['dataset']}, {len(s['seeds'])} seeds, fp32 vs bf16 at step {step:,} of a {s['steps']:,}-step schedule")
    rows = []
    for name, values in quantities.items():
        est = stats.interval_estimates(values)
        delta = stats.difference(values["bf16"], values["fp32"])
        within = delta.low <= 0 <= delta.high
        print(f"  {name:<13} fp32 IQM {est['fp32']['iqm']}  bf16 IQM {est['bf16']['iqm']}  "
              f"bf16 − fp32 {delta}  {'within seed noise' if within else 'BEYOND seed noise'}")
        rows.append([step, name, *(round(getattr(est[p]['iqm'], a), 4) for p in ("fp32", "bf16") for a in ("point", "low", "high")),
                     round(delta.point, 4), round(delta.low, 4), round(delta.high, 4), within])
    args.out.mkdir(parents=True, exist_ok=True)
    columns = ["step", "quantity", "fp32_iqm", "fp32_low", "fp32_high", "bf16_iqm", "bf16_low", "bf16_high",
               "delta", "delta_low", "delta_high", "within_noise"]
    (args.out / "precision.csv").write_text(csv_text(columns, rows))

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for (precision, run), color in zip(runs.items(), ("tab:blue", "tab:red")):
        steps, values = run.curve("score")
        iqm, low, high = stats.curve_bands(values)
        ax.plot(steps, iqm, color=color, label=precision, marker="o")
        ax.fill_between(steps, low, high, color=color, alpha=0.2)
    ax.set_title(f"{s['algo']} on {s['dataset']}, {len(s['seeds'])} seeds: IQM, 95% bootstrap band", fontsize=9)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("D4RL normalised score")
    ax.legend()
    save_figure(fig, args.out / "precision_curves.png")
    (args.out / "runs.json").write_text(json.dumps({p: str(r.path) for p, r in runs.items()}, indent=2) + "\n")
    print(f"wrote {args.out / 'precision.csv'} and {args.out / 'precision_curves.png'}")


if __name__ == "__main__":
    main()

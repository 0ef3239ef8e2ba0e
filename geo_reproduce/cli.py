"""`python -m geo_reproduce` (`make reproduce`): the plan, its estimate, the stages, the report."""
from __future__ import annotations

import dataclasses
import signal
import sys
import time
from pathlib import Path

import click

from geo_common.errors import UserError, cli_errors, console_script
from geo_common.threads import threads_option
from geo_reproduce.estimates import Rates, hms, machine, wall_estimate
from trainer.options import REQUESTS
from geo_reproduce.execution import execute, execute_parallel, make_executor, measure_when_ready, resources_for, set_threads
from geo_reproduce.identity import Fingerprints
from geo_reproduce.plan import ALGOS, MUJOCO, PARKED, PROFILES, Plan, make_plan
from geo_reproduce.results import park, publish, report
from geo_reproduce.stages import Stage, TrainStage, stages


def describe_plan(plan: Plan, prep: list[Stage], training: list[TrainStage], rates: Rates, fps: Fingerprints,
                  jobs: int = 1) -> str:
    precision = plan.profile.precision
    computed, warning = plan.profile.resolved_precision(plan.device)
    where = "this GPU" if plan.device.startswith("cuda") else "this CPU"
    lines = [f"reproduce: profile {plan.profile.name} on {machine()}" + (f", training on {plan.device}" if plan.device != "cpu" else ""), f"estimates: {rates.source}",
             f"precision: {computed}" + (f" (--precision {precision} on {where})" if computed != precision else "")
             + (f"; warning: {warning}" if warning else ""), "datasets:"]
    lines += [f"  - {d.describe()}" for d in plan.data]
    lines.append("stages:")
    for i, stage in enumerate([*prep, *training], 1):
        note = f" [{status}]" if stage in prep and (status := stage.status()) else ""  # a run's status is under runs:
        lines.append(f"  {i:2d}. {stage.name:<72s} ~{hms(stage.estimate())}{note}")
    lines.append("runs:")
    for stage in training:
        job, path = stage.job, stage.run_dir()
        where = f"{path} [{stage.status()}]" if path else "(hash pending: data or table not built yet)"
        lines.append(f"  - {job.data.label} {job.algo} ({job.budget['precision']}): {where}")
    if plan.profile.companions:
        lines.append(f"the report also holds the runs of {', '.join(plan.profile.companions)} (found by hash; "
                     f"`make reproduce PROFILE=<name>` trains them), not counted here")
    one_at_a_time = sum(s.estimate() for s in [*prep, *training])
    lines.append(f"estimated total: {hms(wall_estimate(prep, training, jobs))} with --jobs {jobs} "
                 f"({hms(one_at_a_time)} one stage at a time; + the report, under a minute)"
                 + ("; an upper bound: bf16 runs are estimated at fp32's speed (docs/training.md has bf16's measured "
                    "ratios)" if computed != "fp32" and training else ""))
    return "\n".join(lines)


def commands(plan: Plan, prep: list[Stage], fps: Fingerprints) -> list[str]:
    """The equivalent command lines, each run with its real directory."""
    name = plan.profile.name
    found = [f"make reproduce PROFILE={name}   # = python -m geo_reproduce --profile {name}"]
    found += [s.command for s in prep]
    return found + [job.command(plan.runs_root / (fps.key(job) or "<hash>")) for job in plan.train]


def parse_jobs(value: str) -> int:
    """--jobs: a count ≥ 1, or 'auto' (the cores no other process is using now)."""
    from geo_common.threads import AUTO, free_cores

    if value.strip().lower() == AUTO:
        return free_cores()
    try:
        jobs = int(value)
    except ValueError:
        jobs = 0
    if jobs < 1:
        raise UserError(f"--jobs {value!r}: expected a positive integer or 'auto'")
    return jobs


def _split(value: str, allowed: tuple[str, ...]) -> list[str]:
    chosen = [v.strip() for v in value.split(",") if v.strip()]
    unknown = sorted(set(chosen) - set(allowed))
    if unknown or not chosen:
        raise UserError(f"{value!r}: choose from {', '.join(allowed)}")
    return chosen


@click.command(context_settings={"show_default": True})
@click.option("--profile", type=click.Choice(sorted(PROFILES)), default="paper",
              help="The budgets (geo_reproduce/plan.py; docs/reproducing.md says what each is for): paper, the paper's protocol (1M steps); cpu, Table 1 at 200k; quick and smoke, pipeline checks; the others, cpu's companions and issue runs.")
@click.option("--dry-run", is_flag=True, help="Print the plan, the run hashes and the estimated time; run nothing.")
@click.option("--report-only", is_flag=True, help="Build the report from the plan's runs as they stand; train nothing.")
@click.option("--publish", "publish_to", type=click.Path(file_okay=False, path_type=Path),
              help="Copy every finished run's small files (config, summary, metrics) to DIR/runs/<hash>/ and build the "
                   "report there, e.g. docs/results/cpu-2026-12-14; train nothing. Committed runs are not redone.")
@click.option("--park", "park_runs", is_flag=True,
              help="Commit-sized copies of what another machine needs to continue the plan (stop it first): each "
                   "unfinished generation's checkpoint compacted in place (datasets/.<name>.ckpt/), each unfinished run's "
                   "small files and latest checkpoint (docs/results/in-progress/runs/<hash>/, continued from there "
                   "wherever no local run exists; a finished run's small files until --publish), the runs' penalty "
                   "tables (docs/results/tables/) and an interim report (docs/results/in-progress/<profile>/); "
                   "train nothing.")
@click.option("--measure/--no-measure", default=None,
              help="Time short probe runs before estimating (default: on for paper without --dry-run, off for every other profile).")
@click.option("--tasks", help="Comma-separated subset of hopper, walker2d, halfcheetah, sepsis (default: the profile's).")
@click.option("--algos", help="Comma-separated subset of bc, cql, iql, geo-iql (default: the profile's).")
@click.option("--precision", type=click.Choice(REQUESTS), help="geo-train --precision of every run (default: the profile's): bf16 is oneDNN's bf16 mode on AMX, bf16 tensors on AVX512-BF16 CPUs without AMX and on CUDA; bf16-tensors is bf16 tensors on every machine; auto is bf16 where oneDNN's mode runs on bf16 units, else bf16 tensors on a CPU kind where they are validated against fp32, else fp32. The precision computed is part of each run's hash.")
@click.option("--device", default="auto", help="Every run's geo-train --device: auto (CUDA when present) | cpu | "
              "cuda[:i]. A run's hash names the device kind when it is not the CPU, so a GPU run is never a CPU one.")
@click.option("--jobs", default="1", help="Training runs side by side: a count, or 'auto' for the cores no other process is using now. Each run trains with one torch thread and gives the same results as alone.")
@click.option("--executor", "executor_kind", type=click.Choice(("local", "ray")), default="local",
              help="Where parallel runs go: local processes, or Ray (pip install '.[ray]').")
@click.option("--artifacts", default="artifacts", type=click.Path(file_okay=False, path_type=Path),
              help="Where tables, runs (reproduce/<hash>/) and the report go.")
@click.option("--threads", callback=threads_option, help="torch CPU threads of every training run and of the "
              "stages before them: a count, or 'auto' for the cores no other process is using now (default: one per "
              "run on a CPU). Not part of a run's hash. Oversubscribed cores train tens of times slower.")
@cli_errors
def cli(profile: str, dry_run: bool, report_only: bool, publish_to: Path | None, park_runs: bool, measure: bool | None, tasks: str | None,
        algos: str | None, precision: str | None, device: str, jobs: str, executor_kind: str, artifacts: Path,
        threads: int | None) -> None:
    modes = [flag for flag, on in (("--dry-run", dry_run), ("--report-only", report_only),
                                   ("--publish", publish_to is not None), ("--park", park_runs)) if on]
    if len(modes) > 1:  # one would win silently and the others' work never happen
        raise UserError(f"{' and '.join(modes)}: each is a mode of its own; give one")
    set_threads(threads)
    chosen_profile = PROFILES[profile]
    if precision:
        chosen_profile = dataclasses.replace(chosen_profile, precision=precision)
    # An empty --tasks/--algos is a mistake (a shell variable unset), not "the profile's": _split refuses it.
    families = tuple(_split(tasks, (*MUJOCO, "sepsis"))) if tasks is not None else chosen_profile.families
    chosen = tuple(_split(algos, ALGOS)) if algos is not None else chosen_profile.algos
    n_jobs = parse_jobs(jobs)
    plan = make_plan(chosen_profile, artifacts, families, chosen, device=device)
    rates, fps = Rates.load(plan.speeds), Fingerprints()
    measure = (profile == "paper" and not dry_run) if measure is None else measure
    prep, training = stages(plan, fps, rates, threads=threads)
    if measure and dry_run:
        measure_when_ready(plan, fps, rates)
    print(describe_plan(plan, prep, training, rates, fps, n_jobs), flush=True)
    if dry_run:
        return
    if report_only:
        print(f"report: {report(plan, fps, {}, commands(plan, prep, fps))}")
        return
    if publish_to:
        print(f"published: {publish(plan, fps, publish_to, commands(plan, prep, fps))}")
        return
    if park_runs:
        print("\n".join(park(plan, fps)) or "park: nothing to park (no unfinished run with a checkpoint, no new table)")
        if plan.published is not None:  # where the runs stand, committed beside them (after the parking, which matters more)
            print(f"interim report: {report(plan, fps, {}, commands(plan, prep, fps), plan.published / PARKED / plan.profile.name)}")
        return
    started = time.perf_counter()
    total = len(prep) + len(training)
    timings = execute(plan, prep, rates, 1, total, started, threads)
    if measure:  # now that the data and tables exist, time the training before committing to it
        set_threads(threads)
        measure_when_ready(plan, fps, rates)
        print(f"estimated training time: {hms(sum(s.estimate() for s in training))} ({rates.source})", flush=True)
    from trainer.loop import RunInterrupted

    try:
        if n_jobs > 1:
            resources = resources_for(plan, n_jobs)
            if threads:  # each run's own count (the stages carry it), and Ray's share of the cores to match
                resources = dataclasses.replace(resources, cpus=threads)
            with make_executor(executor_kind, n_jobs, resources) as pool:
                timings.update(execute_parallel(plan, training, rates, len(prep) + 1, total, started, pool,
                                                threads=None if threads or plan.device == "cpu" else resources.cpus))
        else:
            timings.update(execute(plan, training, rates, len(prep) + 1, total, started, threads))
    except KeyboardInterrupt as stop:  # click would say only "aborted"; where the runs stand is what the user needs
        where = (f"{stop.run_dir} has its checkpoint at step {stop.step:,}" if isinstance(stop, RunInterrupted)
                 else f"each run under {plan.runs_root} keeps its latest checkpoint")  # --jobs, or a second Ctrl-C
        print(f"\ninterrupted: {where}; the same command continues the plan from there", file=sys.stderr)
        sys.exit(128 + (stop.signum if isinstance(stop, RunInterrupted) else signal.SIGINT))
    timings["total"] = hms(time.perf_counter() - started)
    print(f"report: {report(plan, fps, timings, commands(plan, prep, fps))}")


def main(argv: list[str] | None = None) -> None:
    """`python -m geo_reproduce`: click's usage errors as one `error:` line too (console_script); exit 0 when done, as
    click's standalone mode did."""
    console_script(cli, "python -m geo_reproduce")(argv)
    sys.exit(0)

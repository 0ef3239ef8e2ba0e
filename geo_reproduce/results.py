"""What `make reproduce` leaves behind: the report of the plan's runs, and commit-sized copies of them."""
from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from geo_common.atomic import remove_empty
from geo_common.errors import UserError
from geo_reproduce.estimates import machine
from geo_reproduce.identity import Fingerprints
from geo_reproduce.plan import PARKED, RUN_FILES, TABLES, Plan, companion_plan
from trainer.run import RunDir, run_state

if TYPE_CHECKING:
    from geo_reproduce.report.runs import Run


def report(plan: Plan, fps: Fingerprints, timings: dict[str, str], commands: list[str], out: Path | None = None,
           run_dirs: list[Path] | None = None, policies: list[Path] | None = None) -> Path:
    """REPORT.md and its tables and figures under `out` (default artifacts/report/) from the plan's runs; Fig. 1's
    policy from `policies` (runs with their checkpoints) where given, else from those runs."""
    from geo_reproduce.report.render import build_report
    from geo_reproduce.report.runs import load_run

    if run_dirs is None:
        run_dirs = [path for job in plan.train if (key := fps.key(job)) and (path := run_with_summary(plan, key))]
    runs = [load_run(path) for path in run_dirs if (path / "summary.json").is_file()]
    own, companions = {(r.task, r.algo) for r in runs}, companion_runs(plan, fps)
    runs += [r for r in companions if (r.task, r.algo) not in own]
    tables = [path for d in plan.data if (path := table_at_hand(plan, d.table_path(plan.artifacts), fps.dataset(d))) is not None]
    context = {"profile": plan.profile.name, "commands": commands, "timings": timings, "machine": machine(),
               "note": plan.profile.note}
    acting = [load_run(path) for path in policies] if policies is not None else runs
    return build_report(runs, tables, out or plan.artifacts / "report", context=context, embeddings=embedding_loader(acting),
                        datasets=dataset_loader, variants=[r for r in companions if (r.task, r.algo) in own])


def report_profile(report: Path) -> str | None:
    """The profile a REPORT.md of ours names on its first line ("… (profile `cpu`)"), None if it names none."""
    first = report.read_text(errors="replace").partition("\n")[0]
    found = re.search(r"\(profile `([^`]+)`\)", first)
    return found.group(1) if found and found.group(1) != "unknown" else None  # "unknown": an older report outside a plan


def table_at_hand(plan: Plan, local: Path, fingerprint: str | None) -> Path | None:
    """A plan's penalty table: built here, else its committed copy (so a fresh clone's report has the tables' sections);
    a local file of other data at the path (its fingerprint not the data's) is not this plan's table."""
    from geo_data.table import read_meta

    if local.is_file() and (fingerprint is None or read_meta(local).get("dataset_fingerprint") == fingerprint):
        return local
    return plan.committed_table(local)


def companion_runs(plan: Plan, fps: Fingerprints) -> list[Run]:
    """The runs of the plan's companion profiles (Profile.companions) on its tasks, found by hash wherever they are:
    here, committed finished, or parked unfinished."""
    from geo_reproduce.report.runs import load_run

    own, found = {fps.key(job) for job in plan.train}, []
    for other in (companion_plan(plan, name) for name in plan.profile.companions):
        found += [load_run(path) for job in other.train  # a companion run that is one of the plan's is no variant of it
                  if (key := fps.key(job)) and key not in own and (path := run_with_summary(other, key))]
    return found


def run_with_summary(plan: Plan, key: str) -> Path | None:
    """The run's directory with what it has done so far: here or committed finished (plan.run_path), else parked."""
    for path in (plan.run_path(key), plan.parked(key)):
        if path is not None and (path / "summary.json").is_file():
            return path
    return None


def dataset_loader(table):
    """table → the dataset it names, if it loads here (a committed report may name data this machine lacks)."""
    from geo_data.registry import load_dataset

    try:
        return load_dataset(table.meta["dataset"])
    except UserError:
        return None


def publish(plan: Plan, fps: Fingerprints, out: Path, commands: list[str]) -> Path:
    """Commit-sized results under `out`: each finished run's small files (runs/<hash>/) and the report built from them."""
    from geo_reproduce.report.render import check_report_folder

    if plan.published is not None and out.resolve().is_relative_to((plan.published / PARKED).resolve()):
        raise UserError(f"--publish {out}: under {plan.published / PARKED}, where --park keeps unfinished runs and "
                        f"interim reports (a publish removes them); nothing was published: publish to "
                        f"{plan.published}/{plan.profile.name}-<date>")
    check_report_folder(out)  # before the runs are copied in
    if (existing := out / "REPORT.md").is_file() and (named := report_profile(existing)) not in (None, plan.profile.name):
        raise UserError(f"{out} holds the report of profile {named}; publishing profile {plan.profile.name} there would "
                        "mix two profiles' runs under one report: nothing was published, choose another folder")
    # Every run checked before one is copied: a refused plan half-published under docs/results/ would be found by
    # later plans as committed runs.
    ready = []
    for job in plan.train:
        key = fps.key(job)
        if key is None or run_state(source := plan.run_path(key)) != "finished":
            where = "data or table missing" if key is None else plan.run_path(key)
            raise UserError(f"{job.data.label} {job.algo}: no finished run to publish ({where}); nothing was published")
        ready.append((job, key, source))
    targets, superseded = [], []
    for job, key, source in ready:
        target = out / "runs" / key
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (source / name).is_file() and source.resolve() != target.resolve():
                shutil.copy2(source / name, target / name)
        targets.append(target)
        parked = None if plan.published is None else plan.published / PARKED / "runs" / key
        found = published_elsewhere(plan, key) if parked is not None and parked.exists() else None
        if parked is not None and found is not None and found.resolve() == target.resolve():
            superseded.append((parked, f"{job.data.label} {job.algo}: published in {target}, {parked} removed"))
    for line in commit_tables(plan):
        print(line)
    written = report(plan, fps, {}, commands, out, run_dirs=targets,
                     policies=[source for _, _, source in ready])  # a published copy keeps no checkpoint to act from
    # Only now: a report that failed leaves the parked copies and the interim report as they were.
    for parked, said in superseded:
        shutil.rmtree(parked)  # the published copy is the one later plans find
        print(said)
    interim = None if plan.published is None else plan.published / PARKED / plan.profile.name  # --park's report
    if (interim is not None and (interim / "REPORT.md").is_file() and report_profile(interim / "REPORT.md") == plan.profile.name
            and not parked_runs(plan)):
        shutil.rmtree(interim)  # its runs are published: the report beside them says where they ended
        print(f"interim report {interim} removed")
    if plan.published is not None:  # nothing left under way: no empty in-progress/ to read as "something is"
        remove_empty([plan.published / PARKED / "runs", plan.published / PARKED])
    return written


def commit_tables(plan: Plan) -> list[str]:
    """Copy the plan's penalty tables to the published tables/ folder, where absent; never replace one that differs
    (committed runs' hashes name its penalties). Returns what it did or refused, one line each."""
    from geo_common.digest import file_sha256

    if plan.published is None:  # a plan with no published folder (tests') commits nothing
        return []
    done = []
    for table in dict.fromkeys(job.table for job in plan.train):
        target = plan.published / TABLES / table.name
        if not table.is_file():
            continue
        if not target.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(table, target)
            done.append(f"table {table} -> {target}")
        elif file_sha256(target) != file_sha256(table):
            done.append(f"warning: {table} differs from the committed {target}; not replaced (runs on it are other runs)")
    return done


def park_generations(plan: Plan) -> list[str]:
    """Each unfinished generation's checkpoint rewritten without SB3's pickled replay buffer (300 MB for 1M rows;
    geo_data.sac_checkpoint.compact_checkpoint, which checks the rewrite gives the buffer back), so that it can be
    committed where it lies and another machine continues the generation. Stop the generation first."""
    from geo_data.sac_checkpoint import checkpoint_dir, compact_checkpoint

    done = []
    for data in plan.data:
        ckpt = None if data.kind in ("d4rl", "sepsis") else checkpoint_dir(data.generated_file)
        if ckpt is not None and (ckpt / "replay.pkl").is_file():
            compact_checkpoint(ckpt)
            done.append(f"{data.label}: generation checkpoint compacted in {ckpt} (commit it)")
    return done


def _replace_with_copy(source: Path, target: Path, checkpoint: bool) -> None:
    """`target` becomes the run's small files (and its latest checkpoint), swapped in whole: never half a copy."""
    staging = target.with_name(f"{target.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for name in RUN_FILES:
        if (source / name).is_file():
            shutil.copy2(source / name, staging / name)
    if checkpoint:
        (staging / "checkpoints").mkdir()
        shutil.copy2(source / "checkpoints" / "latest.pt", staging / "checkpoints" / "latest.pt")
    if target.exists():
        shutil.rmtree(target)
    staging.rename(target)


def parked_runs(plan: Plan) -> list[Path]:
    """The runs parked under the published folder (in-progress/runs/) by any plan of this one's profile, whichever of
    its tasks and algorithms this plan names (report.runs.profile_of: their reproduce.json's budget)."""
    from geo_reproduce.report.runs import load_run, profile_of

    assert plan.published is not None
    parked = sorted((plan.published / PARKED / "runs").glob("*/"))
    return [run for run in parked if profile_of(load_run(run)) == plan.profile.name]


def published_elsewhere(plan: Plan, key: str) -> Path | None:
    """A finished copy of the run in a published results folder (not in-progress/), if there is one."""
    assert plan.published is not None
    return next((p for p in sorted(plan.published.glob(f"*/runs/{key}"))
                 if p.parent.parent.name != PARKED and run_state(p) == "finished"), None)


def park(plan: Plan, fps: Fingerprints) -> list[str]:
    """What another machine needs to continue the plan, commit-sized: each unfinished generation's checkpoint compacted
    in place, and under the published folder (in-progress/runs/<hash>/) each unfinished run's small files and latest
    checkpoint, each finished run's small files until a --publish holds them (the plan is published whole, so a run
    finished in one session would otherwise live only on that machine), and the runs' penalty tables (tables/).
    Returns what it did, one line each."""
    assert plan.published is not None
    done = commit_tables(plan) + park_generations(plan)
    for job in plan.train:
        key = fps.key(job)
        if key is None:
            continue
        parked, source = plan.published / PARKED / "runs" / key, plan.run_path(key)
        state, same = run_state(source), source.resolve() == parked.resolve()
        if not same and source.exists() and parked.exists() and _progress(parked) > _progress(source):  # another machine's
            done.append(f"{job.data.label} {job.algo}: the parked copy in {parked} ({_said(parked)}) is further along than "
                        f"{source} ({_said(source)}): kept; continue from it (move {source} away)")
            continue
        if state == "finished" and (published := published_elsewhere(plan, key)) is not None:
            if parked.exists():
                shutil.rmtree(parked)
                done.append(f"{job.data.label} {job.algo}: finished and published in {published}, {parked} removed")
        elif state == "finished" and not same:
            _replace_with_copy(source, parked, checkpoint=False)
            done.append(f"{job.data.label} {job.algo}: finished, its results kept in {parked} until --publish")
        elif state == "resume" and not same:
            _replace_with_copy(source, parked, checkpoint=True)
            newest = RunDir(source).step_checkpoints()[:1]
            at = f" ({newest[0].stem.replace('_', ' ')})" if newest else ""
            done.append(f"{job.data.label} {job.algo}: parked{at} in {parked}")
    return done


def _progress(path: Path) -> tuple[bool, int]:
    """(finished, steps done) of a run directory: the order in which two copies of one run are further along."""
    summary = RunDir(path).read_summary()
    return bool(summary.get("finished")), int(summary.get("steps_done") or 0)


def _said(path: Path) -> str:
    finished, steps = _progress(path)
    return "finished" if finished else f"step {steps:,}"


def embedding_loader(runs: list) -> Callable:
    """table → (dataset φ, φ of the Geo-IQL policy's (s, π(s)) on dataset states, or None)."""

    def load(table) -> tuple[np.ndarray, np.ndarray | None] | None:
        try:
            return _embeddings(table, runs)
        except UserError:  # a committed report may name data this machine lacks, or a run whose checkpoint won't load
            return None

    return load


def _embeddings(table, runs: list) -> tuple[np.ndarray, np.ndarray | None]:
    from geo_data.registry import load_dataset
    from penalty_builder.scoring import embed_dataset, embedding_stats

    t = load_dataset(table.meta["dataset"])
    mean, std = embedding_stats(table.meta["embedding"])
    phi = embed_dataset(t, table.meta["embedding"])
    geo = [r for r in runs if r.algo == "geo-iql" and r.config.get("dataset", {}).get("fingerprint") == t.fingerprint]
    return phi, (policy_embedding(geo[0].path, t, mean, std) if geo else None)


def policy_embedding(run_dir: Path, t, mean: np.ndarray, std: np.ndarray, n: int = 2_000) -> np.ndarray | None:
    """φ(s, π(s)) of seed 0's deterministic policy on n dataset states, from the run's latest checkpoint."""
    from geo_data.transitions import encode_actions
    from penalty_builder.penalty import embed
    from trainer.policy import load_policy

    if not RunDir(run_dir).has_checkpoint:  # a published run keeps no checkpoints
        return None
    policy = load_policy(run_dir, seed=RunDir(run_dir).read_config()["train"]["seeds"][0])
    rows = np.random.default_rng(0).choice(len(t), size=min(n, len(t)), replace=False)
    obs = t.observations[rows]
    return embed(obs, encode_actions(policy(obs), t.action_kind, t.action_encoding), mean, std)

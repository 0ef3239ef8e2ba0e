"""The stages of `make reproduce`: regenerate a dataset, build its penalty table, train a run.

Each stage says what it would do (`command`), how long it would take (`estimate`) and does it
(`run`, which returns what happened: "built", "skipped (finished)", ...). A stage whose work is
already done is skipped, so the plan can be run again and again.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

from geo_common.atomic import atomic_path, write_text_atomic
from geo_common.errors import UserError
from geo_reproduce.estimates import Rates, build_seconds, generation_seconds, generation_steps, machine, train_seconds
from geo_reproduce.identity import Fingerprints, job_identity
from geo_reproduce.plan import ALPHA, K, DataJob, Plan, TrainJob
from trainer.run import REPRODUCE_RECORD, RunDir, run_state


class Stage:
    name: str
    command: str

    def estimate(self) -> float:
        raise NotImplementedError

    def status(self) -> str:
        """What --dry-run says of the stage beyond its estimate ("" for nothing)."""
        return ""

    def run(self) -> str:
        raise NotImplementedError


class GenerationStage(Stage):
    """A dataset regenerated with SAC by geo-data generate, where the plan needs one and none is present."""

    def __init__(self, data: DataJob, rates: Rates):
        self.data, self.rates = data, rates
        self.name = f"data {data.label}"
        self.command = f"geo-data generate {data.family}" + (
            f" --max-steps {data.cap} --buffer-size {data.cap} --out {data.dataset}" if data.cap else " --rule d4rl-size")

    def estimate(self) -> float:
        return generation_seconds(self.data, self.rates)

    def status(self) -> str:
        """What --dry-run says of a generation still to run: new | continues from step N of M."""
        if not self.data.needs_generation:
            return ""
        done = self.data.generated_steps()
        return f"continues from step {done:,} of {generation_steps(self.data):,}" if done else "new"

    def run(self) -> str:
        if not self.data.needs_generation:
            return "skipped (present)"
        import torch

        from geo_data.generate import generate

        started = time.perf_counter()
        cap = self.data.cap
        kwargs = {"max_steps": cap, "buffer_size": cap} if cap else {"rule": "d4rl-size"}
        generate(self.data.family, seed=0, out=self.data.generated_file, progress=sys.stderr.isatty(),
                 threads=torch.get_num_threads(), **kwargs)
        self.rates.sac_steps_per_s = generation_steps(self.data) / (time.perf_counter() - started)
        return "generated"


class PenaltyStage(Stage):
    """geo-build with the paper's k and α, unless a table for exactly this data exists."""

    def __init__(self, data: DataJob, plan: Plan, fps: Fingerprints, rates: Rates):
        self.data, self.plan, self.fps, self.rates = data, plan, fps, rates
        self.table = data.table_path(plan.artifacts)
        self.name = f"penalties {data.label}"
        self.command = f"geo-build --dataset {data.dataset} --k {K} --alpha {ALPHA} --index flat --out {self.table}"
        self._meta: dict | None = None
        self._said = False  # the warning below, once per plan

    def _table_meta(self) -> dict | None:
        """The table's metadata, read once (estimates are asked for again and again) and again after a rebuild."""
        if self._meta is None and self.table.is_file():
            from geo_data.table import read_meta

            self._meta = read_meta(self.table)
        return self._meta

    def _matches(self, meta: dict | None) -> bool:
        """A table built with the paper's k and α for exactly this data (by fingerprint)."""
        fingerprint = self.fps.dataset(self.data)
        return fingerprint is not None and meta is not None and meta["dataset_fingerprint"] == fingerprint and \
            meta["params"].get("k") == K and meta["params"].get("alpha") == ALPHA

    def _table_matches(self) -> bool:
        meta = self._table_meta()
        if self._matches(meta) and (other := _other_build(meta)) and not self._said:  # e.g. `make demo`'s geo-build
            self._said = True
            print(f"warning: {self.table} is a table of this data built otherwise ({other}) than this plan builds it "
                  f"(`{self.command}`): its runs are not the committed ones (every hash names its table); move it "
                  "away to train on the plan's own", file=sys.stderr)
        return self._matches(meta)

    @functools.cached_property
    def committed(self) -> Path | None:
        """The committed table for this data: the one the committed runs' hashes name (a rebuild on another CPU may
        differ in the last bits, and so in every hash). Read once: estimates are asked for again and again."""
        from geo_data.table import read_meta

        path = self.plan.committed_table(self.table)
        return path if path is not None and self._matches(read_meta(path)) else None

    @functools.cached_property
    def earlier(self) -> Path | None:
        """The plan's own build of this data where plans kept their tables until 2026-12-25 (geo-build's default --out,
        artifacts/<name>-k10-a0.3.parquet), if one lies there: a plan under way goes on with it rather than building
        anew (its runs' hashes name its bits). Another build there (a user's IVF, another λ_base) is not taken."""
        from geo_data.table import read_meta

        path = self.plan.artifacts / self.table.name
        try:
            meta = read_meta(path) if path.is_file() else None
        except UserError:  # not a table: not the plan's
            return None
        return path if self._matches(meta) and not _other_build(meta) else None

    def source(self) -> Path | None:
        """Where a missing table is copied from: this machine's own earlier build first (its runs under way name its
        bits, and until now it was the plan's table whatever was committed), else the committed one (the committed
        runs' hashes name it)."""
        return self.earlier or self.committed

    def estimate(self) -> float:
        return 0.0 if self._table_matches() or self.source() else build_seconds(self.data, self.rates)

    def run(self) -> str:
        if self._table_matches():
            return "skipped (table for this data exists)"
        if (source := self.source()) is not None:
            # Renamed into place whole: another process planning the same data must never read half a table.
            with atomic_path(self.table) as tmp:
                shutil.copy2(source, tmp)
            self.fps.forget(self.table)
            self._meta = None
            return f"copied ({'earlier' if source == self.earlier else 'committed'} table {source})"
        from penalty_builder.build import build_table

        started = time.perf_counter()
        # Exact neighbours: every penalty as the paper defines it (IVF's approximation would need its error reported).
        build_table(self.data.dataset, out=self.table, k=K, alpha=ALPHA, index="flat", progress=sys.stderr.isatty())
        self.fps.forget(self.table)
        self._meta = None
        self.rates.build_s_per_row = (time.perf_counter() - started) / int(self._table_meta()["stats"]["n"])
        return "built"


def _other_build(meta: dict) -> str:
    """How a table's build differs from the plan's own (exact neighbours, geo-build's default λ_base and ε); '' if not."""
    from penalty_builder.build import DEFAULT_EPSILON, DEFAULT_LAMBDA_BASE

    params = meta["params"]
    wanted = {"index": "flat", "lambda_base": DEFAULT_LAMBDA_BASE, "epsilon": DEFAULT_EPSILON}
    return ", ".join(f"{key} {params[key]!r}, not {value!r}" for key, value in wanted.items()
                     if key in params and params[key] != value)  # a key an older table lacks is not compared


def train_run(config) -> Path:
    """geo-train's Python API; a module-level function, so that spawned processes and Ray can call it."""
    from trainer.loop import train

    return train(config)


class TrainStage(Stage):
    """One run (a dataset and an algorithm, every seed batched) in its keyed directory: trained, resumed or skipped.

    `run` is `prepare` (the TrainConfig to train, None when there is nothing to do), the training, and
    `complete` (what happened); the parallel runner calls the three apart.
    """

    def __init__(self, job: TrainJob, plan: Plan, fps: Fingerprints, rates: Rates, train_fn: Callable | None = None,
                 threads: int | None = None):
        self.job, self.plan, self.fps, self.rates, self.threads = job, plan, fps, rates, threads
        self.train_fn = train_fn or train_run
        self.name = f"train {job.data.label} {job.algo} ({len(job.budget['seeds'])} seeds × {job.budget['steps']:,} steps)"
        self.command = job.command(plan.runs_root / "<hash>")
        self.state: str | None = None  # what `prepare` found

    def run_dir(self) -> Path | None:
        key = self.fps.key(self.job)
        return None if key is None else self.plan.run_path(key)

    def _continued(self) -> tuple[str, Path | None, int]:
        """(the run's state, the directory it goes on from, its steps done there): a local run, else the committed
        copy another machine parked (`--park`), which `prepare` copies in."""
        path = self.run_dir()
        if path is None:
            return "new", None, 0
        state = run_state(path)
        if state == "new" and (parked := self.plan.parked(path.name)) is not None:
            state, path = "parked", parked
        done = int(RunDir(path).read_summary().get("steps_done") or 0) if state in ("resume", "parked") else 0
        return state, path, done

    def status(self) -> str:
        """What --dry-run says of the run: new | restart | finished | resume from step N | parked at step N (where)."""
        state, path, done = self._continued()
        if state == "resume":
            return f"resume from step {done:,}"
        if state == "parked":
            assert path is not None
            refused = self._not_here(path)
            return f"parked at step {done:,} in {path}: " + (f"cannot continue here ({refused})" if refused else "continues from there")
        return state

    def _not_here(self, parked: Path) -> str | None:
        """Why a parked run cannot continue on this machine (a bf16 run continues only on the one it began on, and in
        the precision it began in: trainer.setup.check_resume_precision), None where it can."""
        from trainer.setup import check_resume_precision, resolve_device

        try:
            check_resume_precision(str(parked), RunDir(parked).recorded_config(), self.job.budget["precision"],
                                   resolve_device(self.job.device))
        except UserError as refused:
            return str(refused)
        return None

    def _check_own_table(self, path: Path) -> bool:
        """The run resumes on the very file it began on (geo-train checks its sha256). Its hash names the table's
        penalties only, so a table rebuilt since (the same penalties, other bytes: its timings) finds the run but
        cannot continue it: said here with what can be done, where geo-train's refusal would say 'start a new run'.
        False for a run that recorded no sha256 (begun before 2026-12-13)."""
        from geo_common.digest import file_sha256

        recorded = (RunDir(path).recorded_config().get("table") or {}).get("sha256")
        if recorded and recorded != file_sha256(self.job.table):
            raise UserError(f"{path} began on another build of {self.job.table} (sha256 {recorded[:12]}…; the same "
                            "penalties, rebuilt since): put that file back at this path to continue the run, or remove "
                            f"{path} to train it anew")
        return bool(recorded)

    def estimate(self) -> float:
        state, _, done = self._continued()
        if state == "finished":
            return 0.0
        return train_seconds(self.job, self.rates) * (1 - done / self.job.budget["steps"])

    def prepare(self, progress: bool):
        path, job = self.run_dir(), self.job
        if path is None:
            raise UserError(f"{job.data.dataset}: its data or penalty table is missing; the stages before this one failed")
        self.state = run_state(path)
        if self.state == "new" and (parked := self.plan.parked(path.name)) is not None:
            if refused := self._not_here(parked):  # before anything is copied: the next try here would fail the same
                raise UserError(f"{refused} (to start it anew here, remove {parked})")
            shutil.copytree(parked, path)  # begun on another machine: continue from its committed checkpoint
            self.state = run_state(path)
        if self.state == "restart":  # begun but killed before its first checkpoint: nothing to continue
            with RunDir(path).lock():  # unless another process is training it now, before its first checkpoint too
                self.state = run_state(path)  # as it is under the lock (that process may have checkpointed meanwhile)
                if self.state == "restart":
                    shutil.rmtree(path)
        if self.state == "finished":
            return None
        if self.state == "resume":
            config = job.train_config(resume=path, progress=progress, threads=self.threads)
            # The plan's table where it is now (config.json may name an earlier place), for a run whose recorded sha256
            # checks it (one from before that was recorded resumes where config.json says, as ever)
            return dataclasses.replace(config, penalties=str(job.table)) if self._check_own_table(path) else config
        path.mkdir(parents=True)
        prov = job.data.provenance()
        stamp = {"budget": job.budget, "dataset_source": job.data.describe(), "provenance": prov, "machine": machine(),
                 "load_average_at_start": round(os.getloadavg()[0], 2),
                 "identity": job_identity(job, self.fps.dataset(job.data), self.fps.table(job.table)),
                 "command": job.command(path)}
        write_text_atomic(path / REPRODUCE_RECORD, json.dumps(stamp, indent=2, default=str) + "\n")
        return job.train_config(out=path, progress=progress, threads=self.threads)

    def complete(self) -> str:
        if self.state != "finished":
            self.rates.learn_from_run(self.job, RunDir(self.run_dir()))
        return {"finished": "skipped (finished)", "resume": "resumed and finished"}.get(self.state, "trained")

    def run(self) -> str:
        config = self.prepare(sys.stderr.isatty())
        if config is not None:
            self.train_fn(config)
        return self.complete()


def stages(plan: Plan, fps: Fingerprints, rates: Rates, train_fn: Callable | None = None,
           threads: int | None = None) -> tuple[list[Stage], list[TrainStage]]:
    """(data and penalty stages, training stages): the training estimate can be timed in between. `threads`: each
    training run's torch threads (--threads; None: geo-train's own choice)."""
    prep: list[Stage] = [GenerationStage(d, rates) for d in plan.data if d.kind != "sepsis"]
    penalties = [PenaltyStage(d, plan, fps, rates) for d in plan.data]
    for stage in penalties:
        fps.expect_copy(stage.table, stage.source)
    prep += penalties
    return prep, [TrainStage(job, plan, fps, rates, train_fn, threads) for job in plan.train]

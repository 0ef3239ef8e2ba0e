"""Running the stages: one after another with a progress line each, or training runs side by side."""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import time
from typing import Callable, Sequence

from geo_common.errors import UserError
from geo_reproduce.estimates import Rates, hms
from geo_reproduce.identity import Fingerprints
from geo_reproduce.plan import Plan
from geo_reproduce.stages import Stage, TrainStage, train_run
from trainer.run import RunDir


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def execute(plan: Plan, all_stages: Sequence[Stage], rates: Rates, first: int, total: int, started: float,
            threads: int | None = None, log: Callable[[str], None] = print) -> dict[str, str]:
    """Run stages in order (numbered `first`.. of `total`) with a progress line each; {stage: what happened, timing}."""
    timings = {}
    for i, stage in enumerate(all_stages):
        set_threads(threads)  # FAISS (geo-build) resets OpenMP's thread count, which torch shares
        n = first + i
        remaining = sum(s.estimate() for s in all_stages[i:])
        log(f"[{n}/{total}] {stage.name} … | elapsed {hms(time.perf_counter() - started)} | ETA {hms(remaining)}")
        t0 = time.perf_counter()
        outcome = stage.run()
        took = time.perf_counter() - t0
        timings[stage.name] = f"{outcome} in {hms(took)}"
        rates.save(plan.speeds)
        log(f"[{n}/{total}] {stage.name}: {outcome} in {hms(took)} | elapsed {hms(time.perf_counter() - started)}")
    return timings


@dataclasses.dataclass(frozen=True)
class RunResources:
    """What one parallel training run asks for: CPU threads (its torch threads and Ray's num_cpus) and a share of
    a GPU (Ray's num_gpus; 0 on a CPU)."""

    cpus: int
    gpus: float


def run_resources(device_kind: str, jobs: int, cores: int, gpus: int) -> RunResources:
    """A CPU run: one thread (the runs are how a CPU's cores are used). A CUDA run: the GPU computes and its host
    thread only feeds it and steps the evaluation envs, so one or two threads (not every core, N times over), and
    an even share of the GPUs: ceil(jobs / gpus) runs per GPU, so that every run fits on one at once."""
    if device_kind == "cpu":
        return RunResources(cpus=1, gpus=0.0)
    return RunResources(cpus=max(1, min(2, cores // jobs)), gpus=1.0 / math.ceil(jobs / max(gpus, 1)))


def resources_for(plan: Plan, jobs: int) -> RunResources:
    """run_resources on this machine, for the plan's device."""
    from geo_common.threads import usable_cores

    gpus = 0
    if plan.device.startswith("cuda"):
        import torch

        gpus = torch.cuda.device_count()
    return run_resources(plan.device.split(":")[0], jobs, usable_cores(), gpus)


class RayExecutor:
    """The `concurrent.futures` face of Ray (`pip install '.[ray]'`), on a local or joined cluster: each run asks
    for its RunResources, so Ray shows a CUDA run its GPU share (without num_gpus it hides the GPUs)."""

    def __init__(self, jobs: int, resources: RunResources = RunResources(cpus=1, gpus=0.0)):
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray needs Ray: pip install '.[ray]'") from None
        if not ray.is_initialized():  # the GPUs Ray detects itself
            # Ray starts its workers at niceness 15, so on a machine with any other load a training run gets the
            # leftovers (a torch import took 84 s instead of 4 beside two busy processes on 2 cores): at 0 they
            # share the cores as the local pool's processes do. A joined cluster keeps its own setting.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=jobs * resources.cpus, include_dashboard=False, log_to_driver=False)
        options = {"num_cpus": resources.cpus, **({"num_gpus": resources.gpus} if resources.gpus else {})}
        self._remote = ray.remote(**options)(train_run)

    def submit(self, fn, *args):
        assert fn is train_run, "the Ray executor runs training jobs only"
        return self._remote.remote(*args).future()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def make_executor(kind: str, jobs: int, resources: RunResources = RunResources(cpus=1, gpus=0.0)):
    """Where parallel training runs go: a local pool of spawned processes (each trains with `resources.cpus` torch
    threads), or Ray."""
    if kind == "ray":
        return RayExecutor(jobs, resources)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_warnings)


def _worker_warnings() -> None:
    """A spawned run's warnings (its stderr is the plan's) in the plan's own form: one `warning: ...` line each."""
    import warnings

    from geo_common.errors import show_warning

    warnings.showwarning = show_warning


def execute_parallel(plan: Plan, training: list[TrainStage], rates: Rates, first: int, total: int, started: float,
                     executor, log: Callable[[str], None] = print, threads: int | None = None) -> dict[str, str]:
    """Training stages side by side on `executor`, longest first; each run is the same as it would be alone.
    `threads`: each run's torch threads (None: geo-train's own choice, one on a CPU)."""
    from concurrent.futures import as_completed

    timings, pending = {}, {}
    order = sorted(range(len(training)), key=lambda i: -training[i].estimate())
    for i in order:
        stage, n = training[i], first + i
        config = stage.prepare(False)
        if config is None:
            timings[stage.name] = stage.complete()
            log(f"[{n}/{total}] {stage.name}: {timings[stage.name]}")
            continue
        if threads is not None:  # not part of a run's identity: set on its TrainConfig, not on the job
            config = dataclasses.replace(config, threads=threads)
        log(f"[{n}/{total}] {stage.name} … queued | elapsed {hms(time.perf_counter() - started)}")
        pending[executor.submit(train_run, config)] = (n, stage, time.perf_counter())
    for future in as_completed(pending):
        n, stage, queued = pending[future]
        future.result()  # a failed run stops the profile with its own error
        timings[stage.name] = f"{stage.complete()} in {hms(time.perf_counter() - queued)} (queued + trained)"
        rates.save(plan.speeds)
        log(f"[{n}/{total}] {stage.name}: {timings[stage.name]} | elapsed {hms(time.perf_counter() - started)}")
    return timings


def measure(plan: Plan, fps: Fingerprints, rates: Rates, steps: int = 200) -> None:
    """A short run of each algorithm per domain (the first dataset of each), to time the estimate."""
    seen = set()
    # halfcheetah first: it never terminates early, so its evaluation time is not underestimated
    for job in sorted(plan.train, key=lambda j: j.data.task != "halfcheetah-medium-replay"):
        if (job.data.domain, job.algo) in seen or fps.key(job) is None:
            continue
        seen.add((job.data.domain, job.algo))
        out = plan.runs_root / "speed-probe" / f"{job.data.label}-{job.algo}"
        shutil.rmtree(out, ignore_errors=True)
        probe = dataclasses.replace(job, budget={**job.budget, "steps": steps, "eval_every": steps, "eval_episodes": 1})
        train_run(probe.train_config(out=out))
        rates.learn_from_run(probe, RunDir(out))
        shutil.rmtree(out, ignore_errors=True)
    rates.source = f"measured on this machine ({steps}-step probes)"


def measure_when_ready(plan: Plan, fps: Fingerprints, rates: Rates) -> None:
    """Probe where data and tables exist; where they do not yet, the nominal rates stand (said so)."""
    if all(fps.key(job) is None for job in plan.train):
        print("estimate: no dataset or table built yet, so nothing to time; using nominal rates", flush=True)
        return
    measure(plan, fps, rates)
    rates.save(plan.speeds)

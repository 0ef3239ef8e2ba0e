"""The training loop: dataset (+ table) → device replay → batched-seed algorithm → evaluation → run dir.

Python API (what `geo-train` and `make reproduce` call):

    from trainer import TrainConfig, train
    run_dir = train(TrainConfig(penalties="artifacts/hopper.parquet", steps=100_000, seeds=(0, 1, 2)))

`TrainConfig` and the checks before training (`prepare`: TrainConfig → Setup) are trainer/setup.py's.
`dataset` may also be a `Transitions` in memory (config.json then records its name, where and
fingerprint; a resume is given the same Transitions again).

Step t (1-based) does one update of every seed; metrics are logged when t % log_every == 0,
evaluation runs when t % eval_every == 0 and at the end, checkpoints when t % checkpoint_every == 0,
at the end, and on SIGINT/SIGTERM. Then SIGINT raises RunInterrupted (a KeyboardInterrupt, which
geo-train turns into exit status 130) and SIGTERM SystemExit(143); `resume=DIR` continues the run
with the same losses an uninterrupted run would have had. A loss that is non-finite at any step stops
the run unfinished at the next log step, evaluation or checkpoint, naming that step; no checkpoint of
a non-finite state is written.
"""
from __future__ import annotations

import contextlib
import os
import dataclasses
import signal
import sys
import time
from pathlib import Path
from typing import NoReturn

import numpy as np
import torch
from tqdm import tqdm

from geo_common import cpu
from geo_common.errors import UserError
from geo_common.signals import StopSignals
from geo_common.threads import oversubscription, torch_threads
from geo_common.versions import code_revision, versions
from geo_data.transitions import STATE_STD_EPS, Transitions
from trainer.algos import Dims, build_algorithm
from trainer.device import describe, label, pinned_fp32_matmuls
from trainer.loggers import open_loggers
from trainer.replay import DeviceReplay, sample_generators
from trainer.run import RunDir, default_run_dir, non_finite, run_state
from trainer.setup import Setup, TrainConfig, check_resume_precision, make_evaluator, prepare, resolve_device, with_stored
from trainer.trained import load_checked, trained_under

RUNS_ROOT = Path("artifacts/runs")


def new_run_dir(dataset: str, algo: str, name: str | None) -> Path:
    """RUNS_ROOT/<dataset>/<algo>/<timestamp> (trainer.run.default_run_dir), or .../<name> with --run-name;
    created here (mkdir is atomic, so a name is never shared)."""
    if name is None:
        return default_run_dir(RUNS_ROOT, dataset, algo)
    path = RUNS_ROOT / dataset / algo / name
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        path.mkdir()
    except FileExistsError:
        raise UserError(f"{path} exists already: pick another --run-name, or continue it with --resume {path}") from None
    return path


def run_versions() -> dict[str, str]:
    """The versions that set a run's numbers: the libraries of training and evaluation (MuJoCo's are its dynamics)."""
    return versions(("torch", "numpy", "geo-pessimism", "gymnasium", "mujoco", "faiss-cpu", "pyarrow"))


def run_code() -> str | None:
    """The commit of this project's code a run trains with (config.json's "code", and each resume's)."""
    from geo_data.registry import checkout_dir

    return code_revision(checkout_dir())


def run_config(setup: Setup, obs_mean: np.ndarray, obs_std: np.ndarray) -> dict:
    t, table = setup.transitions, setup.table
    in_memory = isinstance(setup.cfg.dataset, Transitions)
    # asdict would deep-copy an in-memory dataset; its name, where and fingerprint are under "dataset".
    train_options = dataclasses.asdict(dataclasses.replace(setup.cfg, dataset=None if in_memory else setup.cfg.dataset))
    return {
        "train": train_options,
        "hyperparameters": dataclasses.asdict(setup.algo_cfg),
        "settings": setup.settings.to_dict(),
        "config_files": setup.config_files,
        "overrides": list(setup.cfg.overrides),  # --set, in order, layered over config_files
        "config_sources": setup.sources,  # each setting and hyperparameter → the file or flag it came from
        "reward_scale": setup.reward_scale,
        "dataset": {
            "name": t.name, "where": os.path.abspath(t.where) if os.path.isfile(t.where) else t.where,  # as the table's
            "fingerprint": t.fingerprint, "split_sha256": t.split_digest, "transitions": len(t),
            "obs_dim": t.obs_dim, "action_kind": t.action_kind,
            "action_dim": t.algorithm_action_dim, "env_id": t.env_id,
            "in_memory": in_memory,
            # A copy with rewards r − P (geo-data export): an IQL run on it is Geo-IQL trained outside a table.
            **({"penalised_copy": {k: t.metadata.get(f"geo.{k}") for k in ("dataset", "lambda_base", "table_sha256")}}
               if t.penalised_copy else {}),
        },  # fmt: skip
        # What a policy needs besides its weights (trainer/policy.py): x = (s − mean) / std, std already σ + 1e-3.
        "state_normalisation": {
            "mean": np.asarray(obs_mean, dtype=np.float32).tolist(), "std": np.asarray(obs_std, dtype=np.float32).tolist(),
            "std_eps": STATE_STD_EPS, "fitted_on": "all rows" if t.training_rows() is None else "split 0",
        },  # fmt: skip
        "table": None if table is None else {
            # absolute (made portable on write): a resume from another directory finds it
            "path": os.path.abspath(table.path), "sha256": table.sha256, "dataset_fingerprint": table.meta["dataset_fingerprint"],
            "lambda_base_table": table.lambda_base,
            # None where no penalty trained (an IQL run given a table): a λ_base it did not use is not its record
            "lambda_base_used": None if setup.penalty is None else setup.settings.lambda_base
            if setup.settings.lambda_base is not None else table.lambda_base,
            "penalty_used": setup.penalty is not None, "params": table.meta["params"], "stats": table.meta["stats"],
        },  # fmt: skip
        "versions": run_versions(),
        "code": run_code(),
        "device": label(setup.device),
        "device_info": describe(setup.device),  # the GPU, CUDA/cuBLAS/cuDNN, matmul precision (trainer/device.py)
        "torch_threads": torch.get_num_threads(),
        "precision": setup.precision,  # what the networks computed in (train.precision is what was asked)
        "command": sys.argv,
    }


def first_non_finite(first: torch.Tensor | None, losses: dict[str, torch.Tensor], step: int) -> torch.Tensor:
    """[losses, seeds]: the step at which each loss of each seed was first non-finite, 0 while it is finite. It stays
    on the device, so every step is checked without a host sync; the host reads it where it syncs anyway."""
    bad = ~torch.isfinite(torch.stack(list(losses.values())))
    return bad.long() * step if first is None else torch.where(bad & (first == 0), step, first)


class RunInterrupted(KeyboardInterrupt):
    """SIGINT stopped train() after writing a checkpoint: a KeyboardInterrupt for Python callers
    (a notebook's interrupt), exit status 128 + signum from geo-train (trainer/cli.py)."""

    def __init__(self, message: str, run_dir: Path, step: int, signum: int = signal.SIGINT):
        super().__init__(message)
        self.run_dir, self.step, self.signum = run_dir, step, signum

    def __reduce__(self):  # rebuilt whole where a process pool hands a worker's exception back
        return type(self), (self.args[0], self.run_dir, self.step, self.signum)


def train(config: TrainConfig) -> Path:
    """Train (or resume) one run of every seed at once; return its run directory.

    The run directory is locked (trainer.run.RunLock) while this call writes it: a second process
    gets a UserError, not a shared metrics.csv."""
    if not isinstance(config, TrainConfig):  # a dict of options failed on its first attribute, deep inside
        raise UserError(f"train() takes a TrainConfig, got {type(config).__name__}: train(TrainConfig(**options))")
    config, stored = with_stored(config)
    # One thread unless asked: torch's default (every core) collapses when another process holds a core,
    # and parallel runs (python -m geo_reproduce --jobs) are how a CPU's cores are used.
    device = resolve_device(config.device)
    on_cpu = device.type == "cpu"
    with torch_threads(config.threads or (1 if on_cpu else None)) as threads, pinned_fp32_matmuls(device), \
            contextlib.ExitStack() as held:
        if (warning := oversubscription(threads)) and on_cpu:
            print(f"warning: {warning}", file=sys.stderr)
        return _train(config, stored, held)  # `held`: the run directory's lock, released however the run ends


def _train(config: TrainConfig, stored: dict | None, held: contextlib.ExitStack) -> Path:
    setup = prepare(config, stored)
    if config.resume and run_state(Path(config.resume)) == "finished":  # checked as any resume, then read-only: no byte changes
        print(f"{config.resume} finished already; nothing to resume", file=sys.stderr)
        return Path(config.resume)
    if stored is not None:  # here, not in prepare: --print-config and a finished run's resume compute nothing
        check_resume_precision(config.resume, stored, setup.precision, setup.device)
    cfg, settings = setup.cfg, setup.settings  # settings: the resolved, typed values a run reads
    t = setup.transitions
    # Locked before anything is written, until train() returns. default_run_dir makes a fresh folder; a new
    # run's folder is removed again if the run fails before writing to it.
    made = not config.resume and (not cfg.out or not Path(cfg.out).exists())
    run = RunDir(config.resume or cfg.out or new_run_dir(t.name, setup.algo, cfg.run_name))
    if not config.resume:
        run.check_new()
    held.enter_context(run.lock(remove_if_unused=made))
    if config.resume and run_state(run.path) == "finished":  # finished by another process since the check above
        print(f"{config.resume} finished already; nothing to resume", file=sys.stderr)
        return run.path
    replay = DeviceReplay(t, setup.device, penalty=setup.penalty, reward_scale=setup.reward_scale,
                          scale_penalty=settings.scale_penalty)
    seeds = list(cfg.seeds)
    algo = build_algorithm(setup.algo, setup.algo_cfg, Dims(t.action_kind, t.obs_dim, t.algorithm_action_dim), seeds,
                           setup.device, setup.precision, settings.steps)
    under = trained_under(setup.algo, seeds, setup.algo_cfg, settings, t.fingerprint,  # every checkpoint records it
                          None if setup.table is None else setup.table.sha256)  # (trainer/trained.py)
    generators = sample_generators(seeds, setup.device)
    evaluator = make_evaluator(setup, replay.obs_mean, replay.obs_std)
    batch_size = settings.batch_size

    step, train_time, wall_time = 0, 0.0, 0.0
    if config.resume:
        path, state = run.load_latest(setup.device)
        if state["device_type"] != setup.device.type:  # CPU and CUDA random streams differ: not the same run
            raise UserError(f"{run.path} ran on {state['device_type']}; resume it there (--device {state['device_type']})")
        load_checked(algo, state, path, run.config_path, under)
        for g, s in zip(generators, state["sample_generators"]):
            g.set_state(s.cpu())
        step, train_time, wall_time = state["step"], state["train_time_s"], state["wall_time_s"]
        run.truncate_metrics(step)
        run.record_resume(step, {"device": label(setup.device), "precision": setup.precision, "threads": torch.get_num_threads(),
                                 "progress": cfg.progress, "cpu": cpu.describe(), "versions": run_versions(),
                                 "code": run_code()},
                          cfg.penalties, None if isinstance(cfg.dataset, Transitions) else setup.transitions.where)
    else:
        run.create(run_config(setup, replay.obs_mean, replay.obs_std))
    loggers = open_loggers(cfg.logger, run.path, seeds, step if config.resume else None, run.read_config(),
                           evaluator.maximise if evaluator is not None else ())
    for logger in loggers:
        held.callback(logger.close)

    def log_metrics(at: int, phase: str, values: dict) -> None:
        run.append_metrics(at, seeds, phase, values)  # metrics.csv: always
        for logger in loggers:
            logger.log(at, phase, values)

    in_memory = isinstance(cfg.dataset, Transitions)
    # As typed when the run began (a resume trains on where the file is now): what reports match runs by.
    started_on = stored["train"]["dataset"] if stored is not None and stored["train"].get("dataset") else cfg.dataset

    def summary(finished: bool, stopped: str | None = None) -> None:
        base = {
            "algo": setup.algo, "dataset": t.name if in_memory else started_on, "steps": settings.steps, "steps_done": step, "finished": finished,
            "wall_time_s": wall_time + (time.perf_counter() - session_start),
            "steps_per_s": step / train_time if train_time > 0 else None, "device": str(setup.device),
            **({"stopped": stopped} if stopped else {}),
        }  # fmt: skip
        if evaluator is None:
            run.write_summary(base, seeds, (), None)
        else:
            run.write_summary(base, seeds, evaluator.maximise, evaluator.reference())

    def stop(stopped: str, which: str) -> NoReturn:
        summary(finished=False, stopped=stopped)
        raise UserError(f"{stopped} ({which}); the run stopped unfinished: {run.path}")

    def stop_if_non_finite() -> None:
        """No checkpoint after a non-finite loss: it would save that state; latest.pt stays the last finite one."""
        found = first_bad.cpu().numpy() if first_bad is not None else None  # syncs the device
        if found is not None and found.any():
            at = int(found[found > 0].min())
            rows, columns = np.nonzero(found == at)
            stop(f"non-finite loss {list(losses)[rows[0]]} at step {at}",
                 "seeds " + ",".join(str(seeds[c]) for r, c in zip(rows, columns) if r == rows[0]))

    def checkpoint() -> None:
        stop_if_non_finite()
        state = algo.state_dict()
        if bad := non_finite(state):  # finite losses, then an update that overflowed
            stop(f"non-finite weights at step {step}", bad)
        run.save_checkpoint(
            {
                "algo": state,
                "sample_generators": [g.get_state() for g in generators],
                "device_type": setup.device.type,
                "train_time_s": train_time,
                "wall_time_s": wall_time + (time.perf_counter() - session_start),
                "trained_under": under,
            },
            step,
        )

    session_start = time.perf_counter()
    if step == settings.steps:  # stopped between its last checkpoint and that step's summary: only the summary is missing
        summary(finished=True)
    bar = tqdm(total=settings.steps, initial=step, unit="step", dynamic_ncols=True, mininterval=0.5, disable=not cfg.progress, desc=f"{setup.algo} S={len(seeds)}")
    window_start, window_steps = time.perf_counter(), 0
    first_bad = None  # first_non_finite's
    try:
        with StopSignals() as signals:
            while step < settings.steps and signals.received is None:
                tick = time.perf_counter()
                losses = algo.update(replay.sample(batch_size, generators))
                step += 1
                first_bad = first_non_finite(first_bad, losses, step)
                window_steps += 1
                if step % cfg.log_every == 0:
                    values = {k: v.detach().float().cpu().numpy() for k, v in losses.items()}  # syncs the device
                    train_time += time.perf_counter() - tick
                    rate = window_steps / (time.perf_counter() - window_start)
                    values["steps_per_s"] = np.full(len(seeds), rate)
                    log_metrics(step, "train", values)
                    stop_if_non_finite()
                    bar.set_postfix(**{k: f"{float(np.mean(v)):.3g}" for k, v in values.items() if k in ("q_loss", "actor_loss")})
                    window_start, window_steps = time.perf_counter(), 0
                else:
                    train_time += time.perf_counter() - tick
                bar.update(1)
                if evaluator is not None and (step % settings.eval_every == 0 or step == settings.steps):
                    stop_if_non_finite()  # a NaN policy's actions would reach the env
                    results = evaluator.evaluate(algo, step)
                    log_metrics(step, "eval", results)
                    if "score" in results:
                        bar.set_postfix(score=f"{float(np.mean(results['score'])):.1f}")
                    window_start, window_steps = time.perf_counter(), 0
                if step % cfg.checkpoint_every == 0 or step == settings.steps:
                    checkpoint()
                    summary(finished=step == settings.steps)
            if signals.received is not None and step < settings.steps:
                checkpoint()
                summary(finished=False)
                name = signals.name
                how = (f"train(TrainConfig(resume={str(run.path)!r}, dataset=<the same Transitions>))" if in_memory
                       else f"geo-train --resume {run.path}")
                message = f"{name}: checkpoint at step {step} written; continue with {how}"
                if signals.received == signal.SIGINT:  # Python callers get a KeyboardInterrupt; geo-train exits 130
                    raise RunInterrupted(message, run.path, step)
                print(f"\n{message}", file=sys.stderr)
                raise SystemExit(128 + signals.received)
    finally:
        bar.close()
        if evaluator is not None and hasattr(evaluator, "close"):  # MuJoCo's envs; the sepsis evaluator holds none
            evaluator.close()
    return run.path


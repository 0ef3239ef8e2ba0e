"""`make reproduce`: every experiment of the paper, from data to report, resumable.

    python -m trainer.reproduce --profile quick|paper [--dry-run] [--tasks hopper,sepsis] [--algos iql,geo-iql]

The plan, in order:
  1. data       D4RL's medium-replay files when present; else the store's full local regenerations
                (`<task>-medium-replay-gen`); else generate one: in full (paper) or capped (quick),
                stamped as such everywhere. icu-sepsis-v2 is sampled from the ICU-Sepsis MDP.
  2. penalties  geo-build k = 10, α = 0.3 per dataset (skipped when a table for the same data exists).
  3. training   BC, CQL, IQL, Geo-IQL per dataset, the seeds batched in one run each, under
                artifacts/reproduce/<hash>/ where the hash covers the run's full configuration:
                finished runs are skipped, interrupted ones resumed from their last checkpoint.
  4. report     artifacts/report/ (trainer.report).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from geo_data.atomic import write_text_atomic
from geo_data.errors import UserError, cli_errors
from geo_data.threads import threads_option

MUJOCO = ("hopper", "walker2d", "halfcheetah")
SEPSIS = "icu-sepsis-v2"
ALGOS = ("bc", "cql", "iql", "geo-iql")
K, ALPHA = 10, 0.3  # the paper's geo-build settings
# D4RL's medium-replay sizes: what a full regeneration is expected to record before reaching "medium".
D4RL_SIZES = {"hopper": 402_000, "walker2d": 302_000, "halfcheetah": 202_000}


@dataclass(frozen=True)
class Profile:
    name: str
    mujoco_steps: int
    sepsis_steps: int
    mujoco_eval_every: int
    sepsis_eval_every: int
    eval_episodes: int
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    # Env steps of a capped regeneration when no full one is present; None: generate in full.
    generation_cap: int | None = None
    checkpoint_every: int = 50_000
    # Continuous CQL's own step budget where it differs (it is ~20× slower per step than IQL on a CPU).
    mujoco_cql_steps: int | None = None
    precision: str = "fp32"  # geo-train --precision of every run
    # What `--tasks` and `--algos` default to.
    families: tuple[str, ...] = ("hopper", "walker2d", "halfcheetah", "sepsis")
    algos: tuple[str, ...] = ("bc", "cql", "iql", "geo-iql")
    note: str = ""  # what the report says this profile cannot tell

    def budget(self, domain: str, algo: str) -> dict[str, Any]:
        steps, every = (self.mujoco_steps, self.mujoco_eval_every) if domain == "mujoco" else (self.sepsis_steps, self.sepsis_eval_every)
        if domain == "mujoco" and algo == "cql" and self.mujoco_cql_steps:
            steps, every = self.mujoco_cql_steps, min(every, self.mujoco_cql_steps)
        return {"profile": self.name, "steps": steps, "eval_every": every, "checkpoint_every": self.checkpoint_every,
                "eval_episodes": self.eval_episodes if domain == "mujoco" else None, "seeds": list(self.seeds),
                "precision": self.precision}


PROFILES = {
    # The paper's protocol: 1M steps × 5 seeds (CORL: evaluate every 5,000 steps, 10 episodes).
    # The paper gives no step count for sepsis; it gets the same 1M.
    "paper": Profile("paper", 1_000_000, 1_000_000, 5_000, 5_000, 10),
    # Reduced budgets sized from the speeds in NOMINAL (measured on these cores while shared) times the
    # ~4× an unshared machine gives: about 40 minutes, of which 15 are the three capped regenerations.
    "quick": Profile("quick", 2_000, 2_000, 500, 500, 5, generation_cap=12_000, checkpoint_every=500,
                     mujoco_cql_steps=100),
    # The largest hopper test one 2-core CPU machine finishes in under 2 hours (docs/results/):
    # BC, IQL and Geo-IQL × 5 seeds on the full regeneration (or D4RL's file), bf16, two runs at once
    # (--jobs 2). Sized from the speeds measured by bench/bench_train.py, recorded in speed.json.
    "cpu": Profile("cpu", 150_000, 150_000, 10_000, 10_000, 10, checkpoint_every=10_000, precision="bf16",
                   families=("hopper",), algos=("bc", "iql", "geo-iql"),
                   note="What a GPU run of the paper profile (`--profile paper`: 1M steps × 5 seeds, four algorithms, "
                        "three MuJoCo tasks and sepsis) would add: the paper's budget (this profile trains 15% of it), "
                        "CQL, walker2d and halfcheetah, and D4RL's own files wherever they can be downloaded."),
    # A pipeline check in minutes: the quick profile's data, token training.
    "smoke": Profile("smoke", 200, 200, 100, 100, 2, generation_cap=12_000, checkpoint_every=100, mujoco_cql_steps=20),
}

# Speeds measured on this 2-core machine on 2026-12-13 while four other sessions shared it (load 5-8),
# one torch thread, every seed batched (5 seeds): what an estimate uses until this machine's own
# measurements (artifacts/reproduce/speed.json, refreshed by every finished run) exist.
NOMINAL = {
    "train_steps_per_s": {("mujoco", "bc"): 15.0, ("mujoco", "iql"): 7.5, ("mujoco", "geo-iql"): 7.5,
                          ("mujoco", "cql"): 0.2, ("sepsis", "bc"): 31.0, ("sepsis", "iql"): 7.5,
                          ("sepsis", "geo-iql"): 8.2, ("sepsis", "cql"): 11.0},
    # One evaluation episode of every seed at once (MuJoCo), one whole evaluation (sepsis: exact survival).
    "eval_s_per_episode": {"mujoco": 1.0, "sepsis": 10.0},
    "sac_steps_per_s": 9.8,  # geo-data generate, 1 thread
    "build_s_per_row": 3.3e-4,  # geo-build on icu-sepsis-v2 (IVF); a 12k-row flat build is ~1e-4
}


# ----------------------------------------------------------------------------- the plan

@dataclass(frozen=True)
class DataJob:
    """Where one dataset comes from. `dataset` is what geo-build and geo-train are given."""

    task: str  # hopper-medium-replay | icu-sepsis-v2
    kind: str  # d4rl | full-regeneration | capped-regeneration | generate-full | sepsis
    dataset: str
    cap: int | None = None

    @property
    def domain(self) -> str:
        return "sepsis" if self.kind == "sepsis" else "mujoco"

    def local_file(self) -> Path | None:
        if self.kind == "capped-regeneration":
            return Path(self.dataset) if Path(self.dataset).is_file() else None
        return None if self.kind == "sepsis" else _located(self.dataset)

    @property
    def needs_generation(self) -> bool:
        return self.kind in ("capped-regeneration", "generate-full") and self.local_file() is None

    @property
    def name(self) -> str:
        return Path(self.dataset).stem if self.dataset.endswith(".hdf5") else self.dataset

    @property
    def label(self) -> str:
        """A file-name-safe name that tells a capped regeneration from a full one."""
        return f"{self.name}-cap{self.cap}" if self.kind == "capped-regeneration" else self.name

    def table_path(self, artifacts: Path) -> Path:
        return artifacts / f"{self.label}-k{K}-a{ALPHA}.parquet"

    def describe(self) -> str:
        """Provenance in words, as every output shows it."""
        if self.kind == "d4rl":
            return f"{self.dataset}: D4RL's dataset file"
        if self.kind == "sepsis":
            return f"{self.dataset}: patients sampled from the ICU-Sepsis MDP (estimated from MIMIC-III), not the paper's MIMIC-III cohort"
        if self.kind == "capped-regeneration":
            return (f"{self.name}: capped local regeneration ({self.cap:,} env steps){_stop_note(self.local_file())} "
                    "by geo-data generate (SAC replay buffer), not D4RL's dataset")
        return f"{self.name}: local regeneration{_stop_note(self.local_file())} by geo-data generate (SAC replay buffer), not D4RL's dataset"


@dataclass(frozen=True)
class TrainJob:
    data: DataJob
    algo: str
    budget: dict[str, Any]
    table: Path

    def train_config(self, out: Path | None = None, resume: Path | None = None, progress: bool = False):
        from trainer.train import TrainConfig

        if resume is not None:
            return TrainConfig(resume=str(resume), progress=progress)
        return TrainConfig(
            penalties=str(self.table),  # every algorithm: the table's index gives all of them the OOD signal
            dataset=self.data.dataset, algo=self.algo, steps=self.budget["steps"], seeds=tuple(self.budget["seeds"]),
            eval_every=self.budget["eval_every"], eval_episodes=self.budget["eval_episodes"] or 10,
            checkpoint_every=self.budget["checkpoint_every"], out=None if out is None else str(out), progress=progress,
            precision=self.budget.get("precision", "fp32"),
        )  # fmt: skip

    def command(self, out: Path) -> str:
        b = self.budget
        cmd = (f"geo-train --penalties {self.table} --dataset {self.data.dataset} --algo {self.algo} --steps {b['steps']} "
               f"--seeds {','.join(map(str, b['seeds']))} --eval-every {b['eval_every']} ")
        if b["eval_episodes"]:
            cmd += f"--eval-episodes {b['eval_episodes']} "
        return cmd + f"--checkpoint-every {b['checkpoint_every']} --precision {b.get('precision', 'fp32')} --out {out}"


PUBLISHED = Path("docs/results")  # committed results: <name>/runs/<hash>/ holds a finished run's small files
RUN_FILES = ("config.json", "summary.json", "metrics.csv", "reproduce.json")  # what publishing keeps of a run


@dataclass
class Plan:
    profile: Profile
    data: list[DataJob]
    train: list[TrainJob]
    artifacts: Path
    published: Path | None = PUBLISHED

    @property
    def runs_root(self) -> Path:
        return self.artifacts / "reproduce"

    def run_path(self, key: str) -> Path:
        """The run's directory: the local one, else a finished copy committed under docs/results/*/runs/<key>/.

        So a fresh machine redoes only what is not committed (a run's hash covers its data's fingerprint:
        other data, such as another machine's regeneration, is another run).
        """
        local = self.runs_root / key
        if local.exists() or self.published is None:
            return local
        for summary in sorted(self.published.glob(f"*/runs/{key}/summary.json")):
            if json.loads(summary.read_text()).get("finished"):
                return summary.parent
        return local


def _located(name: str) -> Path | None:
    """The local file of a registered dataset name, if the registry knows it and it is present."""
    from geo_data.registry import known

    info = known().get(name)
    return info.locate() if info is not None else None


def _stop_note(path: Path | None) -> str:
    """'; SAC stopped at score 18.3 (medium: 44.3, not reached)' from a generated file's metadata."""
    if path is None:
        return ""
    import h5py

    with h5py.File(path, "r") as f:
        meta = f.get("metadata")
        if meta is None or "stop_score" not in meta:
            return ""
        score, target, reached = float(meta["stop_score"][()]), float(meta["target_score"][()]), bool(meta["reached_target"][()])
    return f"; SAC stopped at score {score:.1f} (medium: {target:.1f}, {'reached' if reached else 'not reached'})"


def capped_path(task: str, cap: int) -> Path:
    """A capped regeneration keeps the full one's file name (so configs/<task>.toml applies) in its own folder."""
    from geo_data.registry import store_dir

    return store_dir() / f"capped-{cap}" / f"{task}-gen.hdf5"


def resolve_data(family: str, profile: Profile, locate: Callable[[str], Path | None] | None = None) -> DataJob:
    locate = locate or _located
    task = f"{family}-medium-replay"
    if locate(f"{task}-v2"):
        return DataJob(task, "d4rl", f"{task}-v2")
    if locate(f"{task}-gen"):
        return DataJob(task, "full-regeneration", f"{task}-gen")
    if profile.generation_cap is None:
        return DataJob(task, "generate-full", f"{task}-gen")
    return DataJob(task, "capped-regeneration", _relative(capped_path(task, profile.generation_cap)), cap=profile.generation_cap)


def _relative(path: Path) -> str:
    """Paths inside the working directory are written relative to it: hashes and commands stay portable."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def make_plan(profile: Profile, artifacts: Path, families: tuple[str, ...] = (*MUJOCO, "sepsis"),
              algos: tuple[str, ...] = ALGOS, locate: Callable[[str], Path | None] | None = None) -> Plan:
    data = [resolve_data(f, profile, locate) for f in MUJOCO if f in families]
    if "sepsis" in families:
        data.append(DataJob(SEPSIS, "sepsis", SEPSIS))
    jobs = [TrainJob(d, algo, profile.budget(d.domain, algo), d.table_path(artifacts)) for d in data for algo in ALGOS if algo in algos]
    return Plan(profile, data, jobs, artifacts)


# ----------------------------------------------------------------------------- keys and states

def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def job_identity(job: TrainJob, dataset_fingerprint: str | None, penalty_sha: str | None) -> dict[str, Any]:
    """The full configuration of a run, location-independent: the data by fingerprint, not by path."""
    cfg = dataclasses.asdict(job.train_config())
    # Where, how it is watched and what it is called do not change a run's numbers.
    for key in ("out", "resume", "progress", "device", "dataset", "penalties", "logger", "run_name"):
        cfg.pop(key)
    if not cfg["overrides"]:  # hashes from before --set existed stay valid
        cfg.pop("overrides")
    identity = {"train": cfg, "dataset_fingerprint": dataset_fingerprint, "penalty_sha256": penalty_sha}
    identity["hyperparameters"], identity["settings"] = resolved_hyperparameters(job)
    return identity


def resolved_hyperparameters(job: TrainJob) -> tuple[dict, dict]:
    """The algorithm's Config after configs/<task>.toml, as the trainer will layer it."""
    from trainer.algos import algorithm_class
    from trainer.config import layered

    kind = "discrete" if job.data.domain == "sepsis" else "continuous"
    cfg = job.train_config()  # the flags the trainer layers over the files, exactly as it does
    flags = {"batch_size": cfg.batch_size, "lambda_base": cfg.lambda_base, "steps": cfg.steps, "eval_every": cfg.eval_every}
    algo_cfg, settings, _ = layered(job.algo, algorithm_class(kind, job.algo).Config, job.data.dataset, None, flags)
    return dataclasses.asdict(algo_cfg), settings


def job_key(identity: dict[str, Any]) -> str:
    return _sha(identity)[:16]


def run_state(run_dir: Path) -> str:
    """finished | resume (a checkpoint to continue from) | restart (begun, nothing to continue) | new."""
    summary = run_dir / "summary.json"
    if summary.is_file() and json.loads(summary.read_text()).get("finished"):
        return "finished"
    if (run_dir / "checkpoints" / "latest.pt").is_file():
        return "resume"
    return "restart" if run_dir.exists() else "new"


class Fingerprints:
    """Dataset fingerprints and penalty-column hashes, each computed once per process."""

    def __init__(self):
        self._data: dict[str, str] = {}
        self._tables: dict[Path, str] = {}

    def dataset(self, data: DataJob) -> str | None:
        if data.needs_generation:
            return None
        if data.dataset not in self._data:
            from geo_data.registry import load_dataset

            self._data[data.dataset] = load_dataset(data.dataset).fingerprint
        return self._data[data.dataset]

    def table(self, path: Path) -> str | None:
        if not path.is_file():
            return None
        if path not in self._tables:
            from geo_data.table import read_table

            self._tables[path] = hashlib.sha256(read_table(path).penalty.tobytes()).hexdigest()
        return self._tables[path]

    def forget(self, path: Path) -> None:
        self._tables.pop(path, None)

    def key(self, job: TrainJob) -> str | None:
        """The run's hash, or None while its data or table does not exist yet."""
        fp, table = self.dataset(job.data), self.table(job.table)
        return None if fp is None or table is None else job_key(job_identity(job, fp, table))


# ----------------------------------------------------------------------------- estimates

def machine() -> str:
    import torch

    device = f"CUDA {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else f"CPU × {os.cpu_count()} cores"
    return f"{platform.node()} ({device}, {torch.get_num_threads()} torch threads, torch {torch.__version__})"


@dataclass
class Rates:
    """Seconds per unit of work: measured on this machine where known, else NOMINAL."""

    train_steps_per_s: dict[tuple[str, str], float] = field(default_factory=lambda: dict(NOMINAL["train_steps_per_s"]))
    eval_s_per_episode: dict[str, float] = field(default_factory=lambda: dict(NOMINAL["eval_s_per_episode"]))
    sac_steps_per_s: float = NOMINAL["sac_steps_per_s"]
    build_s_per_row: float = NOMINAL["build_s_per_row"]
    source: str = "nominal (measured here on 2026-12-13 on shared cores; none yet from this machine)"

    def save(self, path: Path) -> None:
        data = {"machine": machine(), "source": self.source, "sac_steps_per_s": self.sac_steps_per_s,
                "build_s_per_row": self.build_s_per_row, "eval_s_per_episode": self.eval_s_per_episode,
                "train_steps_per_s": {f"{d}/{a}": v for (d, a), v in self.train_steps_per_s.items()}}
        write_text_atomic(path, json.dumps(data, indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> Rates:
        if not path.is_file():
            return cls()
        data = json.loads(path.read_text())
        if data.get("machine") != machine():
            return cls()
        rates = cls(source=data["source"], sac_steps_per_s=data["sac_steps_per_s"], build_s_per_row=data["build_s_per_row"],
                    eval_s_per_episode=data["eval_s_per_episode"])
        rates.train_steps_per_s.update({tuple(k.split("/")): v for k, v in data["train_steps_per_s"].items()})
        return rates

    def learn_from_run(self, job: TrainJob, summary: dict[str, Any]) -> None:
        """A finished run's own speed replaces the estimate for its (domain, algorithm)."""
        sps, wall, steps = summary.get("steps_per_s"), summary.get("wall_time_s"), summary.get("steps_done", 0)
        if not sps or not wall or not steps:
            return
        self.train_steps_per_s[(job.data.domain, job.algo)] = sps
        episodes = n_evals(job) * (job.budget["eval_episodes"] or 1)
        self.eval_s_per_episode[job.data.domain] = max(0.0, wall - steps / sps) / episodes
        self.source = "measured on this machine"


def n_evals(job: TrainJob) -> int:
    steps, every = job.budget["steps"], job.budget["eval_every"]
    return steps // every + (steps % every != 0)


def train_seconds(job: TrainJob, rates: Rates) -> float:
    train = job.budget["steps"] / rates.train_steps_per_s[(job.data.domain, job.algo)]
    return train + n_evals(job) * (job.budget["eval_episodes"] or 1) * rates.eval_s_per_episode[job.data.domain]


def generation_seconds(data: DataJob, rates: Rates) -> float:
    if not data.needs_generation:
        return 0.0
    steps = data.cap or D4RL_SIZES[data.task.split("-")[0]]
    return steps / rates.sac_steps_per_s


def build_seconds(data: DataJob, rates: Rates) -> float:
    rows = data.cap or (17_083 * 13 if data.kind == "sepsis" else D4RL_SIZES[data.task.split("-")[0]])
    return rows * rates.build_s_per_row


def hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}h{rest // 60:02d}m" if h else f"{rest // 60}m{rest % 60:02d}s"


# ----------------------------------------------------------------------------- stages

@dataclass
class Stage:
    name: str
    estimate: Callable[[], float]
    run: Callable[[], str]  # returns what happened, e.g. "finished", "skipped (finished)"
    command: str
    # Training stages split `run` for the parallel runner: `prepare` returns the TrainConfig to train
    # (None: nothing to do), anyone may train it, then `complete` says what happened.
    prepare: Callable[[bool], Any] | None = None
    complete: Callable[[], str] | None = None


def generation_stage(data: DataJob, rates: Rates) -> Stage:
    family = data.task.split("-")[0]
    out = None if data.kind == "generate-full" else data.dataset
    cmd = f"geo-data generate {family}" + (f" --max-steps {data.cap} --buffer-size {data.cap} --out {out}" if data.cap else "")

    def run() -> str:
        if not data.needs_generation:
            return "skipped (present)"
        from geo_data.generate import generate

        started = time.perf_counter()
        kwargs = {"max_steps": data.cap, "buffer_size": data.cap, "out": out} if data.cap else {}
        generate(family, seed=0, progress=sys.stderr.isatty(), threads=_torch_threads(), **kwargs)
        rates.sac_steps_per_s = (data.cap or D4RL_SIZES[family]) / (time.perf_counter() - started)
        return "generated"

    return Stage(f"data {data.label}", lambda: generation_seconds(data, rates), run, cmd)


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def penalty_stage(data: DataJob, plan: Plan, fps: Fingerprints, rates: Rates) -> Stage:
    table = data.table_path(plan.artifacts)
    cmd = f"geo-build --dataset {data.dataset} --k {K} --alpha {ALPHA} --index flat --out {table}"

    def run() -> str:
        if table_matches(table, fps.dataset(data)):
            return "skipped (table for this data exists)"
        from penalty_builder.build import build_table

        started = time.perf_counter()
        # Exact neighbours: every penalty as the paper defines it (IVF's approximation would need its error reported).
        build_table(data.dataset, out=table, k=K, alpha=ALPHA, index="flat", progress=sys.stderr.isatty())
        fps.forget(table)
        rates.build_s_per_row = (time.perf_counter() - started) / _rows(table)
        return "built"

    return Stage(f"penalties {data.label}", lambda: 0.0 if table_matches(table, fps.dataset(data)) else build_seconds(data, rates), run, cmd)


def _rows(table: Path) -> int:
    from geo_data.table import read_meta

    return int(read_meta(table)["stats"]["n"])


def table_matches(table: Path, fingerprint: str | None) -> bool:
    """A table built with the paper's k and α for exactly this data (by fingerprint)."""
    if fingerprint is None or not table.is_file():
        return False
    from geo_data.table import read_meta

    meta = read_meta(table)
    return meta["dataset_fingerprint"] == fingerprint and meta["params"].get("k") == K and meta["params"].get("alpha") == ALPHA


def train_stage(job: TrainJob, plan: Plan, fps: Fingerprints, rates: Rates, train_fn: Callable | None = None) -> Stage:
    def run_dir() -> Path | None:
        key = fps.key(job)
        return None if key is None else plan.run_path(key)

    def estimate() -> float:
        path = run_dir()
        return 0.0 if path is not None and run_state(path) == "finished" else train_seconds(job, rates)

    begun: dict[str, str] = {}

    def prepare(progress: bool):
        path = run_dir()
        if path is None:
            raise UserError(f"{job.data.dataset}: its data or penalty table is missing; the stages before this one failed")
        state = begun["state"] = run_state(path)
        if state == "finished":
            return None
        if state == "restart":  # begun but killed before its first checkpoint: nothing to continue
            shutil.rmtree(path)
        if state == "resume":
            return job.train_config(resume=path, progress=progress)
        path.mkdir(parents=True)
        stamp = {"budget": job.budget, "dataset_source": job.data.describe(), "machine": machine(),
                 "load_average_at_start": round(os.getloadavg()[0], 2),
                 "identity": job_identity(job, fps.dataset(job.data), fps.table(job.table)), "command": job.command(path)}
        write_text_atomic(path / "reproduce.json", json.dumps(stamp, indent=2, default=str) + "\n")
        return job.train_config(out=path, progress=progress)

    def complete() -> str:
        state = begun["state"]
        if state != "finished":
            rates.learn_from_run(job, json.loads((run_dir() / "summary.json").read_text()))
        return {"finished": "skipped (finished)", "resume": "resumed and finished"}.get(state, "trained")

    def run() -> str:
        config = prepare(sys.stderr.isatty())
        if config is not None:
            (train_fn or _train)(config)
        return complete()

    name = f"train {job.data.label} {job.algo} ({len(job.budget['seeds'])} seeds × {job.budget['steps']:,} steps)"
    return Stage(name, estimate, run, job.command(plan.runs_root / "<hash>"), prepare, complete)


def _train(config) -> Path:
    from trainer.train import train

    return train(config)


def stages(plan: Plan, fps: Fingerprints, rates: Rates, train_fn: Callable | None = None) -> tuple[list[Stage], list[Stage]]:
    """(data and penalty stages, training stages): the training estimate can be timed in between."""
    prep = [generation_stage(d, rates) for d in plan.data if d.kind != "sepsis"]
    prep += [penalty_stage(d, plan, fps, rates) for d in plan.data]
    return prep, [train_stage(job, plan, fps, rates, train_fn) for job in plan.train]


# ----------------------------------------------------------------------------- running

def wall_estimate(prep: list[Stage], training: list[Stage], jobs: int) -> float:
    """Seconds for the plan: preparation in order, then training on `jobs` slots (no better than its longest run)."""
    runs = [s.estimate() for s in training]
    return sum(s.estimate() for s in prep) + max(max(runs, default=0.0), sum(runs) / jobs)


def describe_plan(plan: Plan, all_stages: list[Stage], rates: Rates, fps: Fingerprints, jobs: int = 1) -> str:
    lines = [f"reproduce: profile {plan.profile.name} on {machine()}", f"estimates: {rates.source}", "datasets:"]
    lines += [f"  - {d.describe()}" for d in plan.data]
    lines.append("stages:")
    for i, stage in enumerate(all_stages, 1):
        lines.append(f"  {i:2d}. {stage.name:<72s} ~{hms(stage.estimate())}")
    lines.append("runs:")
    for job in plan.train:
        key = fps.key(job)
        where = f"{plan.run_path(key)} [{run_state(plan.run_path(key))}]" if key else "(hash pending: data or table not built yet)"
        lines.append(f"  - {job.data.label} {job.algo}: {where}")
    prep = [s for s in all_stages if s.prepare is None]
    training = [s for s in all_stages if s.prepare is not None]
    lines.append(f"estimated total: {hms(wall_estimate(prep, training, jobs))} with --jobs {jobs} "
                 f"({hms(sum(s.estimate() for s in all_stages))} one stage at a time; + the report, under a minute)")
    return "\n".join(lines)


def execute(plan: Plan, all_stages: list[Stage], rates: Rates, first: int, total: int, started: float,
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
        rates.save(plan.runs_root / "speed.json")
        log(f"[{n}/{total}] {stage.name}: {outcome} in {hms(took)} | elapsed {hms(time.perf_counter() - started)}")
    return timings


class RayExecutor:
    """The `concurrent.futures` face of Ray (`pip install '.[ray]'`): one CPU per run, on a local or joined cluster."""

    def __init__(self, jobs: int):
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray needs Ray: pip install '.[ray]'") from None
        if not ray.is_initialized():
            ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
        self._remote = ray.remote(num_cpus=1)(_train)

    def submit(self, fn, *args):
        assert fn is _train, "the Ray executor runs training jobs only"
        return self._remote.remote(*args).future()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def make_executor(kind: str, jobs: int):
    """Where parallel training runs go: a local pool of spawned processes (each trains with one torch thread), or Ray."""
    if kind == "ray":
        return RayExecutor(jobs)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


def execute_parallel(plan: Plan, training: list[Stage], rates: Rates, first: int, total: int, started: float,
                     executor, log: Callable[[str], None] = print) -> dict[str, str]:
    """Training stages side by side on `executor`, longest first; each run is the same as it would be alone."""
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
        log(f"[{n}/{total}] {stage.name} … queued | elapsed {hms(time.perf_counter() - started)}")
        pending[executor.submit(_train, config)] = (n, stage, time.perf_counter())
    for future in as_completed(pending):
        n, stage, queued = pending[future]
        future.result()  # a failed run stops the profile with its own error
        timings[stage.name] = f"{stage.complete()} in {hms(time.perf_counter() - queued)} (queued + trained)"
        rates.save(plan.runs_root / "speed.json")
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
        _train(probe.train_config(out=out))
        rates.learn_from_run(probe, json.loads((out / "summary.json").read_text()))
        shutil.rmtree(out, ignore_errors=True)
    rates.source = f"measured on this machine ({steps}-step probes)"


def report(plan: Plan, fps: Fingerprints, timings: dict[str, str], commands: list[str], out: Path | None = None,
           run_dirs: list[Path] | None = None) -> Path:
    """REPORT.md and its tables and figures under `out` (default artifacts/report/) from the plan's runs."""
    from trainer import report as rep

    if run_dirs is None:
        run_dirs = [plan.run_path(key) for job in plan.train if (key := fps.key(job))]
    runs = [rep.load_run(path) for path in run_dirs if (path / "summary.json").is_file()]
    tables = [d.table_path(plan.artifacts) for d in plan.data if d.table_path(plan.artifacts).is_file()]
    context = {"profile": plan.profile.name, "commands": commands, "timings": timings, "machine": machine(),
               "note": plan.profile.note}
    return rep.build_report(runs, tables, out or plan.artifacts / "report", context=context,
                            embeddings=embedding_loader(plan, runs))


def publish(plan: Plan, fps: Fingerprints, out: Path, commands: list[str]) -> Path:
    """Commit-sized results under `out`: each finished run's small files (runs/<hash>/) and the report built from them."""
    targets = []
    for job in plan.train:
        key = fps.key(job)
        source = plan.run_path(key) if key else None
        if source is None or run_state(source) != "finished":
            raise UserError(f"{job.data.label} {job.algo}: no finished run to publish ({source or 'data or table missing'})")
        target = out / "runs" / key
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (source / name).is_file() and source.resolve() != target.resolve():
                shutil.copy2(source / name, target / name)
        targets.append(target)
    return report(plan, fps, {}, commands, out, run_dirs=targets)


def embedding_loader(plan: Plan, runs: list) -> Callable:
    """table → (dataset φ, φ of the Geo-IQL policy's (s, π(s)) on dataset states, or None)."""

    def load(table) -> tuple[np.ndarray, np.ndarray | None]:
        from geo_data.registry import load_dataset
        from penalty_builder.penalty import embed

        t = load_dataset(table.meta["dataset"])
        mean, std = (np.asarray(table.meta["embedding"][k], dtype=np.float64) for k in ("state_mean", "state_std"))
        phi = embed(t.observations, t.action_features(), mean, std)
        geo = [r for r in runs if r.algo == "geo-iql" and r.config.get("dataset", {}).get("fingerprint") == t.fingerprint]
        return phi, (policy_embedding(geo[0].path, t, mean, std) if geo else None)

    return load


def policy_embedding(run_dir: Path, t, mean: np.ndarray, std: np.ndarray, n: int = 2_000) -> np.ndarray | None:
    """φ(s, π(s)) of seed 0's deterministic policy on n dataset states, from the run's latest checkpoint."""
    import torch

    from geo_data.transitions import encode_actions
    from penalty_builder.penalty import embed
    from trainer.algos import algorithm_class
    from trainer.config import from_dict

    config = json.loads((run_dir / "config.json").read_text())
    ckpt = run_dir / "checkpoints" / "latest.pt"
    if not ckpt.is_file():
        return None
    seeds = list(config["train"]["seeds"])
    cls = algorithm_class(t.action_kind, config["train"]["algo"])
    action_dim = t.n_actions if t.action_kind == "discrete" else t.action_dim
    algo = cls(from_dict(cls.Config, config["hyperparameters"]), t.obs_dim, action_dim, seeds, torch.device("cpu"), config["train"]["steps"])
    algo.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=True)["algo"])
    rows = np.random.default_rng(0).choice(len(t), size=min(n, len(t)), replace=False)
    obs = t.observations[rows]
    from trainer.replay import state_normalisation

    obs_mean, obs_std = state_normalisation(t.observations, t.training_rows())  # the trainer's own
    x = torch.as_tensor((obs - obs_mean) / obs_std, dtype=torch.float32).unsqueeze(0).repeat(len(seeds), 1, 1)
    with torch.no_grad():
        actions = algo.act(x)[0].cpu().numpy()
    return embed(obs, encode_actions(actions, t.action_kind, t.action_encoding), mean, std)


def main(argv: list[str] | None = None) -> None:
    import click

    @click.command(context_settings={"show_default": True})
    @click.option("--profile", type=click.Choice(sorted(PROFILES)), default="paper",
                  help="paper: the paper's protocol (1M steps); quick: the same pipeline on reduced budgets.")
    @click.option("--dry-run", is_flag=True, help="Print the plan, the run hashes and the estimated time; run nothing.")
    @click.option("--report-only", is_flag=True, help="Build the report from the plan's runs as they stand; train nothing.")
    @click.option("--publish", "publish_to", type=click.Path(file_okay=False, path_type=Path),
                  help="Copy every finished run's small files (config, summary, metrics) to DIR/runs/<hash>/ and build the "
                       "report there, e.g. docs/results/cpu-2026-12-14; train nothing. Committed runs are not redone.")
    @click.option("--measure/--no-measure", default=None,
                  help="Time short probe runs before estimating (default: on for paper, off for quick and --dry-run).")
    @click.option("--tasks", help="Comma-separated subset of hopper, walker2d, halfcheetah, sepsis (default: the profile's).")
    @click.option("--algos", help="Comma-separated subset of bc, cql, iql, geo-iql (default: the profile's).")
    @click.option("--precision", type=click.Choice(("fp32", "bf16")), help="geo-train --precision of every run (default: the profile's). Part of each run's hash.")
    @click.option("--jobs", default="1", help="Training runs side by side: a count, or 'auto' for the cores no other process is using now. Each run trains with one torch thread and gives the same results as alone.")
    @click.option("--executor", "executor_kind", type=click.Choice(("local", "ray")), default="local",
                  help="Where parallel runs go: local processes, or Ray (pip install '.[ray]').")
    @click.option("--artifacts", default="artifacts", type=click.Path(file_okay=False, path_type=Path),
                  help="Where tables, runs (reproduce/<hash>/) and the report go.")
    @click.option("--threads", callback=threads_option, help="torch CPU threads: a count, or 'auto' for the cores no "
                  "other process is using now (default: torch's own). Oversubscribed cores train tens of times slower.")
    @cli_errors
    def cli(profile: str, dry_run: bool, report_only: bool, publish_to: Path | None, measure: bool | None, tasks: str | None, algos: str | None,
            precision: str | None, jobs: str, executor_kind: str, artifacts: Path, threads: int | None) -> None:
        set_threads(threads)
        chosen_profile = PROFILES[profile]
        if precision:
            chosen_profile = dataclasses.replace(chosen_profile, precision=precision)
        families = tuple(_split(tasks, (*MUJOCO, "sepsis"))) if tasks else chosen_profile.families
        chosen = tuple(_split(algos, ALGOS)) if algos else chosen_profile.algos
        n_jobs = parse_jobs(jobs)
        plan = make_plan(chosen_profile, artifacts, families, chosen)
        rates, fps = Rates.load(plan.runs_root / "speed.json"), Fingerprints()
        measure = (profile == "paper" and not dry_run) if measure is None else measure
        prep, training = stages(plan, fps, rates)
        if measure and dry_run:
            _measure_when_ready(plan, fps, rates)
        print(describe_plan(plan, prep + training, rates, fps, n_jobs), flush=True)
        if dry_run:
            return
        if report_only:
            print(f"report: {report(plan, fps, {}, commands(plan, prep, fps))}")
            return
        if publish_to:
            print(f"published: {publish(plan, fps, publish_to, commands(plan, prep, fps))}")
            return
        started = time.perf_counter()
        total = len(prep) + len(training)
        timings = execute(plan, prep, rates, 1, total, started, threads)
        if measure:  # now that the data and tables exist, time the training before committing to it
            set_threads(threads)
            _measure_when_ready(plan, fps, rates)
            print(f"estimated training time: {hms(sum(s.estimate() for s in training))} ({rates.source})", flush=True)
        if n_jobs > 1:
            with make_executor(executor_kind, n_jobs) as pool:
                timings.update(execute_parallel(plan, training, rates, len(prep) + 1, total, started, pool))
        else:
            timings.update(execute(plan, training, rates, len(prep) + 1, total, started, threads))
        timings["total"] = hms(time.perf_counter() - started)
        print(f"report: {report(plan, fps, timings, commands(plan, prep, fps))}")

    cli.main(args=argv, standalone_mode=True)


def commands(plan: Plan, prep: list[Stage], fps: Fingerprints) -> list[str]:
    """The equivalent command lines, each run with its real directory."""
    name = plan.profile.name
    found = [f"make reproduce PROFILE={name}   # = python -m trainer.reproduce --profile {name}"]
    found += [s.command for s in prep]
    return found + [job.command(plan.runs_root / (fps.key(job) or "<hash>")) for job in plan.train]


def _measure_when_ready(plan: Plan, fps: Fingerprints, rates: Rates) -> None:
    """Probe where data and tables exist; where they do not yet, the nominal rates stand (said so)."""
    if all(fps.key(job) is None for job in plan.train):
        print("estimate: no dataset or table built yet, so nothing to time; using nominal rates", flush=True)
        return
    measure(plan, fps, rates)
    rates.save(plan.runs_root / "speed.json")


def parse_jobs(value: str) -> int:
    """--jobs: a count ≥ 1, or 'auto' (the cores no other process is using now)."""
    from geo_data.threads import AUTO, free_cores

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


if __name__ == "__main__":
    main()

"""The plan: profiles (budgets), where each dataset comes from, and the training runs over them."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from geo_reproduce import provenance
from trainer.run import run_state

MUJOCO = ("hopper", "walker2d", "halfcheetah")
SEPSIS = "icu-sepsis-v2"
ALGOS = ("bc", "cql", "iql", "geo-iql")  # trainer.algos.NAMES in the paper's order: its tables' rows
K, ALPHA = 10, 0.3  # the paper's geo-build settings
PUBLISHED = Path("docs/results")  # committed results: <name>/runs/<hash>/ holds a finished run's small files
RUN_FILES = ("config.json", "summary.json", "metrics.csv", "reproduce.json")  # what publishing keeps of a run
# Under PUBLISHED, what another machine needs to go on (`python -m geo_reproduce --park`): in-progress/runs/<hash>/ holds an
# unfinished run's small files and latest checkpoint, or a finished one's small files until its plan is published,
# tables/ the penalty tables committed runs trained on (a run's hash covers its table's penalties, and FAISS on another
# CPU need not give the same bits).
PARKED, TABLES = "in-progress", "tables"
PLAN_TABLES = "reproduce-tables"  # under --artifacts: the tables a plan builds or copies in (DataJob.table_path)


def checkout_results() -> Path:
    """The committed results of the checkout this code runs from (its docs/results/, wherever the command runs: a plan
    started elsewhere must still find the committed tables and runs, or it rebuilds and retrains them), else
    PUBLISHED under the working directory (a wheel ships none)."""
    from geo_data.registry import checkout_dir

    checkout = checkout_dir()
    return PUBLISHED if checkout is None else checkout / PUBLISHED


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
    precision: str = "fp32"  # geo-train --precision of every run; auto resolves on this machine (see budget)
    # What `--tasks` and `--algos` default to.
    families: tuple[str, ...] = ("hopper", "walker2d", "halfcheetah", "sepsis")
    algos: tuple[str, ...] = ALGOS
    note: str = ""  # what the report says this profile cannot tell
    overrides: tuple[str, ...] = ()  # geo-train --set SECTION.KEY=VALUE of every run (part of its hash)
    # Profiles whose runs this one's report shows (results.companion_runs): a run of an algorithm it lacks fills that
    # row, labelled with its own budget; one of a task and algorithm it has is a sensitivity run, in its own section.
    companions: tuple[str, ...] = ()

    def budget(self, domain: str, algo: str, device: str = "auto") -> dict[str, Any]:
        steps, every = (self.mujoco_steps, self.mujoco_eval_every) if domain == "mujoco" else (self.sepsis_steps, self.sepsis_eval_every)
        if domain == "mujoco" and algo == "cql" and self.mujoco_cql_steps:
            steps, every = self.mujoco_cql_steps, min(every, self.mujoco_cql_steps)
        return {"profile": self.name, "steps": steps, "eval_every": every, "checkpoint_every": self.checkpoint_every,
                "eval_episodes": self.eval_episodes if domain == "mujoco" else None, "seeds": list(self.seeds),
                "precision": self.computed_precision(device)}

    def computed_precision(self, device: str = "auto") -> str:
        """The precision every run computes in on the plan's training device (`auto`: this machine's, as geo-train's):
        `auto` and `bf16` resolved here, before any stage runs, so a run's hash says what it computed and a bf16
        run is never found as an fp32 one."""
        return self.resolved_precision(device)[0]

    def resolved_precision(self, device: str = "auto") -> tuple[str, str | None]:
        """(computed_precision, the warning geo-train gives for it here, if any: e.g. bf16 tensors emulated)."""
        from trainer.nets import effective_precision
        from trainer.setup import resolve_device

        return effective_precision(self.precision, resolve_device(device).type)


PROFILES = {
    # The paper's protocol: 1M steps × 5 seeds (CORL: evaluate every 5,000 steps, 10 episodes).
    # The paper gives no step count for sepsis; it gets the same 1M.
    "paper": Profile("paper", 1_000_000, 1_000_000, 5_000, 5_000, 10),
    # The whole pipeline on token budgets, sized for the slower CPU here (AVX-512 without AMX: SAC ≈ 38 steps/s,
    # 5-seed IQL ≈ 11 steps/s on one core): the three 5k-step regenerations ≈ 7 min, the 16 runs ≈ 15 min,
    # about 20-25 minutes with --jobs 2. It checks the pipeline; its numbers test nothing.
    "quick": Profile("quick", 1_000, 1_000, 500, 500, 3, generation_cap=5_000, checkpoint_every=500,
                     mujoco_cql_steps=100),
    # Table 1 at 20% of the paper's budget on a 2-core CPU machine: BC, IQL and Geo-IQL × 5 seeds on the
    # three D4RL-sized regenerations (or D4RL's files), two runs at once (--jobs 2). The profile spans
    # sessions on machines of both kinds (AMX-BF16 or not), each run resuming from its parked checkpoint
    # and finished runs found by hash, so it computes in fp32, the one precision every machine has: with
    # `auto` a run begun on one kind would be another run (another hash) on the other, and a task's
    # comparisons would mix precisions.
    "cpu": Profile("cpu", 200_000, 200_000, 10_000, 10_000, 10, checkpoint_every=10_000,
                   families=("hopper", "walker2d", "halfcheetah"), algos=("bc", "iql", "geo-iql"),
                   companions=("cpu-cql", "cpu-lambda", "cpu-shuffle"),
                   note="What a GPU run of the paper profile (`--profile paper`: 1M steps × 5 seeds, four algorithms, "
                        "three MuJoCo tasks and sepsis) would add: the paper's budget (this profile trains 20% of it), "
                        "CQL, sepsis, and D4RL's own files wherever they can be downloaded."),
    # Issue 24.4b, λ_base sensitivity: the cpu profile's hopper Geo-IQL run at λ_base 0.1 instead of its task
    # file's 0.3, fixed before either ran; a sensitivity run beside the cpu profile's, nothing is chosen from it.
    "cpu-lambda": Profile("cpu-lambda", 200_000, 200_000, 10_000, 10_000, 10, checkpoint_every=10_000,
                          families=("hopper",), algos=("geo-iql",), overrides=("geo-iql.lambda_base=0.1",),
                          note="A λ_base sensitivity run (0.1 beside the cpu profile's 0.3 on hopper), not a tuned "
                               "value: nothing is chosen from it."),
    # A control beyond the paper, fixed before it ran: the cpu profile's hopper Geo-IQL run with its P permuted across
    # transitions (seed 0): the same penalty values with no geometry. Where Geo-IQL beats IQL and this run does as
    # well, the gain is not the geometry's.
    "cpu-shuffle": Profile("cpu-shuffle", 200_000, 200_000, 10_000, 10_000, 10, checkpoint_every=10_000,
                           families=("hopper",), algos=("geo-iql",), overrides=("geo-iql.shuffle_penalty_seed=0",),
                           note="A control (the cpu profile's hopper Geo-IQL run with P permuted across transitions), "
                                "not a method: nothing is chosen from it."),
    # Issue 24's CQL row: hopper CQL × 5 seeds at the largest budget that fits these machines, fixed before it runs:
    # 20,000 steps, a tenth of the cpu profile's (CQL's 7,936-row critic passes make a step ~25× IQL's: ≈ 5.5 h on
    # the AMX machine's core, ≈ 16 h on the AMD EPYC's at 1.7 seed-steps/s), parked and continued like the cpu runs.
    # It is compared with the cpu profile's IQL and Geo-IQL at the same step (geo_reproduce.compare_runs --any-budget;
    # the report's comparisons align any two runs at their common step).
    "cpu-cql": Profile("cpu-cql", 20_000, 20_000, 5_000, 5_000, 10, checkpoint_every=1_000, families=("hopper",),
                       algos=("cql",),
                       note="CQL at 20,000 steps, a tenth of the cpu profile's budget: compare it with IQL and Geo-IQL at "
                            "their step 20,000 (geo_reproduce.compare_runs --any-budget), not with their final scores."),
    # Table 1's hopper claim at the paper's budget: IQL and Geo-IQL × 5 seeds × 1M steps on the committed hopper buffer,
    # fp32 (a run continues as it began, across sessions and CPUs), evaluated as the cpu profile's runs are. Each run's
    # cosine actor schedule spans its own 1M steps, so its step 200k is not the cpu profile's 200k run. Predictions
    # written before either passed 200k: docs/notebook.md.
    "cpu-1m": Profile("cpu-1m", 1_000_000, 1_000_000, 10_000, 10_000, 10, checkpoint_every=10_000, families=("hopper",),
                      algos=("iql", "geo-iql"),
                      note="The paper's 1M steps on hopper only, IQL and Geo-IQL: a 1M run's step 200k is not the cpu "
                           "profile's 200k run (each run's cosine actor schedule spans its own budget)."),
    # Issue 46's validation of bf16 tensors, fixed before either ran (docs/notebook.md, 2026-12-24 17:50): IQL and
    # Geo-IQL × 5 seeds × 50,000 steps on hopper and walker2d in fp32 (this profile) and in bf16 tensors (its companion:
    # that path on every machine, so its runs' hashes, and this report's finding them, do not depend on the machine;
    # a bf16 run finishes on the machine it began on). The report sets each bf16 run beside its fp32 one at their
    # final (its sensitivity section); `auto` picks bf16 tensors only where all four are within seed noise.
    "bf16-check": Profile("bf16-check", 50_000, 50_000, 5_000, 5_000, 10, checkpoint_every=5_000,
                          families=("hopper", "walker2d"), algos=("iql", "geo-iql"), companions=("bf16-check-bf16",),
                          note="A check of bf16 against fp32 at a quarter of the cpu profile's budget, not a result "
                               "about the paper: each run's cosine schedule spans its own 50,000 steps."),
    "bf16-check-bf16": Profile("bf16-check-bf16", 50_000, 50_000, 5_000, 5_000, 10, checkpoint_every=5_000,
                               families=("hopper", "walker2d"), algos=("iql", "geo-iql"), precision="bf16-tensors",
                               note="bf16-check's runs in bf16: compare them in bf16-check's report."),
    # Tables 2-3 and Fig. 7: BC, CQL, IQL and Geo-IQL × 5 seeds on icu-sepsis-v2 at the task file's budget
    # (10,000 steps, where docs/sepsis.md saw its metrics settle; the curves every 500 steps show whether
    # they have), with the λ_base and β chosen on the validation patients. About 45 min on one core.
    "sepsis": Profile("sepsis", 10_000, 10_000, 500, 500, 10, checkpoint_every=1_000, families=("sepsis",),
                      note="What the paper's budget would add: 1M steps (it gives no step count for sepsis), and "
                           "the MIMIC-III cohort itself, which this machine does not have."),
    # A pipeline check in minutes: the quick profile's data, token training.
    "smoke": Profile("smoke", 200, 200, 100, 100, 2, generation_cap=12_000, checkpoint_every=100, mujoco_cql_steps=20),
}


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

    @property
    def family(self) -> str:
        """What --tasks and Profile.families name it: hopper, walker2d, halfcheetah or sepsis."""
        return "sepsis" if self.kind == "sepsis" else self.task.split("-")[0]

    def local_file(self) -> Path | None:
        if self.kind == "capped-regeneration":
            return Path(self.dataset) if Path(self.dataset).is_file() else None
        return None if self.kind == "sepsis" else located(self.dataset)

    @property
    def generated_file(self) -> Path:
        """Where `geo-data generate` writes this dataset; its checkpoint lies beside it (datasets/.<name>.ckpt/)."""
        from geo_data.generate import default_path

        return Path(self.dataset) if self.kind == "capped-regeneration" else default_path(self.task, "d4rl-size")

    def generated_steps(self) -> int:
        """Steps of the generation's checkpoint (0 when there is none, or it says nothing)."""
        from geo_data.sac_checkpoint import checkpoint_progress

        return (checkpoint_progress(self.generated_file) or {}).get("steps", 0)

    @property
    def needs_generation(self) -> bool:
        """A generated dataset that is not there, or a full one there cut short (--max-steps): never the finished one."""
        if self.kind not in ("capped-regeneration", "generate-full"):
            return False
        from geo_data.generate import complete

        return (path := self.local_file()) is None or (self.kind == "generate-full" and not complete(path))

    @property
    def name(self) -> str:
        return Path(self.dataset).stem if self.dataset.endswith(".hdf5") else self.dataset

    @property
    def label(self) -> str:
        """A file-name-safe name that tells a capped regeneration from a full one."""
        return f"{self.name}-cap{self.cap}" if self.kind == "capped-regeneration" else self.name

    def table_path(self, artifacts: Path) -> Path:
        """The plan's own table, apart from geo-build's default --out (artifacts/<name>-k10-a0.3.parquet): a user's
        build there (IVF above 100k rows, other λ_base) is never taken for the plan's exact one."""
        return artifacts / PLAN_TABLES / f"{self.label}-k{K}-a{ALPHA}.parquet"

    def provenance(self) -> dict[str, Any]:
        """Where the data came from, as data (reproduce.json's `provenance`)."""
        kind = {"d4rl": "d4rl", "sepsis": "sepsis", "capped-regeneration": "capped-regeneration"}.get(self.kind, "regeneration")
        name = self.dataset if kind in ("d4rl", "sepsis") else self.name
        stop = provenance.sac_stop(self.local_file()) if kind.endswith("regeneration") else None
        return provenance.record(kind, name, cap=self.cap, sac_stop=stop)

    def describe(self) -> str:
        """Provenance in words, as every output shows it."""
        return provenance.describe(self.provenance())


@dataclass(frozen=True)
class TrainJob:
    data: DataJob
    algo: str
    budget: dict[str, Any]
    table: Path
    overrides: tuple[str, ...] = ()  # --set SECTION.KEY=VALUE
    device: str = "cpu"  # what geo-train's --device gets: the plan's, resolved (cpu, cuda, cuda:1)

    @property
    def device_kind(self) -> str:
        return self.device.split(":")[0]

    def train_config(self, out: Path | None = None, resume: Path | None = None, progress: bool = False,
                     threads: int | None = None):
        """The run's TrainConfig; `threads` (not part of its identity) None: geo-train's own choice, one on a CPU."""
        from trainer.setup import TrainConfig

        if resume is not None:
            return TrainConfig(resume=str(resume), progress=progress, device=self.device, threads=threads)
        return TrainConfig(
            penalties=str(self.table),  # every algorithm: the table's index gives all of them the OOD signal
            dataset=self.data.dataset, algo=self.algo, steps=self.budget["steps"], seeds=tuple(self.budget["seeds"]),
            eval_every=self.budget["eval_every"], eval_episodes=self.budget["eval_episodes"] or 10,
            checkpoint_every=self.budget["checkpoint_every"], out=None if out is None else str(out), progress=progress,
            precision=self.budget.get("precision", "fp32"), overrides=self.overrides, device=self.device, threads=threads,
        )  # fmt: skip

    def command(self, out: Path) -> str:
        b = self.budget
        cmd = (f"geo-train --penalties {self.table} --dataset {self.data.dataset} --algo {self.algo} --steps {b['steps']} "
               f"--seeds {','.join(map(str, b['seeds']))} --eval-every {b['eval_every']} ")
        if b["eval_episodes"]:
            cmd += f"--eval-episodes {b['eval_episodes']} "
        cmd += "".join(f"--set {o} " for o in self.overrides)
        device = f"--device {self.device} " if self.device_kind != "cpu" else ""
        return cmd + f"--checkpoint-every {b['checkpoint_every']} --precision {b.get('precision', 'fp32')} {device}--out {out}"


@dataclass
class Plan:
    profile: Profile
    data: list[DataJob]
    train: list[TrainJob]
    artifacts: Path
    published: Path | None = dataclasses.field(default_factory=checkout_results)
    device: str = "cpu"  # every run's training device (make_plan resolves --device)

    @property
    def runs_root(self) -> Path:
        return self.artifacts / "reproduce"

    @property
    def speeds(self) -> Path:
        """This machine's measured speeds, refreshed by every finished stage."""
        return self.runs_root / "speed.json"

    def run_path(self, key: str) -> Path:
        """The run's directory: the local one, else a finished copy committed under docs/results/*/runs/<key>/.

        So a fresh machine redoes only what is not committed (a run's hash covers its data's fingerprint:
        other data, such as another machine's regeneration, is another run).
        """
        local = self.runs_root / key
        if local.exists() or self.published is None:
            return local
        for committed in sorted(self.published.glob(f"*/runs/{key}")):
            if run_state(committed) == "finished":
                return committed
        return local

    def parked(self, key: str) -> Path | None:
        """The committed unfinished copy of the run (`--park`), if there is one to continue from."""
        if self.published is None:
            return None
        path = self.published / PARKED / "runs" / key
        return path if run_state(path) == "resume" else None

    def committed_table(self, table: Path) -> Path | None:
        """The committed copy of a plan's penalty table (same file name), if there is one."""
        path = None if self.published is None else self.published / TABLES / table.name
        return path if path is not None and path.is_file() else None


def located(name: str) -> Path | None:
    """The local file of a registered dataset name, if the registry knows it and it is present."""
    from geo_data.registry import known

    info = known().get(name)
    return info.locate() if info is not None else None


def capped_path(task: str, cap: int) -> Path:
    """A capped regeneration keeps the full one's file name (so trainer/configs/<task>.toml applies) in its own folder."""
    from geo_data.registry import store_dir

    return store_dir() / f"capped-{cap}" / f"{task}-gen.hdf5"


def resolve_data(family: str, profile: Profile, locate: Callable[[str], Path | None] | None = None) -> DataJob:
    from geo_data.generate import complete

    locate = locate or located
    task = f"{family}-medium-replay"
    if locate(f"{task}-v2"):
        return DataJob(task, "d4rl", f"{task}-v2")
    if found := locate(f"{task}-d4rlsize-gen"):  # D4RL's size and shape (docs/datasets.md): the committed Table 1 data
        # cut short by --max-steps: generated on (from its checkpoint), never trained on as the finished one
        return DataJob(task, "full-regeneration" if complete(found) else "generate-full", f"{task}-d4rlsize-gen")
    if (found := locate(f"{task}-gen")) and complete(found):
        return DataJob(task, "full-regeneration", f"{task}-gen")
    if profile.generation_cap is None:  # generated in full by the rule Table 1's data follows (docs/datasets.md)
        return DataJob(task, "generate-full", f"{task}-d4rlsize-gen")
    return DataJob(task, "capped-regeneration", _relative(capped_path(task, profile.generation_cap)), cap=profile.generation_cap)


def _relative(path: Path) -> str:
    """Paths inside the working directory are written relative to it: hashes and commands stay portable."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def make_plan(profile: Profile, artifacts: Path, families: tuple[str, ...] = (*MUJOCO, "sepsis"),
              algos: tuple[str, ...] = ALGOS, locate: Callable[[str], Path | None] | None = None, device: str = "auto") -> Plan:
    """Every stage's settings are checked against the training device here, before any stage runs: a device this
    machine lacks, or a precision it cannot compute in, stops the plan, not its first training stage."""
    from trainer.setup import resolve_device

    device = str(resolve_device(device))
    data = [resolve_data(f, profile, locate) for f in MUJOCO if f in families]
    if "sepsis" in families:
        data.append(DataJob(SEPSIS, "sepsis", SEPSIS))
    return Plan(profile, data, train_jobs(profile, data, algos, artifacts, device), artifacts, device=device)


def train_jobs(profile: Profile, data: list[DataJob], algos: tuple[str, ...], artifacts: Path, device: str) -> list[TrainJob]:
    """The profile's runs on `data`, every algorithm of `algos` on each, in ALGOS' order."""
    return [TrainJob(d, algo, profile.budget(d.domain, algo, device), d.table_path(artifacts), profile.overrides, device)
            for d in data for algo in ALGOS if algo in algos]


def companion_plan(plan: Plan, name: str) -> Plan:
    """Companion profile `name`'s runs on the plan's own data (Profile.companions), on the tasks both have."""
    profile = PROFILES[name]
    data = [d for d in plan.data if d.family in profile.families]
    return dataclasses.replace(plan, profile=profile, data=data,
                               train=train_jobs(profile, data, profile.algos, plan.artifacts, plan.device))

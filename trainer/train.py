"""The training loop: dataset (+ table) → device replay → batched-seed algorithm → evaluation → run dir.

Python API (what `geo-train` and `make reproduce` call):

    from trainer.train import TrainConfig, train
    run_dir = train(TrainConfig(penalties="artifacts/hopper.parquet", steps=100_000, seeds=(0, 1, 2)))

`dataset` may also be a `Transitions` in memory (config.json then records its name, where and
fingerprint; a resume is given the same Transitions again).

Step t (1-based) does one update of every seed; metrics are logged when t % log_every == 0,
evaluation runs when t % eval_every == 0 and at the end, checkpoints when t % checkpoint_every == 0,
at the end, and on SIGINT/SIGTERM. Then SIGINT raises RunInterrupted (a KeyboardInterrupt, which
geo-train turns into exit status 130) and SIGTERM SystemExit(143); `resume=DIR` continues the run
with the same losses an uninterrupted run would have had.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import signal
import sys
import threading
import time
import types
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from geo_common.errors import UserError
from geo_common.threads import oversubscription, torch_threads
from geo_common.versions import versions
from geo_data.registry import load_dataset
from geo_data.scores import dataset_reference_scores, evaluation_env
from geo_data.table import PenaltyTable, read_meta, read_table
from geo_data.transitions import DISCRETE, STATE_STD_EPS, Transitions
from trainer.algos import NAMES, algorithm_class
from trainer.config import DEFAULT_SOURCE, Resolved, from_dict, resolve
from trainer.nets import PRECISIONS, fast_bf16, set_precision
from trainer.replay import DeviceReplay, rescaled_penalty, sample_generators
from trainer.run import RunDir, default_run_dir

if TYPE_CHECKING:  # gymnasium loads only when a run evaluates
    from trainer.evaluation import Evaluator

RUNS_ROOT = Path("artifacts/runs")


@dataclass
class TrainConfig:
    """Every `geo-train` option. None means: from the table / dataset / configs/<task>.toml."""

    penalties: str | None = None  # geo-build table; names its dataset
    dataset: str | Transitions | None = None  # name, path, or Transitions in memory; default: the table's geo.dataset
    env: str | None = None  # evaluation env id, or "none"; default from the dataset
    algo: str | None = None  # geo-iql | iql | bc | cql; default geo-iql with a table, else iql
    steps: int | None = None  # default: the task file's, else 1M (the paper's protocol)
    seeds: tuple[int, ...] = (0,)
    eval_every: int | None = None  # default: the task file's, else 5000
    eval_episodes: int = 10
    eval_max_steps: int | None = None  # cap on evaluation episode length; default: the env's own
    device: str = "auto"  # auto | cpu | cuda[:i]
    out: str | None = None  # run directory; default artifacts/runs/<dataset>/<algo>/<timestamp>/
    resume: str | None = None  # continue this run directory (its own config.json)
    lambda_base: float | None = None  # rescale the table's P to this λ_base (P is linear in it)
    batch_size: int | None = None
    checkpoint_every: int = 50_000
    log_every: int = 1_000
    config: str | None = None  # a TOML file layered over configs/<task>.toml
    progress: bool = True
    threads: int | None = None  # torch CPU threads; None: one on a CPU (never oversubscribed). Results are exact per count.
    precision: str = "fp32"  # fp32 | bf16: the hidden layers' matmuls in oneDNN's bf16 mode (trainer/nets.py)
    overrides: tuple[str, ...] = ()  # --set SECTION.KEY=VALUE, layered over configs/<task>.toml and `config`
    logger: tuple[str, ...] = ("csv",)  # csv (metrics.csv, always) and optionally tensorboard (DIR/tensorboard/seed_<s>/)
    run_name: str | None = None  # the default run directory's last component instead of a timestamp


LOGGERS = ("csv", "tensorboard")


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")
    try:
        return torch.device(device)
    except RuntimeError:
        raise UserError(f"--device {device!r}: expected auto, cpu or cuda[:i]") from None


def check_precision(precision: str, device: torch.device) -> None:
    if precision not in PRECISIONS:
        raise UserError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision == "bf16" and device.type != "cpu":
        raise UserError("--precision bf16 is oneDNN's CPU mode; on CUDA train with --precision fp32")
    if precision == "bf16" and not fast_bf16():
        warnings.warn("this CPU has neither AMX-BF16 nor AVX512-BF16: --precision bf16 will be slower than fp32", stacklevel=2)


def reward_scale(transitions: Transitions, settings: dict) -> float:
    """CORL's normalize_reward: c = max_episode_steps / (max episode return − min episode return)."""
    if not settings["normalize_reward"]:
        return 1.0
    returns = transitions.episode_returns()
    spread = float(returns.max() - returns.min())
    if spread <= 0:
        raise UserError(f"{transitions.where}: normalize_reward needs episodes of different returns")
    return float(settings["max_episode_steps"]) / spread


@dataclass
class Setup:
    """Everything a run needs, resolved and checked before anything is written."""

    cfg: TrainConfig
    transitions: Transitions
    table: PenaltyTable | None
    algo_cfg: Any
    settings: dict
    config_files: list[str]
    device: torch.device
    reward_scale: float
    penalty: np.ndarray | None
    sources: dict = dataclasses.field(default_factory=dict)  # setting/hyperparameter → the file or flag it came from


def check_loggers(logger) -> tuple[str, ...]:
    """("csv", ...): csv always first; tensorboard only when torch.utils.tensorboard imports."""
    names = [logger] if isinstance(logger, str) else list(logger)
    names = [n.strip() for name in names for n in name.split(",") if n.strip()]
    if bad := [n for n in names if n not in LOGGERS]:
        raise UserError(f"--logger {','.join(names)}: unknown {', '.join(bad)} (expected a comma-separated list of {', '.join(LOGGERS)})")
    loggers = tuple(dict.fromkeys(["csv", *names]))
    if "tensorboard" in loggers:
        tensorboard_writer()
    return loggers


def tensorboard_writer():
    """torch.utils.tensorboard.SummaryWriter, or the one-line error saying what to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError("--logger tensorboard needs the tensorboard package: pip install 'geo-pessimism[tensorboard]'") from None
    return SummaryWriter


class _TensorBoard:
    """One event folder per seed, DIR/tensorboard/seed_<s>/, tags `<phase>/<metric>`: TensorBoard overlays the
    seeds of a run. A resume purges events after the checkpoint it starts from, as metrics.csv drops its rows."""

    def __init__(self, folder: Path, seeds: list[int], purge_step: int | None):
        writer = tensorboard_writer()
        self.seeds = seeds
        self.writers = [writer(log_dir=str(folder / f"seed_{s}"), purge_step=purge_step, flush_secs=10) for s in seeds]

    def log(self, step: int, phase: str, values: dict) -> None:
        for name, per_seed in values.items():
            for w, value in zip(self.writers, np.asarray(per_seed, dtype=np.float64).reshape(-1)):
                w.add_scalar(f"{phase}/{name}", float(value), step)
        if phase == "eval":
            for w in self.writers:
                w.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


def _check_run_name(name: str | None, out: str | None) -> None:
    if name is None:
        return
    if out:
        raise UserError("--run-name names the default run directory; with --out give the whole path instead")
    if not name.strip() or name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise UserError(f"--run-name {name!r}: expected a plain folder name, e.g. beta5")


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


def resolve_hyperparameters(cfg: TrainConfig, algo: str, action_kind: str, dataset_name: str) -> Resolved:
    """The flags → hyperparameters step, for geo-train and for reproduce's run hashes alike: the algorithm's
    Config ← configs/<task>.toml ← --config ← --set ← the flags (batch size, λ_base, steps, eval_every)."""
    flags = {"batch_size": cfg.batch_size, "lambda_base": cfg.lambda_base, "steps": cfg.steps, "eval_every": cfg.eval_every}
    config_cls = algorithm_class(action_kind, algo).Config
    return resolve(algo, config_cls, dataset_name, cfg.config, flags, tuple(cfg.overrides))


def prepare(cfg: TrainConfig, stored: dict | None = None) -> Setup:
    table = None
    dataset = cfg.dataset
    if cfg.penalties:
        meta = read_meta(cfg.penalties)  # schema version first: an unknown one stops here
        dataset = meta["dataset"] if dataset is None or dataset == "" else dataset
    if dataset is None or dataset == "":
        raise UserError("no dataset: give --dataset NAME|PATH, or --penalties TABLE (its metadata names the dataset)")
    algo = cfg.algo or ("geo-iql" if cfg.penalties else "iql")
    if algo not in NAMES:
        raise UserError(f"--algo {algo!r}: expected one of {', '.join(NAMES)}")
    if algo == "geo-iql" and not cfg.penalties:
        raise UserError("--algo geo-iql needs a penalty table: --penalties TABLE (build one with geo-build)")
    transitions = dataset if isinstance(dataset, Transitions) else load_dataset(dataset)
    if cfg.penalties:
        table = read_table(cfg.penalties, fingerprint=transitions.fingerprint, dataset_where=transitions.where,
                           n=len(transitions), meta=meta)  # the footer read once per run
    cls = algorithm_class(transitions.action_kind, algo)
    if stored is None:
        r = resolve_hyperparameters(cfg, algo, transitions.action_kind, transitions.name)
        algo_cfg, settings, files, sources = r.algo_cfg, r.settings, r.files, r.sources
    else:  # a resumed run keeps the hyperparameters it started with, whatever the files say now
        algo_cfg, settings, files = from_dict(cls.Config, stored["hyperparameters"]), stored["settings"], stored["config_files"]
        sources = stored.get("config_sources") or {k: "config.json" for k in (*settings, *stored["hyperparameters"])}
    if settings["batch_size"] < 1:
        raise UserError(f"batch_size must be >= 1, got {settings['batch_size']}")
    penalty = None
    if algo == "geo-iql":
        if settings["lambda_base"] is not None and not (np.isfinite(settings["lambda_base"]) and settings["lambda_base"] >= 0):
            raise UserError(f"--lambda-base must be a finite number >= 0, got {settings['lambda_base']}")  # NaN passes `< 0`
        try:
            penalty = rescaled_penalty(table.penalty, table.lambda_base, settings["lambda_base"])
        except ValueError as exc:
            raise UserError(f"{cfg.penalties}: {exc}") from None
    resolved = dataclasses.replace(
        cfg, dataset=dataset, algo=algo, seeds=tuple(int(s) for s in cfg.seeds),
        # A run resumed from before these were settings keeps its own (stored in its TrainConfig).
        steps=int(cfg.steps if cfg.steps is not None else settings["steps"]),
        eval_every=int(cfg.eval_every if cfg.eval_every is not None else settings["eval_every"]),
    )
    for name in ("steps", "eval_every", "eval_episodes", "checkpoint_every", "log_every"):
        if getattr(resolved, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(resolved, name)}")
    if not resolved.seeds or len(set(resolved.seeds)) != len(resolved.seeds):
        raise UserError(f"--seeds must be distinct integers, got {','.join(map(str, resolved.seeds))}")
    resolved = dataclasses.replace(resolved, logger=check_loggers(resolved.logger),
                                   overrides=tuple(resolved.overrides))  # fmt: skip
    if stored is None:
        _check_run_name(resolved.run_name, resolved.out)
    device = resolve_device(cfg.device)
    check_precision(resolved.precision, device)
    return Setup(
        cfg=resolved,
        transitions=transitions,
        table=table,
        algo_cfg=algo_cfg,
        settings=settings,
        config_files=files,
        device=device,
        reward_scale=reward_scale(transitions, settings),
        penalty=penalty,
        sources=sources,
    )


def _value(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    return repr(value) if isinstance(value, str) else str(value)


def describe_config(config: TrainConfig) -> str:
    """`--print-config`: the run's resolved settings and hyperparameters, each with the file or flag it came
    from (a resumed run: its config.json's), without training or writing anything."""
    config, stored = _with_stored(config)
    setup = prepare(config, stored)
    cfg, t = setup.cfg, setup.transitions
    settings = {**setup.settings, "steps": cfg.steps, "eval_every": cfg.eval_every}
    hyper = dataclasses.asdict(setup.algo_cfg)
    width = max(len(k) for k in (*settings, *hyper))
    vwidth = max(len(_value(v)) for v in (*settings.values(), *hyper.values()))

    def rows(values: dict) -> list[str]:
        return [f"  {k:<{width}} = {_value(v):<{vwidth}}  # {setup.sources.get(k, DEFAULT_SOURCE)}" for k, v in values.items()]

    head = f"{cfg.algo} on {t.name}" + (f" (resumed: {config.resume})" if config.resume else "")
    files = [f"  {f}" for f in setup.config_files] or ["  (none: the algorithm's defaults)"]
    return "\n".join([head, "config files:", *files, *(["overrides:", *(f"  --set {o}" for o in cfg.overrides)] if cfg.overrides else []),
                      "settings:", *rows(settings), f"hyperparameters ({type(setup.algo_cfg).__module__}):", *rows(hyper)])


def _manifold_scorer(table_path: str | None, meta: dict | None = None):
    """penalty_builder's ManifoldScorer for the OOD signal, when the builder and the saved index exist."""
    if table_path is None:
        return None
    try:
        scoring = importlib.import_module("penalty_builder.scoring")
    except ImportError:
        return None
    with torch_threads(None):  # FAISS sets OpenMP's thread count, which torch shares: keep the trainer's own
        try:
            return scoring.ManifoldScorer.from_table(table_path, meta)
        except (UserError, FileNotFoundError, OSError) as exc:
            warnings.warn(f"no OOD signal: {exc}", stacklevel=2)
            return None


def make_evaluator(setup: Setup, obs_mean: np.ndarray, obs_std: np.ndarray) -> Evaluator | None:
    """The run's evaluator. A MuJoCo policy is scored in the env whose physics its data came from:
    `--env` when given; else the env the dataset file records (metadata/env_id: the local `*-gen`
    regenerations, collected on v5); else the dataset's own env id (for D4RL's `*-v2` files the v4 env
    of their collection model, geo_data.scores.D4RL_ENV; a Minari dataset's eval env spec, else its env spec,
    geo_data/minari_store.py); else by name. The id used is the summary's reference["env"]. The normalised
    score uses the dataset's own reference returns when it has them (Minari's ref_min_score / ref_max_score,
    in its metadata), else D4RL's for the task family."""
    cfg, t = setup.cfg, setup.transitions
    if cfg.env == "none":
        return None
    if t.action_kind == DISCRETE:
        if t.domain == "sepsis" and (cfg.env is None or cfg.env.startswith("Sepsis/")):
            from trainer.sepsis_eval import SepsisEvaluator

            return SepsisEvaluator(t, obs_mean, obs_std, list(cfg.seeds), setup.device)
        raise UserError(f"{t.where}: no evaluator for this discrete dataset; pass --env none")
    recorded = t.metadata.get("env_id")
    recorded = recorded if isinstance(recorded, str) and recorded else None
    env_id = cfg.env or recorded or t.env_id or evaluation_env(t.name)
    if env_id is None:
        raise UserError(f"{t.where}: no evaluation env known for this dataset; pass --env ENV_ID or --env none")
    from trainer.evaluation import MujocoEvaluator

    try:
        with warnings.catch_warnings():
            # The v4 envs for D4RL's files are chosen on purpose (docs/datasets.md, "Evaluation envs").
            warnings.filterwarnings("ignore", message=r".*is out of date", category=DeprecationWarning)
            return MujocoEvaluator(
                env_id, obs_mean, obs_std, list(cfg.seeds), cfg.eval_episodes, setup.device,
                scorer=_manifold_scorer(cfg.penalties, setup.table.meta if setup.table else None), max_episode_steps=cfg.eval_max_steps,
                reference_scores=dataset_reference_scores(t.metadata),
            )  # fmt: skip
    except Exception as exc:  # gymnasium's errors for unknown ids / missing extras have no common base
        if isinstance(exc, UserError):
            raise
        where = f"--env {env_id}" if cfg.env else f"evaluation env {env_id} (of {t.where}; --env overrides)"
        raise UserError(f"{where}: cannot make it ({type(exc).__name__}: {exc})") from None


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run_config(setup: Setup, obs_mean: np.ndarray, obs_std: np.ndarray) -> dict:
    t, table = setup.transitions, setup.table
    in_memory = isinstance(setup.cfg.dataset, Transitions)
    # asdict would deep-copy an in-memory dataset; its name, where and fingerprint are under "dataset".
    train_options = dataclasses.asdict(dataclasses.replace(setup.cfg, dataset=None if in_memory else setup.cfg.dataset))
    return {
        "train": train_options,
        "hyperparameters": dataclasses.asdict(setup.algo_cfg),
        "settings": setup.settings,
        "config_files": setup.config_files,
        "overrides": list(setup.cfg.overrides),  # --set, in order, layered over config_files
        "config_sources": setup.sources,  # each setting and hyperparameter → the file or flag it came from
        "reward_scale": setup.reward_scale,
        "dataset": {
            "name": t.name, "where": t.where, "fingerprint": t.fingerprint, "transitions": len(t),
            "obs_dim": t.obs_dim, "action_kind": t.action_kind,
            "action_dim": t.algorithm_action_dim, "env_id": t.env_id,
            "in_memory": in_memory,
        },  # fmt: skip
        # What a policy needs besides its weights (trainer/policy.py): x = (s − mean) / std, std already σ + 1e-3.
        "state_normalisation": {
            "mean": np.asarray(obs_mean, dtype=np.float32).tolist(), "std": np.asarray(obs_std, dtype=np.float32).tolist(),
            "std_eps": STATE_STD_EPS, "fitted_on": "all rows" if t.training_rows() is None else "split 0",
        },  # fmt: skip
        "table": None if table is None else {
            "path": str(table.path), "sha256": _file_sha256(table.path), "dataset_fingerprint": table.meta["dataset_fingerprint"],
            "lambda_base_table": table.lambda_base,
            "lambda_base_used": setup.settings["lambda_base"] if setup.settings["lambda_base"] is not None else table.lambda_base,
            "penalty_used": setup.penalty is not None, "params": table.meta["params"], "stats": table.meta["stats"],
        },  # fmt: skip
        "versions": versions(("torch", "numpy", "geo-pessimism", "gymnasium", "mujoco", "faiss-cpu", "pyarrow")),
        "device": str(setup.device) + (f" ({torch.cuda.get_device_name(setup.device)})" if setup.device.type == "cuda" else ""),
        "torch_threads": torch.get_num_threads(),
        "command": sys.argv,
    }


class RunInterrupted(KeyboardInterrupt):
    """SIGINT stopped train() after writing a checkpoint: a KeyboardInterrupt for Python callers
    (a notebook's interrupt), exit status 128 + signum from geo-train (trainer/cli.py)."""

    def __init__(self, message: str, run_dir: Path, step: int, signum: int = signal.SIGINT):
        super().__init__(message)
        self.run_dir, self.step, self.signum = run_dir, step, signum


class _Signals:
    """SIGINT/SIGTERM set a flag; the loop checkpoints at the end of the current step and exits."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.received is not None:  # a second Ctrl-C: stop now, without the checkpoint
            raise KeyboardInterrupt
        self.received = signum

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def train(config: TrainConfig) -> Path:
    """Train (or resume) one run of every seed at once; return its run directory.

    The run directory is locked (trainer.run.RunLock) while this call writes it: a second process
    gets a UserError, not a shared metrics.csv."""
    config, stored = _with_stored(config)
    # One thread unless asked: torch's default (every core) collapses when another process holds a core,
    # and parallel runs (python -m reproduce --jobs) are how a CPU's cores are used.
    cpu = resolve_device(config.device).type == "cpu"
    with torch_threads(config.threads or (1 if cpu else None)) as threads, contextlib.ExitStack() as held:
        if (warning := oversubscription(threads)) and cpu:
            print(f"warning: {warning}", file=sys.stderr)
        return _train(config, stored, held)  # `held`: the run directory's lock, released however the run ends


def _with_stored(config: TrainConfig) -> tuple[TrainConfig, dict | None]:
    """A resume's TrainConfig is the run's own (config.json), but for device, progress, threads and dataset."""
    if not config.resume:
        return config, None
    stored = RunDir(config.resume).read_config()
    saved = from_dict(TrainConfig, stored["train"])
    return dataclasses.replace(saved, resume=config.resume, device=config.device, progress=config.progress,
                               threads=config.threads or saved.threads,
                               dataset=_resumed_dataset(config, stored, saved.dataset)), stored


def _resumed_dataset(config: TrainConfig, stored: dict, saved: str | None):
    """The dataset a resume trains on: the run's own, or, for a run trained on a Transitions in memory,
    the same Transitions given again (checked by fingerprint)."""
    recorded = stored.get("dataset") or {}
    if not isinstance(config.dataset, Transitions):
        if recorded.get("in_memory"):
            raise UserError(f"{config.resume} trained on a dataset in memory ({recorded.get('where')}); resume it from "
                            "Python with TrainConfig(resume=DIR, dataset=<the same Transitions>)")
        return saved
    if config.dataset.fingerprint != recorded.get("fingerprint"):
        raise UserError(f"{config.resume} trained on {recorded.get('where')} (fingerprint {recorded.get('fingerprint')}); "
                        f"the dataset given, {config.dataset.where}, has fingerprint {config.dataset.fingerprint}")
    return config.dataset


def _train(config: TrainConfig, stored: dict | None, held: contextlib.ExitStack) -> Path:
    setup = prepare(config, stored)
    cfg = setup.cfg
    t = setup.transitions
    # Locked before anything is written, until train() returns. default_run_dir makes a fresh folder; a new
    # run's folder is removed again if the run fails before writing to it.
    made = not config.resume and (not cfg.out or not Path(cfg.out).exists())
    run = RunDir(config.resume or cfg.out or new_run_dir(t.name, cfg.algo, cfg.run_name))
    held.enter_context(run.lock(remove_if_unused=made))
    replay = DeviceReplay(t, setup.device, penalty=setup.penalty, reward_scale=setup.reward_scale)
    seeds = list(cfg.seeds)
    cls = algorithm_class(t.action_kind, cfg.algo)
    algo = cls(setup.algo_cfg, t.obs_dim, t.algorithm_action_dim, seeds, setup.device, cfg.steps)
    set_precision([m for m in vars(algo).values() if isinstance(m, torch.nn.Module)], cfg.precision)
    generators = sample_generators(seeds, setup.device)
    evaluator = make_evaluator(setup, replay.obs_mean, replay.obs_std)
    batch_size = int(setup.settings["batch_size"])

    step, train_time, wall_time = 0, 0.0, 0.0
    if config.resume:
        state = run.load_latest(setup.device)
        if state["device_type"] != setup.device.type:  # CPU and CUDA random streams differ: not the same run
            raise UserError(f"{run.path} ran on {state['device_type']}; resume it there (--device {state['device_type']})")
        algo.load_state_dict(state["algo"])
        for g, s in zip(generators, state["sample_generators"]):
            g.set_state(s.cpu())
        step, train_time, wall_time = state["step"], state["train_time_s"], state["wall_time_s"]
        run.truncate_metrics(step)
    else:
        run.create(run_config(setup, replay.obs_mean, replay.obs_std))
    tensorboard = _TensorBoard(run.path / "tensorboard", seeds, step + 1 if config.resume else None) if "tensorboard" in cfg.logger else None
    if tensorboard is not None:
        held.callback(tensorboard.close)

    def log_metrics(at: int, phase: str, values: dict) -> None:
        run.append_metrics(at, seeds, phase, values)  # metrics.csv: always
        if tensorboard is not None:
            tensorboard.log(at, phase, values)

    in_memory = isinstance(cfg.dataset, Transitions)

    def summary(finished: bool, stopped: str | None = None) -> None:
        base = {
            "algo": cfg.algo, "dataset": t.name if in_memory else cfg.dataset, "steps": cfg.steps, "steps_done": step, "finished": finished,
            "wall_time_s": wall_time + (time.perf_counter() - session_start),
            "steps_per_s": step / train_time if train_time > 0 else None, "device": str(setup.device),
            **({"stopped": stopped} if stopped else {}),
        }  # fmt: skip
        if evaluator is None:
            run.write_summary(base, seeds, (), None)
        else:
            run.write_summary(base, seeds, evaluator.maximise, evaluator.reference())

    def checkpoint() -> None:
        run.save_checkpoint(
            {
                "algo": algo.state_dict(),
                "sample_generators": [g.get_state() for g in generators],
                "device_type": setup.device.type,
                "train_time_s": train_time,
                "wall_time_s": wall_time + (time.perf_counter() - session_start),
            },
            step,
        )

    session_start = time.perf_counter()
    bar = tqdm(total=cfg.steps, initial=step, unit="step", dynamic_ncols=True, mininterval=0.5, disable=not cfg.progress, desc=f"{cfg.algo} S={len(seeds)}")
    window_start, window_steps = time.perf_counter(), 0
    try:
        with _Signals() as signals:
            while step < cfg.steps and signals.received is None:
                tick = time.perf_counter()
                losses = algo.update(replay.sample(batch_size, generators))
                step += 1
                window_steps += 1
                if step % cfg.log_every == 0:
                    values = {k: v.detach().float().cpu().numpy() for k, v in losses.items()}  # syncs the device
                    train_time += time.perf_counter() - tick
                    rate = window_steps / (time.perf_counter() - window_start)
                    values["steps_per_s"] = np.full(len(seeds), rate)
                    log_metrics(step, "train", values)
                    # Checked only here, where the losses are on the CPU anyway. No checkpoint: it would save the NaN
                    # state; latest.pt stays the last periodic one.
                    if bad := next((k for k in losses if not np.isfinite(values[k]).all()), None):
                        stopped = f"non-finite loss {bad} at step {step}"
                        summary(finished=False, stopped=stopped)
                        which = ",".join(str(s) for s, v in zip(seeds, values[bad]) if not np.isfinite(v))
                        raise UserError(f"{stopped} (seeds {which}); the run stopped unfinished: {run.path}")
                    bar.set_postfix(**{k: f"{float(np.mean(v)):.3g}" for k, v in values.items() if k in ("q_loss", "actor_loss")})
                    window_start, window_steps = time.perf_counter(), 0
                else:
                    train_time += time.perf_counter() - tick
                bar.update(1)
                if evaluator is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                    results = evaluator.evaluate(algo, step)
                    log_metrics(step, "eval", results)
                    if "score" in results:
                        bar.set_postfix(score=f"{float(np.mean(results['score'])):.1f}")
                    window_start, window_steps = time.perf_counter(), 0
                if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                    checkpoint()
                    summary(finished=step == cfg.steps)
            if signals.received is not None and step < cfg.steps:
                checkpoint()
                summary(finished=False)
                name = signal.Signals(signals.received).name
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


class _CallableModule(types.ModuleType):
    """`from trainer import train` is this module (a package's attribute named like a submodule is the
    submodule once it is imported), so calling the module calls train(): the package re-exports the function
    without shadowing `import trainer.train as m`, mock.patch("trainer.train.X") or pickled TrainConfigs."""

    def __call__(self, config: TrainConfig) -> Path:
        return train(config)


sys.modules[__name__].__class__ = _CallableModule

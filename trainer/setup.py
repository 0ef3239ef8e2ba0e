"""Setup: a TrainConfig (geo-train's options) → a checked Setup: the dataset and table, the layered
hyperparameters, the device; and which evaluator a run gets. Nothing is trained or written here.

    from trainer.setup import TrainConfig, prepare
    setup = prepare(TrainConfig(dataset="hopper-medium-replay-v2", algo="iql"))
"""
from __future__ import annotations

import dataclasses
import importlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from geo_common import cpu
from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_common.threads import torch_threads
from geo_data.registry import known, load_dataset
from geo_data.scores import dataset_reference_scores, evaluation_env
from geo_data.table import PenaltyTable, read_meta, read_table
from geo_data.transitions import DISCRETE, Transitions
from trainer.algos import NAMES, algorithm_class
from trainer.algos.geo_iql import shuffled_penalty
from trainer.config import DEFAULT_SOURCE, Resolved, from_dict, resolve
from trainer.device import check_resume_kind, label, resolve_device, resume_device
from trainer.loggers import check_loggers
from trainer.nets import effective_precision
from trainer.options import DEFAULTS, PRECISIONS, RESUME_OPTIONS, SETTING_FLAGS, TrainConfig
from trainer.run import RunDir, history
from trainer.settings import CONFIG_JSON, Settings, check_hyperparameters, check_run_options, check_settings

if TYPE_CHECKING:  # gymnasium loads only when a run evaluates
    from trainer.evaluation import Evaluator


def resolve_precision(requested: str, device: torch.device) -> str:
    """What the run computes in (trainer.nets.effective_precision), its warning given here."""
    try:
        precision, warning = effective_precision(requested, device.type)
    except ValueError as exc:
        raise UserError(f"--{exc}") from None
    if warning:
        warnings.warn(warning, stacklevel=3)
    return precision


def reward_scale(transitions: Transitions, settings: Settings) -> float:
    """CORL's normalize_reward: c = max_episode_steps / (max episode return − min episode return)."""
    if not settings.normalize_reward:
        return 1.0
    returns = transitions.episode_returns()
    spread = float(returns.max() - returns.min())
    if spread <= 0:
        raise UserError(f"{transitions.where}: normalize_reward needs episodes of different returns")
    return float(settings.max_episode_steps) / spread


@dataclass
class Setup:
    """Everything a run needs, resolved and checked before anything is written."""

    cfg: TrainConfig
    transitions: Transitions
    table: PenaltyTable | None
    algo_cfg: Any
    settings: Settings  # steps and eval_every as cfg's (this, typed, is what a run reads)
    config_files: list[str]
    device: torch.device
    reward_scale: float
    penalty: np.ndarray | None  # the table's P at settings.lambda_base (geo-iql; None for the others)
    precision: str  # what the networks compute in: --precision resolved on this machine (auto, bf16 without units)
    sources: dict = dataclasses.field(default_factory=dict)  # setting/hyperparameter → the file or flag it came from

    @property
    def algo(self) -> str:
        """--algo resolved (prepare sets cfg.algo: geo-iql with a table, else iql)."""
        assert self.cfg.algo is not None
        return self.cfg.algo


def _check_run_name(name: str | None, out: str | None) -> None:
    if name is None:
        return
    if out:
        raise UserError("--run-name names the default run directory; with --out give the whole path instead")
    if not name.strip() or name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise UserError(f"--run-name {name!r}: expected a plain folder name, e.g. beta5")


def resolve_hyperparameters(cfg: TrainConfig, algo: str, action_kind: str, dataset_name: str) -> Resolved:
    """The flags → hyperparameters step, for geo-train and for reproduce's run hashes alike: the algorithm's
    Config ← trainer/configs/<task>.toml ← --config ← --set ← the flags: the options named like a setting (SETTING_FLAGS)."""
    flags = {name: getattr(cfg, name) for name in SETTING_FLAGS}
    config_cls = algorithm_class(action_kind, algo).Config
    return resolve(algo, config_cls, dataset_name, cfg.config, flags, tuple(cfg.overrides))


def check_resume_precision(run: str, stored: dict, precision: str, device: torch.device) -> None:
    """A run computes in one precision from start to end, and one in bf16 finishes on the machine it began on: a bf16
    run's numbers are its kernels' (oneDNN's on one CPU kind, cuBLAS's on one GPU), which another machine need not
    share, while fp32 carries across them (issue 46). The machine: the CPU as geo_common.cpu names it, or the GPU.
    A run from before precisions were recorded (its request, e.g. auto, is all it kept) is not checked."""
    recorded = history(stored, "precision")[-1][1]
    if recorded not in PRECISIONS:
        return
    if precision != recorded:
        raise UserError(f"{run} computes in {recorded} (its config.json), but here its --precision computes {precision}: "
                        f"a run keeps one precision from start to end; resume it where it computes {recorded}, or "
                        f"start a new run")
    if recorded == "fp32":
        return
    if device.type == "cpu":
        there, here, same = history(stored, "cpu")[-1][1], cpu.describe(), cpu.same
    else:  # the GPU's name, from "cuda:0 (NVIDIA H100 80GB HBM3)"
        there, here = (name.partition(" (")[2].removesuffix(")") for name in (history(stored, "device")[-1][1], label(device)))
        same = str.__eq__
    if not same(str(there), here):
        raise UserError(f"{run} computes in {recorded} on {there} (its config.json); this is {here}: a bf16 run "
                        f"finishes on the machine it began on (its numbers are that machine's kernels'); resume it "
                        f"there, or start a new run")


def check_unchanged(run: str, where: str, recorded: dict | None, now: dict) -> None:
    """A resume trains on the inputs its config.json records (`recorded`: its "dataset" or "table"), or not at all:
    the first value of `now` that differs is one error naming both. A value a run never recorded is not checked."""
    for key, value in now.items():
        before = (recorded or {}).get(key)
        if before is not None and before != value:
            raise UserError(f"{where} has {key} {value} where {run} trained on {key} {before} (its config.json): not the "
                            "run's own file; a run resumes only on the inputs it started with: give its own (moved? "
                            "--resume DIR --penalties/--dataset PATH), or start a new run")


PENALTY_SETTINGS = ("lambda_base", "scale_penalty", "shuffle_penalty_seed")  # read by Geo-IQL alone
ACTION_BOUND = 1.0 + 1e-3  # every continuous policy here ends in tanh: actions in [−1, 1], as D4RL's and CORL's


def warn_out_of_reach(transitions: Transitions) -> None:
    """A warning where a continuous dataset's actions leave [−1, 1]: no tanh-bounded actor reaches them, so BC and
    IQL's advantage-weighted regression fit what they can and say nothing (the data's own box needs rescaling)."""
    if transitions.action_kind != "continuous" or not len(transitions):
        return
    low, high = float(transitions.actions.min()), float(transitions.actions.max())
    if low < -ACTION_BOUND or high > ACTION_BOUND:
        warnings.warn(f"{transitions.where}: actions range over [{low:.4g}, {high:.4g}], and every policy here is "
                      "tanh-bounded to [-1, 1]: actions beyond it are out of its reach; rescale them to [-1, 1] "
                      "(as the env's own box maps to it)", stacklevel=3)


def prepare(cfg: TrainConfig, stored: dict | None = None) -> Setup:
    # The device first: a device this machine lacks, or a precision it cannot compute in, stops before any data loads.
    device = resolve_device(cfg.device)
    if stored is not None:
        check_resume_kind(cfg.resume, stored, device)
    precision = resolve_precision(cfg.precision, device)
    table = None
    dataset = cfg.dataset
    if cfg.penalties:
        meta = read_meta(cfg.penalties)  # schema version first: an unknown one stops here
        if stored is not None:
            check_unchanged(cfg.resume, cfg.penalties, stored.get("table"), {
                "dataset_fingerprint": meta["dataset_fingerprint"], "params": meta["params"], "sha256": file_sha256(cfg.penalties)})
        dataset = meta["dataset"] if dataset is None else dataset
    if dataset is None:
        raise UserError("no dataset: give --dataset NAME|PATH, or --penalties TABLE (its metadata names the dataset)")
    algo = cfg.algo or ("geo-iql" if cfg.penalties else "iql")
    if algo not in NAMES:
        raise UserError(f"--algo {algo!r}: expected one of {', '.join(NAMES)}")
    if algo == "geo-iql" and not cfg.penalties:
        raise UserError("--algo geo-iql needs a penalty table: --penalties TABLE (build one with geo-build)")
    transitions = dataset if isinstance(dataset, Transitions) else load_dataset(dataset)
    if stored is not None:
        check_unchanged(cfg.resume, transitions.where, stored.get("dataset"),
                        {"fingerprint": transitions.fingerprint, "split_sha256": transitions.split_digest})
    warn_out_of_reach(transitions)
    if cfg.penalties:
        transitions.refuse_penalised_copy("--penalties")
        table = read_table(cfg.penalties, fingerprint=transitions.fingerprint, dataset_where=transitions.where,
                           n=len(transitions), meta=meta)  # the footer read once per run
    cls = algorithm_class(transitions.action_kind, algo)
    if stored is None:
        r = resolve_hyperparameters(cfg, algo, transitions.action_kind, transitions.name)
        algo_cfg, settings, files, sources = r.algo_cfg, r.settings, r.files, r.sources
        # A penalty's setting asked of a run without one would be recorded and do nothing (task files' values are
        # every algorithm's defaults: only a flag or --set is refused).
        if algo != "geo-iql" and (asked := [sources[k] for k in PENALTY_SETTINGS if sources.get(k, "").startswith("--")]):
            raise UserError(f"{asked[0]}: sets Geo-IQL's penalty; a {algo} run trains on the raw rewards (drop it, or "
                            "--algo geo-iql)")
    else:  # a resumed run keeps the hyperparameters it started with, whatever the files say now; checked as a flag's
        where = f"{cfg.resume}/{CONFIG_JSON}"
        algo_cfg = from_dict(cls.Config, stored["hyperparameters"], f"{where} hyperparameters")
        # Its TrainConfig's steps and eval_every, as before they were settings too (a run from before keeps its own).
        own = {name: value for name in ("steps", "eval_every") if (value := getattr(cfg, name)) is not None}
        settings = Settings.from_record({**stored["settings"], **own}, f"{where} settings")
        check_settings(settings, {}, where)
        check_hyperparameters(algo_cfg, {}, where)
        files = stored["config_files"]
        sources = stored.get("config_sources") or {k: CONFIG_JSON for k in (*stored["settings"], *stored["hyperparameters"])}
    penalty = table.rescaled(settings.lambda_base).penalty if algo == "geo-iql" else None
    if penalty is not None and settings.shuffle_penalty_seed is not None:
        penalty = shuffled_penalty(penalty, settings.shuffle_penalty_seed)
    resolved = dataclasses.replace(cfg, dataset=dataset, algo=algo, steps=settings.steps, eval_every=settings.eval_every)
    check_run_options(resolved, (lambda name: f"{cfg.resume}/{CONFIG_JSON} train.{name}") if stored is not None
                      else (lambda name: f"--{name.replace('_', '-')}"))
    resolved = dataclasses.replace(resolved, seeds=tuple(int(s) for s in resolved.seeds), logger=check_loggers(resolved.logger),
                                   overrides=tuple(resolved.overrides))  # fmt: skip
    if stored is None:
        _check_run_name(resolved.run_name, resolved.out)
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
        precision=precision,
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
    config, stored = with_stored(config)
    setup = prepare(config, stored)
    cfg, t = setup.cfg, setup.transitions
    settings = setup.settings.to_dict()
    hyper = dataclasses.asdict(setup.algo_cfg)
    width = max(len(k) for k in (*settings, *hyper))
    vwidth = max(len(_value(v)) for v in (*settings.values(), *hyper.values()))

    def rows(values: dict) -> list[str]:
        return [f"  {k:<{width}} = {_value(v):<{vwidth}}  # {setup.sources.get(k, DEFAULT_SOURCE)}" for k, v in values.items()]

    head = f"{setup.algo} on {t.name}" + (f" (resumed: {config.resume})" if config.resume else "")
    inputs = [f"dataset: {t.where}"] + ([f"penalty table: {cfg.penalties}"] if cfg.penalties else [])  # a resume's, where found
    files = [f"  {f}" for f in setup.config_files] or ["  (none: the algorithm's defaults)"]
    return "\n".join([head, *inputs, "config files:", *files, *(["overrides:", *(f"  --set {o}" for o in cfg.overrides)] if cfg.overrides else []),
                      "settings:", *rows(settings), f"hyperparameters ({type(setup.algo_cfg).__module__}):", *rows(hyper)])


def _manifold_scorer(table_path: str | None, meta: dict | None = None, dataset: Transitions | None = None):
    """penalty_builder's ManifoldScorer for the OOD signal, when the builder exists and the saved index does (or, for
    an exact table, can be rebuilt from the dataset: a committed table travels without its index)."""
    if table_path is None:
        return None
    try:
        scoring = importlib.import_module("penalty_builder.scoring")
    except ImportError:
        return None
    with torch_threads(None):  # FAISS sets OpenMP's thread count, which torch shares: keep the trainer's own
        try:
            return scoring.ManifoldScorer.from_table(table_path, meta, dataset)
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

            return SepsisEvaluator(t, obs_mean, obs_std, list(cfg.seeds), setup.device, discount=getattr(setup.algo_cfg, "discount", None))
        raise UserError(f"{t.where}: no evaluator for this discrete dataset; pass --env none")
    recorded = t.metadata.get("env_id")
    recorded = recorded if isinstance(recorded, str) and recorded else None
    env_id = cfg.env or recorded or t.env_id or evaluation_env(t.name)
    if env_id is None:
        raise UserError(f"{t.where}: no evaluation env known for this dataset; pass --env ENV_ID or --env none")
    from trainer.evaluation import MujocoEvaluator

    where = f"--env {env_id}" if cfg.env else f"evaluation env {env_id} (of {t.where}; --env overrides)"
    try:
        with warnings.catch_warnings():
            # The v4 envs for D4RL's files are chosen on purpose (docs/datasets.md, "Evaluation envs").
            warnings.filterwarnings("ignore", message=r".*is out of date", category=DeprecationWarning)
            evaluator = MujocoEvaluator(
                env_id, obs_mean, obs_std, list(cfg.seeds), cfg.eval_episodes, setup.device,
                scorer=_manifold_scorer(cfg.penalties, setup.table.meta if setup.table else None, t), max_episode_steps=cfg.eval_max_steps,
                reference_scores=dataset_reference_scores(t.metadata),
            )  # fmt: skip
    except Exception as exc:  # gymnasium's errors for unknown ids / missing extras have no common base
        if isinstance(exc, UserError):
            raise
        raise UserError(f"{where}: cannot make it ({type(exc).__name__}: {exc})") from None
    # Before a step trains: an env of other spaces failed only at the first evaluation, thousands of steps in.
    obs_space, action_space = evaluator.envs.single_observation_space, evaluator.envs.single_action_space
    if getattr(obs_space, "shape", None) != (t.obs_dim,) or getattr(action_space, "shape", None) != (t.action_dim,) \
            or not hasattr(action_space, "low"):
        evaluator.close()
        shown = lambda space: list(space.shape) if hasattr(space, "low") else str(space)  # noqa: E731 (a Box's shape)
        raise UserError(f"{where}: its observations are {shown(obs_space)} and its actions {shown(action_space)}, the "
                        f"dataset's [{t.obs_dim}] and [{t.action_dim}]: not the env its data came from (pass that one, "
                        "or --env none)")
    return evaluator




def with_stored(config: TrainConfig) -> tuple[TrainConfig, dict | None]:
    """A resume's TrainConfig is the run's own (config.json), but for progress, threads, dataset and an explicit
    device (`auto`: the kind the run trained on, trainer.device.resume_device)."""
    if not config.resume:
        return config, None
    # geo-train refuses these flags itself (trainer/cli.py); a Python caller's would otherwise be dropped unsaid
    if given := [f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("resume", *RESUME_OPTIONS)
                 and (f.name in config.named() or getattr(config, f.name) != getattr(DEFAULTS, f.name))]:
        raise UserError(f"a resume continues {config.resume} with its own config.json, changing only {', '.join(RESUME_OPTIONS)} "
                        f"(the last two: where its own inputs are now); drop {', '.join(given)}")
    run = RunDir(config.resume)
    stored = run.read_config()
    saved = from_dict(TrainConfig, stored["train"])
    return dataclasses.replace(saved, resume=config.resume, device=resume_device(config.device, stored), progress=config.progress,
                               threads=config.threads or saved.threads, penalties=_resumed_table(config, stored, saved.penalties, run),
                               dataset=_resumed_dataset(config, stored, saved.dataset, run)), stored


def _resumed_table(config: TrainConfig, stored: dict, saved: str | None, run: RunDir) -> str | None:
    """The table a resume trains on: where the caller says it is now (a reproduce plan's own copy, a moved file), else
    where config.json recorded it (_where_now). A table named anew must be the run's by sha256 (prepare checks it), so
    a run that recorded none, or trained without a table, is refused one."""
    if config.penalties is not None and saved is None:
        raise UserError(f"--penalties {config.penalties}: {config.resume} trained without a penalty table; resume it without one")
    if saved is None:
        return None
    return _moved_input(config, config.penalties, "penalties", "penalty table",
                        (stored.get("table") or {}).get("sha256"), "sha256", _where_now(saved, run.table_where(stored)))


def _where_now(typed: str | None, recorded: str | None) -> str | None:
    """The file config.json recorded (absolute, or portable) where it is on this machine, else the path as the run
    was started with it: a resume runs from any directory, and never takes another checkout's file of the typed
    name. The content is checked either way (prepare: the table's sha256, the dataset's fingerprint)."""
    if typed is None or not recorded or not Path(recorded).exists():  # "" (an older record's) is no place: not "."
        return typed
    return recorded


def _resumed_dataset(config: TrainConfig, stored: dict, saved: str | None, run: RunDir):
    """The dataset a resume trains on: the run's own (a registered name as it is, a path as _where_now finds it), or,
    for a run trained on a Transitions in memory, the same Transitions given again (its fingerprint checked by
    prepare, as a file's is)."""
    recorded = stored.get("dataset") or {}
    if isinstance(config.dataset, Transitions):
        return config.dataset
    if recorded.get("in_memory"):
        raise UserError(f"{config.resume} trained on a dataset in memory ({recorded.get('where')}); resume it from "
                        "Python with TrainConfig(resume=DIR, dataset=<the same Transitions>)")
    if config.dataset is None and (saved is None or saved in known()):
        return saved
    return _moved_input(config, config.dataset, "dataset", "dataset file", recorded.get("fingerprint"), "fingerprint",
                        None if saved is None else _where_now(saved, run.dataset_where(stored)))


def _moved_input(config: TrainConfig, given: str | None, flag: str, what: str, check: str | None, by: str,
                 where: str | None) -> str | None:
    """A resume's input file: `given` (--penalties / --dataset: where it is now, the same by `by`, which config.json
    must have recorded to check it: prepare does), else `where` (config.json's place, _where_now), which must exist."""
    if given is not None:
        if not check:
            raise UserError(f"--{flag} {given}: {config.resume}'s config.json records no {by} of its {what} to check "
                            f"this one against; resume it where its {what} was recorded")
        return given
    if where is not None and not Path(where).exists():
        raise UserError(f"{where}: no such {what} ({config.resume} trained on it); if it moved, say where it is now: "
                        f"geo-train --resume {config.resume} --{flag} PATH")
    return where

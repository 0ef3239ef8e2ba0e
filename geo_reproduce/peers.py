"""Geo-IQL's penalty in another library's IQL (issue 47, part 3): d3rlpy's IQL on a penalised copy's r − P beside
d3rlpy's IQL on the raw rewards, the same seeds, settings and evaluation, compared as the report compares runs.

    .venv-peers/bin/python -m geo_reproduce.peers --out docs/results/d3rlpy-hopper-<date> --jobs 2

Run it in the peers environment (d3rlpy pins gymnasium 1.0.0: docs/other-libraries.md, "Environment"). Both rows
take geo-train's own settings for the task: λ_base, the reward scale c, batch size and IQL's hyperparameters
(`trainer.setup.prepare`, the task file), c applied by d3rlpy's reward scaler from the raw returns' range, so the
critics see c·r and c·(r − P) as geo-train's IQL and Geo-IQL do. What d3rlpy cannot take is said in the report:
its actor is Gaussian (the hopper task file's is deterministic), and it learns from the rows with a successor (a
time-limit row's is not the next row's state). Each run is scored by geo-train's own evaluator (the dataset's env,
env seeds 1000·seed + e, D4RL-normalised) every --eval-every steps and checkpointed there; a finished run's curve is
kept in OUT/runs/<row>-seed<S>.csv (and what it ran under beside it, .json) and skipped on a rerun, so an interrupted
command continues: an unfinished run from its checkpoint (OUT/runs/<row>-seed<S>.ckpt, removed when it finishes), as
if never stopped where it continues on the same machine and versions, from the same state on another (each segment's
CPU recorded: its numbers are then that machine's kernels').

Each d3rlpy row also stands beside this project's own run of its algorithm in --ours (the committed cpu report's
runs, same data and budget): "this project's IQL ≈ IQL (d3rlpy)" by the report's ≈ rule (issue 43: the baseline
checked against an independent implementation). OUT/results.json holds the rows and claims the README reads.
"""
from __future__ import annotations

import csv
import json
import multiprocessing
import os
import signal
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from geo_common import cpu
from geo_common.atomic import atomic_path, write_text_atomic
from geo_common.digest import file_sha256
from geo_common.errors import UserError, cli_errors, console_script
from geo_common.jsonfile import read_json
from geo_common.lock import output_lock
from geo_common.seeds import parse_seeds
from geo_data.export import penalised_copy, read_provenance
from geo_reproduce.plan import ALPHA, K, TABLES, checkout_results
from geo_reproduce.report.pairs import scores_unfit
from geo_reproduce.stats import (EQUIVALENCE_MARGIN, Estimate, difference, equivalence_verdict, interval_estimates,
                                 probability_of_improvement, sample_std, verdict)

DATASET = "hopper-medium-replay-d4rlsize-gen"
OURS = "cpu-2026-12-22"  # under the committed results: this project's runs at the cpu budget, IQL and Geo-IQL, 5 seeds × 200k
# row → (the copy's rewards it trains on, this project's algorithm it stands beside)
ROWS = {"IQL (d3rlpy)": ("infos/raw_rewards", "iql"), "Geo-IQL (d3rlpy: IQL on r − P)": ("rewards", "geo-iql")}
OUR_NAMES = {"iql": "IQL (this project)", "geo-iql": "Geo-IQL (this project)"}
CLAIM = "Geo-IQL (d3rlpy: IQL on r − P) beats IQL (d3rlpy)"


def d3rlpy_inputs(copy, rewards="rewards", max_episode_steps=1000, normalize_reward=True):
    """A penalised copy (geo-data export, D4RL's layout) as d3rlpy's dataset, and the reward scaler that gives
    geo-train's r' = c·(r − P): c = max_episode_steps / (max − min episode return) of the *raw* rewards, the range
    the copy's metadata holds (a scaler fitted on the copy itself would take the penalised returns' range).
    rewards="infos/raw_rewards": the raw rewards, for IQL's c·r; normalize_reward=False: c = 1, no scaler."""
    import d3rlpy
    import h5py

    with h5py.File(copy, "r") as f:
        dataset = d3rlpy.dataset.MDPDataset(
            observations=f["observations"][:], actions=f["actions"][:], rewards=f[rewards][:],
            terminals=f["terminals"][:].astype(np.float32), timeouts=f["timeouts"][:].astype(np.float32),
        )
        low, high = float(f["metadata/geo.raw_return_min"][()]), float(f["metadata/geo.raw_return_max"][()])
    scaler = d3rlpy.preprocessing.ReturnBasedRewardScaler(return_max=high, return_min=low, multiplier=float(max_episode_steps))
    return dataset, scaler if normalize_reward else None


def d3rlpy_iql(setup, steps: int, reward_scaler):
    """d3rlpy's IQL with geo-train's hyperparameters for the task (setup: trainer.setup.prepare's), its actor's
    learning rate on a cosine schedule over the run, as geo-train's; states standardised with σ + 1e-3, as geo-train."""
    import d3rlpy

    cfg = setup.algo_cfg
    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=list(cfg.hidden))
    return d3rlpy.algos.IQLConfig(
        batch_size=setup.settings.batch_size, gamma=cfg.discount, tau=cfg.tau, expectile=cfg.iql_tau, weight_temp=cfg.beta,
        max_weight=cfg.exp_adv_max, actor_learning_rate=cfg.actor_lr, critic_learning_rate=cfg.qf_lr,
        actor_optim_factory=d3rlpy.optimizers.AdamFactory(lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=steps)),
        actor_encoder_factory=encoder, critic_encoder_factory=encoder, value_encoder_factory=encoder,
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(eps=1e-3), reward_scaler=reward_scaler,
    ).create(device="cpu:0")  # fmt: skip


class _Actor:
    """d3rlpy's deterministic policy in geo-train's evaluator, which hands it observations [1, E, ds] (raw here:
    the evaluator is given μ = 0, σ = 1, as d3rlpy scales observations itself)."""

    def __init__(self, algo):
        self.algo = algo

    def act(self, obs):
        import torch

        flat = obs.reshape(-1, obs.shape[-1]).cpu().numpy()
        return torch.as_tensor(self.algo.predict(flat)).reshape(*obs.shape[:-1], -1)


def prepared(dataset, table: str, seed: int, episodes: int):
    """geo-train's setup for Geo-IQL on this table (the task file's λ_base and c), one seed, no run written."""
    from trainer import TrainConfig
    from trainer.setup import prepare

    return prepare(TrainConfig(penalties=table, dataset=dataset, seeds=(seed,), eval_episodes=episodes, progress=False))


def _rng_state() -> dict:
    """The global generators d3rlpy draws from (d3rlpy.seed sets all three; its replay buffer samples with numpy's), in
    types torch.load(weights_only=True) reads back."""
    import random

    import torch

    version, state, gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    return {"python": [version, list(state), gauss], "torch": torch.get_rng_state(),
            "numpy": {"key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)), "pos": np_state["state"]["pos"],
                      "has_gauss": np_state["has_gauss"], "gauss": np_state["gauss"]}}


def _set_rng_state(state: dict) -> None:
    import random

    import torch

    version, values, gauss = state["python"]
    random.setstate((version, tuple(values), gauss))
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state({"bit_generator": "MT19937", "state": {"key": np_state["key"].numpy().astype(np.uint32),
                                                               "pos": np_state["pos"]},
                         "has_gauss": np_state["has_gauss"], "gauss": np_state["gauss"]})


def _save_checkpoint(path: Path, run: str, algo, done: int, curve: list, segments: list) -> None:
    """Run `run` (its row and seed) at step `done`, all a continuation needs to go on as if never stopped: d3rlpy's own
    model file (networks, optimisers, the actor's learning-rate schedule), the generators, the curve so far and the
    segments run."""
    import io

    import d3rlpy
    import torch

    model = io.BytesIO()
    algo.impl.save_model(model)  # d3rlpy's Checkpointer: {module: state_dict}
    model.seek(0)
    state = {"run": run, "d3rlpy": d3rlpy.__version__, "config": _config(algo), "step": done,
             "model": torch.load(model, weights_only=True), "rng": _rng_state(), "curve": curve, "segments": segments}
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _load_checkpoint(path: Path, run: str, algo, data) -> dict:
    """Run `run`'s checkpoint (_save_checkpoint's) loaded into `algo`, built as d3rlpy's fit builds it (scalers, then
    its networks); the generators restored. A damaged one, another run's (the same shapes: IQL's and Geo-IQL's) or one
    another d3rlpy wrote is one error: nothing is mixed."""
    import io

    import d3rlpy
    import torch
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    def unfit(e: BaseException) -> UserError:
        return UserError(f"{path}: not a checkpoint of this run ({type(e).__name__}: {e}); remove it to train the run "
                         "from step 0")

    try:
        state = torch.load(path, weights_only=True)
        version, step = state["d3rlpy"], int(state["step"])
        if missing := {"run", "model", "rng", "curve", "segments"} - set(state):
            raise KeyError(", ".join(sorted(missing)))
    except Exception as e:  # a cut file or not ours: torch and the lookups raise several kinds
        raise unfit(e) from None
    if state["run"] != run:
        raise UserError(f"{path}: the checkpoint of run {state['run']}, not of {run} (moved or copied?); put it back or "
                        "remove it to train this run from step 0")
    if version != d3rlpy.__version__:
        raise UserError(f"{path}: trained by d3rlpy {version} up to step {step:,}; this is d3rlpy {d3rlpy.__version__}: "
                        f"install {version} to continue it, or remove it to start again")
    build_scalers_with_transition_picker(algo, data)
    if "config" in state and (changed := _changed(state["config"], _config(algo))):  # none before 2026-12-25's
        raise UserError(f"{path}: trained up to step {step:,} with other settings ({', '.join(changed)}: the task file "
                        "or this mapping changed since); restore them to continue it, or remove it to start again")
    algo.build_with_dataset(data)
    try:  # another task's or network's checkpoint: its tensors do not fit this run's networks
        buffer = io.BytesIO()
        torch.save(state["model"], buffer)
        buffer.seek(0)
        algo.impl.load_model(buffer)
        _set_rng_state(state["rng"])
    except Exception as e:
        raise unfit(e) from None
    algo.set_grad_step(step)
    return state


def _config(algo) -> dict:
    """d3rlpy's own record of an algorithm's settings (its hyperparameters, scalers, optimisers, networks)."""
    return json.loads(algo.config.serialize())


def _changed(recorded: dict, now: dict) -> list[str]:
    """The settings (IQLConfig's parameters) in which two fitted d3rlpy configs differ. The observation scaler's mean
    and std are not settings but the data's (checked by its fingerprint), and their last bits a CPU's."""
    def settings(config: dict) -> dict:
        found = dict(config)
        if isinstance(scaler := found.get("observation_scaler"), dict) and isinstance(scaler.get("params"), dict):
            found["observation_scaler"] = {**scaler, "params": {k: v for k, v in scaler["params"].items() if k not in ("mean", "std")}}
        return found

    old, new = settings(recorded), settings(now)
    return sorted(k for k in {*old, *new} if old.get(k) != new.get(k))


def train_one(dataset, table: str, copy: str, row: str, seed: int, steps: int, eval_every: int, episodes: int, out: str) -> str:
    """One run: d3rlpy's IQL on the copy's rewards of `row`, evaluated every eval_every steps and checkpointed there
    (OUT/runs/<row>-seed<S>.ckpt), so a stopped run continues where it was, as if never stopped; its curve (with the
    epoch's mean losses) written at the end, the checkpoint then removed."""
    import d3rlpy
    import torch

    from trainer.setup import make_evaluator

    torch.set_num_threads(1)  # one core a run, as geo-train's runs
    setup = prepared(dataset, table, seed, episodes)
    data, scaler = d3rlpy_inputs(copy, ROWS[row][0], setup.settings.max_episode_steps, setup.settings.normalize_reward)
    d3rlpy.seed(seed)
    algo = d3rlpy_iql(setup, steps, scaler)
    checkpoint, run = Path(out).with_suffix(".ckpt"), f"{row}, seed {seed}"
    state = _load_checkpoint(checkpoint, run, algo, data) if checkpoint.is_file() else {"step": 0, "curve": [], "segments": []}
    done, curve, segments = state["step"], state["curve"], state["segments"]
    if done > steps or done % eval_every:  # settings.json pins the folder's budget: a checkpoint copied in from another
        raise UserError(f"{checkpoint}: at step {done:,}, not an evaluation of a {steps:,}-step run evaluated every "
                        f"{eval_every:,} steps; remove it")
    dims = setup.transitions.obs_dim
    evaluator = make_evaluator(setup, np.zeros(dims, np.float32), np.ones(dims, np.float32))
    segment = {"machine": cpu.describe(), "torch": str(torch.__version__), "from": done, "to": done, "wall_s": 0.0}
    started = time.perf_counter()
    for epoch, losses in algo.fitter(data, n_steps=steps - done, n_steps_per_epoch=eval_every, show_progress=False,
                                     logger_adapter=d3rlpy.logging.NoopAdapterFactory()):  # fmt: skip
        step = done + epoch * eval_every
        curve.append({"step": step, "score": float(evaluator.evaluate(_Actor(algo), step)["score"][0]),
                      **{k: float(v) for k, v in sorted(losses.items()) if k.endswith("loss")}})
        segment.update(to=step, wall_s=round(time.perf_counter() - started, 1))
        _save_checkpoint(checkpoint, run, algo, step, curve, [*segments, segment])
        print(f"{Path(out).stem}: step {step:,}/{steps:,}, score {curve[-1]['score']:.1f} "
              f"({(step - done) / max(segment['wall_s'], 1e-9):.0f} steps/s with its evaluations)", flush=True)
    evaluator.close()
    segments = [*segments, segment] if segment["to"] > segment["from"] else segments
    wall = max(sum(s["wall_s"] for s in segments), 0.1)  # each rounded to 0.1 s
    machines = [name for _, name in cpu.stretches(s["machine"] for s in segments)]  # consecutive segments on one CPU: one
    ran = {"row": row, "seed": seed, "steps": steps, "wall_time_s": round(wall, 1), "steps_per_s": round(steps / wall, 2),
           "machine": " → ".join(machines), "segments": segments,
           "torch_threads": 1, "d3rlpy": d3rlpy.__version__, "torch": torch.__version__,
           "config": _config(algo)}
    write_text_atomic(Path(out).with_suffix(".json"), json.dumps(ran, indent=1) + "\n")
    columns = list(dict.fromkeys(k for point in curve for k in point))
    write_text_atomic(out, ",".join(["step", "seed", *columns[1:]]) + "\n" + "".join(
        ",".join([str(p["step"]), str(seed), *(repr(p[k]) if k in p else "" for k in columns[1:])]) + "\n" for p in curve))
    checkpoint.unlink(missing_ok=True)  # the curve is the finished run's record
    return out


def read_curve(path: Path) -> dict[int, float]:
    try:
        with path.open() as f:
            return {int(r["step"]): float(r["score"]) for r in csv.DictReader(f)}
    except (KeyError, TypeError, ValueError) as e:  # a cut or edited curve: no column, no number
        raise UserError(f"{path}: not a readable curve ({type(e).__name__}: {e}); remove it (and its .json) to train "
                        "that run again") from None


def our_finals(folder: Path, setup, table_sha: str, steps: int, seeds: list[int], episodes: int) -> dict[str, np.ndarray]:
    """{algo: final scores per seed} of this project's finished IQL and Geo-IQL runs in a published results folder (its
    runs/) that trained as the d3rlpy rows do: the same data (by fingerprint), steps, seeds, evaluation episodes and
    task settings, fp32, no --set override, P as built, Geo-IQL on the same table at the same λ_base; {} where it has
    none, and one error where an algorithm has two (say which folder)."""
    from geo_reproduce.report.runs import final_scores, load_run

    trained = {k: v for k, v in setup.settings.to_dict().items() if k in ("batch_size", "normalize_reward", "max_episode_steps")}
    found: dict[str, list] = {}
    for path in sorted(p.parent for p in (folder / "runs").rglob("summary.json")) if (folder / "runs").is_dir() else []:
        r = load_run(path)
        settings = r.config.get("settings") or {}
        if (r.algo in OUR_NAMES and r.finished and r.summary.get("steps") == steps and r.seeds == seeds
                and (r.config.get("dataset") or {}).get("fingerprint") == setup.transitions.fingerprint
                and (r.config.get("train") or {}).get("eval_episodes") == episodes and r.precision == "fp32"
                and not r.config.get("overrides") and r.shuffle_penalty_seed is None
                and all(settings.get(k) == v for k, v in trained.items())
                and (r.algo != "geo-iql" or ((r.config.get("table") or {}).get("sha256") == table_sha
                                             and r.lambda_base == setup.settings.lambda_base))):
            found.setdefault(r.algo, []).append(r)
    if twice := [f"{a}: {', '.join(str(r.path) for r in rs)}" for a, rs in found.items() if len(rs) > 1]:
        raise UserError(f"--ours {folder}: more than one run trained as these will be ({'; '.join(twice)}); "
                        "give a folder with one run per algorithm")
    return {a: x for a, (r,) in found.items() if (x := final_scores(r)) is not None}


def claims(finals: dict[str, np.ndarray], ours: dict[str, np.ndarray]) -> list[tuple[str, str, Estimate]]:
    """(claim, verdict, Δ IQM) of the comparison: Geo-IQL's penalty in d3rlpy (the CI of Δ above 0), and each d3rlpy
    row against this project's run of its algorithm (the report's ≈ rule: the CI inside ±EQUIVALENCE_MARGIN)."""
    def decided(claim: str, rule, x: np.ndarray, y: np.ndarray) -> tuple[str, str, Estimate]:
        delta = difference(x, y)  # as the report: below MIN_SEEDS (or a NaN score) no CI decides
        return claim, "not tested" if scores_unfit(x, y) else rule(delta), delta

    (iql_row, geo_row) = list(ROWS)
    found = [decided(CLAIM, verdict, finals[geo_row], finals[iql_row])]
    found += [decided(f"{OUR_NAMES[algo]} ≈ {row}: the 95% CI of Δ IQM inside ±{EQUIVALENCE_MARGIN:g} points",
                      equivalence_verdict, ours[algo], finals[row]) for row, (_, algo) in ROWS.items() if algo in ours]
    return found


def report(curves: dict[str, list[dict[int, float]]], meta: dict, ours: dict[str, np.ndarray] | None = None) -> tuple[str, dict]:
    """(REPORT.md, results.json): each row's final score (IQM, mean, std over seeds), this project's runs beside them,
    and each claim's Δ IQM with its CI and verdict."""
    ours = ours or {}
    finals = {row: np.array([c[max(c)] for c in runs]) for row, runs in curves.items()}
    shown = {**finals, **{OUR_NAMES[a]: x for a, x in ours.items()}}
    estimates = interval_estimates(shown)
    geo, iql = finals[list(ROWS)[1]], finals[list(ROWS)[0]]
    found = claims(finals, ours)
    lines = [f"# {CLAIM}?", "",
             f"{meta['dataset']}, d3rlpy {meta['d3rlpy']} IQL, {len(geo)} seed(s) × {meta['steps']:,} steps, "
             f"evaluated every {meta['eval_every']:,} steps × {meta['episodes']} episode(s) in {meta['env']} "
             f"(geo-train's evaluator; D4RL-normalised). Rewards: the penalised copy's r − P at λ_base {meta['lambda_base']:g} "
             f"(geo-train's for the task; table {meta['table']}) and its raw r, both ×c = {meta['c']:.6g} by d3rlpy's "
             "reward scaler (raw returns' range). Differences from geo-train's IQL: d3rlpy's actor is Gaussian "
             f"(geo-train's task file: deterministic = {meta['deterministic']}), one critic learning rate for Q and V, "
             "and a time-limit row without its successor is not learned from.", "",
             "| row | final IQM [95% CI] | mean [95% CI] | std | per seed |", "| --- | --- | --- | --- | --- |"]
    for row, x in shown.items():
        lines.append(f"| {row} | {estimates[row]['iqm']} | {estimates[row]['mean']} | {sample_std(x):.2f} | "
                     + ", ".join(f"{v:.1f}" for v in x) + " |")
    lines += ["", (f"This project's rows: its committed runs in {meta['ours']} (geo-train; the same data, seeds, steps "
                   f"and evaluation)." if ours else f"This project's rows: none in {meta['ours']} trained as these were."),
              "", "| claim | Δ IQM [95% CI] | verdict |", "| --- | --- | --- |"]
    lines += [f"| {claim} | {d.signed()} | **{v}** |" for claim, v, d in found]
    lines += ["", f"P(Geo-IQL > IQL, both d3rlpy): {probability_of_improvement(geo, iql)}. \"Beats\" is held only when "
                  f"the CI of Δ lies above 0; \"≈\" when it lies inside ±{EQUIVALENCE_MARGIN:g} points, not held when it "
                  f"lies wholly beyond ±{EQUIVALENCE_MARGIN:g}, else inconclusive.", ""]
    results = {"dataset": meta["dataset"], "d3rlpy": meta["d3rlpy"], "ours": meta["ours"],
               "budget": f"{len(geo)} seeds × {meta['steps']:,} steps, {meta['episodes']} eval ep",
               "rows": {row: {"iqm": [e.point, e.low, e.high], "per_seed": shown[row].tolist()}
                        for row, e in ((r, estimates[r]["iqm"]) for r in shown)},
               "claims": [{"claim": c, "status": v, "delta": [d.point, d.low, d.high]} for c, v, d in found]}
    return "\n".join(lines), results


@dataclass(frozen=True)
class Request:
    """What the comparison trains and where it goes: the CLI's options, checked."""

    dataset: str
    penalties: str
    seeds: tuple[int, ...]
    steps: int
    eval_every: int
    eval_episodes: int
    ours: Path
    jobs: int
    out: Path


def _seeds(ctx, param, value: str) -> tuple[int, ...]:
    seeds = parse_seeds(value)
    if len(set(seeds)) < len(seeds):
        raise click.BadParameter(f"{value!r}: a seed given twice")
    if negative := [s for s in seeds if s < 0]:
        raise click.BadParameter(f"{value!r}: seed {negative[0]} is negative")
    return seeds


@click.command(help=" ".join(__doc__.split("\n\n")[0].split()), context_settings={"show_default": True})
@click.option("--dataset", default=DATASET, help="The dataset, a name or a path.")
@click.option("--penalties", help="Its penalty table (default: the committed one of a registered dataset, "
              f"docs/results/{TABLES}/<name>-k{K}-a{ALPHA}.parquet).")
@click.option("--seeds", default="0,1,2,3,4", callback=_seeds, help="Comma-separated seeds; each row trains all.")
@click.option("--steps", type=click.IntRange(min=1), default=200_000, help="Training steps a run (the cpu profile's budget).")
@click.option("--eval-every", type=click.IntRange(min=1), default=10_000, help="Steps between evaluations.")
@click.option("--eval-episodes", type=click.IntRange(min=1), default=10, help="Episodes an evaluation.")
@click.option("--ours", type=click.Path(path_type=Path), help="A published results folder with this project's runs of "
              f"the same data and budget, set beside the d3rlpy rows (default: the checkout's docs/results/{OURS}).")
@click.option("--jobs", type=click.IntRange(min=1), default=1, help="Runs trained side by side, one process and one thread each.")
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="The results folder: settings.json, runs/*.csv (an unfinished run's checkpoint: runs/*.ckpt), REPORT.md "
              "(the penalised copy is a temporary file).")
@cli_errors
def cli(penalties: str | None, ours: Path | None, **options) -> None:
    committed = checkout_results()
    if penalties is None:
        penalties = str(committed / TABLES / f"{Path(options['dataset']).stem}-k{K}-a{ALPHA}.parquet")
        if not Path(penalties).is_file():
            raise UserError(f"--dataset {options['dataset']}: no committed penalty table ({penalties}); give --penalties TABLE")
    req = Request(penalties=penalties, ours=committed / OURS if ours is None else ours, **options)
    try:
        write_report(req)
    except KeyboardInterrupt:  # click would say only "aborted": that the hours trained are kept is what the user needs
        print(f"\ninterrupted: each unfinished run keeps its checkpoint of its last evaluation in {req.out / 'runs'}; "
              "the same command continues them (with any --jobs)", file=sys.stderr)
        sys.exit(128 + signal.SIGINT)


main = console_script(cli, "python -m geo_reproduce.peers")  # a bad flag: one `error:` line, as every CLI here


def check_out(out: Path) -> None:
    """A rerun continues its own folder (settings.json first); any other folder must be new or empty: its REPORT.md and
    results.json would be replaced. Before hours of training."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "settings.json").is_file():
        raise UserError(f"--out {out}: it holds files but no comparison of ours (settings.json); nothing was written: "
                        "choose another folder")


def write_report(req: Request) -> None:
    check_out(req.out)
    if req.steps % req.eval_every:  # d3rlpy trains whole epochs: the rest would go untrained and its final unscored
        raise UserError(f"--steps {req.steps:,} is not a multiple of --eval-every {req.eval_every:,} (d3rlpy trains whole "
                        "epochs of --eval-every steps, each scored at its end: the last one is the final score)")
    if not req.ours.is_dir():
        raise UserError(f"--ours {req.ours}: no such folder (a published results folder with runs/)")
    try:
        import d3rlpy
    except ImportError:
        raise UserError("d3rlpy is not installed here: run this in the peers environment (docs/other-libraries.md)") from None
    setup = prepared(req.dataset, req.penalties, req.seeds[0], req.eval_episodes)
    if setup.transitions.action_kind != "continuous":  # before anything is written: d3rlpy's IQL is continuous only
        raise UserError(f"--dataset {req.dataset}: its actions are {setup.transitions.action_kind}; this comparison trains "
                        "d3rlpy's IQL, continuous actions only")
    if not setup.settings.scale_penalty:  # a reward scaler multiplies the whole reward: c·(r − P), never c·r − P
        raise UserError(f"{req.penalties}: the task trains c·r − P (scale_penalty = false); this comparison trains c·(r − P)")
    # Before hours of training: this project's runs to set beside the rows, found now or said now.
    ours = our_finals(req.ours, setup, file_sha256(req.penalties), req.steps, list(req.seeds), req.eval_episodes)
    if not ours:
        warnings.warn(f"{req.ours} has no IQL or Geo-IQL run trained as these will be ({setup.transitions.name}, seeds "
                      f"{','.join(map(str, req.seeds))}, {req.steps:,} steps, {req.eval_episodes} evaluation episodes): "
                      "the report compares the d3rlpy rows with each other only", stacklevel=2)
    # The copy lives while the runs do (≈ 50 MB for hopper: not for a results folder that is committed), made anew
    # each time from the same inputs, so a rerun trains on the same rewards.
    with output_lock(req.out, "wait for that comparison to end, or stop it (Ctrl-C: its unfinished runs continue from "
                     "their checkpoints when it is run again, with any --jobs)"), \
            tempfile.TemporaryDirectory(prefix="geo-peers-") as folder:
        copy = penalised_copy(setup.transitions, req.penalties, Path(folder) / "penalised.hdf5",
                              lambda_base=setup.settings.lambda_base)
        found = read_provenance(copy)
        paths = train_all(req, copy, found, setup)
    from trainer.setup import make_evaluator

    dims = setup.transitions.obs_dim
    evaluator = make_evaluator(setup, np.zeros(dims, np.float32), np.ones(dims, np.float32))
    env = evaluator.reference()["env"]
    evaluator.close()
    from geo_reproduce.report.runs import labelled

    meta = {"dataset": labelled(setup.transitions.name), "d3rlpy": d3rlpy.__version__, "steps": req.steps, "eval_every": req.eval_every,
            "episodes": req.eval_episodes, "env": env, "lambda_base": found["geo.lambda_base"],
            "table": os.path.basename(req.penalties), "c": setup.reward_scale, "deterministic": setup.algo_cfg.deterministic,
            "ours": _shown(req.ours)}
    text, results = report({row: [read_curve(paths[row, s]) for s in req.seeds] for row in ROWS}, meta, ours)
    write_text_atomic(req.out / "results.json", json.dumps(results, indent=1) + "\n")
    write_text_atomic(req.out / "REPORT.md", text)
    print(text)


def _shown(path: Path) -> str:
    """A path as the committed report and README show it: relative to the checkout where it lies inside it (the same
    on every machine), else as given."""
    from geo_data.registry import checkout_dir

    checkout, resolved = checkout_dir(), path.resolve()
    return str(resolved.relative_to(checkout)) if checkout is not None and resolved.is_relative_to(checkout) else str(path)


def train_all(req: Request, copy: Path, found: dict, setup) -> dict[tuple[str, int], Path]:
    """Every (row, seed) run not finished in req.out yet, --jobs at a time; each run's curve file, by (row, seed). A
    finished run is one of these settings and this d3rlpy (its .json), or one error: a task file changed between
    sessions would otherwise put two settings in one row."""
    import d3rlpy
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    # A rerun continues only the runs of the same settings: finished runs of others are never mixed in.
    settings = {"dataset_fingerprint": found["geo.dataset_fingerprint"], "table_sha256": found["geo.table_sha256"],
                "lambda_base": found["geo.lambda_base"], "steps": req.steps, "eval_every": req.eval_every,
                "eval_episodes": req.eval_episodes}
    recorded = req.out / "settings.json"
    if read_json(recorded, "comparison's settings") not in (None, settings):
        raise UserError(f"{req.out} holds runs of other settings ({recorded}); choose another --out")
    write_text_atomic(recorded, json.dumps(settings, indent=1) + "\n")
    (req.out / "runs").mkdir(parents=True, exist_ok=True)
    paths = {(row, s): req.out / "runs" / f"{ROWS[row][1]}-seed{s}.csv" for row in ROWS for s in req.seeds}
    finished = {key for key, path in paths.items() if path.is_file() and max(read_curve(path), default=0) == req.steps}
    if finished:  # the settings they must have: the copy loaded and the scalers fitted once, only where it is needed
        data, scaler = d3rlpy_inputs(copy, max_episode_steps=setup.settings.max_episode_steps,
                                     normalize_reward=setup.settings.normalize_reward)  # both rows': the raw returns' range
        algo = d3rlpy_iql(setup, req.steps, scaler)
        build_scalers_with_transition_picker(algo, data)  # d3rlpy's config serialises fitted scalers only
        expected = _config(algo)
    for key in finished:
        ran = read_json(paths[key].with_suffix(".json"), "run record") or {}
        if ran.get("d3rlpy") != d3rlpy.__version__ or (changed := _changed(ran.get("config") or {}, expected)):
            why = f"d3rlpy {ran.get('d3rlpy')}" if ran.get("d3rlpy") != d3rlpy.__version__ else f"other settings ({', '.join(changed)})"
            raise UserError(f"{paths[key]}: finished with {why}, not this d3rlpy {d3rlpy.__version__} with these settings; "
                            f"choose another --out, or remove that run (.csv and .json) to train it again")
        paths[key].with_suffix(".ckpt").unlink(missing_ok=True)  # a run stopped between its curve and this removal
    jobs = [(req.dataset, req.penalties, str(copy), row, s, req.steps, req.eval_every, req.eval_episodes, str(path))
            for (row, s), path in paths.items() if (row, s) not in finished]
    if req.jobs == 1:
        for job in jobs:
            print(f"trained {train_one(*job)}", flush=True)
    else:
        # torch and MuJoCo in fresh processes, not forked threads. Pool's exit terminates its workers: an error in one
        # run, Ctrl-C or SIGTERM stops every run now (each continues from its checkpoint), where an executor's exit
        # would wait for every queued run to train.
        with multiprocessing.get_context("spawn").Pool(req.jobs, maxtasksperchild=1) as pool:
            for done in pool.imap_unordered(_train_job, jobs):
                print(f"trained {done}", flush=True)
    return paths


def _train_job(job: tuple) -> str:
    return train_one(*job)

if __name__ == "__main__":
    main()

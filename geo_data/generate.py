"""Regenerate D4RL's medium-replay datasets locally: SAC from scratch, every environment step recorded.

D4RL's medium-replay file is the replay buffer of a Soft Actor-Critic run trained online until its
policy reaches the "medium" level. This module repeats that protocol on Gymnasium's MuJoCo v5 envs
with stable-baselines3's SAC and writes the buffer in D4RL's HDF5 layout, so the file loads through
`geo_data.d4rl.load_hdf5` like D4RL's own. It registers under `<task>-medium-replay-gen`, never under
D4RL's names: it is a faithful regeneration, not D4RL's file, and reports must say so.

Resumable and deterministic for a seed on the same machine (same thread count): a checkpoint holds the
SB3 model and optimisers, its replay buffer, the recorded arrays, every RNG state and the full MuJoCo
integration state, and is written only at evaluation boundaries, so a resumed run replays exactly the
step sequence an uninterrupted one would.
"""
from __future__ import annotations

import json
import os
import pickle
import random
import shutil
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

from geo_common.atomic import atomic_path
from geo_common.errors import UserError
from geo_common.threads import torch_threads
from geo_common.versions import versions
from geo_data.registry import DatasetInfo, store_dir
from geo_data.scores import GYMNASIUM_ENV, normalized_score

# Task → the D4RL-normalised score that counts as "medium": the mean normalised return of D4RL's
# medium-v2 dataset for that task.
MEDIUM_SCORE = {"hopper": 44.3, "walker2d": 62.1, "halfcheetah": 40.7}
TASKS = tuple(f"{family}-medium-replay" for family in MEDIUM_SCORE)
SUFFIX = "-gen"
DEFAULT_MAX_STEPS = 1_000_000
# Evaluation episodes start from fixed seeds (the same start states at every evaluation), drawn
# from the env's own RNG so that evaluating never disturbs the training run's random streams.
EVAL_SEED_OFFSET = 1_000_000
NOTE = (
    "Generated locally by geo-data (SAC from scratch on Gymnasium MuJoCo v5, every environment step recorded, "
    "stopped at the first evaluation reaching D4RL's medium level). It follows D4RL's medium-replay protocol "
    "but is NOT D4RL's released file."
)


@dataclass(frozen=True)
class Settings:
    """Everything that determines the generated data. A checkpoint resumes only under equal settings."""

    task: str  # e.g. "hopper-medium-replay"
    env_id: str
    seed: int
    target_score: float
    eval_every: int
    eval_episodes: int
    # SB3's uniform-random warm-up before the first update (rlkit's min_num_steps_before_training, as D4RL used).
    learning_starts: int = 1000
    buffer_size: int = 1_000_000
    # The protocol itself (D4RL / rlkit SAC), fixed.
    learning_rate: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    net_arch: tuple = (256, 256)
    train_freq: int = 1
    gradient_steps: int = 1
    ent_coef: str = "auto"
    max_episode_steps: int = 1000  # D4RL's; tests shorten it to see time-limit ends


def dataset_name(task: str) -> str:
    return resolve_task(task) + SUFFIX


def default_path(task: str) -> Path:
    return store_dir() / f"{dataset_name(task)}.hdf5"


def checkpoint_dir(out: Path) -> Path:
    return out.parent / f".{out.stem}.ckpt"


def resolve_task(task: str) -> str:
    """'hopper', 'hopper-medium-replay' or 'hopper-medium-replay-gen' → 'hopper-medium-replay'."""
    name = task.lower().removesuffix(SUFFIX)
    if name in MEDIUM_SCORE:
        name += "-medium-replay"
    if name not in TASKS:
        raise UserError(f"cannot generate {task!r}: generatable tasks are {', '.join(TASKS)}")
    return name


def datasets() -> list[DatasetInfo]:
    infos = []
    for task in TASKS:
        family = task.split("-")[0]

        def locate(task=task) -> Path | None:
            path = default_path(task)
            return path if path.is_file() else None

        def load(task=task):
            path = locate(task)
            if path is None:
                raise UserError(
                    f"{dataset_name(task)} is not in the local store ({default_path(task)}); "
                    f"create it with `geo-data generate {task}`"
                )
            from geo_data.d4rl import load_hdf5

            return load_hdf5(path)

        infos.append(
            DatasetInfo(
                name=task + SUFFIX,
                source="generated",
                load=load,
                env_id=GYMNASIUM_ENV[family],
                description=f"local regeneration of D4RL {task} (SAC on {GYMNASIUM_ENV[family]}; not D4RL's file)",
                locate=locate,
                generatable=True,
            )
        )
    return infos


class _Recorder:
    """Every environment step of the training run, in preallocated arrays (D4RL's dtypes)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, nq: int, nv: int):
        self.n = 0
        self.arrays = {
            "observations": np.zeros((capacity, obs_dim), np.float32),
            "actions": np.zeros((capacity, act_dim), np.float32),
            "rewards": np.zeros(capacity, np.float32),
            "next_observations": np.zeros((capacity, obs_dim), np.float32),
            "terminals": np.zeros(capacity, bool),
            "timeouts": np.zeros(capacity, bool),
            "infos/qpos": np.zeros((capacity, nq), np.float64),
            "infos/qvel": np.zeros((capacity, nv), np.float64),
            "infos/action_log_probs": np.zeros(capacity, np.float32),
        }
        self.episode_return = 0.0
        self.recent_returns: deque[float] = deque(maxlen=10)
        self.episodes = 0

    def add(self, **row) -> None:
        for key, value in row.items():
            self.arrays[key][self.n] = value
        self.n += 1
        self.episode_return += float(row["rewards"])
        if row["terminals"] or row["timeouts"]:
            self.recent_returns.append(self.episode_return)
            self.episode_return = 0.0
            self.episodes += 1

    def filled(self) -> dict[str, np.ndarray]:
        return {key: arr[: self.n] for key, arr in self.arrays.items()}

    def bookkeeping(self) -> dict:
        return {"episode_return": self.episode_return, "recent_returns": list(self.recent_returns), "episodes": self.episodes}

    def restore(self, arrays: dict[str, np.ndarray], bookkeeping: dict) -> None:
        self.n = len(arrays["rewards"])
        for key, arr in arrays.items():
            self.arrays[key][: self.n] = arr
        self.episode_return = bookkeeping["episode_return"]
        self.recent_returns.extend(bookkeeping["recent_returns"])
        self.episodes = bookkeeping["episodes"]


def _recording_sac_class():
    """SB3's SAC, unchanged in what it learns, that records each step into `self.recorder`."""
    import torch
    from stable_baselines3 import SAC

    class RecordingSAC(SAC):
        recorder: _Recorder
        progress = None  # a tqdm bar, advanced once a step

        def _excluded_save_params(self):
            # The recording lives in its own checkpoint file, not in SB3's pickled model.
            return super()._excluded_save_params() + ["recorder", "progress", "_pre_step"]

        def _sample_action(self, learning_starts, action_noise=None, n_envs=1):
            """SB3's own action choice (no action noise, as in D4RL), plus the state and log-prob to record."""
            data = self.env.envs[0].unwrapped.data
            self._pre_step = {"infos/qpos": data.qpos.copy(), "infos/qvel": data.qvel.copy()}
            if self.num_timesteps < learning_starts:
                # SB3's warm-up draws uniformly from the action box; record that density's log.
                unscaled = np.array([self.action_space.sample() for _ in range(n_envs)])
                log_prob = -np.sum(np.log(self.action_space.high - self.action_space.low))
            else:
                # The tanh-Gaussian sample SB3's predict() would draw (the same RNG draw), with its log-prob:
                # computed from the pre-tanh Gaussian draw, it avoids an unstable atanh of the action.
                obs, _ = self.policy.obs_to_tensor(self._last_obs)
                with torch.no_grad():
                    squashed, log_prob = self.actor.action_log_prob(obs)
                unscaled = self.policy.unscale_action(squashed.cpu().numpy().reshape((-1, *self.action_space.shape)))
                log_prob = float(log_prob[0])
            # As SB3 does: the buffer keeps the action rescaled to [-1, 1], the env gets it in its own bounds.
            buffer_action = self.policy.scale_action(unscaled)
            action = self.policy.unscale_action(buffer_action)
            self._pre_step["actions"] = action[0]
            self._pre_step["infos/action_log_probs"] = log_prob
            return action, buffer_action

        def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos):
            info = infos[0]
            timeout = bool(info.get("TimeLimit.truncated", False))
            self.recorder.add(
                observations=self._last_obs[0],
                rewards=reward[0],
                # The VecEnv has already reset on an episode end; the true next state is kept in the info.
                next_observations=info["terminal_observation"] if dones[0] else new_obs[0],
                terminals=bool(dones[0]) and not timeout,
                timeouts=timeout,
                **self._pre_step,
            )
            if self.progress is not None:
                self.progress.update(1)
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    return RecordingSAC


def _time_limit(env):
    from gymnasium.wrappers import TimeLimit

    while not isinstance(env, TimeLimit):
        env = env.env
    return env


def _env_state(env) -> dict:
    """Everything the training env carries from one step to the next."""
    import mujoco

    raw = env.unwrapped
    state = np.empty(mujoco.mj_stateSize(raw.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    # The full integration state (incl. the solver's warm start), so stepping on is bit-identical.
    mujoco.mj_getState(raw.model, raw.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return {"mj_state": state, "elapsed_steps": _time_limit(env)._elapsed_steps, "np_random": raw.np_random.bit_generator.state}


def _set_env_state(env, saved: dict) -> None:
    import mujoco

    raw = env.unwrapped
    mujoco.mj_setState(raw.model, raw.data, saved["mj_state"], mujoco.mjtState.mjSTATE_INTEGRATION)
    _time_limit(env)._elapsed_steps = saved["elapsed_steps"]
    raw.np_random.bit_generator.state = saved["np_random"]


def _rng_states(model) -> dict:
    import torch

    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),  # SB3's replay buffer samples with the global numpy RNG
        "python": random.getstate(),
        "action_space": model.action_space.np_random.bit_generator.state,  # warm-up actions
    }


def _set_rng_states(model, saved: dict) -> None:
    import torch

    torch.set_rng_state(saved["torch"])
    np.random.set_state(saved["numpy"])
    random.setstate(saved["python"])
    model.action_space.np_random.bit_generator.state = saved["action_space"]


def _save_checkpoint(ckpt: Path, model, env, recorder: _Recorder, progress_state: dict, settings: Settings) -> None:
    """Write a complete checkpoint beside the old one, then swap; `state.pkl` is written last."""
    new = ckpt.with_name(ckpt.name + ".new")
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir(parents=True)
    model.save(new / "model.zip")
    model.save_replay_buffer(new / "replay.pkl")
    np.savez(new / "record.npz", **recorder.filled())
    state = {
        "settings": asdict(settings),
        "steps": model.num_timesteps,
        "rng": _rng_states(model),
        "env": _env_state(env),
        "recorder": recorder.bookkeeping(),
        **progress_state,
    }
    with open(new / "state.pkl", "wb") as fh:
        pickle.dump(state, fh)
    shutil.rmtree(ckpt, ignore_errors=True)
    os.replace(new, ckpt)


def _find_checkpoint(ckpt: Path) -> Path | None:
    """The complete checkpoint, if any (a crash during the swap leaves only the `.new` one)."""
    for candidate in (ckpt, ckpt.with_name(ckpt.name + ".new")):
        if (candidate / "state.pkl").is_file():
            return candidate
    return None


def unfinished(task: str, out: Path | None = None) -> str | None:
    """'checkpoint at 45,000 steps, last score 7.3' for a run of `task` that can be continued, else None."""
    found = _find_checkpoint(checkpoint_dir(Path(out) if out else default_path(task)))
    if found is None:
        return None
    with open(found / "state.pkl", "rb") as fh:
        state = pickle.load(fh)
    curve = state.get("curve") or []
    return f"checkpoint at {state['steps']:,} steps" + (f", last score {curve[-1]['score']:.1f}" if curve else "")


def _evaluate(model, env, episodes: int, seed: int) -> np.ndarray:
    """Returns of the deterministic policy over `episodes` episodes from fixed start seeds."""
    returns = np.zeros(episodes)
    for j in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_OFFSET + 1000 * seed + j)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            returns[j] += reward
            done = terminated or truncated
    return returns


def generate(
    task: str,
    seed: int = 0,
    max_steps: int | None = None,
    target_score: float | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = True,
    progress: bool = True,
    eval_every: int = 5000,
    eval_episodes: int = 5,
    learning_starts: int = 1000,
    buffer_size: int = 1_000_000,
    threads: int = 1,
    checkpoint_every_s: float = 300.0,
    max_episode_steps: int = 1000,
) -> Path:
    """Run SAC on the task's env, recording every step, until the first evaluation whose mean normalised
    score reaches `target_score` (default: the task's medium level) or `max_steps`; write the D4RL-layout
    file atomically and return its path.

    With `resume`, a checkpoint beside `out` (from a killed run, or a run stopped by `max_steps`)
    is continued; a finished file is returned as it is. A run stopped by `max_steps` keeps its
    checkpoint, so a rerun with a larger cap carries on from there.
    """
    task = resolve_task(task)
    family = task.split("-")[0]
    max_steps = DEFAULT_MAX_STEPS if max_steps is None else int(max_steps)
    if max_steps < 1 or eval_every < 1 or eval_episodes < 1 or threads < 1:
        raise UserError("--max-steps, --eval-every, --eval-episodes and --threads must be positive")
    settings = Settings(
        task=task,
        env_id=GYMNASIUM_ENV[family],
        seed=int(seed),
        target_score=float(MEDIUM_SCORE[family] if target_score is None else target_score),
        eval_every=int(eval_every),
        eval_episodes=int(eval_episodes),
        learning_starts=int(learning_starts),
        buffer_size=int(buffer_size),
        max_episode_steps=int(max_episode_steps),
    )
    out = Path(out).expanduser() if out is not None else default_path(task)
    ckpt = checkpoint_dir(out)
    found = _find_checkpoint(ckpt) if resume else None
    if resume and found is None and out.is_file():
        if progress:
            print(f"{out} is already generated; pass --no-resume to generate it again", file=sys.stderr)
        return out
    if not resume:
        shutil.rmtree(ckpt, ignore_errors=True)
        shutil.rmtree(ckpt.with_name(ckpt.name + ".new"), ignore_errors=True)

    with torch_threads(threads):
        return _run(settings, out, found, max_steps, progress, threads, checkpoint_every_s)


def _run(settings: Settings, out: Path, found: Path | None, max_steps: int, progress: bool, threads: int,
         checkpoint_every_s: float) -> Path:
    """generate()'s run: a fresh SAC, or the one in checkpoint `found`, trained and recorded up to the stop."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    family = settings.task.split("-")[0]
    ckpt = checkpoint_dir(out)
    env = gym.make(settings.env_id, max_episode_steps=settings.max_episode_steps)
    eval_env = gym.make(settings.env_id, max_episode_steps=settings.max_episode_steps)
    if not (np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)):
        raise AssertionError("the recorded log-probs assume SB3's tanh policy acts in the env's own [-1, 1] box")
    vec_env = DummyVecEnv([lambda: env])
    raw = env.unwrapped
    recorder = _Recorder(max_steps, env.observation_space.shape[0], env.action_space.shape[0], raw.model.nq, raw.model.nv)
    RecordingSAC = _recording_sac_class()

    curve: list[dict] = []  # one row per evaluation
    wall_before = 0.0  # wall time of earlier sessions of this run
    if found is not None:
        with open(found / "state.pkl", "rb") as fh:
            state = pickle.load(fh)
        if state["settings"] != asdict(settings):
            changed = sorted(k for k, v in asdict(settings).items() if state["settings"].get(k) != v)
            raise UserError(
                f"the checkpoint in {found} was made with other settings ({', '.join(changed)}); "
                "rerun with the same options, or pass --no-resume to start over"
            )
        if state["steps"] > max_steps:
            raise UserError(f"the checkpoint in {found} is already at step {state['steps']} > --max-steps {max_steps}")
        env.reset(seed=settings.seed)  # gymnasium requires a reset before the restored state replaces it
        model = RecordingSAC.load(found / "model.zip", env=vec_env, device="cpu", force_reset=False)
        model.load_replay_buffer(found / "replay.pkl")
        _set_env_state(env, state["env"])
        _set_rng_states(model, state["rng"])
        with np.load(found / "record.npz") as record:
            recorder.restore({key: record[key] for key in record.files}, state["recorder"])
        curve, wall_before = state["curve"], state["wall_time_s"]
    else:
        model = RecordingSAC(
            "MlpPolicy",
            vec_env,
            learning_rate=settings.learning_rate,
            buffer_size=settings.buffer_size,
            learning_starts=settings.learning_starts,
            batch_size=settings.batch_size,
            tau=settings.tau,
            gamma=settings.gamma,
            train_freq=settings.train_freq,
            gradient_steps=settings.gradient_steps,
            ent_coef=settings.ent_coef,
            policy_kwargs={"net_arch": list(settings.net_arch)},
            seed=settings.seed,
            device="cpu",
            verbose=0,
        )
    model.recorder = recorder

    bar = None
    if progress:
        from tqdm import tqdm

        # Redraw rarely when the bar goes to a log file rather than a terminal.
        interval = 0.5 if sys.stderr.isatty() else 30.0
        bar = tqdm(total=max_steps, initial=model.num_timesteps, unit="step", desc=dataset_name(settings.task), mininterval=interval)
        model.progress = bar

    started = time.monotonic()
    last_checkpoint = started
    reached = False  # a checkpoint is never taken once the target is reached
    try:
        while model.num_timesteps < max_steps and not reached:
            steps = model.num_timesteps
            chunk = min(settings.eval_every - steps % settings.eval_every, max_steps - steps)
            # learn() in chunks continues the same step/update sequence as one long call would.
            model.learn(chunk, reset_num_timesteps=False, log_interval=None)
            steps = model.num_timesteps
            if steps % settings.eval_every == 0 or steps == max_steps:
                returns = _evaluate(model, eval_env, settings.eval_episodes, settings.seed)
                score = float(normalized_score(family, returns.mean()))
                curve.append({"steps": steps, "return": float(returns.mean()), "score": score, "episodes": recorder.episodes})
                reached = score >= settings.target_score
            if bar is not None:
                recent = np.mean(recorder.recent_returns) if recorder.recent_returns else float("nan")
                bar.set_postfix(ret=f"{recent:.0f}", score=f"{curve[-1]['score']:.1f}" if curve else "-", target=settings.target_score)
            now = time.monotonic()
            if not reached and (now - last_checkpoint >= checkpoint_every_s or steps == max_steps):
                wall = wall_before + now - started
                _save_checkpoint(ckpt, model, env, recorder, {"curve": curve, "wall_time_s": wall}, settings)
                last_checkpoint = now
    finally:
        if bar is not None:
            bar.close()

    wall = wall_before + time.monotonic() - started
    _write_hdf5(out, recorder.filled(), settings, curve, reached, wall, threads)
    if reached:  # finished for good: the checkpoint (model + replay buffer) is no longer needed
        shutil.rmtree(ckpt, ignore_errors=True)
    return out


def _write_hdf5(out: Path, arrays: dict[str, np.ndarray], settings: Settings, curve: list[dict], reached: bool, wall: float, threads: int) -> None:
    arrays = dict(arrays)
    n = len(arrays["rewards"])
    # The run stops mid-episode; mark its last step a time-limit end so every episode is delimited.
    last_cut = not (arrays["terminals"][-1] or arrays["timeouts"][-1])
    if last_cut:
        arrays["timeouts"] = arrays["timeouts"].copy()
        arrays["timeouts"][-1] = True
    final = curve[-1] if curve else {"score": float("nan"), "return": float("nan")}
    metadata = {
        "algorithm": "SAC (stable-baselines3)",
        "env_id": settings.env_id,
        **versions({"gymnasium_version": "gymnasium", "mujoco_version": "mujoco", "sb3_version": "stable-baselines3",
                    "torch_version": "torch", "numpy_version": "numpy"}, python=False),
        "seed": settings.seed,
        "target_score": settings.target_score,
        "reached_target": reached,
        "stop_score": final["score"],
        "stop_return": final["return"],
        "steps": n,
        "wall_time_s": wall,
        "torch_threads": threads,
        "generator_settings": json.dumps(asdict(settings)),
        "learning_curve_steps": np.array([row["steps"] for row in curve], np.int64),
        "learning_curve_scores": np.array([row["score"] for row in curve], np.float64),
        "learning_curve_returns": np.array([row["return"] for row in curve], np.float64),
        "last_episode_cut": last_cut,
        "warmup_action_log_probs": "uniform density of SB3's random warm-up actions over the action box",
        "generated_locally": True,
        "note": NOTE,
    }
    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, arr in arrays.items():
                f.create_dataset(key, data=arr)
            for key, value in metadata.items():
                # str() turns str subclasses (torch's TorchVersion) into what h5py stores as a string.
                f.create_dataset(f"metadata/{key}", data=str(value) if isinstance(value, str) else value)

"""Regenerate D4RL's medium-replay datasets locally: SAC from scratch, every environment step recorded.

D4RL's medium-replay file is the replay buffer of a Soft Actor-Critic run trained online until its
policy reaches the "medium" level. This module repeats that protocol on Gymnasium's MuJoCo v5 envs
with stable-baselines3's SAC and writes the buffer in D4RL's HDF5 layout, so the file loads through
`geo_data.d4rl.load_hdf5` like D4RL's own. It registers under `<task>-medium-replay-gen`, never under
D4RL's names: it is a faithful regeneration, not D4RL's file, and reports must say so.

Resumable and deterministic for a seed on the same machine (same thread count): a checkpoint
(geo_data/sac_checkpoint.py) holds the SB3 model and optimisers, its replay buffer, the recorded arrays, every
RNG state and the full MuJoCo integration state, and is written between SAC's steps (every --checkpoint-every
seconds, and on SIGINT/SIGTERM within STOP_CHECK_STEPS steps), so a resumed run replays exactly the step sequence
an uninterrupted one would.
SIGINT then raises GenerationInterrupted (a KeyboardInterrupt; geo-data exits 130), SIGTERM SystemExit(143).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import shutil
import signal
import sys
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from geo_common import cpu, envs
from geo_common.atomic import check_writable, refuse_foreign
from geo_common.errors import UserError
from geo_common.lock import output_lock
from geo_common.signals import StopSignals
from geo_common.threads import torch_threads
from geo_common.versions import versions
from geo_data.d4rl import BY_FILENAME as D4RL_FILENAMES, load_hdf5
from geo_data.hdf5 import is_generation, write_file
from geo_data.manifest import committed
from geo_data.registry import HDF5_SUFFIXES, REGENERATION_RULES, TASKS, DatasetInfo, regeneration_path
from geo_data.sac_checkpoint import (checkpoint_dir, checkpoint_progress, fill_replay, find_checkpoint, restore_env_state,
                                     restore_rng_states, save_checkpoint)
from geo_data.scores import GYMNASIUM_ENV, normalized_score
from geo_data.shape import D4RL

# Task → the D4RL-normalised score that counts as "medium": the mean normalised return of D4RL's
# medium-v2 dataset for that task.
MEDIUM_SCORE = {"hopper": 44.3, "walker2d": 62.1, "halfcheetah": 40.7}
D4RL_SIZES = {family: known.transitions for family, known in D4RL.items()}  # D4RL's medium-replay-v2 files
# Where SAC stops, and the name each rule's file registers under (never D4RL's):
#   medium     at the first evaluation reaching the medium score (D4RL's stated protocol) → <task>-gen
#   d4rl-size  after D4RL's number of environment steps, whatever the score (its buffer's size) → <task>-d4rlsize-gen
RULES = REGENERATION_RULES
SUFFIX = RULES["medium"]
DEFAULT_MAX_STEPS = 1_000_000
MAX_GENERATE_STEPS = 20_000_000  # ≈ 4 GB of recorded steps (hopper's ≈ 200 B each)
# Evaluation episodes start from fixed seeds (the same start states at every evaluation), drawn
# from the env's own RNG so that evaluating never disturbs the training run's random streams.
EVAL_SEED_OFFSET = 1_000_000
# SAC steps between looks at a stop signal (about 15 s on a slow core): how long SIGTERM waits for its checkpoint.
STOP_CHECK_STEPS = 250
NOTES = {
    "medium": "Generated locally by geo-data (SAC from scratch on Gymnasium MuJoCo v5, every environment step recorded, "
              "stopped at the first evaluation reaching D4RL's medium level). It follows D4RL's medium-replay protocol "
              "but is NOT D4RL's released file.",
    "d4rl-size": "Generated locally by geo-data (SAC from scratch on Gymnasium MuJoCo v5, every environment step recorded, "
                 "for D4RL's number of transitions, whatever the score). It has the size of D4RL's medium-replay file "
                 "but is NOT D4RL's released file.",
}


class GenerationInterrupted(KeyboardInterrupt):
    """SIGINT stopped generate() after writing a checkpoint at `step` in `checkpoint`: a KeyboardInterrupt for
    Python callers, exit status 130 from geo-data generate."""

    def __init__(self, message: str, checkpoint: Path, step: int):
        super().__init__(message)
        self.checkpoint, self.step = checkpoint, step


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

    @property
    def rule(self) -> str:
        """d4rl-size runs with no target score (geo-data generate --rule)."""
        return "d4rl-size" if math.isinf(self.target_score) else "medium"


def dataset_name(task: str, rule: str = "medium") -> str:
    return resolve_task(task) + RULES[rule]


def default_path(task: str, rule: str = "medium") -> Path:
    return regeneration_path(resolve_task(task), rule)


def resolve_task(task: str) -> str:
    """'hopper', 'hopper-medium-replay' or 'hopper-medium-replay-gen' (any rule's name) → 'hopper-medium-replay'."""
    name = task.lower()
    for suffix in sorted(RULES.values(), key=len, reverse=True):
        name = name.removesuffix(suffix)
    if name in MEDIUM_SCORE:
        name += "-medium-replay"
    if name not in TASKS:
        raise UserError(f"cannot generate {task!r}: generatable tasks are {', '.join(TASKS)}")
    return name


def datasets() -> list[DatasetInfo]:
    infos = []
    for task in TASKS:
        for rule in RULES:
            family = task.split("-")[0]

            def locate(task=task, rule=rule) -> Path | None:
                path = default_path(task, rule)
                return path if path.is_file() else None

            def load(task=task, rule=rule):
                path = locate(task, rule)
                if path is None:
                    flag = "" if rule == "medium" else f" --rule {rule}"
                    raise UserError(
                        f"{dataset_name(task, rule)} is not in the local store ({default_path(task, rule)}); "
                        f"create it with `geo-data generate {task}{flag}`"
                    )
                return load_hdf5(path)

            size = "stopped at the medium score" if rule == "medium" else f"D4RL's size, {D4RL_SIZES[family]:,} steps"
            infos.append(
                DatasetInfo(
                    name=dataset_name(task, rule),
                    source="generated",
                    load=load,
                    env_id=GYMNASIUM_ENV[family],
                    description=f"local regeneration of D4RL {task} (SAC on {GYMNASIUM_ENV[family]}, {size}; not D4RL's file)",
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

    envs.mute_gyms_notice()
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


def complete(path: Path) -> bool:
    """Whether a dataset file is whole: not a generation cut short by --max-steps (its metadata's `complete`); a file
    without that record (D4RL's, an older generation's) is."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            meta = f.get("metadata")
            return meta is None or "complete" not in meta or bool(meta["complete"][()])
    except OSError:  # not HDF5: its loader says what it is
        return True


def unfinished(name: str, out: Path | None = None) -> str | None:
    """'checkpoint at 45,000 steps, last score 7.3' for a generation of dataset `name` (any rule's name, or a task)
    that can be continued, else None."""
    rule = "d4rl-size" if name.endswith(RULES["d4rl-size"]) else "medium"
    progress = checkpoint_progress(Path(out) if out else default_path(name, rule))
    if progress is None:
        return None
    if not progress:
        return "checkpoint present"
    score = progress["last_score"]
    return f"checkpoint at {progress['steps']:,} steps" + (f", last score {score:.1f}" if isinstance(score, (int, float)) else "")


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
    rule: str = "medium",
) -> Path:
    """Run SAC on the task's env, recording every step, until the rule's stop or `max_steps`; write the
    D4RL-layout file atomically and return its path. Rule "medium": the first evaluation whose mean normalised
    score reaches `target_score` (default: the task's medium level); "d4rl-size": D4RL's number of transitions
    (no target: `target_score` is infinite, and `max_steps` at most that size).

    With `resume`, a checkpoint beside `out` (from a killed run, or a run stopped by `max_steps`)
    is continued; a finished file is returned as it is. A run stopped by `max_steps` keeps its
    checkpoint, so a rerun with a larger cap carries on from there.
    """
    task = resolve_task(task)
    family = task.split("-")[0]
    if rule not in RULES:
        raise UserError(f"--rule {rule!r}: expected one of {', '.join(RULES)}")
    if rule == "d4rl-size":
        if target_score is not None and not math.isinf(target_score):
            raise UserError("--rule d4rl-size records D4RL's number of steps whatever the score: it takes no --target-score")
        target_score = math.inf
        if max_steps is not None and max_steps > D4RL_SIZES[family]:
            raise UserError(f"--rule d4rl-size stops at D4RL's {D4RL_SIZES[family]:,} steps; --max-steps {max_steps:,} is more")
        max_steps = D4RL_SIZES[family] if max_steps is None else max_steps
    max_steps = DEFAULT_MAX_STEPS if max_steps is None else int(max_steps)
    if max_steps < 1 or eval_every < 1 or eval_episodes < 1 or threads < 1:
        raise UserError("--max-steps, --eval-every, --eval-episodes and --threads must be positive")
    # Before SAC starts: each of these would fail inside numpy or SB3, or be clamped, or never stop or checkpoint.
    for wrong, message in ((max_steps > MAX_GENERATE_STEPS, f"--max-steps {max_steps:,}: at most {MAX_GENERATE_STEPS:,} (every "
                            "step is held in memory until the file is written)"),
                           (not 0 <= seed < 2**32, f"--seed {seed}: expected 0 to 2**32 - 1"),
                           (learning_starts < 0, f"--learning-starts {learning_starts}: expected >= 0"),
                           (buffer_size < 1, f"--buffer-size {buffer_size}: expected >= 1"),
                           (max_episode_steps < 1, f"--max-episode-steps {max_episode_steps}: expected >= 1"),
                           (target_score is not None and not (math.isfinite(target_score) or rule == "d4rl-size"),
                            f"--target-score {target_score}: expected a finite score"),
                           (not (math.isfinite(checkpoint_every_s) and checkpoint_every_s >= 0),
                            f"--checkpoint-every {checkpoint_every_s}: expected a finite number of seconds >= 0")):
        if wrong:
            raise UserError(message)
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
    out = Path(out).expanduser() if out is not None else default_path(task, settings.rule)
    if out.suffix.lower() not in HDF5_SUFFIXES:  # hours of SAC, then a name no loader reads as HDF5
        raise UserError(f"--out {out}: the generated dataset is D4RL's HDF5 layout; name it .hdf5 or .h5")
    if out.name in D4RL_FILENAMES:  # `geo-data list` would show a regeneration as D4RL's own file
        raise UserError(f"--out {out}: {out.name} is D4RL's file name for {D4RL_FILENAMES[out.name]}; a regeneration is "
                        "never named as D4RL's data: give another name")
    refuse_foreign(out, is_generation, "a dataset geo-data generate made", "--out")  # before hours of SAC, or reading it as done
    ckpt = checkpoint_dir(out)
    if resume and _already_generated(out, progress, settings):  # read only: a finished file in a read-only store is fine
        return out
    if committed(out):  # what generate would do next replaces the file: never a committed one (hours of SAC)
        raise UserError(f"{out} is a committed dataset (its store's manifest.json lists it): generate never replaces or "
                        "extends it; give another --out")
    check_writable(out, "no SAC run started")  # now, not at its first checkpoint minutes later
    out.parent.mkdir(parents=True, exist_ok=True)  # the lock and the checkpoint lie beside `out`
    # One process at a time: a second one would resume the same checkpoint and swap checkpoints under the first.
    with generation_lock(out):
        found = find_checkpoint(ckpt) if resume else None
        if resume and _already_generated(out, progress, settings):
            return out
        if not resume:
            shutil.rmtree(ckpt, ignore_errors=True)
            shutil.rmtree(ckpt.with_name(ckpt.name + ".new"), ignore_errors=True)

        with torch_threads(threads):
            return _run(settings, out, found, max_steps, progress, threads, checkpoint_every_s)


def _already_generated(out: Path, progress: bool, settings: Settings) -> bool:
    """Whether `out` is a finished generation (the file, no checkpoint to continue), said on stderr with `progress`;
    one made with other settings (another seed, task, warm-up) is refused, never presented as the one asked for."""
    done = out.is_file() and find_checkpoint(checkpoint_dir(out)) is None
    now = json.loads(json.dumps(asdict(settings)))  # as the file records them (tuples as lists)
    if done and (recorded := _recorded_settings(out)) is not None and (other := {
            key: value for key, value in now.items() if key in recorded and recorded[key] != value}):
        said = ", ".join(f"{key} {recorded[key]!r}, not {value!r}" for key, value in other.items())
        again = "" if committed(out) else ", or --no-resume to generate it again"  # a committed file is never replaced
        raise UserError(f"{out} was generated with other settings ({said}); give another --out{again}")
    if done and progress:
        print(f"{out} is already generated" + ("" if committed(out) else "; pass --no-resume to generate it again"),
              file=sys.stderr)
    return done


def _recorded_settings(out: Path) -> dict | None:
    """The generator settings a finished file records (metadata/generator_settings), None if it records none."""
    import h5py

    with contextlib.suppress(OSError, ValueError, KeyError), h5py.File(out, "r") as f:
        value = f["metadata/generator_settings"][()]
        return json.loads(value.decode() if isinstance(value, bytes) else value)
    return None


def generation_lock(out: Path) -> contextlib.AbstractContextManager[None]:
    """The lock a generation writing `out` holds (.<name>.lock beside it, as every output's)."""
    return output_lock(out, "wait for that generation to end (or stop it: it checkpoints): a dataset is generated by "
                            "one process at a time")


def _run(settings: Settings, out: Path, found: Path | None, max_steps: int, progress: bool, threads: int,
         checkpoint_every_s: float) -> Path:
    """generate()'s run: a fresh SAC, or the one in checkpoint `found`, trained and recorded up to the stop."""
    envs.mute_gyms_notice()
    from stable_baselines3.common.vec_env import DummyVecEnv

    family = settings.task.split("-")[0]
    ckpt = checkpoint_dir(out)
    env = envs.make(settings.env_id, max_episode_steps=settings.max_episode_steps)
    eval_env = envs.make(settings.env_id, max_episode_steps=settings.max_episode_steps)
    if not (np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)):
        raise AssertionError("the recorded log-probs assume SB3's tanh policy acts in the env's own [-1, 1] box")
    vec_env = DummyVecEnv([lambda: env])
    raw = env.unwrapped
    recorder = _Recorder(max_steps, env.observation_space.shape[0], env.action_space.shape[0], raw.model.nq, raw.model.nv)
    RecordingSAC = _recording_sac_class()

    curve: list[dict] = []  # one row per evaluation
    wall_before = 0.0  # wall time of earlier sessions of this run
    sessions: list[dict] = []  # the CPU and versions of each session (SAC's floats differ across CPUs and MuJoCo releases)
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
        if (found / "replay.pkl").is_file():
            model.load_replay_buffer(found / "replay.pkl")
        restore_env_state(env, state["env"])
        restore_rng_states(model, state["rng"])
        with np.load(found / "record.npz") as record:
            recorder.restore({key: record[key] for key in record.files}, state["recorder"])
        if not (found / "replay.pkl").is_file():  # a compact checkpoint (compact_checkpoint): the buffer is the record
            fill_replay(model.replay_buffer, recorder.filled(), settings.env_id, found / "replay_patch.npz")
        curve, wall_before = state["curve"], state["wall_time_s"]
        # A checkpoint from before sessions were recorded has each session's CPU only.
        sessions = state.get("sessions") or [{"from_step": None, "cpu": m, "versions": None} for m in state.get("machines", [])]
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
    sessions = _with_this_session(sessions, model.num_timesteps)

    bar = None
    if progress:
        from tqdm import tqdm

        # Redraw rarely when the bar goes to a log file rather than a terminal.
        interval = 0.5 if sys.stderr.isatty() else 30.0
        bar = tqdm(total=max_steps, initial=model.num_timesteps, unit="step", desc=dataset_name(settings.task, settings.rule), mininterval=interval)
        model.progress = bar

    started = time.monotonic()
    last_checkpoint = started
    sized = settings.rule == "d4rl-size"
    finished = False  # the rule's stop: a checkpoint is never taken once it is reached

    def checkpoint() -> None:
        wall = wall_before + time.monotonic() - started
        save_checkpoint(ckpt, model, env, recorder, {"curve": curve, "wall_time_s": wall, "sessions": sessions}, settings)

    try:
        with StopSignals() as signals:
            while model.num_timesteps < max_steps:
                steps = model.num_timesteps
                # learn() in chunks continues the same step/update sequence as one long call would; a chunk ends at
                # the next evaluation or after STOP_CHECK_STEPS steps, where a stop signal is answered.
                chunk = min(settings.eval_every - steps % settings.eval_every, max_steps - steps, STOP_CHECK_STEPS)
                model.learn(chunk, reset_num_timesteps=False, log_interval=None)
                steps = model.num_timesteps
                if steps % settings.eval_every == 0 or steps == max_steps:
                    returns = _evaluate(model, eval_env, settings.eval_episodes, settings.seed)
                    score = float(normalized_score(family, returns.mean()))
                    curve.append({"steps": steps, "return": float(returns.mean()), "score": score, "episodes": recorder.episodes})
                    finished = score >= settings.target_score or (sized and steps >= D4RL_SIZES[family])
                if bar is not None:
                    recent = np.mean(recorder.recent_returns) if recorder.recent_returns else float("nan")
                    bar.set_postfix(ret=f"{recent:.0f}", score=f"{curve[-1]['score']:.1f}" if curve else "-", target=settings.target_score)
                if finished:
                    break
                now = time.monotonic()
                if signals.received is not None and steps < max_steps:
                    checkpoint()
                    message = (f"{signals.name}: checkpoint at step {steps:,} of {max_steps:,} written; "
                               "rerun the same command to continue")
                    if signals.received == signal.SIGINT:  # Python callers get a KeyboardInterrupt; geo-data exits 130
                        raise GenerationInterrupted(message, ckpt, steps)
                    print(f"\n{message}", file=sys.stderr)
                    raise SystemExit(128 + signals.received)
                if now - last_checkpoint >= checkpoint_every_s or steps == max_steps:
                    checkpoint()
                    last_checkpoint = now
    finally:
        if bar is not None:
            bar.close()

    wall = wall_before + time.monotonic() - started
    _write_hdf5(out, recorder.filled(), settings, curve, finished, wall, threads, sessions)
    if finished:  # for good: the checkpoint (model + replay buffer) is no longer needed
        shutil.rmtree(ckpt, ignore_errors=True)
    return out


def _versions() -> dict[str, str]:
    return versions({"gymnasium_version": "gymnasium", "mujoco_version": "mujoco", "sb3_version": "stable-baselines3",
                     "torch_version": "torch", "numpy_version": "numpy"}, python=False)


def _with_this_session(sessions: list[dict], step: int) -> list[dict]:
    """`sessions` with this one appended where its CPU or versions differ from the last one's (warned: the run
    continues under them, so its data after `step` comes from other floating-point arithmetic or another MuJoCo)."""
    this = {"from_step": step, "cpu": cpu.describe(), "versions": _versions()}
    if sessions and (sessions[-1]["cpu"], sessions[-1]["versions"]) == (this["cpu"], this["versions"]):
        return sessions
    moved = bool(sessions) and not cpu.same(str(sessions[-1]["cpu"]), this["cpu"])
    if sessions and not moved and sessions[-1]["versions"] == this["versions"]:
        return [*sessions, this]  # the same CPU, now named precisely (geo_common.cpu.same): recorded, nothing to say
    if sessions:
        last = sessions[-1]
        what = [f"on {this['cpu']}"] if moved else []
        if last["versions"] is None:
            what.append("the versions it ran with before were not recorded")
        else:
            what += [f"{k.removesuffix('_version')} {last['versions'].get(k)} → {v}"
                     for k, v in this["versions"].items() if last["versions"].get(k) != v]
        warnings.warn(f"this generation continues at step {step:,}, {', '.join(what)} (recorded in metadata/sessions)",
                      stacklevel=2)
    return [*sessions, this]


def _cpus(sessions: list[dict]) -> list[str]:
    """Each session's CPU, a CPU repeated by consecutive sessions once (one named before its family and model were
    too: the same CPU)."""
    return [name for _, name in cpu.stretches(str(s["cpu"]) for s in sessions)]


def _write_hdf5(out: Path, arrays: dict[str, np.ndarray], settings: Settings, curve: list[dict], finished: bool, wall: float, threads: int,
                sessions: list[dict]) -> None:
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
        **sessions[-1]["versions"],  # this (the last) session's; `sessions` has each one's
        "seed": settings.seed,
        "target_score": settings.target_score,
        "rule": settings.rule,
        "complete": finished,  # the rule's stop reached (not cut short by --max-steps)
        "reached_target": final["score"] >= settings.target_score,
        "stop_score": final["score"],
        "stop_return": final["return"],
        "steps": n,
        "wall_time_s": wall,
        "torch_threads": threads,
        "generated_on": "; then ".join(_cpus(sessions)),  # one CPU, or the CPUs of each resumed session in turn
        "sessions": json.dumps(sessions),  # [{from_step, cpu, versions}] in turn; null where a session did not record it
        "generator_settings": json.dumps(asdict(settings)),
        "learning_curve_steps": np.array([row["steps"] for row in curve], np.int64),
        "learning_curve_scores": np.array([row["score"] for row in curve], np.float64),
        "learning_curve_returns": np.array([row["return"] for row in curve], np.float64),
        "last_episode_cut": last_cut,
        "warmup_action_log_probs": "uniform density of SB3's random warm-up actions over the action box",
        "generated_locally": True,
        "note": NOTES[settings.rule],
    }
    write_file(out, arrays, metadata)

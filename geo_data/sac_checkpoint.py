"""A generation's checkpoint (geo_data/generate.py): written between SAC's steps, read to continue exactly.

`<dir>/.<name>.ckpt/` beside the dataset holds SB3's model and optimisers (model.zip), its replay buffer
(replay.pkl, or in a compact checkpoint the record plus replay_patch.npz), the recorded steps (record.npz), every
RNG state and the full MuJoCo integration state (state.pkl, written last), and progress.json (what a listing shows,
never unpickled). A new checkpoint is written beside the old one as `.ckpt.new` and swapped in.
"""
from __future__ import annotations

import json
import os
import pickle
import random
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from geo_common import envs
from geo_common.errors import UserError


def checkpoint_dir(out: Path) -> Path:
    return out.parent / f".{out.stem}.ckpt"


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


def restore_env_state(env, saved: dict) -> None:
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


def restore_rng_states(model, saved: dict) -> None:
    import torch

    torch.set_rng_state(saved["torch"])
    np.random.set_state(saved["numpy"])
    random.setstate(saved["python"])
    model.action_space.np_random.bit_generator.state = saved["action_space"]


def _write_progress(ckpt: Path, steps: int, curve: list[dict]) -> None:
    """progress.json: what listing a store shows, as JSON, so reading it never unpickles someone else's checkpoint."""
    (ckpt / "progress.json").write_text(json.dumps({"steps": steps, "last_score": curve[-1]["score"] if curve else None}))


def save_checkpoint(ckpt: Path, model, env, recorder: Any, progress_state: dict, settings: Any) -> None:
    """Write a complete checkpoint beside the old one, then swap; `state.pkl` is written last. `recorder` is the
    generation's _Recorder, `settings` its Settings (a dataclass)."""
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
    _write_progress(new, model.num_timesteps, progress_state.get("curve") or [])
    with open(new / "state.pkl", "wb") as fh:
        pickle.dump(state, fh)
    shutil.rmtree(ckpt, ignore_errors=True)
    os.replace(new, ckpt)


REPLAY_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _rebuilt_replay(arrays: dict[str, np.ndarray], env_id: str) -> dict[str, np.ndarray]:
    """SB3's replay arrays (one env, every step kept) as far as the record gives them back: observations in the
    env's own float64, from the recorded MuJoCo states; next observations the next row's inside an episode;
    actions in SB3's [-1, 1] scale; dones = terminals or time limits. What differs (an episode's true last next
    observation, float rounding) is the checkpoint's patch."""
    env = envs.make(env_id)
    raw = env.unwrapped
    n = len(arrays["rewards"])
    obs = np.empty((n, *env.observation_space.shape), env.observation_space.dtype)
    for i in range(n):
        raw.set_state(arrays["infos/qpos"][i], arrays["infos/qvel"][i])
        obs[i] = raw._get_obs()
    next_obs = np.concatenate([obs[1:], obs[-1:]])
    actions = (2.0 * ((arrays["actions"] - env.action_space.low) / (env.action_space.high - env.action_space.low)) - 1.0)
    env.close()
    return {"observations": obs, "next_observations": next_obs, "actions": actions.astype(np.float32),  # SB3's scale_action
            "rewards": arrays["rewards"], "dones": arrays["terminals"] | arrays["timeouts"], "timeouts": arrays["timeouts"]}


def fill_replay(buffer, arrays: dict[str, np.ndarray], env_id: str, patch: Path) -> None:
    """Refill SB3's buffer from a compact checkpoint: the rebuilt arrays with the patch's rows put back."""
    n = len(arrays["rewards"])
    if n > buffer.buffer_size:
        raise UserError(f"a compact checkpoint of {n:,} steps needs a replay buffer of at least that size")
    rebuilt = _rebuilt_replay(arrays, env_id)
    with np.load(patch) as fixes:
        for key in REPLAY_FIELDS:
            target = getattr(buffer, key)[:n, 0]
            target[:] = rebuilt[key].reshape(target.shape)
            target[fixes[f"{key}_rows"]] = fixes[f"{key}_values"]
    buffer.pos, buffer.full = n % buffer.buffer_size, n == buffer.buffer_size


def compact_checkpoint(ckpt: Path) -> Path:
    """Rewrite a generation checkpoint without SB3's pickled replay buffer (its 1M preallocated rows), which is
    the recorded steps over again: the record compressed, plus a patch of the buffer rows the record does not
    give back bit for bit. Small enough to commit, so a generation can continue on another machine. Checked:
    the buffer rebuilt from the compact files equals the pickled one exactly, else nothing is changed."""
    envs.mute_gyms_notice()
    from stable_baselines3.common.save_util import load_from_pkl

    found = find_checkpoint(ckpt)
    if found is None or not (found / "replay.pkl").is_file():
        raise UserError(f"{ckpt}: no generation checkpoint with a replay buffer to compact")
    buffer = load_from_pkl(found / "replay.pkl")
    with np.load(found / "record.npz") as record:
        arrays = {key: record[key] for key in record.files}
    with open(found / "state.pkl", "rb") as fh:  # this generation's own checkpoint, being compacted on purpose
        state = pickle.load(fh)
    env_id, curve = state["settings"]["env_id"], state.get("curve") or []
    n = len(arrays["rewards"])
    if buffer.full or buffer.pos != n or buffer.n_envs != 1:
        raise UserError(f"{found}: its replay buffer does not hold exactly the {n:,} recorded steps; not compacted")
    rebuilt, patch = _rebuilt_replay(arrays, env_id), {}
    for key in REPLAY_FIELDS:
        stored = getattr(buffer, key)[:n, 0]
        candidate = rebuilt[key].astype(stored.dtype).reshape(stored.shape)
        rows = np.flatnonzero((candidate != stored).reshape(n, -1).any(axis=1))
        patch[f"{key}_rows"], patch[f"{key}_values"] = rows, stored[rows]
    limit = {"rewards": 0, "dones": 0, "timeouts": 0}  # these are the record itself: any difference is another run
    if any(len(patch[f"{key}_rows"]) > most for key, most in limit.items()):
        bad = next(key for key, most in limit.items() if len(patch[f"{key}_rows"]) > most)
        raise UserError(f"{found}: the replay buffer's {bad} are not the recorded steps; not compacted")
    np.savez_compressed(found / "replay_patch.npz", **patch)
    _write_progress(found, state["steps"], curve)
    np.savez_compressed(found / "record.new.npz", **arrays)
    os.replace(found / "record.new.npz", found / "record.npz")
    (found / "replay.pkl").unlink()
    return found


def find_checkpoint(ckpt: Path) -> Path | None:
    """The complete checkpoint, if any (a crash during the swap leaves only the `.new` one)."""
    for candidate in (ckpt, ckpt.with_name(ckpt.name + ".new")):
        if (candidate / "state.pkl").is_file():
            return candidate
    return None


def checkpoint_progress(out: Path) -> dict | None:
    """The progress.json of the checkpoint a generation writing `out` would continue from ({"steps", "last_score"}),
    {} for a checkpoint without a readable one, None for none. Never reads the checkpoint's pickles."""
    found = find_checkpoint(checkpoint_dir(Path(out)))
    if found is None:
        return None
    try:
        progress = json.loads((found / "progress.json").read_text())
        return {"steps": int(progress["steps"]), "last_score": progress.get("last_score")}
    except (OSError, ValueError, KeyError, TypeError):  # a checkpoint from before progress.json, or a damaged one
        return {}

"""gymnasium environments as this project makes them: MuJoCo's warnings go through Python's `warnings`.

MuJoCo prints each warning to stderr at every model compile (MuJoCo 4.2 warns about HalfCheetah's deprecated
`settotalmass` attribute), so an evaluation of 5 seeds × 5 episodes printed it 25 times per evaluation; as a
Python warning it is shown once per process and can be filtered. A handler someone else installed is kept."""
from __future__ import annotations

import warnings
from typing import Any


def route_mujoco_warnings() -> None:
    """MuJoCo's warnings as UserWarnings, unless a handler is already installed."""
    try:
        import mujoco
    except ImportError:  # an environment without MuJoCo has nothing to route
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(lambda message: warnings.warn(f"MuJoCo: {message}", stacklevel=2))


def make(env_id: str, **kwargs: Any):
    """gymnasium.make(env_id, **kwargs), MuJoCo's warnings routed first."""
    import gymnasium as gym

    route_mujoco_warnings()
    return gym.make(env_id, **kwargs)

"""gymnasium environments as this project makes them: MuJoCo's warnings go through Python's `warnings`, and the
legacy gym's import notice is muted (mute_gyms_notice).

MuJoCo prints each warning to stderr at every model compile (MuJoCo 4.2 warns about HalfCheetah's deprecated
`settotalmass` attribute), so an evaluation of 5 seeds × 5 episodes printed it 25 times per evaluation; as a
Python warning it is shown once per process and can be filtered. A handler someone else installed is kept."""
from __future__ import annotations

import contextlib
import io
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


def mute_gyms_notice() -> None:
    """Import the legacy gym (icu-sepsis depends on it; SB3 imports it where installed) with its stderr notice
    muted, before SB3: three lines printed on import, that no user of this package can act on, where every CLI
    here says a warning in one."""
    with contextlib.redirect_stderr(io.StringIO()), contextlib.suppress(ImportError):
        import gym  # noqa: F401

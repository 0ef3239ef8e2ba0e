"""geo_common.envs: MuJoCo's warnings reach Python's warnings (once per process), not stderr at every compile."""
from __future__ import annotations

import subprocess
import sys

import pytest

from geo_common import envs

mujoco = pytest.importorskip("mujoco")


@pytest.fixture
def no_handler():
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(None)
    yield
    mujoco.set_mju_user_warning(previous)


def test_mujoco_warnings_become_python_warnings(no_handler):
    envs.route_mujoco_warnings()
    handler = mujoco.get_mju_user_warning()
    with pytest.warns(UserWarning, match="MuJoCo: compiler attribute"):
        handler("compiler attribute 'x' is deprecated")


def test_a_handler_already_installed_is_kept(no_handler):
    seen = []
    mujoco.set_mju_user_warning(seen.append)
    envs.route_mujoco_warnings()
    mujoco.get_mju_user_warning()("hello")
    assert seen == ["hello"]


def test_making_halfcheetah_twice_prints_nothing_to_stderr():
    """In a fresh process (MuJoCo's handler is process-wide): whatever this MuJoCo warns about HalfCheetah's
    model (4.2: `settotalmass`), stderr holds at most one Python warning of it, not one per compile."""
    code = "from geo_common import envs\nfor _ in range(3): envs.make('HalfCheetah-v5').close()\n"
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stderr
    assert "WARNING: compiler" not in err
    assert err.count("UserWarning: MuJoCo:") <= 1

"""D4RL-format HDF5 files written here: loading (with / without next_observations, timeouts),
bad files, lookup by name, download (file:// URL, no network); the optional Minari provider."""
import sys
import types
import urllib.error

import h5py
import numpy as np
import pytest

from geo_data import UserError, d4rl, minari_store
from trickle_server import TrickleServer
from geo_data.registry import load_dataset

N = 12


def arrays(n=N, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 3)).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[4] = True
    timeouts = np.zeros(n, bool)
    timeouts[8] = True
    return {"observations": obs[:-1], "next_observations": obs[1:], "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32), "terminals": terminals, "timeouts": timeouts}


def write(path, data, metadata=None, infos=None):
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            f[key] = value
        for key, value in (metadata or {}).items():
            f[f"metadata/{key}"] = value
        for key, value in (infos or {}).items():
            f[f"infos/{key}"] = value
    return path


def test_load_with_next_observations_and_timeouts(tmp_path):
    data = arrays()
    qpos = np.arange(N * 2, dtype=np.float64).reshape(N, 2)
    path = write(tmp_path / "hopper_medium_replay-v2.hdf5", data,
                 metadata={"algorithm": b"SAC", "iteration": 7, "policy/fc0/weight": np.zeros((256, 11)),
                           "learning_curve_steps": np.arange(1, 201) * 5000}, infos={"qpos": qpos})
    t = d4rl.load_hdf5(path)
    assert t.name == "hopper-medium-replay-v2" and t.env_id == "Hopper-v4" and t.source == str(path)  # D4RL's model
    np.testing.assert_array_equal(t.observations, data["observations"])
    np.testing.assert_array_equal(t.next_observations, data["next_observations"])
    np.testing.assert_array_equal(t.terminals, data["terminals"])  # timeouts bootstrap: not terminal
    np.testing.assert_array_equal(t.episode_ends, data["terminals"] | data["timeouts"])
    np.testing.assert_array_equal(t.extras["infos/qpos"], qpos)
    assert t.metadata == {"algorithm": "SAC", "iteration": 7, "policy/fc0/weight": "<array float64 [256, 11]>",
                          "learning_curve_steps": list(range(5000, 1_000_001, 5000))}  # 200 evaluations, all kept


def test_keys_the_loader_does_not_read_are_no_error_unless_they_look_like_its_own(tmp_path):
    data = {**arrays(), "timeout_steps": np.arange(N), "rewards_raw": np.zeros(N, np.float32), "time": np.zeros(N)}
    t = d4rl.load_hdf5(write(tmp_path / "extra.hdf5", data), name="extra")
    np.testing.assert_array_equal(t.episode_ends, data["terminals"] | data["timeouts"])


def test_load_without_next_observations_drops_rows_without_a_successor(tmp_path):
    data = arrays()
    del data["next_observations"]
    t = d4rl.load_hdf5(write(tmp_path / "toy.hdf5", data), name="toy")
    # Row 8 (time-limit) and the non-terminal last row 11 have no successor in the file: dropped.
    kept = [i for i in range(N) if i not in (8, N - 1)]
    obs = data["observations"]
    np.testing.assert_array_equal(t.observations, obs[kept])
    np.testing.assert_array_equal(t.next_observations[[0, 1, 2, 3, 5, 6]], obs[[1, 2, 3, 4, 6, 7]])
    np.testing.assert_array_equal(t.terminals, [i == 4 for i in kept])
    # row 4 ends by termination; row 7 now ends the time-limited episode; row 10 the file's last one
    np.testing.assert_array_equal(t.episode_ends, [i in (4, 7, 10) for i in kept])
    assert t.env_id is None


def test_without_timeouts_key_only_terminals_end_episodes(tmp_path):
    data = arrays()
    del data["timeouts"]
    t = d4rl.load_hdf5(write(tmp_path / "walker2d_medium-v2.hdf5", data))
    np.testing.assert_array_equal(t.episode_ends, data["terminals"])
    assert t.env_id == "Walker2d-v4"  # D4RL's file: the old model (docs/datasets.md, "Evaluation envs")


def test_generated_locally_file_loads_the_same_by_path(tmp_path):
    data = arrays()
    path = write(tmp_path / "hopper-medium-replay-gen.hdf5", data, metadata={"generated_locally": True, "seed": 0})
    t = d4rl.load_hdf5(path)
    assert t.name == "hopper-medium-replay-gen" and t.env_id == "Hopper-v5"
    assert t.metadata["generated_locally"] is True
    assert t.fingerprint == d4rl.load_hdf5(write(tmp_path / "plain.hdf5", data)).fingerprint


def _truncated(tmp_path):
    path = write(tmp_path / "full.hdf5", arrays(n=2000))
    raw = path.read_bytes()
    out = tmp_path / "bad.hdf5"
    out.write_bytes(raw[: len(raw) // 2])
    return out


def _with(**changes):
    def make(tmp_path):
        data = arrays()
        for key, value in changes.items():
            if value is None:
                del data[key]
            else:
                data[key] = value
        return write(tmp_path / "bad.hdf5", data)
    return make


def _renamed(key, to):
    def make(tmp_path):
        data = arrays()
        data[to] = data.pop(key)
        return write(tmp_path / "bad.hdf5", data)
    return make


def _not_hdf5(tmp_path):
    path = tmp_path / "bad.hdf5"
    path.write_text("observations,actions\n1,2\n")
    return path


@pytest.mark.parametrize("make, message", [
    (lambda tmp_path: tmp_path / "bad.hdf5", "no such file"),
    (_not_hdf5, "not an HDF5 file"),
    (_truncated, "truncated or corrupt"),
    (_with(rewards=None), "missing rewards"),
    (_renamed("rewards", "reward"), r"missing rewards \(the file has 'reward': a misspelling\?\)"),
    # An optional key misspelt would load silently wrong: every time-limit cut-off inside one long episode.
    (_renamed("timeouts", "timeout"), r"'timeout' is no key the loader reads \(timeouts misspelt\?\): rename it"),
    (_renamed("next_observations", "next_observation"), r"'next_observation' is no key the loader reads \(next_observations"),
    (_with(rewards=np.zeros(N - 1, np.float32)), "ragged lengths: rewards"),
    (_with(timeouts=np.zeros(N + 3, bool)), "ragged lengths: timeouts"),
    (_with(observations=np.full((N, 3), np.nan, np.float32)), "NaN or inf"),
    (_with(actions=np.full((N, 2), np.inf, np.float32)), "NaN or inf"),
    (_with(observations=np.zeros(N, np.float32)), "observations must be 2-D"),
    (_with(rewards=np.zeros((N, 2), np.float32)), "rewards must be 1-D"),
    (_with(next_observations=np.zeros((N, 5), np.float32)), "next_observations shape"),
    (_with(actions=np.array([b"a"] * N)), "actions must be a numeric array"),
])
def test_bad_files_are_user_errors_naming_the_file(tmp_path, make, message):
    path = make(tmp_path)
    with pytest.raises(UserError, match=message) as info:
        d4rl.load_hdf5(path)
    assert str(path) in str(info.value)


def test_names_and_d4rl_urls():
    assert len(d4rl.NAMES) == 24 and "halfcheetah-full-replay-v2" in d4rl.NAMES
    assert d4rl.DATASET_URLS["hopper-medium-replay-v2"] == \
        "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/hopper_medium_replay-v2.hdf5"
    assert d4rl.d4rl_filename("walker2d-medium-expert-v2") == "walker2d_medium_expert-v2.hdf5"
    assert {info.name for info in d4rl.datasets()} == set(d4rl.NAMES)


@pytest.fixture
def isolated_store(tmp_path, monkeypatch):
    """No real D4RL folder, no network: D4RL_DATASET_DIR, ~ and the local store point into tmp_path."""
    d4rl_dir = tmp_path / "d4rl"
    d4rl_dir.mkdir()
    monkeypatch.setenv("D4RL_DATASET_DIR", str(d4rl_dir))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))

    def offline(*args, **kwargs):
        raise urllib.error.URLError("offline")

    monkeypatch.setattr(d4rl.urllib.request, "urlopen", offline)
    return d4rl_dir


def test_registry_finds_a_file_by_name_in_d4rl_dataset_dir(isolated_store):
    data = arrays()
    path = write(isolated_store / "hopper_medium_replay-v2.hdf5", data)
    t = load_dataset("hopper-medium-replay-v2")
    assert t.name == "hopper-medium-replay-v2" and t.source == str(path) and t.env_id == "Hopper-v4"
    np.testing.assert_array_equal(t.rewards, data["rewards"])


def test_the_store_is_searched_and_downloaded_into_when_no_d4rl_dir_is_set(isolated_store, tmp_path, monkeypatch):
    monkeypatch.delenv("D4RL_DATASET_DIR")
    store = tmp_path / "store"  # $GEO_DATASETS_DIR, as isolated_store set it
    assert d4rl.download_dir() == store and d4rl.search_dirs()[-1] == store
    store.mkdir()
    path = write(store / "walker2d_medium-v2.hdf5", arrays())
    assert load_dataset("walker2d-medium-v2").source == str(path)


def test_a_local_regeneration_never_stands_in_for_d4rl(isolated_store):
    write(isolated_store / "hopper_medium_replay-v2.hdf5", arrays(), metadata={"generated_locally": True})
    with pytest.raises(UserError, match="local regeneration"):
        load_dataset("hopper-medium-replay-v2")


def test_missing_offline_says_where_to_put_it_and_how_to_regenerate(isolated_store):
    with pytest.raises(UserError) as info:
        load_dataset("walker2d-medium-replay-v2")
    message = str(info.value)
    assert "walker2d_medium_replay-v2.hdf5" in message and str(isolated_store) in message
    assert "offline" in message and "geo-data generate walker2d-medium-replay --rule d4rl-size" in message
    assert "walker2d-medium-replay-d4rlsize-gen" in message and "geo-data fetch walker2d-medium-replay-v2" in message


def test_download_from_a_file_url_checks_and_renames(tmp_path, monkeypatch):
    source = write(tmp_path / "served.hdf5", arrays())  # urlopen reads a file:// URL: no network
    monkeypatch.setitem(d4rl.DATASET_URLS, "hopper-medium-v2", source.as_uri())
    dest = tmp_path / "dest"
    path = d4rl.download("hopper-medium-v2", dest_dir=dest)
    assert path == dest / "hopper_medium-v2.hdf5" and path.read_bytes() == source.read_bytes()
    assert [p.name for p in dest.iterdir()] == ["hopper_medium-v2.hdf5"]  # no temp file left

    bad = tmp_path / "served.txt"
    bad.write_text("<html>moved</html>")
    monkeypatch.setitem(d4rl.DATASET_URLS, "hopper-expert-v2", bad.as_uri())
    with pytest.raises(UserError, match="not an HDF5 file"):
        d4rl.download("hopper-expert-v2", dest_dir=dest)
    assert [p.name for p in dest.iterdir()] == ["hopper_medium-v2.hdf5"]


def test_download_unknown_name_and_network_error(isolated_store):
    with pytest.raises(UserError, match="unknown D4RL dataset"):
        d4rl.download("hopper-medium-v9")
    with pytest.raises(UserError, match="could not download"):
        d4rl.download("hopper-medium-v2")
    assert list(isolated_store.iterdir()) == []


def test_minari_provider_is_empty_without_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari → ImportError
    assert minari_store.datasets() == []


def test_minari_episodes_become_transitions(monkeypatch):
    rng = np.random.default_rng(0)
    # a terminated episode of 4 steps, then a truncated one of 6
    episodes = [types.SimpleNamespace(observations=rng.normal(size=(T + 1, 3)), actions=rng.normal(size=(T, 2)),
                                      rewards=rng.normal(size=T), terminations=np.arange(T) == T - 1 if done else np.zeros(T, bool))
                for T, done in ((4, True), (6, False))]
    dataset = types.SimpleNamespace(iterate_episodes=lambda: iter(episodes), action_space=types.SimpleNamespace(shape=(2,)),
                                    env_spec=types.SimpleNamespace(id="Hopper-v5"))
    fake = types.SimpleNamespace(list_local_datasets=lambda: {"mujoco/hopper/medium-v0": {}}, load_dataset=lambda name: dataset)
    monkeypatch.setitem(sys.modules, "minari", fake)
    [info] = minari_store.datasets()
    t = info.load()
    assert len(t) == 10 and t.env_id == "Hopper-v5" and t.name == "mujoco/hopper/medium-v0"
    np.testing.assert_array_equal(t.observations[4:], episodes[1].observations[:-1].astype(np.float32))
    np.testing.assert_array_equal(t.next_observations[:4], episodes[0].observations[1:].astype(np.float32))
    np.testing.assert_array_equal(t.episode_ends, [i in (3, 9) for i in range(10)])
    np.testing.assert_array_equal(t.terminals, [i == 3 for i in range(10)])


# ---------------------------------------------------------------- download deadlines (a local server only)


@pytest.fixture
def trickle_server():
    server = TrickleServer()
    yield server
    server.close()


def _served(monkeypatch, server, mode="trickle", name="hopper-medium-v2"):
    monkeypatch.setitem(d4rl.DATASET_URLS, name, server.url(mode, d4rl.d4rl_filename(name)))


def test_a_trickling_server_hits_the_total_timeout(trickle_server, tmp_path, monkeypatch):
    import time

    _served(monkeypatch, trickle_server)
    t0 = time.monotonic()
    with pytest.raises(UserError, match=r"not complete within the 0.6 s timeout \(--timeout\), \d+ B of 9.8 KiB received"):
        d4rl.download("hopper-medium-v2", dest_dir=tmp_path / "dest", timeout=0.6, stall_timeout=5, progress=False)
    assert time.monotonic() - t0 < 3
    assert not (tmp_path / "dest").exists()  # no temp file, no file under D4RL's name, not the folder it made


def test_a_silent_server_hits_the_stall_timeout(trickle_server, tmp_path, monkeypatch):
    import time

    _served(monkeypatch, trickle_server, "stall")
    t0 = time.monotonic()
    with pytest.raises(UserError, match=r"no data for 0.4 s \(--stall-timeout\) after 100 B of 9.8 KiB"):
        d4rl.download("hopper-medium-v2", dest_dir=tmp_path / "dest", timeout=30, stall_timeout=0.4, progress=False)
    assert time.monotonic() - t0 < 3
    assert not (tmp_path / "dest").exists()


def test_geo_data_fetch_takes_both_timeouts(trickle_server, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from geo_data.cli import main

    _served(monkeypatch, trickle_server)
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    result = CliRunner().invoke(main, ["fetch", "hopper-medium-v2", "--timeout", "0.5", "--stall-timeout", "5", "--no-progress"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "0.5 s timeout" in lines[0], result.output
    result = CliRunner().invoke(main, ["fetch", "hopper-medium-v2", "--timeout", "0"])
    assert result.exit_code == 2 and "timeout must be a finite number of seconds > 0" in result.output
    result = CliRunner().invoke(main, ["fetch", "hopper-medium-v2", "--timeout", "inf"])  # would never end
    assert result.exit_code == 2 and "got inf" in result.output
    assert not list((tmp_path / "d4rl").glob("*"))


def test_the_missing_file_hint_names_generate_only_for_generatable_tasks(isolated_store):
    with pytest.raises(UserError) as info:
        load_dataset("ant-expert-v2")
    message = str(info.value)
    assert "geo-data generate ant-expert`" not in message and "cannot make ant-expert" in message
    assert "hopper-medium-replay" in message  # what it can make


# ---------------------------------------------------------------- geo-data info --plot: filesystem errors


@pytest.mark.parametrize("case", ["read-only", "parent is a file", "full disk"])
def test_info_plot_filesystem_errors_are_one_line(tmp_path, monkeypatch, case):
    import errno
    import os

    from click.testing import CliRunner

    from geo_data.cli import main

    data = write(tmp_path / "toy.hdf5", arrays())
    if case == "read-only":  # chmod cannot make a folder read-only for root: os.open refuses as a read-only mount would
        ro = tmp_path / "ro"
        ro.mkdir()
        real_open = os.open

        def open_(path, flags, *args, **kwargs):
            if os.path.abspath(os.fspath(path)).startswith(str(ro) + os.sep) and flags & os.O_CREAT:
                raise OSError(errno.EROFS, "Read-only file system", os.fspath(path))
            return real_open(path, flags, *args, **kwargs)

        monkeypatch.setattr(os, "open", open_)
        plot, expect = ro / "fig.png", f"error: cannot write {ro / 'fig.png'} (read-only file system); no figure written"
    elif case == "parent is a file":
        (tmp_path / "notes.txt").write_text("x")
        plot, expect = tmp_path / "notes.txt" / "fig.png", f"({tmp_path / 'notes.txt'} is a file, not a folder)"
    else:
        import matplotlib.figure

        def full(self, *args, **kwargs):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", full)
        plot, expect = tmp_path / "out" / "fig.png", f"error: cannot write {tmp_path / 'out' / 'fig.png'} (no space left on the device)"
    result = CliRunner().invoke(main, ["info", str(data), "--plot", str(plot)])
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and expect in errors[0] and "Traceback" not in result.output, result.output
    assert not list(tmp_path.glob("**/*.png")) and not list(tmp_path.glob("**/*.tmp"))

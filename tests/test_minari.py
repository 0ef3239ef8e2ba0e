"""Minari datasets by folder or main_data.hdf5 as well as by id; a missing id names Minari and MINARI_DATASETS_PATH
(issue 21.6). The datasets are written here, tiny, by Minari itself; nothing is downloaded."""
from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from geo_data import UserError, load_dataset, minari_store

T, EPISODES = 6, 3


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def write_tiny(dataset_id: str):
    """EPISODES episodes of T steps: the first terminates, the others are truncated."""
    minari = pytest.importorskip("minari", reason="the minari extra: pip install minari")
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    buffers = [EpisodeBuffer(observations=rng.normal(size=(T + 1, 3)).astype(np.float32),
                             actions=rng.uniform(-1, 1, size=(T, 2)).astype(np.float32), rewards=rng.normal(size=T),
                             terminations=np.arange(T) == T - 1 if e == 0 else np.zeros(T, bool),
                             truncations=np.zeros(T, bool) if e == 0 else np.arange(T) == T - 1, infos={})
               for e in range(EPISODES)]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no env spec: Minari warns that it cannot record one
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, action_space=gym.spaces.Box(-1, 1, (2,)),
            observation_space=gym.spaces.Box(-np.inf, np.inf, (3,)), algorithm_name="random", author="tests",
            author_email="tests@example.org", code_permalink="tests/test_minari.py")


def test_a_minari_dataset_loads_by_id_folder_data_folder_and_main_data_file(store):
    write_tiny("toy/tiny/random-v0")
    folder = store / "toy" / "tiny" / "random-v0"
    by_id = load_dataset("toy/tiny/random-v0")
    assert len(by_id) == EPISODES * T and by_id.terminals.sum() == 1 and by_id.episode_ends.sum() == EPISODES
    assert by_id.obs_dim == 3 and by_id.actions.shape == (EPISODES * T, 2) and by_id.action_kind == "continuous"
    for path in (folder, folder / "data", folder / "data" / "main_data.hdf5", f"{folder}/"):
        t = load_dataset(path)
        assert t.fingerprint == by_id.fingerprint and t.name == "toy/tiny/random-v0"
        assert load_dataset(t.where).fingerprint == t.fingerprint  # config.json's `where` loads it again


def test_a_missing_id_names_minari_and_its_datasets_path_and_downloads_nothing(store, monkeypatch):
    for installed in (True, False):
        if not installed:
            monkeypatch.setitem(sys.modules, "minari", None)  # import minari → ImportError
        with pytest.raises(UserError) as error:
            load_dataset("mujoco/hopper/medium-v0")
        message = str(error.value)
        assert "Minari" in message and "MINARI_DATASETS_PATH" in message and str(store) in message
        assert "no such file or folder" in message and "nothing is downloaded" in message
    assert not store.exists() or not any(store.rglob("main_data.hdf5"))
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    with pytest.raises(UserError, match=r"MINARI_DATASETS_PATH unset: ~/\.minari/datasets"):
        load_dataset("mujoco/hopper/medium-v0")


def test_a_minari_folder_without_the_package_says_what_to_install_and_other_folders_are_refused(tmp_path, monkeypatch):
    data = tmp_path / "hopper-v0" / "data"
    data.mkdir(parents=True)
    (data / "main_data.hdf5").write_bytes(b"")
    (data / "metadata.json").write_text("{}")
    assert minari_store.dataset_folder(tmp_path / "hopper-v0") == data
    assert minari_store.dataset_folder(data / "main_data.hdf5") == data
    monkeypatch.setitem(sys.modules, "minari", None)
    for path in (tmp_path / "hopper-v0", data / "main_data.hdf5"):  # not "not a D4RL dataset"
        with pytest.raises(UserError, match=r"pip install minari, or the extra .*'\.\[minari\]'"):
            load_dataset(path)
    (data / "metadata.json").unlink()
    assert minari_store.dataset_folder(tmp_path / "hopper-v0") is None
    with pytest.raises(UserError, match="a folder that is not a Minari dataset"):
        load_dataset(tmp_path / "hopper-v0")

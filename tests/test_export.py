"""`geo-data export` (issue 47): a dataset's copy with rewards r − P for other libraries. The rewards against an
independent computation and against geo-train's own batch, both layouts read back by this project's loaders and
by h5py / minari as their own, the fingerprint refusal, λ_base rescaling, atomic writes and owned outputs. Tiny
datasets and tables written here (the table by the contract, with P chosen here)."""
from __future__ import annotations

import errno
import json
import math

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_data.cli import main as geo_data
from geo_data.export import penalised_copy
from geo_data.registry import load_dataset
from geo_data.table import write_table

from test_outputs_never_inputs import one_error_line

N, LAMBDA_TABLE = 60, 0.1
D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def dataset_file(path, seed=0, next_observations=True):
    """N rows in 4 episodes: ends at a terminal (row 14), timeouts (rows 29 and 44) and the file's end (a timeout)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(N + 1, 3)).astype(np.float32)
    terminals, timeouts = np.zeros(N, bool), np.zeros(N, bool)
    terminals[14], timeouts[[29, 44, N - 1]] = True, True
    data = {"observations": obs[:-1], "actions": rng.uniform(-1, 1, (N, 2)).astype(np.float32),
            "rewards": rng.normal(1.0, 1.0, N).astype(np.float32), "terminals": terminals, "timeouts": timeouts}
    if next_observations:
        data["next_observations"] = obs[1:]
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            f[key] = value
        f["metadata/env_id"] = "Hopper-v5"
    return path


def table_file(path, dataset, seed=1):
    """A table by the contract for `dataset` (named by its path, as geo-build names a file), with P drawn here (0 at
    every fifth row: unpenalised rows)."""
    t = load_dataset(dataset)
    p = np.random.default_rng(seed).exponential(0.2, len(t)).astype(np.float32)
    p[::5] = 0
    zeros = np.zeros(len(t), np.float32)
    columns = {"knn_distance": zeros, "uncertainty": zeros, "density": zeros, "lambda_adapt": zeros, "penalty": p}
    meta = {"dataset": str(dataset), "dataset_fingerprint": t.fingerprint, "params": {"k": 5, "alpha": 0.3, "lambda_base": LAMBDA_TABLE},
            "stats": {"n": len(t)}, "embedding": {}, "versions": {}}
    return write_table(path, columns, meta)


@pytest.fixture
def inputs(tmp_path):
    data = dataset_file(tmp_path / "toy.hdf5")
    return data, table_file(tmp_path / "toy.parquet", data)


def export(*args):
    return CliRunner().invoke(geo_data, ["export", *map(str, args)])


def expected_rewards(data, table, lambda_base):
    """r − P computed here from the files themselves: P from the Parquet column, scaled by λ/λ_table in float32."""
    with h5py.File(data) as f:
        r = f["rewards"][:].astype(np.float32)
    p = pq.read_table(table).column("penalty").to_numpy()
    if lambda_base is not None:
        p = (p * np.float32(lambda_base / LAMBDA_TABLE)).astype(np.float32)
    return r, p, (r - p).astype(np.float32)


def test_the_cli_asks_for_lambda_base_rather_than_take_the_tables(inputs, tmp_path):
    """geo-train's default λ_base is its task file's, not the table's: a bare export would not be what it trains on."""
    data, table = inputs
    result = export(data, "--penalties", table, "--out", tmp_path / "copy.hdf5")
    assert result.exit_code == 2 and "--lambda-base" in result.output and not (tmp_path / "copy.hdf5").exists()


@pytest.mark.parametrize("lambda_base", [LAMBDA_TABLE, 0.3, 0.0])
def test_the_rewards_are_r_minus_p_in_float32_at_the_lambda_base_asked(inputs, tmp_path, lambda_base):
    data, table = inputs
    out = tmp_path / "copy.hdf5"
    result = export(data, "--penalties", table, "--out", out, "--lambda-base", lambda_base)
    assert result.exit_code == 0, result.output
    r, p, expected = expected_rewards(data, table, lambda_base)
    with h5py.File(out) as f:
        assert f["rewards"].dtype == np.float32 and np.array_equal(f["rewards"][:], expected)
        assert np.array_equal(f["infos/raw_rewards"][:], r) and np.array_equal(f["infos/penalties"][:], p)
        meta = {key: f["metadata"][key][()] for key in f["metadata"]}
    assert meta["geo.lambda_base"] == lambda_base
    footer = pq.read_schema(table).metadata
    assert meta["geo.dataset_fingerprint"].decode() == json.loads(footer[b"geo.dataset_fingerprint"])
    assert json.loads(meta["geo.params"]) == json.loads(footer[b"geo.params"])  # as built, λ_base the table's own
    returns = [r[0:15].sum(dtype=np.float64), r[15:30].sum(dtype=np.float64), r[30:45].sum(dtype=np.float64), r[45:].sum(dtype=np.float64)]
    assert math.isclose(meta["geo.raw_return_min"], min(returns)) and math.isclose(meta["geo.raw_return_max"], max(returns))
    assert f"lambda_base {meta['geo.lambda_base']:g}" in result.output
    if lambda_base == 0.0:
        assert np.array_equal(expected, r)


@pytest.mark.parametrize("normalize", [False, True])
def test_the_copy_is_what_geo_train_trains_on_and_c_scales_the_whole_reward(inputs, tmp_path, normalize):
    """geo-train's own batch at every row: r − P itself (c = 1), or c·(r − P) with c from the copy's raw returns."""
    import torch

    from trainer import TrainConfig
    from trainer.replay import DeviceReplay
    from trainer.setup import prepare

    data, table = inputs
    out = penalised_copy(data, table, tmp_path / "copy.hdf5", lambda_base=0.3)
    setup = prepare(TrainConfig(penalties=str(table), lambda_base=0.3, env="none",
                                overrides=("common.normalize_reward=true",) if normalize else ()))
    replay = DeviceReplay(setup.transitions, "cpu", setup.penalty, setup.reward_scale, setup.settings.scale_penalty)
    trained = replay.gather(torch.arange(N)[None]).rewards[0].numpy()
    with h5py.File(out) as f:
        rewards, low, high = f["rewards"][:], f["metadata/geo.raw_return_min"][()], f["metadata/geo.raw_return_max"][()]
    c = setup.settings.max_episode_steps / (high - low) if normalize else 1.0
    assert setup.reward_scale == c
    assert np.array_equal(trained, (np.float32(c) * rewards).astype(np.float32))


def test_a_table_of_another_dataset_is_refused_in_one_line_and_nothing_is_written(inputs, tmp_path):
    data, table = inputs
    other = dataset_file(tmp_path / "other.hdf5", seed=5)
    line = one_error_line(export(other, "--penalties", table, "--lambda-base", "0.3", "--out", tmp_path / "copy.hdf5"), "fingerprint")
    assert "rebuild it with geo-build" in line and str(other) in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.hdf5", "toy.hdf5", "toy.parquet"]


@pytest.mark.parametrize("value", ["-1", "nan", "inf"])
def test_a_bad_lambda_base_is_one_error_line(inputs, tmp_path, value):
    data, table = inputs
    one_error_line(export(data, "--penalties", table, "--lambda-base", value, "--out", tmp_path / "c.hdf5"), "finite number >= 0")
    assert not (tmp_path / "c.hdf5").exists()


def test_a_lambda_base_that_overflows_float32_or_a_name_of_another_format_is_one_error_line(inputs, tmp_path):
    data, table = inputs
    one_error_line(export(data, "--penalties", table, "--lambda-base", "1e38", "--out", tmp_path / "c.hdf5"),
                   "makes the penalty overflow float32")  # r − P would be −inf and NaN, written and exit 0
    one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--out", tmp_path / "c.csv"),
                   "name it .hdf5 or .h5")
    assert not list(tmp_path.glob("c.*"))


def test_the_d4rl_copy_reads_as_d4rls_keys_and_in_this_projects_loader(inputs, tmp_path):
    data, table = inputs
    out = penalised_copy(data, table, tmp_path / "copy.hdf5")
    source, copy = load_dataset(data), load_dataset(out)
    with h5py.File(out) as f:
        assert set(D4RL_KEYS) <= set(f) and f["metadata/env_id"][()] == b"Hopper-v5"
        assert f["terminals"].dtype == bool and np.array_equal(f["timeouts"][:], source.episode_ends & ~source.terminals)
        assert all(len(f[key]) == N for key in D4RL_KEYS)
    for key in ("observations", "actions", "next_observations", "terminals", "episode_ends"):
        assert np.array_equal(getattr(copy, key), getattr(source, key)), key
    _, _, expected = expected_rewards(data, table, None)
    assert np.array_equal(copy.rewards, expected) and copy.env_id == "Hopper-v5"
    assert np.array_equal(copy.extras["infos/raw_rewards"], source.rewards)
    named = penalised_copy(None, table, tmp_path / "named.hdf5")  # the dataset the table names
    assert np.array_equal(load_dataset(named).rewards, copy.rewards)


def test_a_file_without_next_observations_is_copied_row_for_row_as_the_table_keys_it(tmp_path):
    """D4RL's loader drops a time-limit row without a successor: the copy holds the rows the table has, s' stored."""
    data = dataset_file(tmp_path / "toy.hdf5", next_observations=False)
    table = table_file(tmp_path / "toy.parquet", data)
    source = load_dataset(data)
    assert len(source) < N
    copy = load_dataset(penalised_copy(data, table, tmp_path / "copy.hdf5"))
    assert len(copy) == len(source) == pq.read_metadata(table).num_rows
    assert np.array_equal(copy.next_observations, source.next_observations) and np.array_equal(copy.episode_ends, source.episode_ends)


def test_the_minari_copy_reads_in_this_projects_loader_and_in_minari(inputs, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari", reason="the minari extra: pip install minari")
    from minari.dataset.minari_dataset import MinariDataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    data, table = inputs
    out = tmp_path / "store" / "geo" / "toy-penalised-v0"
    result = export(data, "--penalties", table, "--format", "minari", "--lambda-base", "0.3", "--out", out)
    assert result.exit_code == 0, result.output
    r, p, expected = expected_rewards(data, table, 0.3)
    source = load_dataset(data)
    for copy in (load_dataset(out), load_dataset("geo/toy-penalised-v0")):  # by folder, and by id in Minari's store
        assert copy.name == "geo/toy-penalised-v0" and copy.metadata["env_id"] == "Hopper-v5"
        assert np.array_equal(copy.rewards, expected) and copy.rewards.dtype == np.float32
        for key in ("observations", "actions", "next_observations", "terminals", "episode_ends"):
            assert np.array_equal(getattr(copy, key), getattr(source, key)), key
    dataset = MinariDataset(out / "data")
    episodes = list(dataset.iterate_episodes())
    assert [len(e) for e in episodes] == [15, 15, 15, 15] and [bool(e.terminations[-1]) for e in episodes] == [True, False, False, False]
    assert np.array_equal(np.concatenate([e.infos["raw_rewards"][1:] for e in episodes]), r)
    assert np.array_equal(np.concatenate([e.infos["penalties"][1:] for e in episodes]), p)
    meta = dataset.storage.metadata
    assert meta["geo.lambda_base"] == 0.3 and meta["geo.params"]["lambda_base"] == LAMBDA_TABLE
    assert meta["geo.dataset_fingerprint"] == source.fingerprint and minari.__version__ == meta["minari_version"]


def test_a_minari_copy_needs_each_next_observation_to_be_the_next_rows(tmp_path):
    pytest.importorskip("minari", reason="the minari extra: pip install minari")
    data = dataset_file(tmp_path / "toy.hdf5")
    with h5py.File(data, "a") as f:
        f["next_observations"][3] += 1.0  # row 3's successor is not row 4
    table = table_file(tmp_path / "toy.parquet", data)
    line = one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--format", "minari", "--out", tmp_path / "m-v0"), "row 3's next observation")
    assert "--format d4rl" in line and not (tmp_path / "m-v0").exists()


def test_an_export_replaces_only_its_own_copies(inputs, tmp_path):
    data, table = inputs
    mine = tmp_path / "mine.hdf5"
    dataset_file(mine, seed=9)  # the user's own HDF5 dataset: not an input here, and not a copy
    with h5py.File(mine, "a") as f:
        f["metadata/policy/fc0/weight"] = np.ones((4, 3))  # as D4RL's files keep their behaviour policy
    (tmp_path / "notes.txt").write_text("mine\n")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "x").write_text("mine\n")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for out, fmt, said in ((mine, "d4rl", "geo-data export did not write"), (tmp_path / "notes.txt", "d4rl", "name it .hdf5"),
                           (tmp_path / "folder", "minari", "geo-data export did not write")):
        one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--format", fmt, "--out", out), said)
    for out in (data, table):
        one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--out", out), "an input of this command")
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    out = tmp_path / "copy.hdf5"
    assert export(data, "--penalties", table, "--lambda-base", "0.3", "--out", out).exit_code == 0
    assert export(data, "--penalties", table, "--lambda-base", "0.5", "--out", out).exit_code == 0  # its own: replaced
    with h5py.File(out) as f:
        assert np.array_equal(f["rewards"][:], expected_rewards(data, table, 0.5)[2])
    with h5py.File(out, "a") as f:  # a copy whose JSON metadata was edited: no longer known for ours, kept, one line
        del f["metadata/geo.params"]
        f["metadata/geo.params"] = "{not json"
    edited = out.read_bytes()
    one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--out", out), "geo-data export did not write")
    assert out.read_bytes() == edited


def test_a_failed_write_leaves_the_earlier_copy_and_no_temp_file(inputs, tmp_path, monkeypatch):
    data, table = inputs
    out = penalised_copy(data, table, tmp_path / "copy.hdf5")
    before = out.read_bytes()
    real = h5py.Group.create_dataset

    def full_disk(self, name, *args, **kwargs):
        if name == "infos/penalties":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", full_disk)
    with pytest.raises(UserError, match="no space left on the device"):
        penalised_copy(data, table, out, lambda_base=0.5)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["copy.hdf5", "toy.hdf5", "toy.parquet"]


def test_a_failed_minari_write_leaves_the_earlier_folder_and_stale_temp_folders_go(inputs, tmp_path, monkeypatch):
    pytest.importorskip("minari", reason="the minari extra: pip install minari")
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    data, table = inputs
    out = penalised_copy(data, table, tmp_path / "m-v0", format="minari")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    stale = tmp_path / f".m-v0.{2**22 + 12345}.abcd.tmp"  # a killed writer's: its pid runs no more
    (stale / "data").mkdir(parents=True)

    def full_disk(self, episodes):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(HDF5Storage, "update_episodes", full_disk)
    with pytest.raises(UserError, match="no space left on the device"):
        penalised_copy(data, table, out, lambda_base=0.5, format="minari")
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m-v0", "toy.hdf5", "toy.parquet"]
    monkeypatch.undo()
    penalised_copy(data, table, out, lambda_base=0.5, format="minari")  # its own folder: replaced whole
    assert np.array_equal(load_dataset(out).rewards, expected_rewards(data, table, 0.5)[2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m-v0", "toy.hdf5", "toy.parquet"]


def test_a_copy_under_d4rls_file_name_is_not_taken_for_d4rls_dataset(inputs, tmp_path, monkeypatch):
    data, table = inputs
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    penalised_copy(data, table, tmp_path / "d4rl" / "hopper_medium_replay-v2.hdf5")
    with pytest.raises(UserError, match="is a penalised copy .*not D4RL's hopper-medium-replay-v2"):
        load_dataset("hopper-medium-replay-v2")
    by_path = load_dataset(tmp_path / "d4rl" / "hopper_medium_replay-v2.hdf5")  # by its path it loads,
    assert len(by_path) == N and by_path.name == "hopper_medium_replay-v2"  # named by its file, not as D4RL's


def test_every_flag_of_export_has_help():
    command = geo_data.commands["export"]
    assert command.help and all(option.help for option in command.params if option.param_type_name == "option")


def test_a_minari_copy_without_the_extra_says_what_to_install(inputs, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "minari", None)  # import minari → ImportError
    data, table = inputs
    one_error_line(export(data, "--penalties", table, "--lambda-base", "0.3", "--format", "minari", "--out", tmp_path / "m-v0"), "pip install minari")
    assert not (tmp_path / "m-v0").exists()


def discrete_inputs(tmp_path):
    """A 5-action discrete dataset of N rows (an index per row, as icu-sepsis-v2's) and a table of it."""
    from geo_data.transitions import Transitions

    rng = np.random.default_rng(2)
    obs = rng.normal(size=(N + 1, 4)).astype(np.float32)
    data = Transitions(observations=obs[:-1], actions=rng.integers(0, 5, N), rewards=rng.normal(size=N),
                       next_observations=obs[1:], terminals=np.arange(N) % 20 == 19, episode_ends=np.arange(N) % 20 == 19,
                       name="toy-discrete", action_kind="discrete", n_actions=5, action_encoding="index")  # fmt: skip
    p = rng.exponential(0.1, N).astype(np.float32)
    zeros = np.zeros(N, np.float32)
    table = write_table(tmp_path / "d.parquet", {"knn_distance": zeros, "uncertainty": zeros, "density": zeros,
                                                  "lambda_adapt": zeros, "penalty": p},
                        {"dataset": "toy-discrete", "dataset_fingerprint": data.fingerprint, "params": {"lambda_base": 0.1},
                         "stats": {"n": N}, "embedding": {}, "versions": {}})  # fmt: skip
    return data, table, p


def test_a_discrete_dataset_keeps_its_action_kind_in_minaris_layout(tmp_path):
    pytest.importorskip("minari", reason="the minari extra: pip install minari")
    data, table, p = discrete_inputs(tmp_path)
    copy = load_dataset(penalised_copy(data, table, tmp_path / "d-v0", format="minari"))
    assert copy.action_kind == "discrete" and copy.n_actions == 5 and np.array_equal(copy.actions, data.actions)
    assert np.array_equal(copy.rewards, (data.rewards - p).astype(np.float32))


def test_a_discrete_dataset_has_no_d4rl_layout_copy(tmp_path):
    """D4RL's layout has no place for an action kind: written [N], no loader read it back ("actions must be 2-D");
    as one continuous column, a tanh actor could not reach its indices and its split was lost. Refused, nothing
    written, naming the layout that keeps them."""
    data, table, _ = discrete_inputs(tmp_path)
    with pytest.raises(UserError, match="its actions are discrete.*use --format minari"):
        penalised_copy(data, table, tmp_path / "d.hdf5")
    assert not (tmp_path / "d.hdf5").exists()


@pytest.mark.parametrize("layout", ["d4rl", "minari"])
def test_a_penalised_copy_never_takes_a_second_penalty(inputs, tmp_path, layout):
    """The copy's rewards are r − P: a table built from it, a table subtracted from it, or a re-export would count P
    twice; each is refused in one line, in either layout (Minari's loader once dropped the copy's geo.* keys, and all
    three went through). IQL on the copy itself (other libraries' use) trains, its config.json saying what the data
    is, and geo-data info says its returns are of r − P."""
    from penalty_builder import build_table
    from trainer import TrainConfig, train

    if layout == "minari":
        pytest.importorskip("minari", reason="the minari extra: pip install minari")
    data, table = inputs
    copy = penalised_copy(data, table, tmp_path / ("copy.hdf5" if layout == "d4rl" else "copy-v0"), lambda_base=0.3,
                          format=layout)
    for attempt, doing in ((lambda: build_table(str(copy), out=tmp_path / "c.parquet", progress=False), "a penalty table of it"),
                           (lambda: train(TrainConfig(dataset=str(copy), penalties=str(table), env="none", steps=2,
                                                      out=str(tmp_path / "run0"), progress=False)), "--penalties"),
                           (lambda: penalised_copy(str(copy), table, tmp_path / "re.hdf5"), "exporting it")):
        with pytest.raises(UserError, match=f"is a penalised copy .*; {doing}.* would subtract the penalty twice"):
            attempt()
    assert not any((tmp_path / name).exists() for name in ("c.parquet", "run0", "re.hdf5"))
    run = train(TrainConfig(dataset=str(copy), algo="iql", env="none", steps=2, seeds=(0,), out=str(tmp_path / "iql"),
                            progress=False))
    recorded = json.loads((run / "config.json").read_text())["dataset"]["penalised_copy"]
    assert recorded["lambda_base"] == 0.3 and recorded["dataset"] == load_dataset(data).name
    info = CliRunner().invoke(geo_data, ["info", str(copy)])
    assert info.exit_code == 0 and "penalised copy (geo-data export) of" in info.output and "of r − P" in info.output


def test_a_minari_copy_gives_back_the_datasets_side_arrays_and_description(inputs, tmp_path):
    """Minari's fields hold no per-row side arrays and no dataset metadata: the copy keeps them (step infos, entry 0
    the reset's; geo.source_metadata), so a D4RL file's infos/* and its reference returns come back with their names."""
    pytest.importorskip("minari", reason="the minari extra: pip install minari")
    data, table = inputs
    qpos = np.random.default_rng(5).normal(size=(N, 2)).astype(np.float32)
    with h5py.File(data, "a") as f:
        f["infos/qpos"], f["infos/flag"] = qpos, np.arange(N) % 3 == 0
        f["metadata/ref_min_score"], f["metadata/ref_max_score"] = -20.0, 3000.0
    table = table_file(tmp_path / "toy2.parquet", data)
    copy = load_dataset(penalised_copy(data, table, tmp_path / "toy-v0", lambda_base=0.3, format="minari"))
    assert set(copy.extras) == {"infos/qpos", "infos/flag"} and np.array_equal(copy.extras["infos/qpos"], qpos)
    assert np.array_equal(copy.extras["infos/flag"], np.arange(N) % 3 == 0)
    assert copy.metadata["ref_min_score"] == -20.0 and copy.metadata["ref_max_score"] == 3000.0
    assert copy.penalised_copy and copy.metadata["env_id"] == "Hopper-v5"


def test_a_sepsis_copy_in_minaris_layout_keeps_its_patient_split_and_its_evaluation(tmp_path):
    """icu-sepsis-v2 can be copied only in Minari's layout: without its split the copy trained on the held-out test
    patients, without its "mdp" it was read as a MuJoCo dataset and the sepsis evaluation never ran."""
    pytest.importorskip("minari", reason="the minari extra: pip install minari")
    from geo_data.sepsis import sample_icu_sepsis
    from trainer import TrainConfig, train

    source = sample_icu_sepsis(n_patients=60, seed=0)
    p = np.random.default_rng(3).exponential(0.05, len(source)).astype(np.float32)
    zeros = np.zeros(len(source), np.float32)
    table = write_table(tmp_path / "s.parquet", {"knn_distance": zeros, "uncertainty": zeros, "density": zeros,
                                                  "lambda_adapt": zeros, "penalty": p},
                        {"dataset": source.name, "dataset_fingerprint": source.fingerprint, "params": {"lambda_base": 0.1},
                         "stats": {"n": len(source)}, "embedding": {}, "versions": {}})  # fmt: skip
    copy = load_dataset(penalised_copy(source, table, tmp_path / "sepsis-penalised-v0", format="minari"))
    assert set(copy.extras) == set(source.extras)
    for key, value in source.extras.items():
        assert np.array_equal(copy.extras[key], value) and copy.extras[key].dtype == value.dtype, key
    assert np.array_equal(copy.training_rows(), source.training_rows()) and len(copy.training_rows()) < len(copy)
    assert copy.domain == "sepsis" and copy.action_encoding == source.action_encoding == "dose-levels-5x5"
    assert copy.env_id == source.env_id and copy.metadata["mdp"] == "icu-sepsis"
    run = train(TrainConfig(dataset=str(tmp_path / "sepsis-penalised-v0"), algo="iql", steps=4, eval_every=4, seeds=(0,),
                            out=str(tmp_path / "run"), progress=False))
    summary = json.loads((run / "summary.json").read_text())
    assert "survival" in json.dumps(summary), summary  # the sepsis evaluator scored it

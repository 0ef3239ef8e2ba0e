"""geo-build as a user runs it: a summary on success; on every bad input one `error:` line on
stderr, a non-zero exit, no traceback and no output file."""
import subprocess
import sys
import urllib.error

import h5py
import numpy as np
import pytest

from geo_data import d4rl
from geo_data.table import read_table
from penalty_builder import cli
from fs_faults import read_only

N = 300


def d4rl_file(path, n=N, seed=0, **changes):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 3)).astype(np.float32)
    data = {"observations": obs[:-1], "next_observations": obs[1:], "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32), "terminals": np.zeros(n, bool), "timeouts": np.arange(n) % 100 == 99}
    data.update(changes)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


def run(capsys, *args):
    with pytest.raises(SystemExit) as info:
        cli.main(list(args))
        raise SystemExit(0)
    out, err = capsys.readouterr()
    return info.value.code, out, err


def test_build_prints_a_summary_and_writes_table_and_index(tmp_path, capsys):
    data = d4rl_file(tmp_path / "toy.hdf5")
    code, out, err = run(capsys, "--dataset", str(data), "--k", "5", "--out", str(tmp_path / "out" / "t.parquet"), "--quiet")
    assert code == 0 and out.strip() == str(tmp_path / "out" / "t.parquet")
    table = read_table(tmp_path / "out" / "t.parquet")
    assert len(table) == N and table.meta["params"]["k"] == 5 and (tmp_path / "out" / "t.faiss").is_file()

    code, out, err = run(capsys, "--dataset", str(data), "--out", str(tmp_path / "s.parquet"), "--lambda-base", "0.5")
    assert code == 0
    for text in (f"N = {N}", "tau", "sigma_MAD", "penalised 70.0 %", "p50", "p99", "seconds", "search", "s.parquet", "s.faiss"):
        assert text in out, text
    assert "vs exact" not in out  # an exact search has nothing to check

    code, out, err = run(capsys, "--dataset", str(data), "--index", "ivf", "--nlist", "4", "--nprobe", "1",
                         "--out", str(tmp_path / "ivf.parquet"))
    check = read_table(tmp_path / "ivf.parquet").meta["stats"]["index_check"]
    assert code == 0 and f"vs exact  {N:,} rows searched again exactly: Ũ the same on {100 * check['rows_exact']:.1f} %" in out


def test_degenerate_spread_prints_a_warning_line(tmp_path, capsys):
    obs = np.repeat(np.random.default_rng(0).normal(size=(40, 3)), 5, axis=0).astype(np.float32)
    obs[:60] += np.random.default_rng(1).normal(size=(60, 3)).astype(np.float32) * 3
    n = len(obs)
    data = d4rl_file(tmp_path / "dup.hdf5", n=n, observations=obs, next_observations=obs, actions=np.zeros((n, 1), np.float32))
    code, out, err = run(capsys, "--dataset", str(data), "--k", "3", "--out", str(tmp_path / "d.parquet"))
    assert code == 0
    said = [line for line in err.splitlines() if "warning" in line.lower()]
    assert len(said) == 1 and said[0].startswith("warning: ") and "Traceback" not in err
    assert "DegenerateSpreadWarning" not in err and ".py:" not in err  # words, not Python's file:line form


def _truncated(path):
    d4rl_file(path, n=5000)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    return path


def _not_hdf5(path):
    path.write_text("not hdf5\n")
    return path


BAD_FILES = {
    "missing file": lambda p: p,
    "not HDF5": _not_hdf5,
    "truncated": _truncated,
    "missing keys": lambda p: d4rl_file(p, rewards=None),
    "ragged lengths": lambda p: d4rl_file(p, terminals=np.zeros(N - 7, bool)),
    "NaN": lambda p: d4rl_file(p, rewards=np.full(N, np.nan, np.float32)),
    "inf": lambda p: d4rl_file(p, observations=np.full((N, 3), np.inf, np.float32)),
    "wrong shape": lambda p: d4rl_file(p, actions=np.zeros((N, 2, 2), np.float32)),
    "obs dim 0": lambda p: d4rl_file(p, observations=np.zeros((N, 0), np.float32), next_observations=np.zeros((N, 0), np.float32)),
    "action dim 0": lambda p: d4rl_file(p, actions=np.zeros((N, 0), np.float32)),
}


def assert_one_error_line(code, out, err, tmp_path, expect=""):
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and expect in lines[0], err
    assert "Traceback" not in err + out
    assert not list(tmp_path.glob("**/*.parquet")) and not list(tmp_path.glob("**/*.faiss")) and not list(tmp_path.glob("**/*.tmp"))


@pytest.mark.parametrize("problem", list(BAD_FILES))
def test_bad_dataset_files(tmp_path, capsys, problem):
    path = BAD_FILES[problem](tmp_path / "bad.hdf5")
    code, out, err = run(capsys, "--dataset", str(path), "--out", str(tmp_path / "o.parquet"))
    assert_one_error_line(code, out, err, tmp_path, expect=str(path))


@pytest.mark.parametrize("args, expect", [
    (["--k", "0"], "k must satisfy"), (["--k", str(N)], "k must satisfy"), (["--k", "many"], "'many' is not a valid integer"),
    (["--alpha", "0"], "alpha"), (["--alpha", "1.5"], "alpha"), (["--lambda-base", "-1"], "lambda_base"),
    (["--lambda-base", "nan"], "lambda_base"), (["--epsilon", "-1"], "epsilon"), (["--index", "hnsw"], "--index"),
    (["--index", "ivf", "--nlist", "0"], "nlist"), (["--nprobe", "0"], "nprobe"), (["--bogus"], "No such option"),
])
def test_bad_parameters(tmp_path, capsys, args, expect):
    data = d4rl_file(tmp_path / "toy.hdf5")
    code, out, err = run(capsys, "--dataset", str(data), "--out", str(tmp_path / "o.parquet"), *args)
    assert_one_error_line(code, out, err, tmp_path, expect)


def test_unknown_dataset_name_and_missing_option(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_one_error_line(*run(capsys, "--dataset", "hoppr-medium-replay-v2"), tmp_path, "unknown dataset 'hoppr-medium-replay-v2'")
    assert_one_error_line(*run(capsys, "--dataset", "nowhere/x.hdf5"), tmp_path, "no such file")
    assert_one_error_line(*run(capsys), tmp_path, "--dataset")


def test_d4rl_name_offline_says_where_to_put_the_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("D4RL_DATASET_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "datasets"))

    def offline(*args, **kwargs):
        raise urllib.error.URLError("[Errno -2] Name or service not known")

    monkeypatch.setattr(d4rl.urllib.request, "urlopen", offline)
    code, out, err = run(capsys, "--dataset", "hopper-medium-replay-v2", "--k", "10", "--alpha", "0.3")
    assert_one_error_line(code, out, err, tmp_path, "hopper_medium_replay-v2.hdf5")
    for text in (str(tmp_path / ".d4rl" / "datasets"), "geo-data fetch hopper-medium-replay-v2",
                 "geo-data generate hopper-medium-replay --rule d4rl-size", "hopper-medium-replay-d4rlsize-gen"):
        assert text in err


def test_console_entry_point_in_a_fresh_process(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    ok = subprocess.run([sys.executable, "-m", "penalty_builder.cli", "--dataset", str(data), "--out", str(tmp_path / "a.parquet"),
                         "--quiet"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and (tmp_path / "a.parquet").is_file(), ok.stderr
    bad = subprocess.run([sys.executable, "-m", "penalty_builder.cli", "--dataset", str(data), "--alpha", "2", "--out",
                          str(tmp_path / "b.parquet")], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and bad.stderr.startswith("error:") and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b.parquet").exists()
    help_text = subprocess.run([sys.executable, "-m", "penalty_builder.cli", "--help"], capture_output=True, text=True, timeout=120).stdout
    for option in ("--dataset", "--k", "--alpha", "--lambda-base", "--epsilon", "--index", "--nlist", "--nprobe", "--out", "--quiet"):
        assert option in help_text
    assert "default: 10" in help_text and "default: 0.3" in help_text


def test_d4rl_name_exactly_as_the_issue_writes_it(tmp_path, capsys, monkeypatch):
    """`geo-build --dataset hopper-medium-replay-v2 --k 10 --alpha 0.3` with D4RL's file in $D4RL_DATASET_DIR."""
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "d4rl"
    store.mkdir()
    monkeypatch.setenv("D4RL_DATASET_DIR", str(store))
    d4rl_file(store / "hopper_medium_replay-v2.hdf5")
    code, out, err = run(capsys, "--dataset", "hopper-medium-replay-v2", "--k", "10", "--alpha", "0.3")
    assert code == 0, err
    table = read_table(tmp_path / "artifacts" / "hopper-medium-replay-v2-k10-a0.3.parquet")
    assert len(table) == N and table.meta["dataset"] == "hopper-medium-replay-v2"
    assert table.meta["params"]["k"] == 10 and table.meta["params"]["alpha"] == 0.3
    assert (tmp_path / "artifacts" / "hopper-medium-replay-v2-k10-a0.3.faiss").is_file()


def _symlink_to(data):
    (data.parent / "link").symlink_to(data)
    return data.parent / "link"


OUTS_THAT_LOSE_DATA = {  # --out, from the dataset's path → what the error says
    "the dataset itself": (lambda data: data, "the input dataset"),
    "the dataset by another spelling": (lambda data: data.parent / "." / "out" / ".." / data.name, "the input dataset"),
    "a symlink to the dataset": (_symlink_to, "the input dataset"),
    "a .faiss table, its own index": (lambda data: data.parent / "x.faiss", "FAISS index"),
}


@pytest.mark.parametrize("case", list(OUTS_THAT_LOSE_DATA))
def test_an_output_that_is_an_input_is_refused_before_any_work(tmp_path, capsys, monkeypatch, case):
    data = d4rl_file(tmp_path / "toy.hdf5")
    before = data.read_bytes()
    make_out, expect = OUTS_THAT_LOSE_DATA[case]
    monkeypatch.setattr(cli.B, "_load", lambda *a: pytest.fail("loaded the dataset before checking --out"))
    assert_one_error_line(*run(capsys, "--dataset", str(data), "--out", str(make_out(data))), tmp_path, expect)
    assert data.read_bytes() == before


def test_an_output_that_is_a_registered_datasets_file_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "d4rl"
    store.mkdir()
    monkeypatch.setenv("D4RL_DATASET_DIR", str(store))
    data = d4rl_file(store / "hopper_medium_replay-v2.hdf5")
    before = data.read_bytes()
    assert_one_error_line(*run(capsys, "--dataset", "hopper-medium-replay-v2", "--out", str(data)), tmp_path,
                          "the input dataset")
    assert data.read_bytes() == before


def test_the_table_records_the_sha256_of_the_index_written_beside_it(tmp_path, capsys):
    import hashlib

    data = d4rl_file(tmp_path / "toy.hdf5")
    code, out, err = run(capsys, "--dataset", str(data), "--k", "5", "--out", str(tmp_path / "t.parquet"), "--quiet")
    assert code == 0, err
    params = read_table(tmp_path / "t.parquet").meta["params"]
    assert params["index_file"] == "t.faiss"
    assert params["index_sha256"] == hashlib.sha256((tmp_path / "t.faiss").read_bytes()).hexdigest()
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))


# ---------------------------------------------------------------- filesystem errors (issue 13, item 5) and debris (item 9)


def _no_build(monkeypatch):
    from penalty_builder import build

    def fail(*args, **kwargs):
        raise AssertionError("the build ran although the output cannot be written")

    monkeypatch.setattr(build, "build_penalties", fail)


@pytest.mark.parametrize("where", ["file", "folder", "missing subfolder"])
def test_a_read_only_out_is_refused_before_the_build(tmp_path, capsys, monkeypatch, where):
    data = d4rl_file(tmp_path / "toy.hdf5")
    ro = tmp_path / "ro"
    ro.mkdir()
    out = {"file": ro / "t.parquet", "folder": f"{ro}/", "missing subfolder": ro / "sub" / "t.parquet"}[where]
    read_only(monkeypatch, ro)
    _no_build(monkeypatch)
    code, out_, err = run(capsys, "--dataset", str(data), "--out", str(out))
    assert code == 2
    assert_one_error_line(code, out_, err, tmp_path, f"cannot write {str(out).rstrip('/')} (read-only file system)")
    assert list(ro.iterdir()) == []


def test_an_out_under_a_file_is_refused_before_the_build(tmp_path, capsys, monkeypatch):
    data = d4rl_file(tmp_path / "toy.hdf5")
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file, not a folder\n")
    _no_build(monkeypatch)
    for out in (blocker / "t.parquet", blocker / "deeper" / "t.parquet", f"{blocker}/"):
        code, out_, err = run(capsys, "--dataset", str(data), "--out", str(out))
        assert code == 2
        assert_one_error_line(code, out_, err, tmp_path, f"({blocker} is a file, not a folder)")
    assert blocker.read_text() == "a file, not a folder\n"


def test_an_index_path_that_is_a_folder_is_refused_before_the_build(tmp_path, capsys, monkeypatch):
    data = d4rl_file(tmp_path / "toy.hdf5")
    (tmp_path / "t.faiss").mkdir()
    _no_build(monkeypatch)
    code, out, err = run(capsys, "--dataset", str(data), "--out", str(tmp_path / "t.parquet"))
    assert code == 2 and err.strip() == f"error: cannot write {tmp_path / 't.faiss'} (it is a folder); nothing was built"


def test_too_little_free_space_is_refused_before_the_build(tmp_path, capsys, monkeypatch):
    import collections

    from penalty_builder import build

    data = d4rl_file(tmp_path / "toy.hdf5")
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(build.shutil, "disk_usage", lambda path: usage(10 << 20, 10 << 20, 4096))
    _no_build(monkeypatch)
    code, out, err = run(capsys, "--dataset", str(data), "--out", str(tmp_path / "t.parquet"))
    assert_one_error_line(code, out, err, tmp_path, "no space left on the device: about 1.0 MiB needed")


@pytest.mark.parametrize("writer", ["table", "index"])
def test_a_full_disk_during_the_write_is_one_line_and_keeps_the_earlier_output(tmp_path, capsys, monkeypatch, writer):
    import errno

    from geo_data import table as table_module
    from penalty_builder import build

    data = d4rl_file(tmp_path / "toy.hdf5")
    out = tmp_path / "out" / "t.parquet"
    assert run(capsys, "--dataset", str(data), "--out", str(out), "--quiet")[0] == 0
    before = {p.name: p.read_bytes() for p in out.parent.iterdir()}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if writer == "table":
        monkeypatch.setattr(table_module.pq, "write_table", full)
        expect = f"error: cannot write {out} (no space left on the device)"
    else:
        def faiss_full(index, path):
            raise RuntimeError("Error in void faiss::write_index(...) at impl/index_write.cpp:822: "
                               "Error: 'ret == (1)' failed: write error in t.faiss: 0 != 1 (No space left on device)")
        monkeypatch.setattr(build.faiss, "write_index", faiss_full)
        expect = f"error: cannot write {out.with_suffix('.faiss')} (the FAISS index write failed:"
    code, out_, err = run(capsys, "--dataset", str(data), "--out", str(out), "--lambda-base", "0.5", "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith(expect), err
    assert "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before  # no temp file, the old table and index intact


def test_temp_files_of_a_killed_writer_are_cleaned_on_the_next_write(tmp_path, capsys):
    import os
    import subprocess
    import time

    data = d4rl_file(tmp_path / "toy.hdf5")
    out = tmp_path / "out" / "t.parquet"
    out.parent.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)  # a pid that ran and is gone
    stale = [out.parent / f".t.parquet.{dead_pid}.abc123.tmp", out.parent / f".t.faiss.{dead_pid}.x_9.tmp"]
    old = out.parent / ".t.parquet.k2j3h4.tmp"  # an older writer's name, no pid: stale after a minute untouched
    live = [out.parent / f".t.parquet.{os.getpid()}.zz.tmp", out.parent / ".t.parquet.fresh1.tmp"]
    other = [out.parent / ".other.parquet.123.ab.tmp", out.parent / "notes.tmp"]
    for p in stale + [old] + live + other:
        p.write_bytes(b"partial")
    os.utime(old, (time.time() - 120, time.time() - 120))
    os.utime(other[0], (time.time() - 120, time.time() - 120))
    assert run(capsys, "--dataset", str(data), "--out", str(out), "--quiet")[0] == 0
    left = {p.name for p in out.parent.iterdir()}
    assert left == {"t.parquet", "t.faiss", *(p.name for p in live + other)}

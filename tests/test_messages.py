"""What the CLIs say when something is off: warnings as one `warning:` line in words, and an error for a missing D4RL
file that names what this checkout has (the committed regeneration) before what it would take to get D4RL's."""
from __future__ import annotations

import warnings

import pytest

from geo_common.errors import one_line_warnings


def test_a_warning_inside_a_cli_is_one_line_in_words(capsys):
    with one_line_warnings():
        warnings.warn("first line\nsecond line", UserWarning)
    err = capsys.readouterr().err
    assert err == "warning: first line second line\n"
    assert warnings.showwarning is not None and warnings.showwarning.__module__ == "warnings"  # Python's own, restored


def test_geo_train_says_no_ood_signal_in_one_line(tmp_path, capsys):
    from penalty_builder.build import build_table
    from test_geo_train import collected_hopper
    from trainer.cli import entry

    data, tiny = collected_hopper(tmp_path, 300)
    table = build_table(str(data), out=tmp_path / "t.parquet", index="ivf", progress=False)
    (tmp_path / "t.faiss").unlink()  # the index the OOD signal scores against (an IVF one: a flat one is rebuilt)
    entry(["--penalties", str(table), "--dataset", str(data), "--config", str(tiny), "--steps", "2", "--eval-every", "2",
           "--eval-episodes", "1", "--eval-max-steps", "5", "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if "no OOD signal" in line]
    assert len(said) == 1 and said[0].startswith("warning: no OOD signal: "), err
    assert "UserWarning" not in err and ".py:" not in err and "warnings.warn(" not in err, err


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """No D4RL file anywhere and no network: the download fails at once."""
    from geo_data import d4rl

    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    monkeypatch.setattr(d4rl, "download", lambda name, **_: (_ for _ in ()).throw(
        d4rl.UserError("could not download it: no network")))


def test_a_missing_d4rl_file_names_the_committed_regeneration_first(offline, capsys):
    from penalty_builder.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["--dataset", "hopper-medium-replay-v2", "--k", "10", "--alpha", "0.3"])
    line, = capsys.readouterr().err.splitlines()
    assert stop.value.code == 2 and line.startswith("error: hopper-medium-replay-v2: ")
    committed = line.index("--dataset hopper-medium-replay-d4rlsize-gen")
    assert committed < line.index("geo-data fetch hopper-medium-replay-v2") < line.index(
        "geo-data generate hopper-medium-replay --rule d4rl-size"), line
    assert "not D4RL's file" in line


def test_geo_train_gives_the_same_advice(offline, capsys):
    from trainer.cli import entry

    with pytest.raises(SystemExit) as stop:
        entry(["--dataset", "walker2d-medium-replay-v2", "--algo", "iql", "--steps", "1"])
    line, = capsys.readouterr().err.splitlines()
    assert stop.value.code == 2 and "--dataset walker2d-medium-replay-d4rlsize-gen" in line
    assert line.index("d4rlsize-gen") < line.index("geo-data fetch walker2d-medium-replay-v2")


def test_without_a_committed_regeneration_fetch_comes_first(offline, capsys, monkeypatch, tmp_path):
    from penalty_builder.cli import main

    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))  # a store holding nothing (an installed copy)
    with pytest.raises(SystemExit):
        main(["--dataset", "hopper-medium-replay-v2"])
    line, = capsys.readouterr().err.splitlines()
    assert "--dataset hopper-medium-replay-d4rlsize-gen" not in line
    assert line.index("geo-data fetch hopper-medium-replay-v2") < line.index(
        "geo-data generate hopper-medium-replay --rule d4rl-size"), line


def test_a_d4rl_name_no_regeneration_exists_for_says_so(offline, capsys):
    from penalty_builder.cli import main

    with pytest.raises(SystemExit):
        main(["--dataset", "hopper-expert-v2"])
    line, = capsys.readouterr().err.splitlines()
    assert "geo-data fetch hopper-expert-v2" in line and "d4rlsize-gen" not in line and "cannot make" in line


def test_geo_data_list_marks_the_committed_datasets(capsys, monkeypatch, tmp_path):
    import json

    from geo_data.cli import entry
    from geo_data.manifest import MANIFEST
    from geo_data.registry import store_dir

    entry(["list"])
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    committed = json.loads((store_dir() / MANIFEST).read_text())["files"]
    names = {entry["name"] for entry in committed.values()}
    assert names and all("committed" in rows[name] for name in names)
    assert all("committed" not in line for name, line in rows.items() if name not in names)

    store = tmp_path / "store"  # the same file, without the manifest that commits it: present, not committed
    store.mkdir()
    name = sorted(names)[0]
    (store / f"{name}.hdf5").symlink_to(store_dir() / f"{name}.hdf5")
    monkeypatch.setenv("GEO_DATASETS_DIR", str(store))
    entry(["list"])
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith(name + " "))
    assert str(store / f"{name}.hdf5") in row and "committed" not in row


def test_peers_and_compare_runs_say_a_mistake_in_one_error_line_before_any_work(tmp_path, capsys):
    from geo_reproduce import compare_runs, peers
    from geo_reproduce import sweep_sepsis_lambda as sweep

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "REPORT.md").write_text("my notes\n")
    cases = [(peers.main, ["--steps", "abc", "--out", str(tmp_path / "o")], "'abc' is not a valid integer"),
             (peers.main, ["--step", "0", "--out", str(tmp_path / "o")], "--step"),  # no prefix stands for --steps
             (peers.main, ["--seeds", "1,1", "--out", str(tmp_path / "o")], "a seed given twice"),
             (peers.main, [], "--out"),
             (peers.main, ["--out", str(foreign)], "no comparison of ours"),  # its REPORT.md would be replaced
             (compare_runs.main, ["--metric"], "--metric"),
             (sweep.main, ["--seeds", "0,,1"], "expected comma-separated integers"),
             (sweep.main, ["--lambdas", "0.1,nan"], "expected finite numbers"), (sweep.main, ["--lambdas", "a"], "numbers")]
    for main, argv, said in cases:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.startswith("error: ") and err.count("\n") == 1 and said in err, (argv, err)
    assert [p.name for p in tmp_path.iterdir()] == ["mine"] and (foreign / "REPORT.md").read_text() == "my notes\n"

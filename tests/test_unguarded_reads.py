"""Issue 20, root cause 6 (the rest): what the tools read from files they did not just write. A truncated or
garbled summary.json, speed.json or reproduce.json is one `error:` line naming it; float terminals other than
0/1 (NaN, 0.5) are refused, not read as terminals; `python -m geo_reproduce` with a bad flag is one `error:` line.
Each: exit 2, no traceback, every file byte-identical."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geo_common.errors import UserError
from geo_data.transitions import as_flags
from geo_reproduce import cli as reproduce_cli
from geo_reproduce import plan as plans
from geo_reproduce.estimates import Rates
from geo_reproduce.report.__main__ import main as report_main
from penalty_builder import cli as build_cli

from test_cli_extras import _fake_run
from test_geo_build_cli import d4rl_file

REPO = Path(__file__).resolve().parents[1]


def files(folder) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def one_error_line(capsys, call, expect: str, code: int = 2) -> str:
    with pytest.raises(SystemExit) as done:
        call()
    assert done.value.code == code
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert "Traceback" not in captured.err + captured.out
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], captured.err
    return lines[0]


@pytest.mark.parametrize("body", [b'{"finished": tr', b"", b"\xff\xfe garbage", b"[1, 2]"])
def test_a_damaged_summary_json_is_one_error_line(tmp_path, capsys, body):
    run = _fake_run(tmp_path / "runs" / "a", {0: [1.0, 2.0]})
    (run / "summary.json").write_bytes(body)
    before = files(tmp_path)
    line = one_error_line(capsys, lambda: report_main(["--runs", str(tmp_path / "runs"), "--tables", str(tmp_path),
                                                       "--out", str(tmp_path / "report")]), "not a readable run summary")
    assert str(run / "summary.json") in line
    assert files(tmp_path) == before


@pytest.mark.parametrize("body", ['{"machine": "', '{"machine": "%s", "measured": {}}', '{"machine": "%s", "source": "x", "measured": [1]}',
                                  '{"machine": "%s", "source": "x", "measured": {"sac_steps_per_s": -1}}',
                                  '{"machine": "%s", "source": "x", "measured": {"train_steps_per_s": {"mujoco/iql": "fast"}}}'])
def test_a_damaged_speed_json_is_one_error_line(tmp_path, capsys, monkeypatch, body):
    from geo_reproduce.estimates import machine

    monkeypatch.setattr(plans, "located", lambda name: None)
    speeds = tmp_path / "reproduce" / "speed.json"
    speeds.parent.mkdir()
    speeds.write_text(body.replace("%s", machine()))
    before = files(tmp_path)
    with pytest.raises(UserError, match="not a readable speeds file"):
        Rates.load(speeds)
    line = one_error_line(capsys, lambda: reproduce_cli.main(["--profile", "quick", "--dry-run", "--tasks", "hopper",
                                                              "--artifacts", str(tmp_path)]), "speed.json")
    assert "delete the file" in line and files(tmp_path) == before


@pytest.mark.parametrize("bad", [np.nan, 0.5, 2.0, -1.0])
def test_float_terminals_other_than_0_or_1_are_refused(tmp_path, capsys, bad):
    terminals = np.zeros(300, np.float32)
    terminals[7] = bad
    data = d4rl_file(tmp_path / "bad.hdf5", terminals=terminals)
    before = files(tmp_path)
    line = one_error_line(capsys, lambda: build_cli.main(["--dataset", str(data), "--k", "5", "--quiet",
                                                          "--out", str(tmp_path / "t.parquet")]), "terminals must be 0 or 1")
    assert "row 7" in line and str(data) in line and files(tmp_path) == before
    timeouts = np.zeros(300, np.float32)
    timeouts[3] = bad
    d4rl_file(tmp_path / "bad2.hdf5", timeouts=timeouts)
    one_error_line(capsys, lambda: build_cli.main(["--dataset", str(tmp_path / "bad2.hdf5"), "--k", "5", "--quiet",
                                                   "--out", str(tmp_path / "t.parquet")]), "timeouts must be 0 or 1")


def test_float_flags_of_0_and_1_still_load():
    np.testing.assert_array_equal(as_flags(np.array([0.0, 1.0, 0.0], np.float32), "x", "terminals"), [False, True, False])
    np.testing.assert_array_equal(as_flags(np.array([True, False]), "x", "terminals"), [True, False])
    with pytest.raises(UserError, match=r"got nan \(row 1; 1 such values\)"):
        as_flags(np.array([0.0, np.nan]), "x", "terminals")


def test_python_m_reproduce_bad_flags_are_one_error_line_and_help_still_works(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args, expect in ((["--profile", "nope"], "--profile"), (["--jobs"], "--jobs")):  # the entry point, in-process
        with pytest.raises(SystemExit) as exit_:
            reproduce_cli.main(args)
        out, err = capsys.readouterr()
        lines = [line for line in err.splitlines() if line.strip()]
        assert exit_.value.code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], err
        assert "Usage:" not in err + out
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # and `python -m geo_reproduce` in a fresh process
    p = subprocess.run([sys.executable, "-m", "geo_reproduce", "--bogus"], capture_output=True, text=True, cwd=tmp_path, env=env)
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "No such option" in lines[0], p.stderr
    assert "Usage:" not in p.stderr + p.stdout
    p = subprocess.run([sys.executable, "-m", "geo_reproduce", "--help"], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert p.returncode == 0 and "Usage:" in p.stdout and "--profile" in p.stdout
    assert list(tmp_path.iterdir()) == []


def test_a_metrics_row_with_an_infinite_step_is_one_error_naming_the_file(tmp_path):
    from trainer.run import RunDir

    (tmp_path / "metrics.csv").write_text("step,seed,phase,metric,value\n10,0,eval,score,5.0\n1e400,0,eval,score,5.0\n")
    with pytest.raises(UserError, match="metrics.csv: a score row is not numbers"):  # not OverflowError from int(inf)
        RunDir(tmp_path).curve("score")


def test_a_metric_logged_twice_for_one_seed_and_step_is_one_error_not_the_later_value(tmp_path):
    """A row appended by hand (or a damaged merge) would replace the score a run logged: every reader refuses it."""
    from trainer.run import RunDir

    rows = "step,seed,phase,metric,value\n10,0,eval,score,5.0\n10,1,eval,score,6.0\n10,0,train,score,1.0\n"
    (tmp_path / "metrics.csv").write_text(rows)
    assert RunDir(tmp_path).curve("score").values.tolist() == [[5.0, 6.0]]  # one per seed and phase: fine
    (tmp_path / "metrics.csv").write_text(rows + "10,0,eval,score,1e9\n")
    with pytest.raises(UserError, match=r"metrics.csv: score of seed 0 at step 10 is there twice \(5.0, 1000000000.0\)"):
        RunDir(tmp_path).curve("score")

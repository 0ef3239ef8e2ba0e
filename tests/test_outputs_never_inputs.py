"""Issue 13, item 1 beyond geo-build (found by the sweep, tests/bad_inputs.py): geo-export's --out, geo-plot's --out and
geo-data info's --plot never replace a file the command reads. One `error:` line, exit 2, the input byte-identical."""
from __future__ import annotations

import torch
from click.testing import CliRunner

from geo_data.cli import main as geo_data
from trainer import plot
from trainer.cli import export_main
from trainer.loop import TrainConfig, train

from test_cli_extras import _fake_run
from test_geo_build_cli import d4rl_file

torch.set_num_threads(1)


def one_error_line(result, expect: str) -> str:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], result.output
    return lines[0]


def test_info_plot_onto_the_dataset_is_refused(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    before = data.read_bytes()
    for target in (data, tmp_path / "sub" / ".." / "toy.hdf5"):
        one_error_line(CliRunner().invoke(geo_data, ["info", str(data), "--plot", str(target)]), "an input of this command")
    link = tmp_path / "fig.png"
    link.symlink_to(data)
    one_error_line(CliRunner().invoke(geo_data, ["info", str(data), "--plot", str(link)]), "an input of this command")
    assert data.read_bytes() == before


def test_plot_onto_a_runs_own_file_is_refused(tmp_path):
    run = _fake_run(tmp_path / "a", {0: [1.0, 2.0], 1: [2.0, 3.0]})
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    for name in ("metrics.csv", "config.json"):
        one_error_line(CliRunner().invoke(plot.main, [str(run), "--out", str(run / name)]), "an input of this command")
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert CliRunner().invoke(plot.main, [str(run), "--out", str(run / "fig.png")]).exit_code == 0  # beside them: fine


def test_export_onto_a_runs_own_file_is_refused(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    run = train(TrainConfig(device="cpu", dataset=str(data), algo="bc", steps=2, env="none", config=str(tiny), out=str(tmp_path / "run"),
                            checkpoint_every=1, log_every=1, progress=False))
    files = [p for p in run.rglob("*") if p.is_file()]
    before = {p: p.read_bytes() for p in files}
    for target in (run / "checkpoints" / "latest.pt", run / "checkpoints" / "step_1.pt", run / "config.json", run / "metrics.csv"):
        one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(target)]), "an input of this command")
    assert {p: p.read_bytes() for p in files} == before


def test_export_under_a_file_or_into_a_read_only_folder_is_one_error_line(tmp_path, monkeypatch):
    from fs_faults import read_only

    data = d4rl_file(tmp_path / "toy.hdf5")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    run = train(TrainConfig(device="cpu", dataset=str(data), algo="bc", steps=2, env="none", config=str(tiny), out=str(tmp_path / "run"),
                            checkpoint_every=1, log_every=1, progress=False))
    (tmp_path / "notes.txt").write_text("mine")
    one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "notes.txt" / "p.pt")]), "is a file")
    (tmp_path / "ro").mkdir()
    read_only(monkeypatch, tmp_path / "ro")
    one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "ro" / "p.pt")]), "read-only")
    assert list((tmp_path / "ro").iterdir()) == [] and (tmp_path / "notes.txt").read_text() == "mine"


def test_plot_of_a_junk_metrics_csv_is_one_error_line(tmp_path):
    run = _fake_run(tmp_path / "a", {0: [1.0, 2.0], 1: [2.0, 3.0]})
    (run / "metrics.csv").write_text("garbage\n\x00\x01\n")
    one_error_line(CliRunner().invoke(plot.main, [str(run), "--out", str(tmp_path / "fig.png")]), "metrics.csv")
    assert not (tmp_path / "fig.png").exists()

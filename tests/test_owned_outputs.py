"""Issue 20, root cause 3: a tool writes only what it owns. geo-train writes into a new folder or its own run
directory, never into a folder of the user's files; a table's FAISS index is never another table's; geo-build
replaces only its own tables. Each refusal: exit 2, one `error:` line, every file byte-identical."""
from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner

from geo_common.errors import UserError

from geo_data.table import index_path_for, read_meta
from penalty_builder import cli as build_cli
from trainer.cli import main as geo_train

from test_geo_build_cli import d4rl_file
from test_outputs_never_inputs import one_error_line

torch.set_num_threads(1)


def files(folder) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_train_into_a_folder_of_the_users_files_is_refused(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metrics.csv").write_text("my,own\n1,2\n")
    (mine / "summary.json").write_text('{"mine": true}\n')
    (mine / "config.json").write_text('{"train": "not a run of geo-train"}\n')
    before = files(tmp_path)
    result = CliRunner().invoke(geo_train, ["--dataset", str(data), "--algo", "bc", "--steps", "2", "--env", "none",
                                            "--no-progress", "--out", str(mine)])
    line = one_error_line(result, "not a geo-train run directory")
    assert str(mine) in line and "metrics.csv" in line
    assert files(tmp_path) == before and sorted(p.name for p in mine.iterdir()) == ["config.json", "metrics.csv", "summary.json"]


def test_train_into_a_new_or_empty_folder_is_fine(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    (tmp_path / "empty").mkdir()
    for out in (tmp_path / "empty", tmp_path / "new"):
        args = ["--dataset", str(data), "--algo", "bc", "--steps", "2", "--env", "none", "--config", str(tiny),
                "--no-progress", "--out", str(out)]
        assert CliRunner().invoke(geo_train, args).exit_code == 0
        assert (out / "summary.json").is_file()
        one_error_line(CliRunner().invoke(geo_train, args), "already holds a run")  # its own run: --resume, not overwritten


def test_a_second_table_of_the_same_stem_keeps_the_first_ones_index(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    other = d4rl_file(tmp_path / "other.hdf5", seed=3)
    build = lambda d, out: CliRunner().invoke(build_cli.geo_build, ["--dataset", str(d), "--k", "5", "--quiet", "--out", str(out)])  # noqa: E731
    assert build(data, tmp_path / "a.parquet").exit_code == 0
    first = files(tmp_path)
    assert build(other, tmp_path / "a.pq").exit_code == 0  # its own index: a.pq.faiss
    assert index_path_for(tmp_path / "a.pq") == tmp_path / "a.pq.faiss" and (tmp_path / "a.pq.faiss").is_file()
    assert all(files(tmp_path)[name] == body for name, body in first.items())
    assert read_meta(tmp_path / "a.pq")["params"]["index_file"] == "a.pq.faiss"
    before = files(tmp_path)
    line = one_error_line(build(other, tmp_path / "a"), "the index of another table")  # a's index would be a.faiss
    assert str(tmp_path / "a.parquet") in line and files(tmp_path) == before


def test_build_does_not_replace_a_file_that_is_not_its_table(tmp_path):
    data = d4rl_file(tmp_path / "toy.hdf5")
    notes = tmp_path / "notes.parquet"
    notes.write_text("my notes, not a table\n")
    before = files(tmp_path)
    result = CliRunner().invoke(build_cli.geo_build, ["--dataset", str(data), "--k", "5", "--quiet", "--out", str(notes)])
    one_error_line(result, "not a penalty table geo-build wrote")
    assert files(tmp_path) == before


def test_plot_writes_the_format_its_suffix_names_and_refuses_others(tmp_path):
    from trainer import plot

    from test_cli_extras import _fake_run

    run = _fake_run(tmp_path / "a", {0: [1.0, 2.0], 1: [2.0, 3.0]})
    for name, magic in (("fig.pdf", b"%PDF"), ("fig.png", b"\x89PNG"), ("fig.svg", b"<?xml")):
        assert CliRunner().invoke(plot.main, [str(run), "--out", str(tmp_path / name)]).exit_code == 0
        assert (tmp_path / name).read_bytes().startswith(magic)
    before = files(tmp_path)
    one_error_line(CliRunner().invoke(plot.main, [str(run), "--out", str(tmp_path / "fig.jpg")]), "not .jpg")
    (tmp_path / "notes.png").write_text("my notes\n")
    before = files(tmp_path)
    one_error_line(CliRunner().invoke(plot.main, [str(run), "--out", str(tmp_path / "notes.png")]), "is not a PNG figure matplotlib wrote")
    assert files(tmp_path) == before


def test_export_and_generate_do_not_replace_a_file_of_another_kind(tmp_path):
    from trainer.cli import export_main
    from geo_data.cli import main as geo_data
    from trainer.loop import TrainConfig, train

    data = d4rl_file(tmp_path / "toy.hdf5")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    run = train(TrainConfig(dataset=str(data), algo="bc", steps=2, env="none", config=str(tiny), out=str(tmp_path / "run"),
                            checkpoint_every=1, log_every=1, progress=False))
    (tmp_path / "policy.pt").write_text("my own notes\n")
    (tmp_path / "mine.hdf5").write_text("not an HDF5 file\n")
    before = files(tmp_path)
    one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "policy.pt")]), "is not a policy geo-export wrote")
    one_error_line(CliRunner().invoke(geo_data, ["generate", "hopper", "--no-progress", "--out", str(tmp_path / "mine.hdf5")]),
                   "is not a dataset geo-data generate made")
    assert files(tmp_path) == before
    assert CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "p.pt")]).exit_code == 0
    assert CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "p.pt")]).exit_code == 0  # its own: replaced


def test_a_folder_holding_only_reproduces_record_takes_the_new_run(tmp_path):
    """python -m geo_reproduce writes reproduce.json into the run's folder before it starts the run (geo_reproduce/stages.py)."""
    from trainer.run import REPRODUCE_RECORD, RunDir

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / REPRODUCE_RECORD).write_text("{}\n")
    RunDir(tmp_path / "run").check_new()
    (tmp_path / "run" / "notes.txt").write_text("mine\n")
    with pytest.raises(UserError, match=r"not a geo-train run directory \(it holds notes.txt\)"):
        RunDir(tmp_path / "run").check_new()


# -- issue 44, cause 5: a tool replaces only what it made, told by the file's contents, not by its format ----------------


def test_generate_and_publish_leave_a_users_own_hdf5_in_d4rls_layout_untouched(tmp_path):
    from geo_data.cli import main as geo_data

    mine = d4rl_file(tmp_path / "mine.hdf5")  # an HDF5 file in D4RL's layout, as D4RL's own and a user's are
    before = files(tmp_path)
    for resume in ("--resume", "--no-resume"):
        one_error_line(CliRunner().invoke(geo_data, ["generate", "hopper", "--no-progress", resume, "--out", str(mine)]),
                       "is not a dataset geo-data generate made")
    one_error_line(CliRunner().invoke(geo_data, ["publish", str(mine), "--made-by", "me"]), "not a dataset geo-data generate made")
    assert files(tmp_path) == before


def test_build_replaces_neither_a_users_parquet_nor_a_file_at_its_index_path(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = d4rl_file(tmp_path / "toy.hdf5")
    pq.write_table(pa.table({"penalty": [1.0, 2.0]}), tmp_path / "mine.parquet")  # a Parquet file, not a table of ours
    (tmp_path / "other.faiss").write_text("my notes\n")
    before = files(tmp_path)
    build = lambda out: CliRunner().invoke(build_cli.geo_build, ["--dataset", str(data), "--k", "5", "--quiet", "--out", str(out)])  # noqa: E731
    one_error_line(build(tmp_path / "mine.parquet"), "is not a penalty table geo-build wrote")
    one_error_line(build(tmp_path / "other.parquet"), f"{tmp_path / 'other.faiss'}: it exists and is not a FAISS index geo-build wrote")
    assert files(tmp_path) == before
    assert build(tmp_path / "t.parquet").exit_code == 0 and build(tmp_path / "t.parquet").exit_code == 0  # its own: replaced


def test_export_replaces_only_a_policy_it_wrote(tmp_path):
    from trainer.cli import export_main
    from trainer.loop import TrainConfig, train

    data = d4rl_file(tmp_path / "toy.hdf5")
    tiny = tmp_path / "tiny.toml"
    tiny.write_text("[common]\nbatch_size = 16\n[bc]\nhidden = [8, 8]\n")
    run = train(TrainConfig(dataset=str(data), algo="bc", steps=2, env="none", config=str(tiny), out=str(tmp_path / "run"),
                            progress=False))
    torch.jit.save(torch.jit.script(torch.nn.Linear(3, 2)), str(tmp_path / "theirs.pt"))  # a TorchScript file of someone else's
    torch.save({"weights": torch.zeros(2)}, tmp_path / "checkpoint.pt")  # a zip archive too
    before = files(tmp_path)
    for name in ("theirs.pt", "checkpoint.pt"):
        one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / name)]), "is not a policy geo-export wrote")
    assert files(tmp_path) == before
    assert CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "p.pt")]).exit_code == 0
    assert CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "p.pt")]).exit_code == 0  # its own: replaced
    onnx = pytest.importorskip("onnx", reason="the onnx extra: pip install onnx onnxruntime")
    theirs = onnx.helper.make_model(onnx.helper.make_graph([], "theirs", [], []))
    onnx.save(theirs, str(tmp_path / "theirs.onnx"))
    before = files(tmp_path)
    one_error_line(CliRunner().invoke(export_main, [str(run), "--format", "onnx", "--out", str(tmp_path / "theirs.onnx")]),
                   "is not a policy geo-export wrote")
    assert files(tmp_path) == before
    for _ in range(2):
        assert CliRunner().invoke(export_main, [str(run), "--format", "onnx", "--out", str(tmp_path / "p.onnx")]).exit_code == 0


def test_a_figure_replaces_only_a_figure_matplotlib_wrote(tmp_path):
    from trainer import plot

    from test_cli_extras import _fake_run

    run = _fake_run(tmp_path / "a", {0: [1.0, 2.0], 1: [2.0, 3.0]})
    (tmp_path / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)  # a PNG, of another program's
    before = files(tmp_path)
    one_error_line(CliRunner().invoke(plot.main, [str(run), "--out", str(tmp_path / "photo.png")]), "is not a PNG figure matplotlib wrote")
    assert files(tmp_path) == before


def test_a_report_goes_only_into_a_new_folder_or_a_report_of_ours(tmp_path):
    from geo_reproduce.report.render import build_report

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "table1.csv").write_text("my,own\n1,2\n")
    before = files(tmp_path)
    with pytest.raises(UserError, match=rf"cannot write a report into {mine}: it holds files but no report of ours"):
        build_report([], [], mine)
    assert files(tmp_path) == before
    build_report([], [], tmp_path / "report")
    (tmp_path / "report" / "notes.txt").write_text("beside the report\n")
    build_report([], [], tmp_path / "report")  # a report of ours: written again


def test_a_report_into_a_file_or_with_a_bad_table_writes_nothing(tmp_path):
    from geo_reproduce.report.__main__ import main as report_main

    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    for out, words in ((notes, "it is a file"), (notes / "rep", f"{notes} is a file")):
        with pytest.raises(SystemExit) as exit_:
            report_main(["--runs", str(tmp_path / "none"), "--out", str(out)])
        assert exit_.value.code == 2
    bad = tmp_path / "bad.parquet"
    bad.write_text("not a table")
    with pytest.raises(SystemExit):
        report_main(["--runs", str(tmp_path / "none"), "--tables", str(bad), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists() and notes.read_text() == "mine\n"


def test_a_rebuilt_report_keeps_no_figure_of_an_earlier_builds_data(tmp_path):
    """Rebuilt into its own folder from other tables, a report's figures are only its own: an earlier build's
    penalty histogram of a dataset this one lacks would stand beside it, unnamed."""
    from geo_reproduce.report.render import build_report
    from test_report import tiny_table

    build_report([], [tiny_table(tmp_path / "hopper.parquet")], tmp_path / "report")
    old = sorted(p.name for p in (tmp_path / "report" / "figures").glob("penalty_hist_*.png"))
    assert old == ["penalty_hist_hopper-medium-replay-gen.png"]
    (tmp_path / "report" / "figures" / "mine.txt").write_text("not a figure of a report\n")
    (tmp_path / "report" / "figures" / "mine.png").write_bytes(b"\x89PNG\r\n\x1a\n a figure of the user's own")
    (tmp_path / "report" / "figures" / "fig6_learning_curves_old.png").write_bytes(b"\x89PNG\r\n\x1a\n a user's copy")
    build_report([], [], tmp_path / "report")
    assert not list((tmp_path / "report" / "figures").glob("penalty_hist_*.png"))
    for mine in ("mine.txt", "mine.png", "fig6_learning_curves_old.png"):  # only the report's own figures go
        assert (tmp_path / "report" / "figures" / mine).is_file()


def test_nothing_is_written_inside_a_run_directory(tmp_path):
    """A finished run is read-only: a policy exported into its checkpoints/ would be read as a checkpoint, a new run
    under it would nest in its files. geo-plot's documented default (RUN/<metric>.png) is the one exception."""
    from trainer.cli import export_main
    from test_geo_build_cli import d4rl_file as make_data

    data = make_data(tmp_path / "toy.hdf5")
    run = tmp_path / "run"
    result = CliRunner().invoke(geo_train, ["--dataset", str(data), "--algo", "bc", "--steps", "2", "--env", "none",
                                            "--out", str(run), "--no-progress"])
    assert result.exit_code == 0, result.output
    before = files(run)
    one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(run / "checkpoints" / "step_9.pt")]),
                   "is inside the run directory")
    one_error_line(CliRunner().invoke(geo_train, ["--dataset", str(data), "--algo", "bc", "--steps", "2", "--env", "none",
                                                  "--out", str(run / "checkpoints" / "sub"), "--no-progress"]),
                   "is inside the run directory")
    # geo-build's table and geo-data export's penalised copy: another command's files in a run's folder too
    one_error_line(CliRunner().invoke(build_cli.geo_build, ["--dataset", str(data), "--k", "5", "--out", str(run / "t.parquet")]),
                   "is inside the run directory")
    from geo_data.cli import main as geo_data
    from test_export import table_file

    table = table_file(tmp_path / "toy.parquet", data)
    one_error_line(CliRunner().invoke(geo_data, ["export", str(data), "--penalties", str(table), "--lambda-base", "0.1",
                                                 "--out", str(run / "checkpoints" / "copy.hdf5")]),
                   "is inside the run directory")
    (tmp_path / "ck").symlink_to(run / "checkpoints")  # a link into the run is the run's folder
    one_error_line(CliRunner().invoke(export_main, [str(run), "--out", str(tmp_path / "ck" / "p.pt")]),
                   "is inside the run directory")
    assert files(run) == before


def test_an_interrupted_report_can_be_built_again(tmp_path, monkeypatch):
    """A --publish or --park stopped midway left CSVs and no REPORT.md, and every later build refused the folder as
    not ours: the folder is marked first now."""
    import geo_reproduce.report.render as render

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(render, "write_figures", interrupted)
    with pytest.raises(KeyboardInterrupt):
        render.build_report([], [], tmp_path / "report")
    assert (tmp_path / "report" / "verdicts.csv").is_file()  # half a report
    monkeypatch.undo()
    assert render.build_report([], [], tmp_path / "report").read_text().startswith(render.HEADING)


def test_a_plan_names_a_table_of_another_build_at_its_path():
    from geo_reproduce.stages import _other_build

    assert _other_build({"params": {"index": "flat", "lambda_base": 0.1, "epsilon": 1e-6}}) == ""
    assert _other_build({"params": {"index": "ivf", "lambda_base": 0.3, "epsilon": 1e-6}}) == \
        "index 'ivf', not 'flat', lambda_base 0.3, not 0.1"


def test_a_second_writer_of_one_table_or_copy_is_refused_while_the_first_writes(tmp_path):
    """Two geo-builds (or exports) of one output at once: the second is one `error:` line before its work, where both
    worked and the last rename won; the lock goes with the first, and so does a folder made only for it."""
    from geo_common.lock import output_lock
    from geo_data.cli import main as geo_data

    data = d4rl_file(tmp_path / "toy.hdf5")
    table, copy = tmp_path / "new" / "t.parquet", tmp_path / "copy.hdf5"
    build = ["--dataset", str(data), "--k", "5", "--quiet", "--out", str(table)]
    export = ["export", str(data), "--penalties", str(table), "--lambda-base", "0.1", "--out", str(copy)]
    with output_lock(table, "wait"):
        before = files(tmp_path)
        line = one_error_line(CliRunner().invoke(build_cli.geo_build, build), "is in use by pid")
        assert str(table) in line and "a table and its index are written by one process" in line and files(tmp_path) == before
    assert not (tmp_path / "new").exists()  # made for the lock, empty: removed with it
    with output_lock(table.with_suffix(".faiss"), "wait"):  # `--out new/t` writes new/t.faiss too
        one_error_line(CliRunner().invoke(build_cli.geo_build, build), "t.faiss is in use by pid")
    assert CliRunner().invoke(build_cli.geo_build, build).exit_code == 0
    assert sorted(p.name for p in table.parent.iterdir()) == ["t.faiss", "t.parquet"]  # no lock left
    with output_lock(copy, "wait"):
        line = one_error_line(CliRunner().invoke(geo_data, export), "is in use by pid")
        assert "a copy is written by one process at a time" in line and not copy.exists()
    assert CliRunner().invoke(geo_data, export).exit_code == 0 and copy.is_file()
    assert not list(tmp_path.glob(".*.lock"))

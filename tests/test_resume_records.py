"""Issue 44: a resume records what it ran under (or refuses what it may not change), a finished run is read-only, and
every checkpoint load is checked against the run's config.json first."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from geo_common.errors import UserError
from test_geo_build_cli import d4rl_file
from trainer.cli import main as geo_train
from trainer.loop import TrainConfig, train
from trainer.run import RunDir

torch.set_num_threads(1)
TINY = "[common]\nbatch_size = 16\n[iql]\nhidden = [8, 8]\n[bc]\nhidden = [8, 8]\n"


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("resume-records")
    (root / "tiny.toml").write_text(TINY)
    return d4rl_file(root / "toy.hdf5"), root / "tiny.toml"


def a_run(inputs, out: Path, steps: int = 6, **extra) -> Path:
    data, tiny = inputs
    return train(TrainConfig(dataset=str(data), algo="iql", steps=steps, env="none", config=str(tiny), out=str(out), seeds=(0, 1),
                             checkpoint_every=2, log_every=1, progress=False, **extra))


@pytest.fixture(scope="module")
def finished(inputs, tmp_path_factory) -> Path:
    return a_run(inputs, tmp_path_factory.mktemp("finished") / "run")


def interrupted(finished: Path, where: Path, at: int = 4) -> Path:
    """A copy of the finished run as it stood at step `at`: its checkpoint, metrics and summary of that step."""
    run = shutil.copytree(finished, where)
    (run / "checkpoints" / "latest.pt").write_bytes((run / "checkpoints" / f"step_{at}.pt").read_bytes())
    RunDir(run).truncate_metrics(at)
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "steps_done": at, "finished": False}))
    return run


# -- cause 2: a finished run is read-only to a resume ------------------------------------------------------------------

def test_metrics_csv_ends_every_line_in_a_newline_whoever_wrote_it(finished, tmp_path):
    raw = (finished / "metrics.csv").read_bytes()
    assert b"\r" not in raw and raw.startswith(b"step,seed,phase,metric,value\n")
    run = interrupted(finished, tmp_path / "run")
    # A run of an older version ended its rows in \r\n: its first resume rewrites the file with \n throughout.
    (run / "metrics.csv").write_bytes(raw.replace(b"\n", b"\r\n").replace(b"value\r\n", b"value\n", 1))
    RunDir(run).truncate_metrics(4)
    assert b"\r" not in (run / "metrics.csv").read_bytes()
    kept = (run / "metrics.csv").read_bytes()
    RunDir(run).truncate_metrics(4)  # nothing to drop: the file is not rewritten
    assert (run / "metrics.csv").read_bytes() == kept


def test_a_resume_of_a_finished_run_changes_no_byte(finished, tmp_path):
    run = shutil.copytree(finished, tmp_path / "run")
    before = files(run)
    result = CliRunner().invoke(geo_train, ["--resume", str(run), "--no-progress", "--threads", "2"])
    assert result.exit_code == 0 and "finished already" in result.output, result.output
    assert files(run) == before and sorted(p.name for p in run.iterdir()) == sorted(p.name for p in finished.iterdir())
    assert train(TrainConfig(resume=str(run), progress=True, device="cpu")) == run and files(run) == before


def test_a_run_stopped_between_its_last_checkpoint_and_summary_is_finished_by_a_resume(finished, tmp_path):
    run = shutil.copytree(finished, tmp_path / "run")
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "steps_done": 4, "finished": False}))
    train(TrainConfig(resume=str(run), progress=False))
    assert json.loads((run / "summary.json").read_text())["finished"]
    assert (run / "metrics.csv").read_bytes() == (finished / "metrics.csv").read_bytes()


# -- cause 1: what a resume may change is recorded with its step; anything else is refused ----------------------------

def test_a_resume_with_another_thread_count_records_it_from_the_step_it_changed_at(finished, tmp_path):
    run = interrupted(finished, tmp_path / "run")
    with pytest.warns(UserWarning, match=r"trained with 1 torch threads up to step 4; it continues with 2"):
        train(TrainConfig(resume=str(run), threads=2, progress=False))
    config = json.loads((run / "config.json").read_text())
    assert config["torch_threads"] == 1 and config["train"]["threads"] is None  # what the run began under
    [record] = config["resumes"]
    assert record["step"] == 4 and record["changed"] == {"threads": [1, 2]} and record["machine"]
    assert json.loads((run / "summary.json").read_text())["finished"]


def test_a_resume_refuses_every_option_it_may_not_change_python_callers_too(finished, tmp_path):
    run = interrupted(finished, tmp_path / "run")
    before = files(run)
    for options, named in (({"steps": 10}, "steps"), ({"eval_episodes": 3, "lambda_base": 0.5}, "eval_episodes, lambda_base"),
                           ({"algo": "bc"}, "algo"), ({"config": "other.toml"}, "config")):
        with pytest.raises(UserError, match=rf"changing only device, threads, progress, penalties, dataset .*; drop {named}$"):
            train(TrainConfig(resume=str(run), progress=False, **options))
    assert files(run) == before
    line = CliRunner().invoke(geo_train, ["--resume", str(run), "--eval-episodes", "3"]).output
    assert line.startswith("error: ") and "drop --eval-episodes" in line


def test_a_hand_edited_resume_record_is_one_error_line(finished, tmp_path):
    run = interrupted(finished, tmp_path / "run")
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "resumes": [{"step": "four", "changed": {}}]}))
    with pytest.raises(UserError, match=r"config.json: a damaged run config \(resumes missing or malformed\)"):
        train(TrainConfig(resume=str(run), progress=False))


# -- cause 4: every load of a checkpoint is checked against config.json first -------------------------------------------

def edited(run: Path, section: str, key: str, value) -> Path:
    config = json.loads((run / "config.json").read_text())
    config[section][key] = value
    (run / "config.json").write_text(json.dumps(config, indent=2))
    return run


def without_record(run: Path) -> Path:
    """The run's checkpoints as a version before issue 44 wrote them: no trained_under."""
    for path in (run / "checkpoints").glob("*.pt"):
        state = torch.load(path, weights_only=True)
        del state["trained_under"]
        torch.save(state, path)
    return run


@pytest.mark.parametrize("older", [False, True], ids=["recorded", "older checkpoint"])
def test_a_checkpoint_that_does_not_fit_config_json_is_one_error_line_for_a_resume_and_a_policy(finished, tmp_path, older):
    from trainer.cli import export_main
    from trainer.policy import load_policy

    run = edited(interrupted(finished, tmp_path / "run"), "hyperparameters", "hidden", [16, 16])
    if older:
        without_record(run)
    says = (r"qf\.net\.net\.0\.weight is \[4, 5, 8\] float32 in the checkpoint, \[4, 5, 16\] float32 by config.json" if older
            else r"hyperparameters\.hidden is \[16, 16\] in config.json, \[8, 8\] in the checkpoint")
    before = files(run)
    result = CliRunner().invoke(geo_train, ["--resume", str(run), "--no-progress"])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and "Traceback" not in result.output, result.output
    assert lines[0].startswith(f"error: {run / 'checkpoints' / 'latest.pt'} does not fit {run / 'config.json'}: ")
    assert re.search(says, lines[0]), lines[0]
    with pytest.raises(UserError, match=says):
        load_policy(run, 0)
    result = CliRunner().invoke(export_main, [str(run), "--seed", "0", "--out", str(tmp_path / "p.pt")])
    assert result.exit_code == 2 and result.output.startswith("error: ") and "does not fit" in result.output, result.output
    assert files(run) == before and not (tmp_path / "p.pt").exists()


def test_a_hand_edited_value_that_changes_no_shape_is_found_too(finished, tmp_path):
    run = edited(interrupted(finished, tmp_path / "run"), "hyperparameters", "actor_lr", 1e-3)
    with pytest.raises(UserError, match=r"hyperparameters\.actor_lr is 0\.001 in config.json, 0\.0003 in the checkpoint"):
        train(TrainConfig(resume=str(run), progress=False))
    run = edited(interrupted(finished, tmp_path / "run2"), "settings", "batch_size", 32)
    with pytest.raises(UserError, match=r"settings\.batch_size is 32 in config.json, 16 in the checkpoint"):
        train(TrainConfig(resume=str(run), progress=False))


@pytest.mark.parametrize("algo", ["iql", "bc", "cql"])
@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_every_algorithms_checkpoint_fits_its_own_config_json(tmp_path, algo, kind):
    """No false alarm: each algorithm's checkpoint, and one as a version before issue 44 wrote it, loads."""
    from geo_data.sepsis import sample_icu_sepsis
    from trainer.policy import load_policy

    data = str(d4rl_file(tmp_path / "toy.hdf5")) if kind == "continuous" else sample_icu_sepsis(n_patients=20, seed=0)
    cql = "q_hidden = [8, 8]\nactor_hidden = [8, 8]" if kind == "continuous" else "hidden = [8, 8]"
    (tmp_path / "tiny.toml").write_text(f"{TINY}[cql]\n{cql}\n")
    run = train(TrainConfig(dataset=data, algo=algo, steps=3, env="none", config=str(tmp_path / "tiny.toml"), seeds=(0, 1),
                            out=str(tmp_path / "run"), checkpoint_every=2, log_every=1, progress=False))
    assert load_policy(run, 1).step == 3 and load_policy(without_record(run), 0).step == 3



def test_another_runs_checkpoint_of_the_same_settings_is_refused(finished, tmp_path):
    """A checkpoint records the data it trained on: one of another dataset (or table), copied in with the same
    settings, would act with that data's policy under this run's normalisation. Refused for a policy and a resume."""
    from trainer.policy import load_policy

    run = shutil.copytree(finished, tmp_path / "run")
    recorded = json.loads((run / "config.json").read_text())
    for path in (run / "checkpoints").glob("*.pt"):
        state = torch.load(path, weights_only=True)
        assert state["trained_under"]["dataset_fingerprint"] == recorded["dataset"]["fingerprint"]
        assert state["trained_under"].get("table_sha256") == (recorded.get("table") or {}).get("sha256")
        state["trained_under"]["dataset_fingerprint"] = "f" * 64  # as another dataset's run wrote it
        torch.save(state, path)
    with pytest.raises(UserError, match=r"dataset_fingerprint is '[0-9a-f]{64}' in config.json, 'f{64}' in the checkpoint; "
                                        r"was config.json edited, or is the checkpoint another run's\?"):
        load_policy(run, 0)
    older = json.loads((run / "config.json").read_text())  # a config.json from before it recorded the fingerprint
    del older["dataset"]["fingerprint"]
    (run / "config.json").write_text(json.dumps(older))
    load_policy(run, 0)  # not recorded on one side: not compared


# -- what a run ran under, recorded; what it reads back, checked (an outside hostile read, 2026-12-25) ------------------

def test_a_run_records_the_commit_of_its_code_and_a_resume_on_other_code_says_so(finished, tmp_path, monkeypatch):
    """The package's version is one number across every commit: config.json names the commit (and uncommitted
    changes); a resume on other code is recorded and warned, as a change of CPU is."""
    import subprocess

    from geo_common.versions import code_revision
    from geo_data.registry import checkout_dir

    recorded = json.loads((finished / "config.json").read_text())["code"]
    assert recorded == code_revision(checkout_dir())
    if recorded is not None:  # a git checkout (CI's clone, a worktree); None from a wheel
        head = subprocess.run(["git", "-C", str(checkout_dir()), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        assert recorded.split(" ")[0] == head and re.fullmatch(r"[0-9a-f]{40}( \(uncommitted changes\))?", recorded)
    run = interrupted(finished, tmp_path / "run")
    monkeypatch.setattr("trainer.loop.run_code", lambda: "f" * 40)
    with pytest.warns(UserWarning, match=rf"trained on code {re.escape(str(recorded))} up to step 4; it continues on f{{40}}"):
        train(TrainConfig(resume=str(run), progress=False))
    [record] = json.loads((run / "config.json").read_text())["resumes"]
    assert record["changed"]["code"] == [recorded, "f" * 40]


def test_code_revision_is_none_outside_a_git_checkout(tmp_path):
    from geo_common.versions import code_revision

    assert code_revision(None) is None and code_revision(tmp_path) is None


def test_the_summary_keeps_the_dataset_as_the_run_was_started_with_it(inputs, tmp_path, monkeypatch):
    """Reports match runs by summary.json's dataset: a resume from another folder (where the file's recorded place is
    absolute) rewrote it to that absolute path, and the run dropped out of its report."""
    data, tiny = inputs
    shutil.copy(data, tmp_path / "toy.hdf5")
    monkeypatch.chdir(tmp_path)
    run = train(TrainConfig(dataset="toy.hdf5", algo="iql", steps=6, env="none", config=str(tiny), out=str(tmp_path / "run"),
                            seeds=(0,), checkpoint_every=2, progress=False))
    run = interrupted(run, tmp_path / "again")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    train(TrainConfig(resume=str(run), progress=False))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["dataset"] == "toy.hdf5"


def test_a_resume_on_the_same_rows_with_another_split_is_refused(tmp_path):
    """The fingerprint is of the MDP sample; the split chooses the rows trained on and the normalisation's: a resume
    whose data splits them otherwise trained on and normalised by other rows, unsaid."""
    import dataclasses

    import numpy as np

    from geo_data.sepsis import sample_icu_sepsis

    data = sample_icu_sepsis(n_patients=20, seed=0)
    run = train(TrainConfig(dataset=data, algo="iql", steps=4, env="none", out=str(tmp_path / "run"), seeds=(0,),
                            checkpoint_every=2, progress=False))
    run = interrupted(run, tmp_path / "again", at=2)
    split = np.asarray(data.extras["split"])
    other = dataclasses.replace(data, extras={**data.extras, "split": np.where(split == 0, 2, np.where(split == 2, 0, split))})
    assert other.fingerprint == data.fingerprint and other.split_digest != data.split_digest
    before = files(run)
    with pytest.raises(UserError, match=r"has split_sha256 [0-9a-f]{64} where .* trained on split_sha256 [0-9a-f]{64}"):
        train(TrainConfig(resume=str(run), dataset=other, progress=False))
    assert files(run) == before
    train(TrainConfig(resume=str(run), dataset=data, progress=False))  # its own split: resumed
    assert json.loads((run / "summary.json").read_text())["finished"]


def test_a_config_json_section_of_another_type_is_one_error_line(finished, tmp_path):
    """A hand edit that leaves the four sections every run has but gives another one a wrong type ("device_info":
    "cpu") was an AttributeError deep in a resume, or ("precision": ["fp32"]) skipped the precision check."""
    for key, value in (("device_info", "cpu"), ("dataset", "toy"), ("versions", None), ("precision", ["fp32"])):
        run = interrupted(finished, tmp_path / key)
        config = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**config, key: value}))
        result = CliRunner().invoke(geo_train, ["--resume", str(run), "--no-progress"])
        assert result.exit_code == 2 and result.output.startswith("error: ") and len(result.output.strip().splitlines()) == 1
        assert f"a damaged run config ({key} missing or malformed)" in result.output, result.output


def test_a_cuda_run_records_its_host_cpu(monkeypatch):
    """Evaluation runs on the host: a CUDA run's first resume said its CPU was "(not recorded)" and recorded a change."""
    from trainer import device as device_module

    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "NVIDIA H100")
    monkeypatch.setattr(device_module, "_cublas_version", lambda: None)
    monkeypatch.setattr(torch.backends.cudnn, "version", lambda: None)
    info = device_module.describe(torch.device("cuda", 0))
    from geo_common import cpu

    assert info["kind"] == "cuda" and info["cpu"] == cpu.describe()


def test_a_run_finished_by_another_process_while_this_resume_waited_is_left_as_it_is(finished, tmp_path, monkeypatch):
    """Read "unfinished", then finished by another process before this one held the lock: read again under the lock,
    so no resume record is added and no summary rewritten."""
    import trainer.loop as loop

    run = interrupted(finished, tmp_path / "run")
    checked = loop.check_resume_precision

    def finished_meanwhile(*args, **kwargs):
        checked(*args, **kwargs)
        shutil.copy(finished / "summary.json", run / "summary.json")  # the other process's last write

    monkeypatch.setattr(loop, "check_resume_precision", finished_meanwhile)
    config = (run / "config.json").read_bytes()
    assert train(TrainConfig(resume=str(run), progress=False)) == run
    assert (run / "config.json").read_bytes() == config and (run / "summary.json").read_bytes() == (finished / "summary.json").read_bytes()

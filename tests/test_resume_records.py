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

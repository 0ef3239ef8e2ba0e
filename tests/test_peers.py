"""The d3rlpy recipe (docs/other-libraries.md, issue 47) on a tiny exported copy: its reward scaler gives geo-train's
own c·(r − P), d3rlpy's IQL trains a handful of steps on it, and `python -m geo_reproduce.peers` writes its report.
Only where d3rlpy is installed: the peers environment (it pins gymnasium 1.0.0), which .ci/run builds."""
from __future__ import annotations

import inspect
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

d3rlpy = pytest.importorskip("d3rlpy", reason="the peers extra, in its own environment: docs/other-libraries.md")

from geo_data.export import penalised_copy  # noqa: E402
from geo_reproduce import peers  # noqa: E402

from test_export import table_file  # noqa: E402

DOCS = Path(__file__).resolve().parent.parent / "docs" / "other-libraries.md"
N = 300
pytestmark = pytest.mark.filterwarnings("ignore:no OOD signal:UserWarning")  # the tiny table has no FAISS index


@pytest.fixture
def hopper(tmp_path):
    """N rows shaped like hopper's (11-dim states, 3-dim actions, Hopper-v5), named so that the hopper task file
    applies (normalize_reward, λ_base 0.3), in episodes of 50 ending at terminals and time limits."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(N + 1, 11)).astype(np.float32)
    ends = np.arange(N) % 50 == 49
    path = tmp_path / "hopper-medium-replay-gen.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["next_observations"] = obs[:-1], obs[1:]
        f["actions"] = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
        f["rewards"] = rng.uniform(0, 3, N).astype(np.float32)
        f["terminals"], f["timeouts"] = ends & (np.arange(N) < 150), ends & (np.arange(N) >= 150)
        f["metadata/env_id"] = "Hopper-v5"
    return path, table_file(tmp_path / "hopper.parquet", path)


def test_the_docs_recipe_is_the_code_that_runs_and_trains(hopper, tmp_path, monkeypatch):
    """docs/other-libraries.md's d3rlpy blocks, executed on a tiny copy: the first is peers.d3rlpy_inputs itself,
    the second trains on it (200,000 steps shrunk to 5)."""
    data, table = hopper
    monkeypatch.chdir(tmp_path)
    penalised_copy(data, table, "hopper-penalised.hdf5", lambda_base=0.3)
    recipe, training = re.findall(r"```python\n(.*?)```", DOCS.read_text(), re.S)
    assert inspect.getsource(peers.d3rlpy_inputs) in recipe
    shrunk = training.replace("n_steps=200_000, n_steps_per_epoch=10_000", "n_steps=5, n_steps_per_epoch=5, show_progress=False")
    assert shrunk != training
    namespace: dict = {}
    exec(compile(recipe + shrunk, str(DOCS), "exec"), namespace)
    assert namespace["iql"].grad_step == 5 and namespace["scaler"].multiplier == 1000.0


def test_the_recipes_scaler_gives_geo_trains_reward_and_iql_trains_on_it(hopper, tmp_path):
    import torch

    from trainer.replay import DeviceReplay

    data, table = hopper
    setup = peers.prepared(str(data), str(table), 0, 1)
    assert setup.settings.normalize_reward and setup.settings.lambda_base == 0.3  # the hopper task file's
    copy = penalised_copy(data, table, tmp_path / "copy.hdf5", lambda_base=setup.settings.lambda_base)
    dataset, scaler = peers.d3rlpy_inputs(copy)
    with h5py.File(copy) as f:
        rewards = f["rewards"][:]
    replay = DeviceReplay(setup.transitions, "cpu", setup.penalty, setup.reward_scale, setup.settings.scale_penalty)
    trained = replay.gather(torch.arange(N)[None]).rewards[0].numpy()  # geo-train's c·(r − P) at every row
    assert np.allclose(scaler.transform_numpy(rewards), trained, rtol=1e-6, atol=0)
    assert np.array_equal(np.concatenate([e.rewards[:, 0] for e in dataset.episodes]), rewards)
    iql = peers.d3rlpy_iql(setup, 5, scaler)
    iql.fit(dataset, n_steps=5, n_steps_per_epoch=5, show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    assert iql.grad_step == 5 and iql.predict(dataset.episodes[0].observations[:2]).shape == (2, 3)


def test_the_comparison_command_trains_both_rows_and_reports_the_claim(hopper, tmp_path, capsys):
    import json

    from test_report import write_run

    data, table = hopper
    out, ours = tmp_path / "results", tmp_path / "ours"
    from geo_common.digest import file_sha256

    setup = peers.prepared(str(data), str(table), 0, 1)
    name, sha = setup.transitions.name, file_sha256(table)
    # As the d3rlpy rows train: the data, seeds 0-3, 20 steps, 1 episode, the task's settings; Geo-IQL on the table.
    trained = {"train": {"dataset": name, "eval_episodes": 1}, "dataset": {"fingerprint": setup.transitions.fingerprint},
               "settings": setup.settings.to_dict(), "precision": "fp32",
               "table": {"sha256": sha, "lambda_base_used": setup.settings.lambda_base}}
    for algo, scores in (("iql", [1.0, 2.0, 3.0, 2.0]), ("geo-iql", [4.0, 5.0, 6.0, 5.0])):  # this project's runs beside them
        write_run(ours / "runs", name, algo, {"score": scores}, steps=20, config=trained)
    write_run(ours / "runs" / "bc", name, "bc", {"score": [9.0] * 4}, steps=20, config=trained)  # no d3rlpy row of BC
    for variant, change in (("lambda", {"table": {"sha256": sha, "lambda_base_used": 1.0}}),  # another λ: not beside them
                            ("bf16", {"precision": "bf16-tensors"}), ("data", {"dataset": {"fingerprint": "0" * 64}})):
        write_run(ours / "runs" / variant, name, "geo-iql", {"score": [50.0] * 4}, steps=20, config={**trained, **change})
    args = ["--dataset", str(data), "--penalties", str(table), "--seeds", "0,1,2,3", "--steps", "20", "--eval-every", "10",
            "--eval-episodes", "1", "--ours", str(ours), "--out", str(out)]
    peers.main(args)
    text = (out / "REPORT.md").read_text()
    assert "| IQL (d3rlpy) |" in text and "| Geo-IQL (d3rlpy: IQL on r − P) |" in text and "Hopper-v5" in text
    assert f"| {peers.CLAIM} |" in text and "λ_base 0.3" in text and "| IQL (this project) | 2.00 [1.00, 3.00] |" in text
    results = json.loads((out / "results.json").read_text())
    assert [c["claim"].partition(": the 95% CI")[0] for c in results["claims"]] == [
        peers.CLAIM, "IQL (this project) ≈ IQL (d3rlpy)", "Geo-IQL (this project) ≈ Geo-IQL (d3rlpy: IQL on r − P)"]
    assert all(c["status"] in ("held", "not held", "inconclusive at this budget") for c in results["claims"])
    assert "local regeneration" in results["dataset"] and set(results["rows"]) >= {"IQL (d3rlpy)", "Geo-IQL (this project)"}
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == sorted(f"{a}-seed{s}.{x}" for a in ("geo-iql", "iql") for s in (0, 1, 2, 3) for x in ("csv", "json"))
    assert peers.our_finals(ours, setup, sha, 20, [0, 1], 1) == {}  # other seeds: not beside them
    assert peers.our_finals(ours, setup, sha, 20, [0, 1, 2, 3], 10) == {}  # another evaluation
    found = peers.our_finals(ours, setup, sha, 20, [0, 1, 2, 3], 1)
    assert set(found) == {"iql", "geo-iql"} and list(found["geo-iql"]) == [4.0, 5.0, 6.0, 5.0]  # not a variant's 50s
    write_run(ours / "runs" / "again", name, "iql", {"score": [7.0] * 4}, steps=20, config=trained)
    with pytest.raises(peers.UserError, match="more than one run trained as these will be"):
        peers.our_finals(ours, setup, sha, 20, [0, 1, 2, 3], 1)
    shutil.rmtree(ours / "runs" / "again")
    assert list(peers.read_curve(out / "runs" / "geo-iql-seed1.csv")) == [10, 20]
    ran = json.loads((out / "runs" / "iql-seed0.json").read_text())  # what the run ran under, beside its curve
    assert ran["steps"] == 20 and ran["machine"] and ran["config"]["batch_size"] == 256 and ran["steps_per_s"] > 0
    assert not list(out.rglob("*.hdf5"))  # the copy was temporary: a results folder is committed
    capsys.readouterr()
    peers.main(args)  # a rerun trains nothing more
    assert "trained" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as stop:
        peers.main([*args[:-2], "--steps", "30", "--out", str(out)])  # other settings: never mixed in
    assert stop.value.code == 2 and "holds runs of other settings" in capsys.readouterr().err
    elsewhere = [a if a != str(ours) else str(tmp_path / "typo") for a in args]
    with pytest.raises(SystemExit) as stop:  # --ours mistyped: said before any training
        peers.main([*elsewhere[:-1], str(tmp_path / "fresh")])
    assert stop.value.code == 2 and "--ours" in capsys.readouterr().err and not (tmp_path / "fresh").exists()
    from geo_common.lock import output_lock

    with output_lock(out, "wait"), pytest.raises(SystemExit) as stop:  # another comparison writing it
        peers.main(args)
    assert stop.value.code == 2 and f"{out} is in use by pid" in capsys.readouterr().err
    (out / "runs" / "iql-seed3.csv").write_text("step,seed,score\n")  # a run cut before its first evaluation
    peers.main(args)  # is trained again, not read as finished
    assert list(peers.read_curve(out / "runs" / "iql-seed3.csv")) == [10, 20]
    record = out / "runs" / "iql-seed2.json"  # a run finished under other settings (the task file changed since)
    kept = record.read_text()
    ran["config"]["batch_size"] = 128
    record.write_text(json.dumps({**json.loads(kept), "config": ran["config"]}))
    with pytest.raises(SystemExit) as stop:
        peers.main(args)
    assert stop.value.code == 2 and "iql-seed2.csv: finished with other settings (batch_size)" in capsys.readouterr().err
    record.write_text(kept)
    curve = out / "runs" / "iql-seed2.csv"
    curve.write_text(curve.read_text() + "30,2,\n")  # an edited curve, a row without its score: one error line
    with pytest.raises(SystemExit) as stop:
        peers.main(args)
    assert stop.value.code == 2 and "iql-seed2.csv: not a readable curve" in capsys.readouterr().err
    for wrong, said in ((["--steps", "25"], "not a multiple of --eval-every 10"), (["--seeds", "0,-1"], "negative")):
        with pytest.raises(SystemExit) as stop:
            peers.main([*args[:-2], "--out", str(tmp_path / "wrong"), *wrong])
        assert stop.value.code == 2 and said in capsys.readouterr().err and not (tmp_path / "wrong").exists()


def test_a_stopped_run_continues_from_its_checkpoint_as_if_never_stopped(hopper, tmp_path, monkeypatch, capsys):
    """Stopped after its second evaluation (Ctrl-C, the session's end), a run continues from its checkpoint to the
    curve and losses of the run never stopped; the checkpoint goes when the run finishes; a damaged one is one error."""
    import json

    data, table = hopper
    copy = penalised_copy(data, table, tmp_path / "copy.hdf5", lambda_base=0.3)

    def run(name: str) -> str:
        return Path(peers.train_one(str(data), str(table), str(copy), list(peers.ROWS)[1], 0, 30, 10, 1,
                                    str(tmp_path / f"{name}.csv"))).read_text()

    straight = run("straight")
    assert straight.splitlines()[0].split(",")[:3] == ["step", "seed", "score"] and "actor_loss" in straight
    saved = peers._save_checkpoint

    def stopped_after_20(path, run, algo, done, *rest):
        saved(path, run, algo, done, *rest)
        if done == 20:
            raise KeyboardInterrupt

    monkeypatch.setattr(peers, "_save_checkpoint", stopped_after_20)
    with pytest.raises(KeyboardInterrupt):
        run("stopped")
    assert (tmp_path / "stopped.ckpt").is_file() and not (tmp_path / "stopped.csv").exists()
    monkeypatch.setattr(peers, "_save_checkpoint", saved)
    import torch

    older = torch.load(tmp_path / "stopped.ckpt", weights_only=True)
    torch.save({**older, "d3rlpy": "2.0.0"}, tmp_path / "older.ckpt")
    shutil.copy(tmp_path / "stopped.ckpt", tmp_path / "cut.ckpt")
    capsys.readouterr()
    assert run("stopped") == straight  # bit for bit: networks, optimisers, the cosine schedule, the generators
    said = capsys.readouterr().out  # one line an evaluation, from where it continued
    assert "stopped: step 30/30, score" in said and "step 20/30" not in said
    assert not (tmp_path / "stopped.ckpt").exists()
    ran = json.loads((tmp_path / "stopped.json").read_text())
    assert [(s["from"], s["to"]) for s in ran["segments"]] == [(0, 20), (20, 30)] and ran["steps_per_s"] > 0
    with pytest.raises(peers.UserError, match="older.ckpt: trained by d3rlpy 2.0.0 up to step 20; this is d3rlpy"):
        run("older")
    changed = {**older["config"], "expectile": 0.9}
    torch.save({**older, "config": changed}, tmp_path / "changed.ckpt")  # the task file's expectile changed since
    with pytest.raises(peers.UserError, match=r"changed.ckpt: trained up to step 20 with other settings \(expectile:"):
        run("changed")
    torch.save({**older, "run": "IQL (d3rlpy), seed 0"}, tmp_path / "other.ckpt")  # IQL's, renamed as Geo-IQL's
    with pytest.raises(peers.UserError, match=r"the checkpoint of run IQL \(d3rlpy\), seed 0, not of Geo-IQL"):
        run("other")
    with open(tmp_path / "cut.ckpt", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(peers.UserError, match="cut.ckpt: not a checkpoint of this run.*remove it"):
        run("cut")


def test_with_jobs_an_error_in_one_run_stops_them_all_at_once(hopper, tmp_path, capsys):
    """--jobs 2 with one run's checkpoint damaged: one `error:` line as soon as that run fails, the other runs
    stopped (they continue from their checkpoints on a rerun), not trained to the end first."""
    import json

    from geo_common.digest import file_sha256

    data, table = hopper
    out = tmp_path / "out"
    (out / "runs").mkdir(parents=True)
    setup = peers.prepared(str(data), str(table), 0, 1)
    (out / "settings.json").write_text(json.dumps({  # as train_all records it: this folder is a comparison of ours
        "dataset_fingerprint": setup.transitions.fingerprint, "table_sha256": file_sha256(table), "lambda_base": 0.3,
        "steps": 200, "eval_every": 10, "eval_episodes": 1}))
    (out / "runs" / "iql-seed0.ckpt").write_bytes(b"not a checkpoint")  # the first job
    with pytest.raises(SystemExit) as stop:
        peers.main(["--dataset", str(data), "--penalties", str(table), "--seeds", "0,1,2,3", "--steps", "200",
                    "--eval-every", "10", "--eval-episodes", "1", "--ours", str(tmp_path), "--jobs", "2", "--out", str(out)])
    assert stop.value.code == 2 and "iql-seed0.ckpt: not a checkpoint of this run" in capsys.readouterr().err
    assert len(list((out / "runs").glob("*.csv"))) < 7  # 8 runs of 200 steps: stopped, not trained to the end
    assert not list(tmp_path.glob(".*.lock"))


def test_ctrl_c_says_the_runs_are_kept_and_the_rerun_continues_them(hopper, tmp_path, monkeypatch, capsys):
    """Ctrl-C after a run's first evaluation: exit 130, one line saying where its checkpoint is and that the same
    command continues it (click alone said "aborted"), the lock released; the rerun starts from that checkpoint."""
    data, table = hopper
    out = tmp_path / "out"
    saved = peers._save_checkpoint

    def interrupted(*args, **kwargs):  # Ctrl-C as the first checkpoint is written
        saved(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(peers, "_save_checkpoint", interrupted)
    command = ["--dataset", str(data), "--penalties", str(table), "--seeds", "0", "--steps", "20", "--eval-every", "10",
               "--eval-episodes", "1", "--ours", str(tmp_path), "--out", str(out)]
    with pytest.raises(SystemExit) as stop:
        peers.main(command)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 130 and err[-1] == (f"interrupted: each unfinished run keeps its checkpoint of its last "
                                                  f"evaluation in {out / 'runs'}; the same command continues them (with any --jobs)")
    assert (out / "runs" / "iql-seed0.ckpt").is_file() and not list(tmp_path.glob(".*.lock"))
    monkeypatch.setattr(peers, "_save_checkpoint", saved)
    peers.main(command)
    assert (out / "REPORT.md").is_file() and not list((out / "runs").glob("*.ckpt"))  # continued and finished


def test_fewer_than_four_seeds_decide_no_claim():
    """As the report: with 3 seeds a 95% bootstrap CI decides null pairs far too often (pairs.MIN_SEEDS)."""
    three, four = np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0, 2.0])
    rows = list(peers.ROWS)
    assert [v for _, v, _ in peers.claims({rows[0]: three, rows[1]: three + 50}, {"iql": three})] == ["not tested"] * 2
    assert [v for _, v, _ in peers.claims({rows[0]: four, rows[1]: four + 50}, {"iql": four})] == ["held", "held"]


def test_a_discrete_dataset_is_refused_before_anything_is_written(tmp_path, capsys):
    from penalty_builder.build import build_table

    table = build_table("icu-sepsis-v2", out=tmp_path / "sepsis.parquet", progress=False)  # IVF: seconds
    with pytest.raises(SystemExit) as stop:
        peers.main(["--dataset", "icu-sepsis-v2", "--penalties", str(table), "--ours", str(tmp_path), "--steps", "20",
                    "--eval-every", "10", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "continuous actions only" in capsys.readouterr().err and not (tmp_path / "out").exists()

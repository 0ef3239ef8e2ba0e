"""geo-train --precision and the one-thread default; python -m geo_reproduce --jobs gives each run the results it has alone."""
from __future__ import annotations

import json
import os
import warnings
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_reproduce import cli, estimates, execution, identity, plan as plans, stages
from test_geo_train import collected_hopper, read_rows
from trainer.cli import main
from trainer.loop import TrainConfig, train
from trainer.run import RunDir


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collected_hopper(tmp_path_factory.mktemp("jobs"), 1500)


def config(data, out, **extra) -> TrainConfig:
    dataset, tiny = data
    return TrainConfig(device="cpu", dataset=str(dataset), algo="iql", env="none", steps=30, log_every=10, config=str(tiny),
                       out=str(out), progress=False, **extra)


def back_to_step_20(run) -> None:
    """The finished run as it stood at its step-20 checkpoint: a resume continues it (a finished one's changes nothing)."""
    (run / "checkpoints" / "latest.pt").write_bytes((run / "checkpoints" / "step_20.pt").read_bytes())
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "steps_done": 20, "finished": False}))


def test_precision_is_recorded_and_kept_on_resume(data, tmp_path, monkeypatch):
    from trainer.nets import effective_precision

    computed = effective_precision("bf16", "cpu")[0]  # what --precision bf16 computes on this CPU
    torch.set_num_threads(2)
    run = train(config(data, tmp_path / "bf16", precision="bf16", checkpoint_every=10))
    stored = json.loads((run / "config.json").read_text())
    assert stored["train"]["precision"] == "bf16" and stored["precision"] == computed
    assert stored["torch_threads"] == 1  # the CPU default: one thread, whatever torch had
    assert torch.get_num_threads() == 2
    seen = []
    import trainer.nets as nets_module  # build_algorithm reads set_precision from it at the call

    original = nets_module.set_precision
    monkeypatch.setattr(nets_module, "set_precision", lambda modules, p: seen.append(p) or original(modules, p))
    back_to_step_20(run)
    train(TrainConfig(resume=str(run), progress=False))
    assert seen == [computed]
    fp32 = train(config(data, tmp_path / "fp32"))
    assert (read_rows(fp32) != read_rows(run)) == (computed != "fp32")  # bf16 really ran where it can
    bad = CliRunner().invoke(main, ["--dataset", str(data[0]), "--precision", "fp16", "--env", "none"])
    assert bad.exit_code == 2 and "--precision" in bad.output


@pytest.fixture
def no_bf16_units(monkeypatch):
    """This CPU as one without bf16 units, where oneDNN's bf16 mode computes fp32, on any machine."""
    from trainer import nets

    monkeypatch.setattr(nets, "bf16_support", lambda: "none")
    monkeypatch.setattr(nets, "bf16_tensor_units", lambda: False)


def test_bf16_without_bf16_units_warns_computes_fp32_and_records_it(data, tmp_path, no_bf16_units):
    with pytest.warns(UserWarning, match="computes fp32"):
        run = train(config(data, tmp_path / "bf16", precision="bf16"))
    fp32 = train(config(data, tmp_path / "fp32"))
    stored = json.loads((run / "config.json").read_text())
    assert stored["train"]["precision"] == "bf16" and stored["precision"] == "fp32"
    assert read_rows(run) == read_rows(fp32)  # the plain fp32 path: the same numbers


# (oneDNN's mode, bf16 units) → what auto and bf16 compute: AMX; an AMD EPYC Zen 4/5 (AVX512-BF16, the mode computes
# fp32); a CPU without bf16 units whose mode emulates bf16; one where it computes fp32.
@pytest.mark.parametrize("support, units, auto, bf16, warns", [
    ("native", True, "bf16", "bf16", False), ("none", True, "fp32", "bf16-tensors", False),
    ("emulated", False, "fp32", "bf16", True), ("none", False, "fp32", "fp32", True)])
def test_auto_is_bf16_only_where_onednns_mode_runs_on_bf16_units(monkeypatch, support, units, auto, bf16, warns):
    from trainer import nets

    monkeypatch.setattr(nets, "bf16_support", lambda: support)
    monkeypatch.setattr(nets, "bf16_tensor_units", lambda: units)
    assert nets.effective_precision("auto", "cpu") == (auto, None)
    assert nets.effective_precision("fp32", "cpu") == ("fp32", None)
    computed, warning = nets.effective_precision("bf16", "cpu")
    assert computed == bf16 and (warning is not None) == warns
    assert nets.effective_precision("auto", "cuda") == ("fp32", None)
    assert nets.effective_precision("bf16", "cuda") == ("bf16-tensors", None)
    computed, warning = nets.effective_precision("bf16-tensors", "cpu")  # that path on every machine, slow without units
    assert computed == "bf16-tensors" and (warning is None) == units and nets.effective_precision("bf16-tensors", "cuda") == (computed, None)
    assert plans.PROFILES["cpu"].budget("mujoco", "iql")["precision"] == "fp32"  # Table 1: one precision on every machine


@pytest.mark.parametrize("support, units, auto", [("native", True, "bf16"), ("none", True, "bf16-tensors"),
                                                  ("emulated", False, "fp32"), ("none", False, "fp32")])
def test_auto_picks_bf16_tensors_only_on_a_cpu_kind_where_they_are_validated(monkeypatch, support, units, auto):
    """Issue 46's rule: bf16 tensors validated against fp32 (and faster) on a CPU kind are auto's there, on bf16
    units the mode does not use; AMX keeps the mode; no other kind, and no CPU without bf16 units, takes them."""
    from geo_common import cpu
    from trainer import nets

    monkeypatch.setattr(nets, "bf16_support", lambda: support)
    monkeypatch.setattr(nets, "bf16_tensor_units", lambda: units)
    monkeypatch.setattr(cpu, "kind", lambda: "AMD EPYC (family 26, model 2)")
    monkeypatch.setattr(nets, "BF16_TENSORS_VALIDATED", {"AMD EPYC (family 25, model 17)": "a Zen 4's validation"})
    assert nets.effective_precision("auto", "cpu") == ("fp32" if auto == "bf16-tensors" else auto, None)  # another kind's
    monkeypatch.setattr(nets, "BF16_TENSORS_VALIDATED", {"AMD EPYC (family 26, model 2)": "this kind's validation"})
    assert nets.effective_precision("auto", "cpu") == (auto, None)
    assert nets.effective_precision("auto", "cuda") == ("fp32", None)  # validated on CPUs, not on a GPU


def test_a_run_keeps_its_precision_and_a_bf16_run_its_machine(data, tmp_path, monkeypatch):
    from geo_common import cpu
    from trainer import nets

    monkeypatch.setattr(nets, "bf16_support", lambda: "native")
    run = train(config(data, tmp_path / "run", precision="bf16", checkpoint_every=10))
    back_to_step_20(run)
    before = (run / "config.json").read_bytes()
    monkeypatch.setattr(nets, "bf16_support", lambda: "none")
    monkeypatch.setattr(nets, "bf16_tensor_units", lambda: False)
    with pytest.raises(UserError, match=r"computes in bf16 \(its config.json\), but here its --precision computes fp32: "
                                        r"a run keeps one precision"):
        train(TrainConfig(resume=str(run), progress=False))
    monkeypatch.setattr(nets, "bf16_support", lambda: "native")
    monkeypatch.setattr(cpu, "describe", lambda: "Another CPU, AMX-BF16")
    with pytest.raises(UserError, match=r"computes in bf16 on .* \(its config.json\); this is Another CPU, AMX-BF16: a bf16 "
                                        r"run finishes on the machine it began on"):
        train(TrainConfig(resume=str(run), progress=False))
    assert (run / "config.json").read_bytes() == before  # refused before anything was written
    from trainer.setup import describe_config

    assert "precision" in describe_config(TrainConfig(resume=str(run)))  # inspecting it computes nothing: not refused
    monkeypatch.undo()
    monkeypatch.setattr(nets, "bf16_support", lambda: "native")
    monkeypatch.setattr(cpu, "describe", lambda: "AMD EPYC (family 26, model 2), AVX-512, AVX512-BF16, no AMX")
    stored = json.loads(before)  # begun where describe() did not name the family and model yet: the same CPU
    stored["device_info"]["cpu"] = "AMD EPYC, AVX-512, AVX512-BF16, no AMX"
    (run / "config.json").write_text(json.dumps(stored))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "continues on another CPU"
        train(TrainConfig(resume=str(run), progress=False))
    after = json.loads((run / "config.json").read_text())
    assert RunDir(run).read_summary()["finished"]  # the precise name recorded, silently: later moves are seen
    assert after["resumes"][-1]["changed"] == {"cpu": ["AMD EPYC, AVX-512, AVX512-BF16, no AMX",
                                                       "AMD EPYC (family 26, model 2), AVX-512, AVX512-BF16, no AMX"]}
    from trainer.run import cpu_history

    assert [name for _, name in cpu_history(after)] == ["AMD EPYC (family 26, model 2), AVX-512, AVX512-BF16, no AMX"]
    monkeypatch.undo()
    fp32 = train(config(data, tmp_path / "fp32", checkpoint_every=10))
    back_to_step_20(fp32)
    monkeypatch.setattr(cpu, "describe", lambda: "Another CPU, AMX-BF16")
    with pytest.warns(UserWarning, match="it continues on Another CPU"):  # fp32 carries across machines, recorded
        train(TrainConfig(resume=str(fp32), progress=False))


def test_parallel_runs_match_serial_runs(data, tmp_path):
    configs = lambda root: [config(data, root / f"seed{s}", seeds=(s,), precision=p) for s, p in ((0, "fp32"), (1, "bf16"))]  # noqa: E731
    serial = [train(c) for c in configs(tmp_path / "serial")]
    with execution.make_executor("local", 2) as pool:
        parallel = [f.result() for f in [pool.submit(stages.train_run, c) for c in configs(tmp_path / "parallel")]]
    for a, b in zip(serial, parallel):
        assert read_rows(a) == read_rows(b)  # bit for bit, in another process beside another run




class FakeStage:
    """A training stage as the parallel runner sees it: estimate, prepare (what to train, or None), complete."""

    def __init__(self, name: str, seconds: float, todo):
        self.name, self.seconds, self.todo = name, seconds, todo

    def estimate(self) -> float:
        return self.seconds

    def prepare(self, progress: bool):
        return self.todo

    def complete(self) -> str:
        return "trained" if self.todo else "skipped (finished)"


def test_execute_parallel_runs_longest_first_and_skips_finished(tmp_path, monkeypatch):
    trained, log = [], []
    monkeypatch.setattr(execution, "train_run", lambda c: trained.append(c) or c)
    training = [FakeStage("short", 1.0, "a"), FakeStage("done", 0.0, None), FakeStage("long", 9.0, "b")]
    plan = plans.Plan(plans.PROFILES["smoke"], [], [], tmp_path)
    with ThreadPoolExecutor(max_workers=1) as pool:
        timings = execution.execute_parallel(plan, training, estimates.Rates(), 1, 3, 0.0, pool, log=log.append)
    assert trained == ["b", "a"]
    assert timings["done"] == "skipped (finished)" and timings["long"].startswith("trained")


def test_jobs_values():
    assert cli.parse_jobs("2") == 2 and cli.parse_jobs("auto") >= 1
    for bad in ("0", "x", "-1"):
        with pytest.raises(UserError):
            cli.parse_jobs(bad)


def tiny_plan(data, artifacts) -> tuple[plans.Plan, list]:
    """A reproduce plan of two training runs (BC, IQL; two seeds, 30 steps, one evaluation episode) on a small hopper
    file, its table built here: what `python -m geo_reproduce --jobs 2` runs, at a size a test can afford."""
    from penalty_builder.build import build_table

    job = plans.DataJob("hopper-medium-replay", "capped-regeneration", str(data[0]), cap=1500)
    budget = {"profile": "test", "steps": 30, "eval_every": 30, "checkpoint_every": 30, "eval_episodes": 1,
              "seeds": [0, 1], "precision": "fp32"}
    plan = plans.Plan(plans.PROFILES["smoke"], [job], [plans.TrainJob(job, a, budget, job.table_path(artifacts))
                                                       for a in ("bc", "iql")], artifacts)
    build_table(job.dataset, out=job.table_path(artifacts), index="flat", progress=False)
    torch.set_num_threads(1)  # FAISS set OpenMP's (shared) thread count to every core
    return plan, stages.stages(plan, identity.Fingerprints(), estimates.Rates())[1]


def test_a_plan_on_a_local_ray_cluster_gives_the_local_pools_results(data, tmp_path):
    """--executor ray (issue 21.8): the same plan on a local Ray cluster and on the local process pool, run for run.
    One worker each (one torch import): what is tested is the way there and back, not the speed-up."""
    ray = pytest.importorskip("ray", reason="the ray extra: pip install ray (.ci/run installs it)")
    results = {}
    for kind in ("local", "ray"):
        plan, training = tiny_plan(data, tmp_path / kind)
        try:
            try:
                pool = execution.make_executor(kind, 1)  # Ray: a local ray.init(num_cpus=1, include_dashboard=False)
            except Exception as exc:  # Ray's own node start-up (it times out on an overloaded machine), not ours
                if "timed out during startup" not in str(exc):
                    raise
                pytest.skip(f"Ray could not start a local node here: {exc}")
            with pool:
                timings = execution.execute_parallel(plan, training, estimates.Rates(), 1, 2, 0.0, pool, log=lambda line: None)
            if kind == "ray":  # Ray's default niceness of 15 starves its runs beside any other load
                assert ray.get(ray.remote(lambda: os.nice(0)).remote()) == 0  # by value: tests/ is not on Ray's path
        finally:
            ray.shutdown()
        assert [t.split(" ")[0] for t in timings.values()] == ["trained", "trained"]
        results[kind] = {stage.job.algo: read_rows(stage.run_dir()) for stage in training}
        assert all(any(r[2] == "eval" for r in rows) for rows in results[kind].values())
    assert results["ray"] == results["local"]  # bit for bit, run for run


def test_a_plan_resolves_precision_for_its_training_device_before_any_stage(monkeypatch):
    import dataclasses

    from trainer import setup

    monkeypatch.setattr(setup, "resolve_device", lambda device: torch.device("cuda"))  # a CUDA box, without one
    cpu_profile = plans.PROFILES["cpu"]
    assert cpu_profile.budget("mujoco", "iql")["precision"] == "fp32"  # auto: fp32 on CUDA
    plan = plans.make_plan(dataclasses.replace(cpu_profile, precision="bf16"), plans.PUBLISHED, ("hopper",),
                           locate=lambda name: None)
    assert {job.budget["precision"] for job in plan.train} == {"bf16-tensors"}

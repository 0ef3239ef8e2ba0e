"""The training device without a GPU: every algorithm's step on the meta device, the device rules of a run's
record, identity and resume, and the resources parallel runs ask for (docs/training.md, "On a GPU")."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import gpu_check  # noqa: E402  (bench/gpu_check.py: the fixed batches and the algorithms as trainer/loop.py builds them)

SEEDS, B = [0, 1], 8


@pytest.fixture
def meta_fused_adam(monkeypatch):
    """Fused Adam (the trainer's optimiser) on meta: torch's fused kernels have meta implementations, only its
    device list leaves meta out."""
    import torch.optim.optimizer as optimizer

    supported = optimizer._get_fused_kernels_supported_devices
    monkeypatch.setattr(optimizer, "_get_fused_kernels_supported_devices", lambda: [*supported(), "meta"])


@pytest.mark.parametrize("kind,algo", gpu_check.ALGORITHMS)
def test_every_update_runs_on_the_meta_device_without_a_host_sync(kind, algo, meta_fused_adam):
    """On meta, a tensor made without the device meets meta ones and fails, and a host sync (.item(), .cpu(),
    float(t), bool(t), numpy) raises: what would silently slow or break a CUDA step fails here."""
    model = gpu_check.build(kind, algo, "meta", SEEDS, hidden=16)
    batch = gpu_check.fixed_batch(kind, "meta", len(SEEDS), B, penalised=algo == "geo-iql")
    for _ in range(2):  # the second step: optimiser state and schedules exist
        losses = model.update(batch)
    assert losses and all(v.device.type == "meta" and v.shape == (len(SEEDS),) for v in losses.values())
    obs = torch.zeros(len(SEEDS), 3, gpu_check.OBS, device="meta")
    assert model.act(obs).device.type == "meta"


def test_a_host_sync_fails_on_the_meta_device():
    """The check's premise: each host sync the step must not do raises on meta."""
    t = torch.ones(2, device="meta")
    for sync in (lambda: t.sum().item(), lambda: t.cpu(), lambda: float(t.sum()), lambda: bool(t.sum() > 0)):
        with pytest.raises((RuntimeError, NotImplementedError)):
            sync()


# --- the device of a run: resolution, record, resume ---------------------------------------------------------------

@pytest.fixture
def one_gpu(monkeypatch):
    """This machine as one with one CUDA device (nothing runs on it: the rules only)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)


def test_a_cuda_index_beyond_the_device_count_is_one_error(one_gpu):
    from geo_common.errors import UserError
    from trainer.device import resolve_device

    assert resolve_device("cuda:0") == torch.device("cuda:0") and resolve_device("auto") == torch.device("cuda")
    with pytest.raises(UserError, match=r"--device cuda:1: this machine has 1 CUDA device \(cuda:0\)") as raised:
        resolve_device("cuda:1")
    assert "\n" not in str(raised.value)
    with pytest.raises(UserError, match="expected auto, cpu or cuda"):
        resolve_device("meta")


def test_fp32_matmuls_are_pinned_for_the_run_and_restored(monkeypatch):
    from geo_common.errors import UserError
    from trainer.device import TF32_OVERRIDE, pinned_fp32_matmuls

    before = torch.backends.cuda.matmul.fp32_precision
    torch.backends.cuda.matmul.fp32_precision = "tf32"  # what a library may have set
    try:
        with pinned_fp32_matmuls(torch.device("cpu")):
            assert torch.backends.cuda.matmul.fp32_precision == "ieee" and torch.backends.cudnn.fp32_precision == "ieee"
        assert torch.backends.cuda.matmul.fp32_precision == "tf32"
    finally:
        torch.backends.cuda.matmul.fp32_precision = before
    monkeypatch.setenv(TF32_OVERRIDE, "1")
    with pytest.raises(UserError, match=TF32_OVERRIDE):
        with pinned_fp32_matmuls(torch.device("cuda")):
            pass


def test_a_cuda_device_record_names_the_gpu_its_libraries_and_the_matmul_precision(one_gpu, monkeypatch):
    from trainer.device import describe, label, pinned_fp32_matmuls

    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "NVIDIA H100")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    with pinned_fp32_matmuls(torch.device("cuda")):
        record = describe(torch.device("cuda"))
    assert record["kind"] == "cuda" and record["gpu"] == "NVIDIA H100" and record["matmul_precision"] == "ieee"
    assert {"cuda", "cublas", "cudnn", "deterministic_algorithms", "cublas_workspace_config"} <= set(record)
    assert label(torch.device("cuda")) == "cuda:0 (NVIDIA H100)"
    assert describe(torch.device("cpu"))["kind"] == "cpu"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """An unfinished CPU run (20 of 30 steps checkpointed) and its inputs."""
    from test_geo_train import collected_hopper
    from trainer.loop import TrainConfig, train

    root = tmp_path_factory.mktemp("device")
    dataset, tiny = collected_hopper(root, 600)
    run = train(TrainConfig(dataset=str(dataset), algo="iql", env="none", steps=30, log_every=10, checkpoint_every=10,
                            config=str(tiny), out=str(root / "run"), progress=False, device="cpu"))
    (run / "checkpoints" / "latest.pt").write_bytes((run / "checkpoints" / "step_20.pt").read_bytes())
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "steps_done": 20, "finished": False}))
    return run


def test_a_run_records_its_device(tiny_run):
    import json

    stored = json.loads((tiny_run / "config.json").read_text())
    assert stored["device"] == "cpu" and stored["device_info"]["kind"] == "cpu" and stored["device_info"]["cpu"]


def test_a_resume_trains_on_the_runs_device_not_this_machines_auto(tiny_run, one_gpu, monkeypatch):
    import json

    from geo_common.errors import UserError
    from trainer import setup
    from trainer.loop import TrainConfig, train

    assert setup.with_stored(TrainConfig(resume=str(tiny_run)))[0].device == "cpu"  # auto would be CUDA here
    # An explicit device of another kind is refused before any data loads.
    monkeypatch.setattr(setup, "load_dataset", lambda *a: pytest.fail("data loaded before the device check"))
    with pytest.raises(UserError, match=r"trained on cpu \(its config.json\); resume it on cpu \(--device cpu\)"):
        train(TrainConfig(resume=str(tiny_run), device="cuda", progress=False))
    monkeypatch.undo()
    train(TrainConfig(resume=str(tiny_run), progress=False))
    stored = json.loads((tiny_run / "config.json").read_text())
    assert json.loads((tiny_run / "summary.json").read_text())["finished"]
    [record] = stored["resumes"]
    assert record["step"] == 20 and record["changed"] == {}  # the same device, machine and libraries: nothing to say


def _now(stored: dict, **changes) -> dict:
    """What a resume runs under (RunDir.record_resume's `now`): the run's own start, but for `changes`."""
    from trainer.run import STARTED

    return {**{option: started(stored) for option, started in STARTED.items()}, **changes}


def test_a_resume_on_another_device_of_its_kind_says_so_and_records_the_step(tiny_run, tmp_path):
    import json

    from trainer.run import RunDir

    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    stored = {**json.loads((tiny_run / "config.json").read_text()), "device": "cuda:0 (NVIDIA A100)", "resumes": []}
    run.config_path.write_text(json.dumps(stored))
    run.record_resume(50, _now(stored))
    assert run.read_config()["resumes"][0]["changed"] == {}
    with pytest.warns(UserWarning, match=r"trained on cuda:0 \(NVIDIA A100\) up to step 50; it continues on cuda:0 \(NVIDIA H100\)"):
        run.record_resume(50, _now(stored, device="cuda:0 (NVIDIA H100)"))
    assert run.read_config()["resumes"][1]["changed"] == {"device": ["cuda:0 (NVIDIA A100)", "cuda:0 (NVIDIA H100)"]}
    assert RunDir.device(run.read_config()) == "cuda:0 (NVIDIA H100)"
    assert run.read_config()["device"] == "cuda:0 (NVIDIA A100)"  # config.json keeps what the run began under


def test_a_resume_on_another_cpu_or_with_other_libraries_says_so_and_records_the_step(tiny_run, tmp_path):
    import json

    from geo_common import cpu
    from trainer.run import RunDir, history

    stored = json.loads((tiny_run / "config.json").read_text())
    assert stored["device_info"]["cpu"] == cpu.describe() and stored["versions"]["mujoco"]
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    old = {k: v for k, v in stored.items() if k not in ("device_info", "resumes")}  # a run from before config.json named its CPU
    run.config_path.write_text(json.dumps(old))
    newer = {**stored["versions"], "mujoco": "99.0.0"}
    with pytest.warns(UserWarning) as said:
        run.record_resume(44_694, _now(old, cpu="AMD EPYC", versions=newer))
    messages = [str(w.message) for w in said]
    assert any("trained on (not recorded) up to step 44694; it continues on AMD EPYC" in m for m in messages)
    assert any(f"continues at step 44694 with mujoco {stored['versions']['mujoco']} → 99.0.0" in m for m in messages)
    config = run.read_config()
    [record] = config["resumes"]
    assert record["step"] == 44_694 and record["machine"] == "AMD EPYC" and record["when"].endswith("+00:00")
    assert record["changed"] == {"cpu": ["(not recorded)", "AMD EPYC"], "versions": [stored["versions"], newer]}
    run.record_resume(50_000, _now(old, cpu="AMD EPYC", versions=newer))  # the same again: nothing new
    assert run.read_config()["resumes"][1]["changed"] == {}
    assert history(run.read_config(), "cpu") == [(0, "(not recorded)"), (44_694, "AMD EPYC")]
    # A run resumed by a version before issue 44 kept its changes as <option>_from_step: read the same way.
    older = {**old, "cpu_from_step": {"0": "Xeon", "30": "AMD EPYC"}}
    assert history(older, "cpu") == [(0, "Xeon"), (30, "AMD EPYC")]


def test_bf16_on_cuda_is_bf16_tensors_and_auto_stays_fp32_there():
    from trainer.setup import resolve_precision

    assert resolve_precision("bf16", torch.device("cuda")) == "bf16-tensors"
    assert resolve_precision("auto", torch.device("cuda")) == "fp32"  # bf16 tensors not validated: auto keeps fp32


# --- reproduce: the device in a run's identity, checked at plan time, and what parallel runs ask for ---------------

def _quick_plan(tmp_path, device: str = "cpu"):
    from geo_reproduce import plan as plans

    return plans.make_plan(plans.PROFILES["quick"], tmp_path, ("hopper",), ("iql",), locate=lambda name: None, device=device)


def test_a_cpu_runs_hash_is_what_it_was_before_the_device_was_in_the_identity(tmp_path, monkeypatch):
    """Pinned: the hash this job had before the device could be part of a run's identity (committed CPU runs are
    found by their hashes). It covers trainer/configs/hopper-medium-replay.toml and the quick profile's budget."""
    from geo_reproduce.identity import job_identity, job_key

    monkeypatch.chdir(__file__.rsplit("/tests/", 1)[0])  # the dataset path is relative to the checkout
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    job = _quick_plan(tmp_path, "auto").train[0]
    assert job.data.dataset == "datasets/capped-5000/hopper-medium-replay-gen.hdf5"
    identity = job_identity(job, "fp-0123", "sha-4567")
    assert "device" not in identity and job_key(identity) == "e4e6474b520f7497"


def test_committed_runs_are_found_by_their_identitys_hash():
    import json
    from pathlib import Path

    from geo_reproduce.identity import job_key

    root = Path(__file__).resolve().parents[1] / "docs" / "results"
    stamps = sorted(root.glob("*/runs/*/reproduce.json"))
    assert stamps
    for stamp in stamps:
        assert job_key(json.loads(stamp.read_text())["identity"]) == stamp.parent.name, stamp


def test_a_cuda_run_is_another_run_and_is_told_its_device(tmp_path, one_gpu, monkeypatch):
    from geo_reproduce.identity import job_identity, job_key

    monkeypatch.chdir(__file__.rsplit("/tests/", 1)[0])
    cpu_job, cuda_job = _quick_plan(tmp_path, "cpu").train[0], _quick_plan(tmp_path, "auto").train[0]
    assert cuda_job.device == "cuda" and cpu_job.device == "cpu"
    cuda_identity = job_identity(cuda_job, "fp-0123", "sha-4567")
    assert cuda_identity["device"] == "cuda"
    assert job_key(cuda_identity) != job_key(job_identity(cpu_job, "fp-0123", "sha-4567"))
    assert cuda_job.train_config().device == "cuda" and cuda_job.train_config(resume=tmp_path).device == "cuda"
    assert "--device cuda " in cuda_job.command(tmp_path) and "--device" not in cpu_job.command(tmp_path)


def test_a_plan_resolves_bf16_on_cuda_and_refuses_a_missing_device(tmp_path, one_gpu):
    import dataclasses

    from geo_common.errors import UserError
    from geo_reproduce import plan as plans

    plan = plans.make_plan(dataclasses.replace(plans.PROFILES["quick"], precision="bf16"), tmp_path, ("hopper",),
                           locate=lambda name: None, device="cuda")
    assert {job.budget["precision"] for job in plan.train} == {"bf16-tensors"}  # resolved before any stage, in the hash
    with pytest.raises(UserError, match="this machine has 1 CUDA device"):
        plans.make_plan(plans.PROFILES["quick"], tmp_path, ("hopper",), locate=lambda name: None, device="cuda:3")


@pytest.mark.parametrize("kind,jobs,cores,gpus,cpus,share", [
    ("cpu", 4, 16, 0, 1, 0.0), ("cuda", 4, 16, 1, 2, 0.25), ("cuda", 4, 4, 1, 1, 0.25), ("cuda", 3, 16, 2, 2, 0.5),
    ("cuda", 1, 16, 1, 2, 1.0), ("cuda", 2, 16, 4, 2, 1.0)])
def test_run_resources(kind, jobs, cores, gpus, cpus, share):
    from geo_reproduce.execution import RunResources, run_resources

    assert run_resources(kind, jobs, cores, gpus) == RunResources(cpus=cpus, gpus=share)


class FakeRay:
    """What RayExecutor calls of Ray, recording the resources asked for (no Ray install needed)."""

    def __init__(self):
        self.init_kwargs, self.remote_options = None, None

    def is_initialized(self):
        return False

    def init(self, **kwargs):
        self.init_kwargs = kwargs

    def remote(self, **options):
        self.remote_options = options
        return lambda fn: fn


@pytest.mark.parametrize("device,options", [("cpu", {"num_cpus": 1}), ("cuda", {"num_cpus": 2, "num_gpus": 0.5})])
def test_ray_asks_for_a_gpu_share_when_cuda_trains(device, options, monkeypatch):
    import sys

    from geo_reproduce import execution

    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    resources = execution.run_resources(device, 2, 16, 1)
    execution.make_executor("ray", 2, resources)
    assert ray.remote_options == options and ray.init_kwargs["num_cpus"] == 2 * options["num_cpus"]


def test_parallel_cuda_runs_get_their_threads(tmp_path):
    from concurrent.futures import Future

    from geo_reproduce import execution
    from trainer.setup import TrainConfig

    class Stage:
        name = "train x"

        def estimate(self):
            return 1.0

        def prepare(self, progress):
            return TrainConfig(dataset="x", device="cuda")

        def complete(self):
            return "trained"

    class Pool:
        submitted = []

        def submit(self, fn, config):
            self.submitted.append(config)
            future = Future()
            future.set_result(None)
            return future

    rates = type("Rates", (), {"save": lambda self, path: None})()
    execution.execute_parallel(_quick_plan(tmp_path), [Stage()], rates, 1, 1, 0.0, Pool(), log=lambda line: None, threads=2)
    assert [c.threads for c in Pool.submitted] == [2]


def test_gpu_check_dry_run_passes(tmp_path):
    """bench/gpu_check.sh --dry-run: every check of the GPU day, CPU against CPU at tiny sizes."""
    out = tmp_path / "gpu_check.json"
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHON": sys.executable, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([str(root / "bench" / "gpu_check.sh"), "--dry-run", "--out", str(out)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads(out.read_text())
    assert results["ok"] and results["dry_run"] and results["device"]["kind"] == "cpu"
    assert set(results["losses"]) == {f"{kind}/{algo}" for kind, algo in gpu_check.ALGORITHMS}
    assert results["run"]["resume"]["metrics_identical"] and results["run"]["resume"]["actor_weights_identical"]
    assert results["run"]["cross_device"]["ok"] and results["evaluation"]["cpu_us_per_step"] > 0
    assert {algo: r["steps_per_s"] > 0 for algo, r in results["speed"].items()} == {"iql": True, "geo-iql": True}


def test_gpu_check_catches_a_loss_that_differs_between_devices(monkeypatch):
    """The loss comparison can fail: a device copy whose critic learns at another rate is caught."""
    real, built = gpu_check.build, []

    def skewed(*args, **kwargs):
        model = real(*args, **kwargs)
        built.append(model)
        if len(built) % 2 == 0:  # the second of each pair: the "device" copy
            for optimizer in (v for v in vars(model).values() if isinstance(v, torch.optim.Optimizer)):
                for group in optimizer.param_groups:
                    group["lr"] *= 10
        return model

    monkeypatch.setattr(gpu_check, "build", skewed)
    results = gpu_check.check_losses(torch.device("cpu"), gpu_check.DRY)
    assert not any(r["ok"] for r in results.values()) and all(r["max_relative_gap_per_step"][0] == 0 for r in results.values())


def test_a_cpu_recorded_before_its_family_and_model_were_named_is_the_same_cpu():
    from geo_common import cpu

    now = "AMD EPYC (family 26, model 2), AVX-512, AVX512-BF16, no AMX"
    assert cpu.same(now, now) and cpu.same("AMD EPYC, AVX-512, AVX512-BF16, no AMX", now)
    assert not cpu.same("AMD EPYC (family 25, model 17), AVX-512, AVX512-BF16, no AMX", now)  # a Zen 4 is not a Zen 5
    assert not cpu.same("AMD EPYC, AVX-512, no AMX", now)  # other units
    from trainer.run import cpu_history

    zen4 = "AMD EPYC (family 25, model 17), AVX-512, AVX512-BF16, no AMX"
    moves = {"device_info": {"cpu": "AMD EPYC, AVX-512, AVX512-BF16, no AMX"}, "resumes": [
        {"step": 10, "changed": {"cpu": ["AMD EPYC, AVX-512, AVX512-BF16, no AMX", now]}},  # named precisely: one stretch
        {"step": 20, "changed": {"cpu": [now, zen4]}}]}  # then a Zen 4: another
    assert cpu_history(moves) == [(0, now), (20, zen4)]



def test_a_bf16_run_on_cuda_resumes_on_another_gpu_of_its_model_only(monkeypatch):
    import torch

    from geo_common.errors import UserError
    from trainer import setup

    stored = {"precision": "bf16-tensors", "device": "cuda:0 (NVIDIA H100 80GB HBM3)", "train": {}}
    cuda = torch.device("cuda")
    monkeypatch.setattr(setup, "label", lambda device: "cuda:1 (NVIDIA H100 80GB HBM3)")
    setup.check_resume_precision("run", stored, "bf16-tensors", cuda)  # another index, the same model: its kernels
    monkeypatch.setattr(setup, "label", lambda device: "cuda:0 (NVIDIA A100-SXM4-40GB)")
    with pytest.raises(UserError, match=r"computes in bf16-tensors on NVIDIA H100 80GB HBM3 \(its config.json\); this is "
                                        r"NVIDIA A100-SXM4-40GB: a bf16 run finishes on the machine it began on"):
        setup.check_resume_precision("run", stored, "bf16-tensors", cuda)
    setup.check_resume_precision("run", {**stored, "precision": "fp32"}, "fp32", cuda)  # fp32 carries across GPUs

"""geo-train on a GPU, checked in one go (issue 26): ≤ 8 minutes on one GPU, the results as JSON.

    bench/gpu_check.sh [--out FILE]     # on a CUDA machine (the script sets what bit-exact resume needs)
    bench/gpu_check.sh --dry-run        # the same code, CPU against CPU at tiny sizes (tests/test_device.py runs it)

  losses      every algorithm (bc, cql, iql, geo-iql; continuous and discrete): a few updates on one fixed batch on
              the CPU and on the device, each loss compared to a relative tolerance (fp32 with TF32 off: the two
              differ by summation order only, which Adam's steps grow)
  resume      a run checkpointed half way and resumed on the device: metrics.csv and the final weights bit-identical
              to the run straight through (deterministic algorithms, CUBLAS_WORKSPACE_CONFIG)
  cross       that run's policy loaded on the CPU acts as on the device (to a tolerance); its TorchScript export,
              written on the device, runs on the CPU and acts as the CPU policy does
  evaluation  one policy step for 10 envs on the device (observations over, act, actions back): evaluation's cost
              per env step, beside the CPU's
  speed       IQL and Geo-IQL, 5 seeds batched, eager: training steps/s on the device
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ALGORITHMS = [("continuous", "bc"), ("continuous", "cql"), ("continuous", "iql"), ("continuous", "geo-iql"),
              ("discrete", "bc"), ("discrete", "cql"), ("discrete", "iql"), ("discrete", "geo-iql")]
OBS, ACT, N_ACTIONS = 11, 3, 4  # hopper's observation and action sizes; a small discrete action set
LOSS_RTOL = 1e-3  # CPU vs CUDA, each loss at every step of `losses`


@dataclasses.dataclass(frozen=True)
class Sizes:
    hidden: int
    batch: int
    seeds: int
    loss_steps: int
    run_steps: int  # the resumed run's
    speed_steps: int
    rows: int  # synthetic dataset


REAL = Sizes(hidden=256, batch=256, seeds=5, loss_steps=10, run_steps=2_000, speed_steps=1_000, rows=20_000)
DRY = Sizes(hidden=16, batch=8, seeds=2, loss_steps=3, run_steps=20, speed_steps=5, rows=400)


def fixed_batch(kind: str, device, seeds: int, batch: int, penalised: bool, obs: int = OBS):
    """One batch of fixed numbers, made on the CPU and moved: the same values on every device."""
    from trainer.algos.common import Batch

    g = torch.Generator().manual_seed(7)
    actions = (torch.randint(N_ACTIONS, (seeds, batch), generator=g) if kind == "discrete"
               else torch.rand(seeds, batch, ACT, generator=g) * 2 - 1)
    penalties = torch.rand(seeds, batch, generator=g) if penalised else torch.zeros(seeds, batch)
    made = Batch(observations=torch.randn(seeds, batch, obs, generator=g), actions=actions,
                 rewards=torch.randn(seeds, batch, generator=g) - penalties,
                 next_observations=torch.randn(seeds, batch, obs, generator=g),
                 dones=(torch.rand(seeds, batch, generator=g) < 0.1).float(),
                 indices=torch.randint(100, (seeds, batch), generator=g), penalties=penalties)
    return Batch(**{k: v.to(device) for k, v in vars(made).items()})


def build(kind: str, algo: str, device, seeds: list[int], hidden: int, obs: int = OBS):
    """The algorithm as trainer/loop.py builds it (build_algorithm, fp32), its Config's defaults but `hidden`-wide."""
    from trainer.algos import Dims, algorithm_class, build_algorithm

    cfg = algorithm_class(kind, algo).Config()
    widths = {f: (hidden, hidden) for f in ("hidden", "q_hidden", "actor_hidden") if hasattr(cfg, f)}
    dims = Dims(kind, obs, N_ACTIONS if kind == "discrete" else ACT)
    return build_algorithm(algo, dataclasses.replace(cfg, **widths), dims, seeds, device, "fp32", 100)


def relative_gap(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| / max(|a|, 1e-6), elementwise, on the CPU."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float(((a - b).abs() / a.abs().clamp(min=1e-6)).max())


def same_noise(model) -> None:
    """CQL's random draws from CPU generators, moved to its device: CPU and CUDA streams differ, so the losses of
    the two are comparable only on the same numbers."""
    generators = [torch.Generator().manual_seed(s) for s in range(len(model.noise))]
    draw = lambda sample: torch.stack([sample(g) for g in generators]).to(model.device)  # noqa: E731
    model._randn = lambda n: draw(lambda g: torch.randn(n, model.action_dim, generator=g))
    model._rand_uniform = lambda n: draw(lambda g: torch.rand(n, model.action_dim, generator=g)) * 2 - 1


def check_losses(device: torch.device, sizes: Sizes) -> dict:
    seeds = list(range(sizes.seeds))
    results = {}
    for kind, algo in ALGORITHMS:
        models = [build(kind, algo, d, seeds, sizes.hidden) for d in (torch.device("cpu"), device)]
        for model in models:
            if hasattr(model, "noise"):
                same_noise(model)
        batches = [fixed_batch(kind, d, sizes.seeds, sizes.batch, algo == "geo-iql") for d in (torch.device("cpu"), device)]
        gaps = []
        for _ in range(sizes.loss_steps):
            cpu_losses, device_losses = (m.update(b) for m, b in zip(models, batches))
            gaps.append(max(relative_gap(cpu_losses[k], device_losses[k]) for k in cpu_losses))
        results[f"{kind}/{algo}"] = {"max_relative_gap_per_step": gaps, "ok": max(gaps) <= LOSS_RTOL}
    return results


def synthetic(rows: int):
    """A continuous dataset of random transitions, episodes of 100 steps."""
    from geo_data.transitions import Transitions

    rng = np.random.default_rng(0)
    ends = (np.arange(rows) % 100) == 99
    return Transitions(observations=rng.standard_normal((rows, OBS)), actions=rng.uniform(-1, 1, (rows, ACT)),
                       rewards=rng.standard_normal(rows), next_observations=rng.standard_normal((rows, OBS)),
                       terminals=np.zeros(rows, bool), episode_ends=ends, name="gpu-check-synthetic")


def _rows(run: Path) -> list[str]:
    """metrics.csv less its timings (steps_per_s), which no two runs share."""
    return [row for row in (run / "metrics.csv").read_text().splitlines() if ",steps_per_s," not in row]


def check_run(device: torch.device, sizes: Sizes, root: Path) -> dict:
    """A run on the device: its resume ("resume") and its policy on another device ("cross_device")."""
    from trainer.policy import load_policy
    from trainer.loop import TrainConfig, train

    data = synthetic(sizes.rows)
    half = sizes.run_steps // 2
    config = TrainConfig(dataset=data, algo="iql", env="none", steps=sizes.run_steps, seeds=tuple(range(sizes.seeds)),
                         log_every=max(1, half // 5), checkpoint_every=half, batch_size=sizes.batch, progress=False,
                         device=str(device), overrides=(f"iql.hidden=[{sizes.hidden}, {sizes.hidden}]",),
                         out=str(root / "run"))
    run = train(config)
    straight, final = _rows(run), torch.load(run / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    shutil.copy(run / "checkpoints" / f"step_{half}.pt", run / "checkpoints" / "latest.pt")  # back to mid-run: unfinished
    summary = json.loads((run / "summary.json").read_text())  # (a finished run's resume changes nothing)
    (run / "summary.json").write_text(json.dumps({**summary, "steps_done": half, "finished": False}))
    train(TrainConfig(resume=str(run), dataset=data, progress=False))
    resumed = torch.load(run / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    weights_equal = all(torch.equal(a, b) for a, b in zip(final["algo"]["actor"].values(), resumed["algo"]["actor"].values()))
    resume = {"steps": sizes.run_steps, "resumed_at": half, "metrics_identical": _rows(run) == straight,
              "actor_weights_identical": weights_equal}
    resume["ok"] = resume["metrics_identical"] and weights_equal

    obs = np.random.default_rng(1).standard_normal((10, OBS)).astype(np.float32)
    on_device, on_cpu = load_policy(run, 0, device=str(device)), load_policy(run, 0, device="cpu")
    exported = on_device.export(root / "policy.pt")
    script = torch.jit.load(str(exported), map_location="cpu")
    with torch.no_grad():
        scripted = script(torch.as_tensor(obs)).numpy()
    cross = {"device_vs_cpu_action_gap": float(np.abs(on_device(obs) - on_cpu(obs)).max()),
             "export_on_cpu_vs_cpu_action_gap": float(np.abs(scripted - on_cpu(obs)).max())}
    cross["ok"] = max(cross.values()) <= 1e-4
    return {"resume": resume, "cross_device": cross, "ok": resume["ok"] and cross["ok"]}


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def check_evaluation_cost(device: torch.device, root: Path, calls: int) -> dict:
    """µs per policy call for 10 observations: what evaluation pays per env step, on the device and on the CPU."""
    from trainer.policy import load_policy

    obs = np.zeros((10, OBS), np.float32)
    cost = {}
    for where in dict.fromkeys(("cpu", str(device))):
        policy = load_policy(root / "run", 0, device=where)
        policy(obs)
        start = time.perf_counter()
        for _ in range(calls):
            policy(obs)  # numpy back: the host sync every env step has
        cost[f"{where}_us_per_step"] = 1e6 * (time.perf_counter() - start) / calls
    return cost


def check_speed(device: torch.device, sizes: Sizes) -> dict:
    """Training steps/s (sample, gather, update) of IQL and Geo-IQL with `sizes.seeds` seeds, eager."""
    from trainer.replay import DeviceReplay, sample_generators

    data = synthetic(sizes.rows)
    penalty = np.random.default_rng(2).uniform(0, 1, sizes.rows).astype(np.float32)
    seeds = list(range(sizes.seeds))
    speed = {}
    for algo in ("iql", "geo-iql"):
        replay = DeviceReplay(data, device, penalty=penalty if algo == "geo-iql" else None)
        model = build("continuous", algo, device, seeds, sizes.hidden)
        generators = sample_generators(seeds, device)
        for _ in range(max(2, sizes.speed_steps // 10)):  # warm-up: kernels chosen, allocator grown
            model.update(replay.sample(sizes.batch, generators))
        _synchronize(device)
        start = time.perf_counter()
        for _ in range(sizes.speed_steps):
            model.update(replay.sample(sizes.batch, generators))
        _synchronize(device)
        speed[algo] = {"seeds": sizes.seeds, "batch": sizes.batch, "hidden": sizes.hidden,
                       "steps_per_s": sizes.speed_steps / (time.perf_counter() - start)}
    return speed


def section(results: dict, name: str, check, *args) -> None:
    """results[name] = check(*args), or its error: one failing check does not hide the others' results."""
    try:
        results[name] = check(*args)
    except Exception as exc:  # a one-shot report: every failure is a result
        results[name] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}


def run_checks(dry_run: bool) -> dict:
    from trainer.device import describe, pinned_fp32_matmuls

    if not dry_run and not torch.cuda.is_available():
        raise SystemExit("error: no CUDA device here; bench/gpu_check.sh --dry-run runs the same checks CPU against CPU")
    device, sizes = (torch.device("cpu"), DRY) if dry_run else (torch.device("cuda"), REAL)
    started = time.perf_counter()
    # What bit-exact resume on CUDA needs (with CUBLAS_WORKSPACE_CONFIG); an op without a deterministic kernel warns.
    torch.use_deterministic_algorithms(True, warn_only=True)
    with pinned_fp32_matmuls(device), tempfile.TemporaryDirectory() as tmp:
        results = {"dry_run": dry_run, "device": describe(device), "torch": torch.__version__, "sizes": dataclasses.asdict(sizes)}
        section(results, "losses", check_losses, device, sizes)
        section(results, "run", check_run, device, sizes, Path(tmp))
        section(results, "evaluation", check_evaluation_cost, device, Path(tmp), 20 if dry_run else 500)  # of that run
        section(results, "speed", check_speed, device, sizes)
    losses = results["losses"]
    results["ok"] = (all(r["ok"] for r in losses.values()) if "error" not in losses else False) and results["run"]["ok"] \
        and not any("error" in results[k] for k in ("evaluation", "speed"))
    results["wall_s"] = time.perf_counter() - started
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="CPU against CPU at tiny sizes: the code path, not a GPU result")
    parser.add_argument("--out", type=Path, help="Write the results JSON here too (default: standard output only).")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = run_checks(args.dry_run)
    text = json.dumps(results, indent=2) + "\n"
    if args.out:
        args.out.write_text(text)
    sys.stdout.write(text)
    return 0 if results["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""Where one training step's time goes, by kind of work, on this CPU (torch.profiler, one thread).

    python bench/profile_step.py [--algo iql] [--seeds 1] [--steps 50] [--peak]

The step is bench_train's (same synthetic hopper-shaped data, batch 256): the replay's sample, timed on its own,
then the update, profiled over --steps updates after a warm-up. Each operator's self time (so nested calls are
counted once) goes to one of:

  matmul 256-wide   every product whose three sizes are all ≥ 64 (the hidden layers, forward and backward)
  matmul narrow     the rest (the input layer's K = ds + da, the 256 → 1 outputs and their backward)
  optimiser         fused Adam and the target networks' lerp
  elementwise etc.  everything else the update runs (activations and their backward, losses, copies)

and the untraced remainder of the update's wall time is the Python and dispatch overhead between operators.
Matmul rows give their GFLOP/s; with --peak, beside this core's measured fp32 peak (bench_train.matmul_peak).
The profiler itself slows the operators a little: the shares are what to read, the wall times (timed without the
profiler) what a step costs.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_train  # noqa: E402

MATMULS = {"aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm", "aten::addbmm"}
OPTIMISER = ("adam", "foreach", "lerp")
WIDE = 64  # a matmul size below this runs far under the GEMM kernels' peak


@dataclass
class Share:
    """One kind of work: operator self time (µs) over the profiled updates, and a matmul's FLOPs."""

    us: float = 0.0
    flops: float = 0.0
    calls: dict[str, float] = field(default_factory=dict)  # "name shapes" → µs, for --shapes


def matmul_flops(shapes: list[list[int]]) -> tuple[float, int]:
    """(FLOPs, smallest of M, K, N) of one call of a matmul operator, from its input shapes."""
    operands = [s for s in shapes if len(s) >= 2][-2:]  # [.., M, K] and [.., K, N]; a bias/self operand comes first
    (*batch, m, k), (*_, n) = operands
    count = 1
    for b in batch:
        count *= b
    return 2.0 * count * m * k * n, min(m, k, n)


def kind_of(name: str, shapes: list[list[int]]) -> str:
    if name in MATMULS:
        return "matmul 256-wide" if matmul_flops(shapes)[1] >= WIDE else "matmul narrow"
    if any(word in name.lower() for word in OPTIMISER):
        return "optimiser"
    return "elementwise etc."


def profile(algo: str, seeds: int, steps: int, rows: int = 100_000) -> dict:
    """{"sample_ms", "update_ms", "profiled_ms", "shares": {kind: Share}} per step for `algo` at `seeds` seeds, on one
    torch thread (the caller's thread count put back after)."""
    from geo_common.threads import torch_threads

    with torch_threads(1):
        return _profile(algo, seeds, steps, rows)


def _profile(algo: str, seeds: int, steps: int, rows: int) -> dict:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    from trainer.algos import algorithm_class
    from trainer.replay import DeviceReplay, sample_generators

    t, penalty = bench_train.synthetic(rows)
    cls = algorithm_class("continuous", algo)
    model = cls(cls.Config(), t.obs_dim, t.action_dim, list(range(seeds)), "cpu", total_steps=10**6)
    replay = DeviceReplay(t, "cpu", penalty=penalty if algo == "geo-iql" else None)
    gens = sample_generators(range(seeds), "cpu")

    def timed(call, n: int) -> float:
        start = time.perf_counter()
        for _ in range(n):
            call()
        return (time.perf_counter() - start) / n * 1e3

    batches = [replay.sample(bench_train.BATCH, gens) for _ in range(10 + 2 * steps)]  # warm-up, timed, profiled
    sample_ms = timed(lambda: replay.sample(bench_train.BATCH, gens), steps)
    feed = iter(batches)
    for _ in range(10):  # warm-up: the allocator, Adam's state
        model.update(next(feed))
    update_ms = timed(lambda: model.update(next(feed)), steps)
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        profiled_ms = timed(lambda: model.update(next(feed)), steps)

    shares: dict[str, Share] = {}
    for event in prof.key_averages(group_by_input_shape=True):
        if event.self_cpu_time_total <= 0:
            continue
        shapes = [list(s) for s in event.input_shapes]
        share = shares.setdefault(kind_of(event.key, shapes), Share())
        share.us += event.self_cpu_time_total
        share.calls[f"{event.key} {shapes}"] = event.self_cpu_time_total
        if event.key in MATMULS:
            share.flops += event.count * matmul_flops(shapes)[0]
    return {"sample_ms": sample_ms, "update_ms": update_ms, "profiled_ms": profiled_ms, "shares": shares,
            "steps": steps, "seeds": seeds, "algo": algo}


def table(result: dict, peak: float | None = None, shapes: int = 0) -> str:
    steps, shares = result["steps"], result["shares"]
    traced = sum(s.us for s in shares.values()) / steps / 1e3
    rows = [(kind, s.us / steps / 1e3, s.flops / s.us / 1e3 if s.flops else None) for kind, s in sorted(shares.items())]
    rows.append(("python and dispatch (untraced)", max(result["profiled_ms"] - traced, 0.0), None))
    total = sum(ms for _, ms, _ in rows)
    lines = [f"{result['algo']}, {result['seeds']} seed(s), batch {bench_train.BATCH}, one thread: sample "
             f"{result['sample_ms']:.2f} ms, update {result['update_ms']:.2f} ms a step "
             f"({result['profiled_ms']:.2f} ms under the profiler, over {steps} steps)",
             f"{'':32s} {'ms/step':>8s} {'share':>6s}  GFLOP/s"]
    for kind, ms, gflops in rows:
        rate = "" if gflops is None else f"{gflops:7.1f}" + (f" ({gflops / peak:.0%} of the {peak:.0f} peak)" if peak else "")
        lines.append(f"{kind:32s} {ms:8.2f} {ms / total:6.1%}  {rate}")
        calls = shares[kind].calls if kind in shares else {}
        for call, us in sorted(calls.items(), key=lambda c: -c[1])[:shapes]:
            lines.append(f"    {us / steps / 1e3:8.2f} ms  {call}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", default="iql", choices=["iql", "geo-iql", "bc", "cql"], help="the algorithm's update")
    parser.add_argument("--seeds", type=bench_train.positive, default=1, help="seeds batched in the run (default 1)")
    parser.add_argument("--steps", type=bench_train.positive, default=50, help="updates timed and profiled (default 50)")
    parser.add_argument("--peak", action="store_true", help="also measure this core's fp32 matmul peak (~10 s)")
    parser.add_argument("--shapes", type=bench_train.positive, default=0, metavar="N", help="list each kind's N costliest operator calls")
    args = parser.parse_args(argv)
    peak = bench_train.matmul_peak()["fp32"] if args.peak else None
    print(table(profile(args.algo, args.seeds, args.steps), peak, args.shapes))


if __name__ == "__main__":
    main()

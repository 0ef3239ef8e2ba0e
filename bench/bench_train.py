"""geo-train speed, side by side in one run on the same synthetic data, against this CPU's own peak.

    python bench/bench_train.py [--quick] [--baseline-rev REV] [--algos iql,geo-iql,bc,cql] [--seeds 1,5,10]
                                [--jax-corl DIR --jax-python PY]

Rows: seed-steps/s of each algorithm × precision (fp32; what --precision bf16 computes here, where it is not fp32:
oneDNN's bf16 mode on AMX, bf16 tensors on AVX512-BF16 without AMX) × seeds per run × processes
side by side (1, or 2 each with one thread: `python -m geo_reproduce --jobs 2`). Every row runs in processes of
its own with one torch thread, as real runs do; "2 procs" is the sum of two at once. The rows are timed in
interleaved rounds (--rounds, default 5): each round times every row once, a block of steps each, one after
another, so a slow spell of the (virtual) machine falls on all the rows of a round; a row's number is its median
over rounds, and each ratio the median of the rounds' own ratios, with their smallest and largest.
Beside each row: the share of the compute limit, seed-steps/s × FLOPs per seed-step (counted by
torch's FlopCounterMode on one update) ÷ the measured matmul peak of the cores it used.
The baseline row ("today's") is the code at --baseline-rev (default: the commit before the fast
path), fp32, one process, torch's default threads (every core), timed in this same run.
The peer row, when d3rlpy is installed (`pip install '.[peers]'`; it pins gymnasium 1.0.0, so use a
separate environment): d3rlpy's IQL (its defaults: 2×256 MLPs, batch 256, τ 0.7, β 3) on the same
data, one seed, one thread, fp32, its own sampler and update — against geo-train's 1-seed IQL.
The JAX-CORL row, with --jax-corl DIR (a checkout of nissymori/JAX-CORL, from GitHub; or $JAX_CORL) and
--jax-python PY (an interpreter with its imports; or $JAX_PYTHON): JAX-CORL's IQL, its own train state and
jitted update (8 updates per call, each drawing its batch inside the jit) with its defaults (2×256 MLPs,
batch 256, τ 0.7, β 3), on the same data, one seed, one thread, fp32 (`jax_corl_worker` says how its script
is loaded). Its environment, separate from the project's (JAX-CORL pins only gym, cython and mujoco-py, for
D4RL, which the row does without; run with jax 0.10.2, flax 0.12.8, optax 0.2.9, distrax 0.1.9, pydantic 2.14,
omegaconf 2.4):
    python3 -m venv ~/jaxpeer && ~/jaxpeer/bin/pip install jax flax optax distrax pydantic omegaconf tqdm numpy
    python bench/bench_train.py --algos iql --seeds 1 --jax-corl ~/JAX-CORL --jax-python ~/jaxpeer/bin/python

Beside them, each algorithm at 5 seeds with torch's huge pages (the trainer's default) against 4 KiB pages.

Targets (issue 10; ratios from one run on idle cores, paired by round):
  IQL 5 seeds on both cores ≥ 4× the baseline      geo-iql / iql ≥ 0.97 per precision
  5 batched seeds ≥ 2× five 1-seed runs            CQL ≥ 4× the baseline's CQL
  geo-train's IQL ≥ 3× d3rlpy's, one seed and one thread each
and, with no target (issue 25), geo-train's IQL ÷ JAX-CORL's, one seed and one thread each.
A step is what the training loop does: sample I [S, B], gather the batch (r' = c·(r − P[I])), update.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import statistics
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parent.parent
BATCH = 256
BASELINE_REV = "c044237"  # the last commit before fp32/bf16 precision, fused Adam and the one-thread default
STEPS = {"iql": 60, "geo-iql": 60, "bc": 300, "cql": 4}  # per block (one row, one round) at 5 seeds (scaled by 5/S)
REPLY = "bench-reply: "  # the prefix of a worker's answers on its stdout
JAX_CORL_IMPORTS = "jax, flax, optax, distrax, pydantic, omegaconf, tqdm"  # what its algos/iql.py needs, stand-ins aside


def synthetic(n: int, ds: int = 11, da: int = 3):
    """hopper-medium-replay's shapes (ds 11, da 3), and a penalty column shaped like geo-build's."""
    from geo_data.transitions import Transitions

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, ds)).astype(np.float32)
    actions, rewards = rng.uniform(-1, 1, (n, da)), rng.normal(3, 1, n)
    next_obs, terminals = obs + rng.normal(0, 0.1, (n, ds)).astype(np.float32), rng.random(n) < 0.001
    t = Transitions(
        observations=obs, actions=actions, rewards=rewards, next_observations=next_obs, terminals=terminals,
        episode_ends=terminals | (np.arange(n) % 1000 == 999), name="bench-hopper-shaped",  # a terminal ends its episode
    )  # fmt: skip
    penalty = (0.1 * np.maximum(0, rng.standard_t(3, n) + 0.5)).astype(np.float32)
    return t, penalty


# ----------------------------------------------------------------------------- one measurement (a worker process)

def worker(algo: str, seeds: int, precision: str, steps: int, rows: int, threads: int | None) -> None:
    """Serves blocks of one training loop's steps (seed-steps/s); FLOPs per seed-step from one counted update."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    from trainer.algos import algorithm_class
    from trainer.replay import DeviceReplay, sample_generators

    t, penalty = synthetic(rows)
    cls = algorithm_class("continuous", algo)
    model = cls(cls.Config(), t.obs_dim, t.action_dim, list(range(seeds)), "cpu", total_steps=10**6)
    try:
        from trainer.nets import set_precision
    except ImportError:  # the baseline revision has fp32 only
        if precision != "fp32":
            raise
    else:
        set_precision([m for m in vars(model).values() if isinstance(m, torch.nn.Module)], precision)
    replay = DeviceReplay(t, "cpu", penalty=penalty if algo == "geo-iql" else None)
    gens = sample_generators(range(seeds), "cpu")

    def step() -> None:
        model.update(replay.sample(BATCH, gens))

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:  # FLOPs of one update (the count does not depend on warm-up)
        step()
    serve(step, steps, seeds, {"flops_per_seed_step": counter.get_total_flops() / seeds, "threads": torch.get_num_threads()})


def serve(call: Callable[[], None], calls: int, seeds: int, info: dict, finish: Callable[[], None] = lambda: None) -> None:
    """A worker's side of the rounds: warm up (a JIT compile, the allocator, Adam's state), say `info`, then at each
    line on stdin time a block of `calls` calls, after max(1, calls // 10) more untimed ones (the worker sat idle
    while the other rows ran), and answer seed-steps/s; until stdin closes. `finish` waits for work still in flight
    (JAX dispatches asynchronously). Answers are the lines beginning with REPLY: libraries print too."""

    def run(n: int) -> float:
        start = time.perf_counter()
        for _ in range(n):
            call()
        finish()
        return time.perf_counter() - start

    run(max(2, calls // 10))
    print(REPLY + json.dumps(info), flush=True)
    for _ in sys.stdin:
        run(max(1, calls // 10))
        print(REPLY + json.dumps({"seed_steps_per_s": seeds * calls / run(calls)}), flush=True)


def peer_worker(steps: int, rows: int) -> None:
    """Serves blocks of d3rlpy's IQL: its replay sampling and update, one seed, one thread, fp32."""
    import d3rlpy
    import torch

    torch.set_num_threads(1)
    t, _ = synthetic(rows)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=t.observations, actions=np.asarray(t.actions, np.float32), rewards=np.asarray(t.rewards, np.float32),
        terminals=t.terminals.astype(np.float32), timeouts=(t.episode_ends & ~t.terminals).astype(np.float32),
    )  # fmt: skip
    iql = d3rlpy.algos.IQLConfig(batch_size=BATCH).create(device="cpu:0")
    iql.build_with_dataset(dataset)
    serve(lambda: iql.update(dataset.sample_transition_batch(BATCH)), steps, 1, {"version": d3rlpy.__version__})


def one_thread_jax():
    """JAX computing on one thread, like torch's workers. XLA:CPU sizes its thread pools by the CPUs the process
    may use when its client is made, and XLA_FLAGS' --xla_cpu_multi_thread_eigen=false alone leaves them their
    threads (jax 0.10.2 ran a jitted matmul on 4): so the client is made while this thread may use one CPU, then
    every thread may use all of them again (its work then ran on one thread, not pinned to a core)."""
    os.environ.update(JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_cpu_multi_thread_eigen=false")
    import jax

    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    jax.devices()  # makes the client, and reads XLA_FLAGS once
    for thread in os.listdir("/proc/self/task"):  # threads made meanwhile inherited the one CPU
        os.sched_setaffinity(int(thread), cpus)
    return jax


def jax_corl_worker(steps: int, rows: int, checkout: str) -> None:
    """Serves blocks of JAX-CORL's IQL (the checkout's algos/iql.py), run as its own main loop runs it: its
    `create_iql_train_state`, its `IQL.update_n_times` under jax.jit (n_jitted_updates updates per call, each
    drawing its batch's indices inside the jit), its config's defaults; one seed, one thread, fp32.

    algos/iql.py is a script, loaded as a module with three concessions that leave its update as it is: d4rl,
    gym and wandb (its data loading, evaluation and logging) are empty stand-ins; sys.argv is empty while it
    loads (it reads its config from the command line, OmegaConf.from_cli); and the CPU client is made before it
    sets XLA_FLAGS for GPUs, so one_thread_jax's flags hold. The data is `synthetic` as its Transition, without
    its reward normalisation and action clipping (data preparation, no part of a step)."""
    jax = one_thread_jax()
    import jax.numpy as jnp

    gym = types.ModuleType("gym")
    gym.Env = object  # its signatures are annotated with gym.Env
    sys.modules.update(d4rl=types.ModuleType("d4rl"), gym=gym, wandb=types.ModuleType("wandb"))
    spec = importlib.util.spec_from_file_location("jax_corl_iql", Path(checkout) / "algos" / "iql.py")
    iql = importlib.util.module_from_spec(spec)
    argv, sys.argv = sys.argv, sys.argv[:1]
    try:
        spec.loader.exec_module(iql)
    finally:
        sys.argv = argv

    t, _ = synthetic(rows)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    dataset = iql.Transition(
        observations=f32(t.observations), actions=f32(t.actions), rewards=f32(t.rewards),
        next_observations=f32(t.next_observations), dones=f32(t.terminals), dones_float=f32(t.terminals | t.episode_ends),
    )  # fmt: skip
    config = iql.IQLConfig(batch_size=BATCH)
    rng, key = jax.random.split(jax.random.PRNGKey(config.seed))
    state = iql.create_iql_train_state(key, dataset.observations[0], dataset.actions[0], config)
    update = jax.jit(iql.IQL.update_n_times, static_argnums=(3,))

    def call() -> None:
        nonlocal rng, state
        rng, key = jax.random.split(rng)
        state, _ = update(state, dataset, key, config)

    commit = subprocess.run(["git", "-C", checkout, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    n = config.n_jitted_updates  # seed-steps per call
    serve(call, max(2, steps // n), n, {"version": jax.__version__, "commit": commit.stdout.strip() or "(not a git checkout)"},
          finish=lambda: jax.block_until_ready(state))


def jax_corl_missing(checkout: str, python: str) -> str | None:
    """Why the JAX-CORL row cannot run (a checkout without algos/iql.py, an interpreter without its imports), or
    None when it can."""
    if not (Path(checkout) / "algos" / "iql.py").is_file():
        return f"{checkout}/algos/iql.py not found (--jax-corl: a checkout of JAX-CORL)"
    try:
        probe = subprocess.run([python, "-c", f"import {JAX_CORL_IMPORTS}"], capture_output=True, text=True)
    except OSError as e:
        return f"--jax-python {python}: {e.strerror}"
    if probe.returncode:
        error = (probe.stderr.strip().splitlines() or [f"exit {probe.returncode}"])[-1]
        return f"--jax-python {python} lacks JAX-CORL's imports ({error})"
    return None


def matmul_peak() -> dict:
    """GFLOP/s of batched 256×256 matmuls on one thread: float32, float32 in oneDNN's bf16 mode, native bf16."""
    import torch

    torch.set_num_threads(1)
    x, w = torch.randn(10, 256, 256), torch.randn(10, 256, 256)
    flops = 2 * 10 * 256**3

    from trainer.nets import _matmul_precision, effective_precision

    def seconds(a, b, mode: str) -> float:
        """Seconds per call over a block of ≥ 0.1 s in oneDNN's float32 matmul mode `mode`."""
        with _matmul_precision(mode):
            calls, start = 0, time.perf_counter()
            while (elapsed := time.perf_counter() - start) < 0.1:
                torch.bmm(a, b)
                calls += 1
            return elapsed / calls

    # The best block of each kind over 8 interleaved rounds, after a second of warm-up: a virtual core's speed
    # wanders (an AMD EPYC here gave one kind 20 GFLOP/s in one round and 30 in the next), and a peak is what the
    # core can do, not its average; interleaving keeps a slow spell from landing on one kind only.
    kinds = {"fp32": (x, w, "none"), "fp32_bf16_mode": (x, w, "bf16"), "bf16": (x.bfloat16(), w.bfloat16(), "none")}
    warm = time.perf_counter()
    while time.perf_counter() - warm < 1.0:
        torch.bmm(x, w)
    best = dict.fromkeys(kinds, math.inf)
    for _ in range(8):
        for kind, args in kinds.items():
            best[kind] = min(best[kind], seconds(*args))
    return {**{kind: flops / t / 1e9 for kind, t in best.items()}, "bf16_precision": effective_precision("bf16", "cpu")[0]}


# ----------------------------------------------------------------------------- the orchestrator

def run_json(args: list[str], python: str = sys.executable) -> dict:
    """`python bench_train.py *args` (the peak): its last line of output, as JSON."""
    done = subprocess.run([python, __file__, *args], capture_output=True, text=True, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    if done.returncode:
        raise SystemExit(f"{args[0]} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


class Cell:
    """One row × column of the table: `procs` worker processes (serve), started once and kept for every round; a
    block times them at once and sums their seed-steps/s into `rates`, one entry per round."""

    def __init__(self, label: str, args: list[str], procs: int = 1, python: str = sys.executable, code: Path = REPO,
                 env: dict[str, str] | None = None):
        self.label, self.rates = label, []
        env = {**os.environ, "PYTHONPATH": str(code), **(env or {})}
        self._errors = [tempfile.TemporaryFile("w+") for _ in range(procs)]
        self._procs = [subprocess.Popen([python, __file__, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=err, text=True, env=env, cwd=REPO) for err in self._errors]
        self.info: dict | None = None

    def _reply(self, i: int) -> dict:
        proc = self._procs[i]
        for line in proc.stdout:
            if line.startswith(REPLY):
                return json.loads(line[len(REPLY):])
        self._errors[i].seek(0)
        raise SystemExit(f"{self.label} failed (exit {proc.wait()}):\n{self._errors[i].read()[-3000:]}")

    def ready(self) -> Cell:
        """Wait for every process's warm-up; `info` is the first one's."""
        self.info = [self._reply(i) for i in range(len(self._procs))][0]
        return self

    def block(self) -> None:
        for proc in self._procs:
            proc.stdin.write("go\n")
            proc.stdin.flush()
        self.rates.append(sum(self._reply(i)["seed_steps_per_s"] for i in range(len(self._procs))))

    @property
    def rate(self) -> float:
        """The median over rounds."""
        return statistics.median(self.rates)

    def close(self) -> None:
        for proc, err in zip(self._procs, self._errors):
            proc.stdin.close()
            proc.wait()
            err.close()


def ratio(a: Cell, b: Cell) -> tuple[float, float, float]:
    """a ÷ b paired by round (both timed in the same round, close together in time): the median, min and max."""
    per_round = [x / y for x, y in zip(a.rates, b.rates)]
    return statistics.median(per_round), min(per_round), max(per_round)


def show(r: tuple[float, float, float]) -> str:
    return f"{r[0]:.2f}× [{r[1]:.2f}, {r[2]:.2f}]"


def gather_cost_us(rows: int, seeds: int = 5, reps: int = 3000) -> float:
    """Median µs of the penalty lookup P[I] for I [seeds, 256] drawn uniformly from `rows` rows (O(1) in rows)."""
    import statistics

    import torch

    torch.set_num_threads(1)
    penalty = torch.rand(rows)
    indices = [torch.randint(rows, (seeds, BATCH)) for _ in range(reps)]
    times = []
    for block in range(0, reps, 100):  # 100 gathers a sample, so timer resolution does not matter
        start = time.perf_counter()
        for idx in indices[block : block + 100]:
            penalty[idx]
        times.append((time.perf_counter() - start) / 100 * 1e6)
    return statistics.median(times)


def export_revision(rev: str, into: Path) -> Path:
    """The tree of `rev` (its Python packages) under `into`, for the baseline rows."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "geo_data", "trainer", "penalty_builder"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def positive(text: str) -> int:
    """An argparse type: a whole number ≥ 1 (argparse then gives one usage error line)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number ≥ 1, got {text!r}")
    return value


def listed(item: Callable[[str], object]) -> Callable[[str], list]:
    """An argparse type: a comma-separated list of `item`s."""
    return lambda text: [item(part) for part in text.split(",")]


def algo_name(text: str) -> str:
    if text not in STEPS:
        raise argparse.ArgumentTypeError(f"unknown algorithm {text!r} (expected {', '.join(STEPS)})")
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a fifth of the steps (a smoke run; noisier numbers)")
    parser.add_argument("--algos", type=listed(algo_name), default="iql,geo-iql,bc,cql", help="comma-separated algorithms")
    parser.add_argument("--seeds", type=listed(positive), default="1,5,10", help="comma-separated seeds-per-run counts")
    parser.add_argument("--rows", type=positive, default=400_000, help="dataset rows (hopper-medium-replay: ~400k)")
    parser.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision timed as today's baseline ('' to skip)")
    parser.add_argument("--jax-corl", metavar="DIR", default=os.environ.get("JAX_CORL"),
                        help="a checkout of JAX-CORL: adds its IQL as a peer row (default $JAX_CORL)")
    parser.add_argument("--jax-python", metavar="PY", default=os.environ.get("JAX_PYTHON", sys.executable),
                        help="the interpreter with JAX-CORL's imports, for that row (default $JAX_PYTHON, else this one)")
    parser.add_argument("--rounds", type=positive, help="interleaved rounds, each timing every row once (default 5; --quick 3)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--peak", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--peer", help=argparse.SUPPRESS)
    parser.add_argument("--jax-peer", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(*json.loads(args.worker))
        return
    if args.peer:
        peer_worker(*json.loads(args.peer))
        return
    if args.jax_peer:
        jax_corl_worker(*json.loads(args.jax_peer))
        return
    if args.peak:
        print(json.dumps(matmul_peak()))
        return
    with tempfile.TemporaryDirectory() as tmp:
        bench(args, Path(tmp))


def bench(args: argparse.Namespace, tmp: Path) -> None:
    algos, seed_counts = args.algos, args.seeds
    scale = 0.2 if args.quick else 1.0
    rounds = args.rounds or (3 if args.quick else 5)
    steps_for = lambda algo, S: max(2, int(STEPS[algo] * scale * 5 / S))  # noqa: E731
    load = os.getloadavg()[0]
    print(f"geo-train bench: {os.cpu_count()} cores, load average {load:.2f} at start; data {args.rows:,} × 11 (da 3), batch {BATCH}")
    jax_corl = args.jax_corl and str(Path(args.jax_corl).resolve())
    if jax_corl and (missing := jax_corl_missing(jax_corl, args.jax_python)):
        print(f"JAX-CORL's peer row skipped: {missing}")
        jax_corl = None
    peak = run_json(["--peak"])
    print(f"matmul peak, one core (bmm 10×256×256): fp32 {peak['fp32']:.0f} GFLOP/s, fp32 in oneDNN bf16 mode "
          f"{peak['fp32_bf16_mode']:.0f}, native bf16 {peak['bf16']:.0f}")
    # --precision bf16 computes in oneDNN's bf16 mode (fp32 tensors; its limit the mode's peak) or on bf16 tensors
    # (its limit native bf16's), whichever geo-train resolves it to here; where it resolves to fp32, no bf16 rows.
    precisions = ("fp32",) if peak["bf16_precision"] == "fp32" else ("fp32", peak["bf16_precision"])
    if len(precisions) == 1:
        print("no bf16 rows: this CPU has no bf16 units and oneDNN's bf16 mode computes plain fp32 (geo-train's "
              "--precision bf16 trains in fp32)")

    # Every cell of one group is timed once per round, one after another, for `rounds` rounds: a slow spell of the
    # machine lands on every row of the round alike, and each ratio below is taken within rounds. A group is the
    # rows compared with each other (an algorithm, its baseline and peers), so few processes are alive at once.
    baseline = export_revision(args.baseline_rev, tmp) if args.baseline_rev and {"iql", "cql"} & set(algos) else None

    def group(family: tuple[str, ...]) -> dict[tuple, Cell]:
        """The cells of one family of algorithms (their processes started now), its baseline and, for IQL, the peers."""
        cells: dict[tuple, Cell] = {}
        for algo in (a for a in family if a in algos):
            for precision in precisions:
                for S in seed_counts:
                    for procs in (1, 2):
                        cells[(algo, precision, S, procs)] = Cell(
                            f"{algo} {precision} S={S} ×{procs}",
                            ["--worker", json.dumps([algo, S, precision, steps_for(algo, S), args.rows, 1])], procs)
            if 5 in seed_counts:  # the trainer's huge pages (trainer/__init__.py) against the 4 KiB pages without them
                cells[(algo, "small pages")] = Cell(f"{algo} fp32 S=5 4 KiB pages", ["--worker", json.dumps(
                    [algo, 5, "fp32", steps_for(algo, 5), args.rows, 1])], env={"THP_MEM_ALLOC_ENABLE": "0"})
            if baseline is not None and algo in ("iql", "cql"):
                cells[(algo, "baseline")] = Cell(f"{algo} baseline", ["--worker", json.dumps(
                    [algo, 5, "fp32", steps_for(algo, 5), args.rows, None])], code=baseline)
        if "iql" in family and "iql" in algos and 1 in seed_counts:
            peer_args = [steps_for("iql", 1), args.rows]
            if importlib.util.find_spec("d3rlpy"):
                cells[("d3rlpy",)] = Cell("d3rlpy iql", ["--peer", json.dumps(peer_args)])
            if jax_corl:
                cells[("jax-corl",)] = Cell("JAX-CORL iql", ["--jax-peer", json.dumps([*peer_args, jax_corl])], python=args.jax_python)
        return cells

    cells: dict[tuple, Cell] = {}
    for family in (("iql", "geo-iql"), ("bc",), ("cql",)):
        timed = group(family)
        for cell in timed.values():
            cell.ready()
        for r in range(rounds if timed else 0):
            for cell in timed.values():
                cell.block()
            print(f"  round {r + 1}/{rounds} of {', '.join(dict.fromkeys(k[0] for k in timed))} done", flush=True)
        for cell in timed.values():
            cell.close()
        cells.update(timed)
    report(cells, algos, precisions, seed_counts, peak, rounds, args.baseline_rev)


def report(cells: dict[tuple, Cell], algos: list[str], precisions: tuple[str, ...], seed_counts: list[int], peak: dict,
           rounds: int, baseline_rev: str) -> None:
    print(f"\nseed-steps/s, the median of {rounds} interleaved rounds (rows: algorithm, precision; columns: seeds per run ×"
          " processes), and the share of the compute limit of the cores used: seed-steps/s × FLOPs per seed-step ÷ the"
          " matmul peak")
    cols = [(S, n) for S in seed_counts for n in (1, 2)]
    print(f"  {'':<16}" + "".join(f"{f'{S}s×{n}p':>16}" for S, n in cols))
    for algo in algos:
        for precision in precisions:
            limit = peak[{"fp32": "fp32", "bf16": "fp32_bf16_mode", "bf16-tensors": "bf16"}[precision]]
            line = ""
            for S, n in cols:
                cell = cells[(algo, precision, S, n)]
                share = cell.rate * cell.info["flops_per_seed_step"] / (n * limit * 1e9)
                line += f"{cell.rate:9.1f} ({100 * share:3.0f}%)"
            print(f"  {algo + ' ' + precision:<16}" + line)
    for algo in ("iql", "cql"):
        if (b := cells.get((algo, "baseline"))) is not None:
            print(f"  {algo + ' baseline':<16}{b.rate:9.1f}  (5 seeds, fp32, 1 process, {b.info['threads']} threads, "
                  f"code at {baseline_rev})")
    peer, jax_peer = cells.get(("d3rlpy",)), cells.get(("jax-corl",))
    if peer is not None:
        print(f"  {'d3rlpy iql':<16}{peer.rate:9.1f}  (peer: d3rlpy {peer.info['version']}, 1 seed, fp32, 1 process, 1 thread)")
    if jax_peer is not None:
        print(f"  {'jax-corl iql':<16}{jax_peer.rate:9.1f}  (peer: JAX-CORL {jax_peer.info['commit']}, "
              f"jax {jax_peer.info['version']}, 1 seed, fp32, 1 process, 1 thread)")

    print(f"\ntargets (ratios: the median over rounds of each round's ratio [its smallest, largest])")
    for algo in ("iql", "cql"):
        if (b := cells.get((algo, "baseline"))) is not None and 5 in seed_counts:
            best = max((ratio(cells[(algo, p, 5, 2)], b) for p in precisions), key=lambda r: r[0])
            print(f"  {algo} 5 seeds, both cores vs baseline   {show(best)}   (target ≥ 4×: {'met' if best[0] >= 4 else 'NOT met'})")

    def against(other: Cell) -> tuple[tuple, tuple]:
        """geo-train's 1-seed, 1-process IQL ÷ the peer's seed-steps/s: in its faster precision, and in fp32."""
        best = max((ratio(cells[("iql", p, 1, 1)], other) for p in precisions), key=lambda r: r[0])
        return best, ratio(cells[("iql", "fp32", 1, 1)], other)

    if peer is not None:
        best, fp32 = against(peer)
        print(f"  geo-train iql vs d3rlpy, 1 seed 1 thread   {show(best)} (fp32 alone {fp32[0]:.2f}×)   "
              f"(target ≥ 3×: {'met' if best[0] >= 3 else 'NOT met'})")
    if jax_peer is not None:
        best, fp32 = against(jax_peer)
        faster = (f"JAX-CORL is faster, {1 / best[0]:.2f}× geo-train's best" if best[0] < 1
                  else f"JAX-CORL is faster than geo-train's fp32, {1 / fp32[0]:.2f}×" if fp32[0] < 1 else "geo-train is faster")
        print(f"  geo-train iql vs JAX-CORL, 1 seed 1 thread {show(best)} (fp32 alone {fp32[0]:.2f}×)   (no target: {faster})")
    if {"iql", "geo-iql"} <= set(algos):
        worst = min((ratio(cells[("geo-iql", p, S, 1)], cells[("iql", p, S, 1)]) for p in precisions for S in seed_counts),
                    key=lambda r: r[0])
        print(f"  geo-iql / iql, worst cell           {show(worst)}   (target ≥ 0.97: {'met' if worst[0] >= 0.97 else 'NOT met'})")
    if "iql" in algos and {1, 5} <= set(seed_counts):
        batched = min((ratio(cells[("iql", p, 5, 1)], cells[("iql", p, 1, 1)]) for p in precisions), key=lambda r: r[0])
        print(f"  5 batched seeds vs 1-seed runs      {show(batched)} seed-steps/s, steady state   "
              f"(target ≥ 2×: {'met' if batched[0] >= 2 else 'NOT met'})")
    for algo in algos:
        if (small := cells.get((algo, "small pages"))) is not None:
            print(f"  {algo} huge pages vs 4 KiB pages{'':<{9 - len(algo)}}{show(ratio(cells[(algo, 'fp32', 5, 1)], small))}   "
                  "(5 seeds, fp32, 1 process; no target: THP_MEM_ALLOC_ENABLE=1 is the trainer's default)")
    gather = {n: gather_cost_us(n) for n in (10**4, 10**5, 10**6, 10**7)}
    spread = max(gather.values()) / min(gather.values()) - 1
    print("  P[I] gather, I [5, 256]           " + ", ".join(f"{n:.0e} rows {us:.1f} µs" for n, us in gather.items())
          + f"   (flat ±10 %: {'met' if spread <= 0.10 else 'NOT met'}, spread {100 * spread:.0f} %)")
    print(f"load average at end {os.getloadavg()[0]:.2f} (a number above the cores used means the timing shared them)")


if __name__ == "__main__":
    main()

"""Bad-input and fault sweep of the CLIs (issues 13 and 20): geo-build, geo-train, geo-data, geo-export, geo-plot,
python -m geo_reproduce(.report), each case in its own temp dir, each CLI in a fresh process of this tree's code.

    .venv/bin/python -m pytest -m sweep --sweep tests/test_sweep.py      # as tests (not in the default run: --sweep)
    OMP_NUM_THREADS=1 nice -n 19 env PYTHONPATH=. .venv/bin/python tests/bad_inputs.py          # the counts and a table
    ... tests/bad_inputs.py --only 'train/ckpt*'      # cases whose tool/name matches a glob
    ... tests/bad_inputs.py --quick                    # one case per root cause, for development

The default test run has one test per root cause; this sweep is the wider evidence (counts), run on demand.
Causes: issue 13's root causes 1..10 (0: a usual user mistake), and issue 20's, by name (20:concurrency,
20:resume, 20:non-finite, 20:outputs, 20:save-faults, 20:typos, 20:shared-store, 20:hostile-files), and issue 44's
(44:resume-record, 44:finished-read-only, 44:failed-export, 44:checkpoint-config, 44:outputs), and issue 46's
(46:precision), an outside sweep's of 2026-12-24 (outside:cli: the CLIs it found outside the error rules) and a
second one's of 2026-12-25 (outside:runs: a penalty counted twice, writes into a run, devices, report outputs) and a
third's (outside:resume: a moved input given to a resume, other commands' writes into a run).

A case is "clean" when all of these hold:
  * the exit code is the expected one: 2 for a usage error (a bad flag, file or table: UserError or click's),
    non-zero for a runtime fault, 0 where the tool recovers on its own (e.g. a damaged latest.pt);
  * for an error: stderr's last non-empty line starts with `error:`, it is the only such line, it names what
    the case says it must (the file, usually), and no `Traceback` appears anywhere;
  * nothing lost: every file in the case dir before the run has the same sha256 after it;
  * nothing left behind: no new file or folder (no stray output, no `.*.tmp`, no `.lock`) unless the case
    expects it;
  * for a fault (signal, kill -9, full disk, NaN loss, ...): its recovery, e.g. `--resume` finishes the run and
    metrics.csv and the final checkpoint's tensors equal an uninterrupted run's, bit for bit.

Results: a table on stdout, a summary "N cases, K clean, D defects", and results.csv / results.md under --out
(default artifacts/bad-inputs/). Cases run one at a time unless --jobs N (each case in its own temp dir).

Faults are injected in the child process (`--child TOOL ... ` with GEO_SWEEP_FAULT=kind:arg): root cannot make
a folder read-only with chmod, so a read-only folder is tests/fs_faults.read_only's os.open/os.mkdir refusal.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import csv
import errno
import fnmatch
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
N = 300  # rows of the toy datasets
TINY = "[common]\nbatch_size = 32\n[iql]\nhidden = [16, 16]\n[bc]\nhidden = [16, 16]\n[cql]\nq_hidden = [16, 16]\nactor_hidden = [16, 16]\n"
TIME_METRICS = {"steps_per_s"}
DATA = {"t": "toy.hdf5", "t2": "toy2.hdf5", "tp": "pend.hdf5"}  # each fixture table's dataset
TIME_KEYS = {"train_time_s", "wall_time_s"}
# A CLI call that takes longer has hung (a lock never released, a server never answering); generous, since on a
# shared 2-core machine the 1000-step reference run alone can take minutes. $GEO_SWEEP_TIMEOUT_S overrides it.
TIMEOUT_S = float(os.environ.get("GEO_SWEEP_TIMEOUT_S", 600))

ENTRY = {
    "build": ("penalty_builder.cli", "main"),
    "train": ("trainer.cli", "entry"),
    "data": ("geo_data.cli", "entry"),
    "export": ("trainer.cli", "export_entry"),
    "plot": ("trainer.plot", "entry"),
    "reproduce": ("geo_reproduce.cli", "main"),
    "report": ("geo_reproduce.report.__main__", "main"),
    "compare": ("geo_reproduce.compare_runs", "main"),
    "peers": ("geo_reproduce.peers", "main"),
}


# ----------------------------------------------------------------------------------------- the child process

class _Patch:
    """What tests/fs_faults.read_only expects of pytest's monkeypatch."""

    def setattr(self, target, name, value):
        setattr(target, name, value)


def _apply_fault(spec: str) -> None:
    """GEO_SWEEP_FAULT in the child: one fault, injected before the CLI runs."""
    kind, _, arg = spec.partition(":")
    if kind == "readonly":
        sys.path.insert(0, str(TESTS))
        from fs_faults import read_only

        read_only(_Patch(), arg)
    elif kind in ("signal", "nan_rewards"):  # during training step N (DeviceReplay.sample's N-th call)
        from trainer.replay import DeviceReplay

        at, _, sig = arg.partition(":")
        original, calls = DeviceReplay.sample, {"n": 0}

        def sample(self, *args, **kwargs):
            calls["n"] += 1
            if kind == "signal" and calls["n"] == int(at):
                os.kill(os.getpid(), getattr(signal, f"SIG{sig}"))
            batch = original(self, *args, **kwargs)
            if kind == "nan_rewards" and calls["n"] >= int(at):
                import torch

                batch.rewards = torch.full_like(batch.rewards, float("nan"))
            return batch

        DeviceReplay.sample = sample
    elif kind in ("full_ckpt", "kill_ckpt"):  # torch.save of checkpoint step N: disk full, or kill -9 mid-write
        import torch

        real = torch.save

        def save(obj, path, *args, **kwargs):
            if obj.get("step") == int(arg):
                if kind == "kill_ckpt":
                    Path(path).write_bytes(b"PK\x03\x04 half a checkpoint")
                    os.kill(os.getpid(), signal.SIGKILL)
                raise RuntimeError("[enforce fail at inline_container.cc:595] . PytorchStreamWriter failed writing file data/3: file write failed")
            return real(obj, path, *args, **kwargs)

        torch.save = save  # trainer/run.py's save_checkpoint reads it at the call
    elif kind in ("full_table", "kill_table"):  # the Parquet write of geo-build
        import geo_data.table as table_mod

        def write_table(table, where, *args, **kwargs):
            Path(where).write_bytes(b"PAR1 half a table")
            if kind == "kill_table":
                os.kill(os.getpid(), signal.SIGKILL)
            raise OSError(errno.ENOSPC, "No space left on device")

        table_mod.pq.write_table = write_table
    elif kind == "full_index":
        import penalty_builder.build as build_mod

        def write_index(index, where):
            Path(where).write_bytes(b"half")
            raise RuntimeError("Error in faiss::FileIOWriter::operator()\nwrite error in f: 0 != 1 (No space left on device)")

        build_mod.faiss.write_index = write_index
    elif kind == "full_metrics":  # metrics.csv's third append: 7 bytes, then ENOSPC
        import trainer.run as run_mod

        calls = {"n": 0}
        real_open = run_mod.Path.open

        def open_(self, mode="r", *args, **kwargs):
            f = real_open(self, mode, *args, **kwargs)
            if self.name == "metrics.csv" and mode == "a":
                calls["n"] += 1
                if calls["n"] == int(arg):
                    real_write = f.write

                    def write(text):
                        real_write(text[:7])
                        f.flush()
                        raise OSError(errno.ENOSPC, "No space left on device")

                    f.write = write
            return f

        run_mod.Path.open = open_
    elif kind == "full_json":  # the run's NAME (summary.json, config.json) written on a full disk
        import trainer.run as run_mod

        real_write = run_mod.write_text_atomic

        def write_text_atomic(target, text):
            if Path(target).name == arg:
                with run_mod.atomic_path(target) as tmp:
                    tmp.write_text(text[:5])
                    raise OSError(errno.ENOSPC, "No space left on device")
            return real_write(target, text)

        run_mod.write_text_atomic = write_text_atomic
    elif kind == "full_export":  # geo-export's TorchScript write on a full disk
        import trainer.policy as policy_mod

        real_atomic = policy_mod.atomic_path

        @__import__("contextlib").contextmanager
        def atomic_path(target):
            with real_atomic(target) as tmp:
                yield tmp
                raise OSError(errno.ENOSPC, "No space left on device")

        policy_mod.atomic_path = atomic_path
    elif kind == "full_png":
        import matplotlib.figure

        def savefig(self, *args, **kwargs):
            raise OSError(errno.ENOSPC, "No space left on device")

        matplotlib.figure.Figure.savefig = savefig
    elif kind == "url":  # NAME=URL: a D4RL name served from the sweep's local HTTP server
        from geo_data import d4rl

        name, _, url = arg.partition("=")
        d4rl.DATASET_URLS[name] = url
    elif kind:
        raise SystemExit(f"unknown fault {spec!r}")


def child(tool: str, argv: list[str]) -> None:
    import importlib

    if os.environ.get("GEO_SWEEP_FAULT"):
        _apply_fault(os.environ["GEO_SWEEP_FAULT"])
    module, name = ENTRY[tool]
    getattr(importlib.import_module(module), name)(argv)
    sys.exit(0)


# ----------------------------------------------------------------------------------------- the parent side

@dataclass
class Result:
    code: int
    out: str
    err: str


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(folder: Path) -> dict[str, str]:
    """Every file and folder under `folder`: relative path -> sha256 (folders: "dir")."""
    found = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        found[rel] = "dir" if path.is_dir() and not path.is_symlink() else ("link" if path.is_symlink() else _sha(path))
    return found


class Ctx:
    """One case's world: its temp dir, the shared fixtures, a way to run a CLI."""

    def __init__(self, folder: Path, fixtures: Path):
        self.dir, self.fx = folder, fixtures
        self.allow: list[str] = []  # globs (relative) of files the case may create or change

    def copy(self, name: str, as_: str | None = None) -> Path:
        src, dst = self.fx / name, self.dir / (as_ or name)
        (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)
        return dst

    def table(self, name="t") -> tuple[Path, Path]:
        """A copy of fixture table `name` with its index and dataset: (table, dataset); for --penalties + --dataset."""
        self.copy(f"{name}.faiss")
        return self.copy(f"{name}.parquet"), self.copy(DATA[name])

    def env(self, fault: str | None, extra: dict | None = None) -> dict:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "GEO_SWEEP_FAULT": fault or "",
               "GEO_DATASETS_DIR": str(self.fx.parent / "store"), "D4RL_DATASET_DIR": str(self.dir / ".d4rl"),
               "HOME": str(self.fx.parent / "home"), "MPLCONFIGDIR": str(self.fx.parent / "mpl"), "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
        return {**env, **{k: str(v).replace("{dir}", str(self.dir)) for k, v in (extra or {}).items()}}

    def argv(self, tool: str, args) -> list[str]:
        return [sys.executable, str(Path(__file__).resolve()), "--child", tool, "--", *map(str, args)]

    def cli(self, tool: str, *args, fault: str | None = None, timeout: float = TIMEOUT_S, env: dict | None = None) -> Result:
        try:
            p = subprocess.run(self.argv(tool, args), capture_output=True, text=True, cwd=self.dir,
                               env=self.env(fault, env), timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            return Result(124, exc.stdout or "", f"(sweep: timed out after {timeout} s)\n{exc.stderr or ''}")
        return Result(p.returncode, p.stdout, p.stderr)

    def popen(self, tool: str, *args, fault: str | None = None) -> subprocess.Popen:
        return subprocess.Popen(self.argv(tool, args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=self.dir, env=self.env(fault))

    # a short training command on a copy of the toy table
    def train_args(self, *extra, table="t", steps=4) -> list:
        t, d = self.dir / f"{table}.parquet", self.dir / DATA[table]
        if not t.exists():
            self.table(table)
        return ["--penalties", t, "--dataset", d, "--steps", steps, "--env", "none", "--config", self.fx / "tiny.toml",
                "--no-progress", "--log-every", 1, "--checkpoint-every", 2, *extra]


# what a case checks ---------------------------------------------------------------------------------------

USAGE, FAULT, OK, SIGNAL = "exit 2", "exit !=0", "exit 0", "signal"


@dataclass
class Case:
    name: str
    tool: str
    cause: int | str  # issue 13's root cause 1..10 (0: a usual user mistake outside them); issue 20's by name
    expect: str  # USAGE | FAULT | OK | SIGNAL (SIGNAL: the exit code in `code`)
    run: Callable[[Ctx], Result]  # prepares its files in ctx.dir, runs the CLI(s), returns the result to judge
    says: str = ""  # the error line (or for OK, stderr) must contain this; "{dir}" is the case dir
    recover: Callable[[Ctx, Result], str | None] | None = None  # a problem, or None when the recovery holds
    code: int | None = None  # SIGNAL's exit code
    allow: tuple[str, ...] = ()  # globs of files the case may create or change


def error_problems(case: Case, r: Result, where: Path) -> list[str]:
    problems = []
    text = r.out + r.err
    if "Traceback" in text:
        problems.append("traceback")
    lines = [line for line in r.err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    says = case.says.replace("{dir}", str(where))
    if case.expect in (USAGE, FAULT):
        if case.expect == USAGE and r.code != 2:
            problems.append(f"exit {r.code}, not 2")
        if case.expect == FAULT and r.code == 0:
            problems.append("exit 0")
        if len(errors) != 1:
            problems.append(f"{len(errors)} error: lines")
        elif not lines[-1].startswith("error:"):
            problems.append("error: line is not the last")
        if says and not any(says.lower() in e.lower() for e in errors):  # wording, not capitals: "No space left" names it too
            problems.append(f"error line lacks {says!r}")
    elif case.expect == OK:
        if r.code != 0:
            problems.append(f"exit {r.code}, not 0")
        if errors:
            problems.append("an error: line")
        if says and says not in text:
            problems.append(f"output lacks {says!r}")
    elif case.expect == SIGNAL and r.code != case.code:
        problems.append(f"exit {r.code}, not {case.code}")
    return problems


def run_case(case: Case, fixtures: Path) -> dict:
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=fixtures.parent))
    ctx = Ctx(folder, fixtures)
    t0 = time.time()
    got, problems = "?", []
    try:
        before: dict[str, str] | None = None

        def start():  # the case calls ctx.cli after its setup; the first CLI call takes the snapshot
            nonlocal before
            if before is None:
                before = snapshot(folder)

        real_cli, real_popen = ctx.cli, ctx.popen
        ctx.prepare = real_cli  # a CLI call that sets a case up: the snapshot is taken after it
        ctx.cli = lambda *a, **k: (start(), real_cli(*a, **k))[1]
        ctx.popen = lambda *a, **k: (start(), real_popen(*a, **k))[1]
        r = case.run(ctx)
        got = f"exit {r.code}"
        problems += error_problems(case, r, folder)
        if case.recover is not None:
            problem = case.recover(ctx, r)
            if problem:
                problems.append(problem)
        after = snapshot(folder)
        allowed = list(case.allow) + ctx.allow
        may = lambda rel: any(fnmatch.fnmatch(rel, g) for g in allowed)
        lost = [rel for rel, h in (before or {}).items() if after.get(rel) != h and not may(rel)]
        left = [rel for rel in after if rel not in (before or {}) and not (may(rel) and not rel.endswith((".tmp", ".lock")))
                and not (after[rel] == "dir" and rel.split("/")[0] == ".d4rl")]
        if lost:
            problems.append("changed/lost: " + ", ".join(lost[:4]))
        if left:
            problems.append("left behind: " + ", ".join(left[:4]))
        last = [line for line in (r.err or "").splitlines() if line.strip()]
        detail = last[-1] if last else ""
    except Exception as exc:  # a bug in the sweep itself: reported, never hidden
        import traceback

        problems.append(f"sweep error: {type(exc).__name__}: {exc}")
        detail = traceback.format_exc().splitlines()[-1]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {"case": case.name, "tool": case.tool, "cause": case.cause, "expected": case.expect if case.expect != SIGNAL else f"exit {case.code}",
            "got": got, "clean": not problems, "problems": "; ".join(problems), "detail": detail[:300],
            "seconds": round(time.time() - t0, 1)}


# ----------------------------------------------------------------------------------------- fixtures

def build_fixtures(fx: Path) -> None:
    """Toy D4RL files (tests/test_geo_build_cli.py's writer), their tables, a tiny-network config, reference runs."""
    sys.path.insert(0, str(TESTS))
    import numpy as np
    from test_geo_build_cli import d4rl_file

    from penalty_builder.build import build_table

    fx.mkdir(parents=True, exist_ok=True)
    d4rl_file(fx / "toy.hdf5")
    d4rl_file(fx / "toy2.hdf5", seed=1)
    d4rl_file(fx / "pend.hdf5", actions=np.random.default_rng(2).uniform(-2, 2, (N, 1)).astype(np.float32))
    d4rl_file(fx / "pend2.hdf5", seed=7, actions=np.random.default_rng(9).uniform(-2, 2, (N, 1)).astype(np.float32))
    for name, data in (("t", "toy"), ("t2", "toy2"), ("tp", "pend"), ("tq", "pend2")):
        build_table(str(fx / f"{data}.hdf5"), out=fx / f"{name}.parquet", k=5, index="flat")
    build_table(str(fx / "toy.hdf5"), out=fx / "t_k3.parquet", k=3, index="flat")  # toy's table rebuilt with another k
    (fx / "tiny.toml").write_text(TINY)
    ctx = Ctx(fx, fx)
    for name, steps in (("ref8", 8), ("ref1000", 1000)):  # uninterrupted runs to compare resumed ones with
        r = ctx.cli("train", *reference_args(fx, steps), "--out", fx / name)
        assert r.code == 0, r.err
    r = ctx.cli("train", "--penalties", fx / "t.parquet", "--dataset", fx / "toy.hdf5", "--steps", 4, "--env", "none",
                "--config", fx / "tiny.toml", "--no-progress", "--log-every", 1, "--checkpoint-every", 2, "--out", fx / "short")
    assert r.code == 0, r.err
    # The short run as one stopped between its last checkpoint and its summary: what a resume continues (a finished
    # run's resume changes nothing, issue 44), for the cases of a resume's faults.
    shutil.copytree(fx / "short", fx / "stopped")
    summary = json.loads((fx / "stopped" / "summary.json").read_text())
    (fx / "stopped" / "summary.json").write_text(json.dumps({**summary, "finished": False}))


def reference_args(fx: Path, steps: int) -> list:
    return ["--penalties", fx / "t.parquet", "--dataset", fx / "toy.hdf5", "--steps", steps, "--seeds", "0,1",
            "--env", "none", "--config", fx / "tiny.toml", "--no-progress", "--log-every", 1, "--checkpoint-every", 2 if steps < 10 else 50]


# ----------------------------------------------------------------------------------------- recovery checks

def metrics_rows(run: Path) -> list[tuple]:
    with (run / "metrics.csv").open() as f:
        return [tuple(r.values()) for r in csv.DictReader(f) if r["metric"] not in TIME_METRICS]


def checkpoint_diff(a: Path, b: Path) -> str | None:
    import torch

    def walk(x, y, where):
        if isinstance(x, dict):
            if set(x) != set(y):
                return f"{where}: keys differ"
            for key in x:
                if key in TIME_KEYS:
                    continue
                if (d := walk(x[key], y[key], f"{where}.{key}")):
                    return d
        elif isinstance(x, (list, tuple)):
            if len(x) != len(y):
                return f"{where}: lengths differ"
            for i, (u, v) in enumerate(zip(x, y)):
                if (d := walk(u, v, f"{where}[{i}]")):
                    return d
        elif isinstance(x, torch.Tensor):
            if not (isinstance(y, torch.Tensor) and x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y)):
                return f"{where}: tensors differ"
        elif x != y:
            return f"{where}: {x!r} != {y!r}"
        return None

    return walk(torch.load(a, weights_only=True), torch.load(b, weights_only=True), "checkpoint")


def same_as(ref: str, run="run") -> Callable[[Ctx], str | None]:
    """The run in ctx.dir/run finished, bit-exact to the fixture run `ref`: metrics.csv and latest.pt."""
    def check(ctx: Ctx) -> str | None:
        path = ctx.dir / run
        summary = json.loads((path / "summary.json").read_text())
        if not summary.get("finished"):
            return "resumed run not finished"
        if metrics_rows(path) != metrics_rows(ctx.fx / ref):
            return "metrics.csv differs from the uninterrupted run"
        if (d := checkpoint_diff(path / "checkpoints" / "latest.pt", ctx.fx / ref / "checkpoints" / "latest.pt")):
            return f"final checkpoint differs from the uninterrupted run ({d})"
        if list(path.rglob("*.tmp")) or (path / ".lock").exists():
            return "debris (.tmp / .lock) after the resume"
        return None
    return check


def then(*steps: Callable[[Ctx], str | None]) -> Callable[[Ctx, Result], str | None]:
    def check(ctx, r):
        for step in steps:
            if (p := step(ctx)):
                return p
        return None
    return check


def resumes(extra_check: Callable[[Ctx], str | None] | None = None, run="run", warn_ok=True):
    """Recovery: `geo-train --resume RUN` exits 0 with no error line and no traceback."""
    def check(ctx: Ctx) -> str | None:
        r = ctx.cli("train", "--resume", ctx.dir / run, "--no-progress")
        if r.code != 0 or "Traceback" in r.err or any(l.startswith("error:") for l in r.err.splitlines()):
            return f"resume failed: exit {r.code}: {(r.err.strip().splitlines() or [''])[-1][:200]}"
        return extra_check(ctx) if extra_check else None
    return check


# ----------------------------------------------------------------------------------------- cases

def cli(tool, *args, fault=None, pre=None, env=None):
    """A case body: optional file preparation `pre(ctx)` -> extra args, then one CLI call.
    Args may be callables of ctx (a path prepared in ctx.dir); env: extra variables ("{dir}": the case dir)."""
    def body(ctx: Ctx) -> Result:
        extra = pre(ctx) if pre else []
        resolved = []
        for a in args:
            v = a(ctx) if callable(a) else a
            resolved += v if isinstance(v, list) else [v]
        return ctx.cli(tool, *resolved, *extra, fault=fault, env=env)
    return body


D = lambda name: (lambda ctx: ctx.dir / name)  # a path in the case dir (not created)
C = lambda name, as_=None: (lambda ctx: ctx.copy(name, as_))  # a fixture copied in
TOY = C("toy.hdf5")


def build(*args, fault=None, pre=None):
    return cli("build", "--dataset", TOY, *args, fault=fault, pre=pre)


def train(*extra, steps=4, table="t", fault=None, pre=None):
    return cli("train", lambda ctx: ctx.train_args(*[e(ctx) if callable(e) else e for e in extra], table=table, steps=steps),
               fault=fault, pre=pre)


def write(name, data: bytes | str):
    def make(ctx):
        p = ctx.dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        return p
    return make


def hdf5(name="bad.hdf5", **changes):
    """A toy D4RL file with some arrays replaced (None: the key left out)."""
    def make(ctx):
        sys.path.insert(0, str(TESTS))
        from test_geo_build_cli import d4rl_file

        return d4rl_file(ctx.dir / name, **changes)
    return make


def np_():
    import numpy as np

    return np


def truncated_hdf5(ctx):
    sys.path.insert(0, str(TESTS))
    from test_geo_build_cli import _truncated

    return _truncated(ctx.dir / "big.hdf5")


# penalty tables: a copy of the toy table with one thing wrong -----------------------------------------------

def table_with(transform, name="bad.parquet"):
    """ctx -> [--penalties BAD --dataset toy.hdf5]: the toy table rewritten by transform(pyarrow table) -> table."""
    def make(ctx):
        import pyarrow.parquet as pq

        t, d = ctx.table()
        out = ctx.dir / name
        pq.write_table(transform(pq.read_table(t)), out)
        return ["--penalties", out, "--dataset", d]
    return make


def penalty_values(fn, dtype="float32", nullable=False):
    def transform(t):
        import pyarrow as pa

        p = t.column("penalty").to_numpy().astype("float64").copy()
        values = fn(p)
        arr = pa.array(values, type=getattr(pa, dtype)(), from_pandas=nullable)
        return t.set_column(t.column_names.index("penalty"), pa.field("penalty", arr.type, nullable=nullable), arr)
    return transform


def footer(key: str, value: bytes | None):
    def transform(t):
        meta = dict(t.schema.metadata)
        if value is None:
            meta.pop(key.encode(), None)
        else:
            meta[key.encode()] = value
        return t.replace_schema_metadata(meta)
    return transform


def params_edit(fn):
    def transform(t):
        params = json.loads(t.schema.metadata[b"geo.params"])
        fn(params)
        return footer("geo.params", json.dumps(params).encode())(t)
    return transform


def raw_table(fn, name="bad.parquet"):
    """A table file whose bytes are fn(bytes of the toy table)."""
    def make(ctx):
        t, d = ctx.table()
        out = ctx.dir / name
        out.write_bytes(fn(t.read_bytes(), t))
        return ["--penalties", out, "--dataset", d]
    return make


def damaged_pages(raw, t):
    import pyarrow.parquet as pq

    md = pq.read_metadata(t)
    chunk = md.row_group(0).column(md.schema.names.index("penalty"))
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    raw = bytearray(raw)
    raw[start:start + 16] = b"\xff" * 16
    return bytes(raw)


def table_train(make, says="{dir}/bad.parquet", cause=4, name=None, expect=USAGE):
    return dict(tool="train", cause=cause, expect=expect, says=says,
                run=cli("train", make, "--steps", 2, "--env", "none", "--config", lambda c: c.fx / "tiny.toml",
                        "--no-progress", "--out", D("never")))


# checkpoints ------------------------------------------------------------------------------------------------

class _Code:
    """Unpickling this makes a folder: what weights_only=True must refuse (the sweep checks it is not there)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def _damage(kind: str, path: Path, marker: Path) -> None:
    import torch

    if kind == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif kind == "junk":
        path.write_bytes(b"not a checkpoint\n" * 64)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "code":
        torch.save({**torch.load(path, weights_only=True), "payload": _Code(str(marker))}, path)
    elif kind == "not a dict":
        torch.save([1, 2, 3], path)


def damaged_run(kind: str, which: str):
    """A copy of the stopped 4-step run with `which` checkpoints damaged: "all", or "latest" (+ step_4 truncated)."""
    def body(ctx):
        run = ctx.copy("stopped", "run")
        ckpts = run / "checkpoints"
        targets = list(ckpts.iterdir()) if which == "all" else [ckpts / "latest.pt"]
        for p in targets:
            _damage(kind, p, ctx.dir / "PWNED")
        if which != "all":
            _damage("truncated", ckpts / "step_4.pt", ctx.dir / "PWNED")
        return ctx.cli("train", "--resume", run, "--no-progress")
    return body


def not_executed(ctx):
    return "the checkpoint's pickled code ran" if (ctx.dir / "PWNED").exists() else None


def fallback_ok(ctx):
    if metrics_rows(ctx.dir / "run") != metrics_rows(ctx.fx / "short"):
        return "metrics after the fallback differ from the original run"
    return None


def config_json(content: bytes):
    def body(ctx):
        run = ctx.copy("short", "run")
        (run / "config.json").write_bytes(content)
        return ctx.cli("train", "--resume", run, "--no-progress")
    return body


# signals and kills ------------------------------------------------------------------------------------------

def self_signal(sig: str, at: int = 5):
    """The reference run's command, signalled (by itself, at step `at`: deterministic) then resumed."""
    def body(ctx):
        return ctx.cli("train", *reference_args(ctx.fx, 8), "--out", ctx.dir / "run", fault=f"signal:{at}:{sig}")
    return body


def external_signal(sig: int):
    """The 1000-step reference run's command, signalled from outside once its step-100 checkpoint is there."""
    def body(ctx):
        run = ctx.dir / "run"
        p = ctx.popen("train", *reference_args(ctx.fx, 1000), "--out", run)
        deadline = time.time() + 120
        while time.time() < deadline and p.poll() is None and not (run / "checkpoints" / "step_100.pt").exists():
            time.sleep(0.01)
        if p.poll() is not None:
            out, err = p.communicate()
            return Result(p.returncode, out, "(sweep: finished before the signal)\n" + err)
        p.send_signal(sig)
        out, err = p.communicate(timeout=TIMEOUT_S)
        return Result(p.returncode, out, err)
    return body


def finished(procs) -> list[Result]:
    """Processes started together (a race), each waited for in turn."""
    results = []
    for p in procs:
        out, err = p.communicate(timeout=TIMEOUT_S)
        results.append(Result(p.returncode, out, err))
    return results


def unexpected(results: list[Result]) -> Result:
    """A race that ended with other exit codes than the case expects: a defect, with every process's stderr."""
    return Result(99, "", f"(sweep: exit codes {[r.code for r in results]})\n" + "".join(r.err for r in results))


def one_wins(procs) -> Result:
    """Processes racing for one thing (an --out, a run): exactly one succeeds, and the loser's result is the case's."""
    results = finished(procs)
    bad = [r for r in results if r.code != 0]
    return bad[0] if len(bad) == 1 and len(results) == 2 else unexpected(results)


def concurrent_same_out(ctx):
    args = ctx.train_args(steps=200) + ["--out", ctx.dir / "run"]
    return one_wins([ctx.popen("train", *args) for _ in range(2)])


def concurrent_default_dirs(ctx):
    t, d = ctx.table()
    args = ["--penalties", t, "--dataset", d, "--steps", 30, "--env", "none", "--config", ctx.fx / "tiny.toml", "--no-progress"]
    results = finished([ctx.popen("train", *args) for _ in range(3)])
    runs = sorted((ctx.dir / "artifacts" / "runs").glob("*/*/*"))
    if [r.code for r in results] != [0, 0, 0] or len(runs) != 3:
        return Result(99, "", f"(sweep: exits {[r.code for r in results]}, {len(runs)} run dirs)\n" + "".join(r.err for r in results))
    return Result(0, "", "")


def same_run_name_twice(ctx):
    t, d = ctx.table()
    args = ["--penalties", t, "--dataset", d, "--steps", 2, "--env", "none", "--config", ctx.fx / "tiny.toml",
            "--no-progress", "--run-name", "exp1"]
    first = ctx.cli("train", *args)
    if first.code != 0:
        return Result(99, "", "(sweep: the first run failed)\n" + first.err)
    ctx.allow.append("artifacts*")
    return ctx.cli("train", *args)


def resume_live(ctx):
    run = ctx.dir / "run"
    p = ctx.popen("train", *ctx.train_args(steps=100000), "--out", run)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "metrics.csv").is_file() and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    r = ctx.cli("train", "--resume", run, "--no-progress")
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=TIMEOUT_S)
    return r


def no_double_rows(ctx):
    keys = [r[:4] for r in metrics_rows(ctx.dir / "run")]
    return "metrics.csv has rows twice" if len(keys) != len(set(keys)) else None


def stale_lock_takeover(ctx):
    run = ctx.copy("stopped", "run")
    dead = subprocess.Popen(["true"])
    dead.wait()
    (run / ".lock").write_text(f"{dead.pid} {os.uname().nodename}\n")
    return ctx.cli("train", "--resume", run, "--no-progress")


def preexisting_output(make_args, fault):
    """geo-build over an earlier good table: a failed write must leave the earlier table and index as they were."""
    def body(ctx):
        ctx.copy("t.parquet", "out.parquet")
        ctx.copy("t.faiss", "out.faiss")
        return ctx.cli("build", "--dataset", ctx.copy("toy.hdf5"), "--k", 5, "--out", ctx.dir / "out.parquet", fault=fault)
    return body


def build_killed_then_rebuilt(ctx):
    data = ctx.copy("toy.hdf5")
    r = ctx.cli("build", "--dataset", data, "--out", ctx.dir / "o.parquet", "--quiet", fault="kill_table")
    if r.code != -9 or not list(ctx.dir.glob(".o.*.tmp")):
        return Result(99, "", f"(sweep: the kill left no temp file, exit {r.code})\n{r.err}")
    ctx.allow += ["o.parquet", "o.faiss"]
    return ctx.cli("build", "--dataset", data, "--out", ctx.dir / "o.parquet", "--quiet")


def stale_tmp_of_dead_pid(target: str, body_args):
    """A `.target.<dead pid>.x.tmp` beside the target before the run: the next write removes it."""
    def body(ctx):
        dead = subprocess.Popen(["true"])
        dead.wait()
        (ctx.dir / f".{target}.{dead.pid}.abc123.tmp").write_bytes(b"debris")
        ctx.allow.append(f".{target}.*.tmp")  # checked below: it must be gone
        return body_args(ctx)
    return body


def tmp_gone(ctx):
    return "stale temp file still there" if list(ctx.dir.rglob("*.tmp")) else None


# the local HTTP server of the fetch cases --------------------------------------------------------------------

SERVER = None  # tests/trickle_server.TrickleServer, started by the first fetch case


def fetch(mode, *args):
    def body(ctx):
        global SERVER
        if SERVER is None:
            sys.path.insert(0, str(TESTS))
            from trickle_server import TrickleServer

            SERVER = TrickleServer()
        url = SERVER.url(mode, "hopper_medium-v2.hdf5")
        return ctx.cli("data", "fetch", "hopper-medium-v2", "--no-progress", *args, fault=f"url:hopper-medium-v2={url}")
    return body


def with_eval(table_make, says="", expect=OK):
    """A geo-train run that evaluates (Pendulum-v1: obs 3, action 1, as the pend dataset), so the OOD scorer
    loads the table's FAISS index."""
    def body(ctx):
        t, d = ctx.table("tp")
        t = table_make(ctx, t) or t
        ctx.allow.append("run*")
        return ctx.cli("train", "--penalties", t, "--dataset", d, "--steps", 2, "--env", "Pendulum-v1", "--eval-every", 2,
                       "--eval-episodes", 1, "--eval-max-steps", 5, "--config", ctx.fx / "tiny.toml", "--no-progress",
                       "--out", ctx.dir / "run")
    return body


def no_ood(ctx):
    rows_ = metrics_rows(ctx.dir / "run")
    return "ood_distance logged from a wrong index" if any(r[3] == "ood_distance" for r in rows_) else None


def has_ood(ctx):
    rows_ = metrics_rows(ctx.dir / "run")
    return None if any(r[3] == "ood_distance" for r in rows_) else "no ood_distance from the right index"


def other_index(ctx, t):
    shutil.copyfile(ctx.fx / "t2.faiss", t.with_suffix(".faiss"))  # same N, same dim (toy2: obs 3, act 2 vs pend's 1)


def other_index_same_shape(ctx, t):  # another build of a pend-shaped dataset (fixture tq): same N, same dim
    shutil.copyfile(ctx.fx / "tq.faiss", t.with_suffix(".faiss"))


def copied_table_swapped(ctx, t):
    """A copy of the table (no .faiss beside the copy) finds its original's index by name: another build's now."""
    copy = ctx.dir / "copy.parquet"
    shutil.copyfile(t, copy)
    other_index_same_shape(ctx, t)
    return copy


def copied_table(ctx, t):
    """A copy of the table whose index is only beside the original: found by its recorded name, checksum good."""
    copy = ctx.dir / "copy.parquet"
    shutil.copyfile(t, copy)
    return copy


def junk_index(ctx, t):
    t.with_suffix(".faiss").write_bytes(b"junk" * 100)


def missing_index(ctx, t):
    t.with_suffix(".faiss").unlink()


def ro(name=""):
    return lambda ctx: f"readonly:{ctx.dir / name}" if name else f"readonly:{ctx.dir}"


def faulted(tool, make_args, fault_fn):
    """One CLI call whose fault spec depends on the case dir."""
    def body(ctx):
        args = make_args(ctx)
        return ctx.cli(tool, *args, fault=fault_fn(ctx))
    return body


def mkdir(name):
    def make(ctx):
        (ctx.dir / name).mkdir(parents=True, exist_ok=True)
        return ctx.dir / name
    return make


# issue 20's cases ------------------------------------------------------------------------------------------------

def interrupted(ctx: Ctx, steps: int = 8, config: Path | None = None) -> Path:
    """The 8-step reference command on copies of the toy table and dataset in the case dir, SIGINT-ed at step 5
    (its checkpoint of step 5, unfinished): set up before the snapshot, so a refused resume must leave it as it is."""
    t, d = ctx.table()
    args = ["--penalties", t, "--dataset", d, "--steps", steps, "--seeds", "0,1", "--env", "none", "--config",
            config or ctx.fx / "tiny.toml", "--no-progress", "--log-every", 1, "--checkpoint-every", 2 if steps < 10 else 50,
            "--out", ctx.dir / "run"]
    r = ctx.prepare("train", *args, fault="signal:5:INT")
    if r.code != 130:
        raise RuntimeError(f"the interrupted run exited {r.code}: {r.err[-300:]}")
    return ctx.dir / "run"


def resume_after(change: Callable[[Ctx], None], steps: int = 8, config=None, *extra):
    def body(ctx):
        run = interrupted(ctx, steps, config(ctx) if config else None)
        change(ctx)
        return ctx.cli("train", "--resume", run, "--no-progress", *extra)
    return body


def replace_with(name: str, fixture: str):
    return lambda ctx: shutil.copyfile(ctx.fx / fixture, ctx.dir / name)


def edit_reward(ctx):
    import h5py

    with h5py.File(ctx.dir / "toy.hdf5", "r+") as f:
        f["rewards"][7] += 1.0


def concurrent_resumes(ctx):
    run = interrupted(ctx, steps=1000)
    ctx.allow.append("run*")
    return one_wins([ctx.popen("train", "--resume", run, "--no-progress") for _ in range(2)])


def one_writer_at_a_time(procs) -> Result:
    """Two writers of one output started at once: where their writes overlap, the second is one `error:` line naming
    the first's lock (geo_common.lock.output_lock); where they do not, both succeed, one after the other."""
    results = finished(procs)
    lost = [r for r in results if r.code != 0]
    said = [line for line in lost[0].err.splitlines() if line.strip()] if len(lost) == 1 else []
    refused = lost and lost[0].code == 2 and "Traceback" not in lost[0].err and said[-1:] == [
        line for line in said if line.startswith("error:") and "is in use by pid" in line]
    return Result(0, "", "") if not lost or refused else unexpected(results)


def concurrent_builds(ctx):
    data = ctx.copy("toy.hdf5")
    ctx.allow += ["o.parquet", "o.faiss"]
    return one_writer_at_a_time([ctx.popen("build", "--dataset", data, "--k", k, "--out", ctx.dir / "o.parquet", "--quiet")
                                 for k in (3, 5)])


def concurrent_exports(ctx):
    data, table = ctx.copy("toy.hdf5"), ctx.copy("t.parquet")
    ctx.allow += ["c.hdf5"]
    return one_writer_at_a_time([ctx.popen("data", "export", data, "--penalties", table, "--lambda-base", lam, "--out",
                                           ctx.dir / "c.hdf5") for lam in (0.3, 0.5)])


def loss_logged_twice(ctx):
    """The 8-step reference run with its last actor_loss row appended again, another value (a hand edit, a bad merge)."""
    run = ctx.copy("ref8", "runs/a")
    last = [line for line in (run / "metrics.csv").read_text().splitlines() if ",train,actor_loss," in line][-1]
    with (run / "metrics.csv").open("a") as f:
        f.write(last.rsplit(",", 1)[0] + ",1e9\n")
    return run


def table_and_index_agree(ctx):
    """The table read back, its index the one its footer's sha256 names (not the other writer's)."""
    from geo_common.digest import file_sha256
    from geo_data.table import read_meta

    params = read_meta(ctx.dir / "o.parquet")["params"]
    return None if params["index_sha256"] == file_sha256(ctx.dir / "o.faiss") else "the index is the other build's"


def nan_checkpoint(which=("latest.pt",)):
    def damage(ctx):
        import torch

        for name in which:
            path = ctx.dir / "run" / "checkpoints" / name
            state = torch.load(path, weights_only=True)
            first = _first_float_tensor(state["algo"])
            first.view(-1)[0] = float("nan")
            torch.save(state, path)
    return damage


def _first_float_tensor(state):
    import torch

    if isinstance(state, torch.Tensor) and state.is_floating_point():
        return state
    values = state.values() if isinstance(state, dict) else state if isinstance(state, (list, tuple)) else ()
    for value in values:
        if (found := _first_float_tensor(value)) is not None:
            return found
    return None


def no_nonfinite_checkpoint(ctx):
    import torch

    from trainer.run import non_finite

    for path in (ctx.dir / "run" / "checkpoints").glob("*.pt"):
        if (bad := non_finite(torch.load(path, weights_only=True)["algo"])):
            return f"{path.name} holds non-finite weights ({bad})"
    return None


def starts_with(name: str, magic: bytes):
    return lambda ctx, r: None if (ctx.dir / name).read_bytes().startswith(magic) else f"{name} is not {magic!r}"


def index_kept(ctx, r):
    return None if (ctx.dir / "a.faiss").read_bytes() == (ctx.fx / "t.faiss").read_bytes() else "a.faiss was replaced"


def hostile_generation(ctx, progress: bytes | None = None):
    """A generation's checkpoint folder in the case's own store: a state.pkl whose unpickling makes PWNED."""
    import pickle

    ckpt = ctx.dir / "store" / ".hopper-medium-replay-gen.ckpt"
    ckpt.mkdir(parents=True)
    (ckpt / "state.pkl").write_bytes(pickle.dumps(_Code(str(ctx.dir / "PWNED"))))
    if progress is not None:
        (ckpt / "progress.json").write_bytes(progress)
    return []


def in_store(name: str, data: bytes | None = None, manifest: bytes | None = None):
    def make(ctx):
        store = ctx.dir / "store"
        store.mkdir(exist_ok=True)
        if data is None:
            shutil.copyfile(ctx.fx / "toy.hdf5", store / name)
        else:
            (store / name).write_bytes(data)
        if manifest is not None:
            (store / "manifest.json").write_bytes(manifest)
        return store / name
    return make


def run_with(name: str, body: bytes):
    """A copy of the 8-step reference run with one of its files replaced."""
    def make(ctx):
        run = ctx.copy("ref8", "runs/a")
        (run / name).write_bytes(body)
        return ctx.dir / "runs"
    return make


def flags_hdf5(key: str, value: float, name="bad.hdf5"):
    def make(ctx):
        import numpy as np

        sys.path.insert(0, str(TESTS))
        from test_geo_build_cli import d4rl_file

        flags = np.zeros(N, np.float32)
        flags[7] = value
        return d4rl_file(ctx.dir / name, **{key: flags})
    return make



# issue 44's cases -------------------------------------------------------------------------------------------------

def edit_json(name: str, edit: Callable[[dict], None], run: str = "run"):
    """A change of a case's run: its `name` (config.json, summary.json) edited by `edit(dict)`."""
    def change(ctx):
        path = ctx.dir / run / name
        record = json.loads(path.read_text())
        edit(record)
        path.write_text(json.dumps(record, indent=2))
    return change


def setting(section: str, key: str, value):
    return edit_json("config.json", lambda c: c[section].__setitem__(key, value))


def unrecorded(ctx):
    """The run's checkpoints as versions before issue 44 wrote them: no trained_under."""
    import torch

    for path in (ctx.dir / "run" / "checkpoints").glob("*.pt"):
        state = torch.load(path, weights_only=True)
        state.pop("trained_under", None)
        torch.save(state, path)


def resumed_with(option: str, before, now, step: int = 5):
    """Recovery: the resume finished and config.json's last resume record changed `option` from `before` to `now` at `step`."""
    def check(ctx):
        config = json.loads((ctx.dir / "run" / "config.json").read_text())
        record = (config.get("resumes") or [{}])[-1]
        if record.get("step") != step or record.get("changed", {}).get(option) != [before, now]:
            return f"config.json's resume record is {record}, not {option} {before} -> {now} at step {step}"
        return None if json.loads((ctx.dir / "run" / "summary.json").read_text())["finished"] else "the resumed run did not finish"
    return check


def finished_resume(*extra, change: Callable[[Ctx], None] | None = None):
    """A resume of a copy of the finished short run (after `change`): a finished run is read-only."""
    def body(ctx):
        ctx.copy("short", "run")
        if change:
            change(ctx)
        return ctx.cli("train", "--resume", ctx.dir / "run", "--no-progress", *extra)
    return body


def crlf_metrics(ctx):
    """metrics.csv as versions before issue 44 wrote it: its rows ended in \\r\\n."""
    path = ctx.dir / "run" / "metrics.csv"
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n").replace(b"value\r\n", b"value\n", 1))


def failed_run(ctx):
    """A run stopped by a non-finite loss at step 3 (its last finite checkpoint: step 2), set up before the snapshot."""
    r = ctx.prepare("train", *ctx.train_args(steps=10), "--out", ctx.dir / "run", fault="nan_rewards:3")
    if r.code != 2:
        raise RuntimeError(f"the NaN run exited {r.code}: {r.err[-300:]}")
    return ctx.dir / "run"


def users_torchscript(ctx):
    import torch

    torch.jit.save(torch.jit.script(torch.nn.Linear(3, 2)), str(ctx.dir / "theirs.pt"))
    return ctx.dir / "theirs.pt"


def users_checkpoint(ctx):
    import torch

    torch.save({"weights": torch.zeros(2)}, ctx.dir / "model.pt")
    return ctx.dir / "model.pt"


def users_parquet(ctx):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"penalty": [1.0, 2.0]}), ctx.dir / "mine.parquet")
    return ctx.dir / "mine.parquet"


def cql_run(ctx):
    t, d = ctx.table()
    r = ctx.prepare("train", "--dataset", d, "--algo", "cql", "--steps", 2, "--seeds", "0,1", "--env", "none", "--config",
                    ctx.fx / "tiny.toml", "--no-progress", "--out", ctx.dir / "run")
    if r.code != 0:
        raise RuntimeError(f"the CQL run exited {r.code}: {r.err[-300:]}")
    return ctx.dir / "run"


def one_seed_export(ctx, r):
    import torch

    module = torch.jit.load(str(ctx.dir / "p.pt"))
    rows = {name: tuple(t.shape) for name, t in module.state_dict().items()}
    return None if all(shape[0] == 1 for name, shape in rows.items() if name.startswith("actor.")) else f"not one seed's actor: {rows}"



def cases() -> list[Case]:
    np = np_()
    tiny = lambda c: c.fx / "tiny.toml"
    L: list[Case] = []

    def add(name, tool, cause, expect, run, says="", recover=None, code=None, allow=()):
        L.append(Case(name, tool, cause, expect, run, says, recover, code, tuple(allow)))

    # 1. data loss: an output that is an input, or the table its own index --------------------------------------
    add("out is the input dataset", "build", 1, USAGE, build("--out", D("toy.hdf5")), "overwrite the input dataset")
    add("out is the input via ../", "build", 1, USAGE,
        cli("build", "--dataset", TOY, "--out", "sub/../toy.hdf5", pre=lambda c: (mkdir("sub")(c), [])[1]), "overwrite the input dataset")
    add("out is a symlink to the input", "build", 1, USAGE,
        cli("build", "--dataset", TOY, "--out", D("link.parquet"), pre=lambda c: ((c.dir / "link.parquet").symlink_to(c.dir / "toy.hdf5"), [])[1]),
        "overwrite the input dataset")
    add("out .faiss: table is its own index", "build", 1, USAGE, build("--out", D("t.faiss")), "its own FAISS index")
    add("out is the input (.h5)", "build", 1, USAGE,
        cli("build", "--dataset", C("toy.hdf5", "toy.h5"), "--out", D("toy.h5")), "overwrite the input dataset")
    add("out's index would be the input", "build", 1, USAGE,
        cli("build", "--dataset", C("toy.hdf5", "x.faiss"), "--out", D("x.parquet")), "overwrite the input dataset")
    add("export --out is the run's latest.pt", "export", 1, USAGE,
        cli("export", C("short", "run"), "--out", D("run/checkpoints/latest.pt")), "")
    add("export --out is the run's config.json", "export", 1, USAGE,
        cli("export", C("short", "run"), "--out", D("run/config.json")), "")
    add("info --plot is the dataset itself", "data", 1, USAGE, cli("data", "info", TOY, "--plot", D("toy.hdf5")), "")
    add("plot --out is the run's metrics.csv", "plot", 1, USAGE,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out", D("run/metrics.csv")), "")

    # 2. NaN: tables, --lambda-base, a loss going non-finite -----------------------------------------------------
    def p_bad(value_fn, says, **kw):
        return table_train(table_with(penalty_values(value_fn, **kw)), says=says, cause=2)

    for label, fn, says in [
        ("NaN penalties", lambda p: np.where(np.arange(N) % 50 == 3, np.nan, p), "6 NaN penalties"),
        ("inf penalties", lambda p: np.where(np.arange(N) == 7, np.inf, p), "1 infinite penalty"),
        ("negative penalties", lambda p: p - 1.0, "negative"),
    ]:
        add(f"table with {label}", "train", 2, USAGE, **{k: v for k, v in p_bad(fn, says).items() if k in ("run", "says")})
    add("table with null penalties", "train", 2, USAGE,
        table_train(table_with(penalty_values(lambda p: [None if i % 70 == 0 else float(v) for i, v in enumerate(p)], nullable=True)))["run"], "null")
    for value in ("nan", "inf", "-inf", "-1", "-0.0001"):
        add(f"--lambda-base {value}", "train", 2, USAGE, train("--lambda-base", value, "--out", D("never")), "--lambda-base")
    add("--lambda-base nan (geo-build)", "build", 2, USAGE, build("--lambda-base", "nan", "--out", D("o.parquet")), "lambda_base")
    add("--lambda-base inf (geo-build)", "build", 2, USAGE, build("--lambda-base", "inf", "--out", D("o.parquet")), "lambda_base")
    add("--set geo-iql.lambda_base=nan", "train", 2, USAGE, train("--set", "geo-iql.lambda_base=nan", "--out", D("never")), "lambda")
    add("--set iql.beta=nan", "train", 2, USAGE, train("--set", "iql.beta=nan", "--out", D("never")), "beta")
    add("--set iql.iql_tau=nan", "train", 2, USAGE, train("--set", "iql.iql_tau=nan", "--out", D("never")), "iql_tau")
    add("--set common.batch_size=0", "train", 0, USAGE, train("--set", "common.batch_size=0", "--out", D("never")), "batch_size")
    add("loss goes NaN at step 3", "train", 2, USAGE,
        train("--out", D("run"), steps=10, fault="nan_rewards:3"), "non-finite loss",
        recover=lambda ctx, r: (None if not json.loads((ctx.dir / "run/summary.json").read_text())["finished"]
                                and sorted(p.name for p in (ctx.dir / "run/checkpoints").iterdir()) == ["latest.pt", "step_2.pt"]
                                else "NaN run reported finished or a NaN checkpoint written"), allow=("run*",))
    add("dataset with NaN rewards (train)", "train", 2, USAGE,
        cli("train", "--dataset", hdf5(rewards=np.full(N, np.nan, np.float32)), "--algo", "iql", "--steps", 2, "--env", "none",
            "--no-progress", "--out", D("never")), "NaN or inf")

    # 3. degenerate shapes ----------------------------------------------------------------------------------------
    obs0 = dict(observations=np.zeros((N, 0), np.float32), next_observations=np.zeros((N, 0), np.float32))
    act0 = dict(actions=np.zeros((N, 0), np.float32))
    for label, changes in (("obs dim 0", obs0), ("action dim 0", act0)):
        add(f"{label} (build)", "build", 3, USAGE, cli("build", "--dataset", hdf5(**changes), "--out", D("o.parquet")), "bad.hdf5")
        add(f"{label} (train iql)", "train", 3, USAGE,
            cli("train", "--dataset", hdf5(**changes), "--algo", "iql", "--steps", 2, "--env", "none", "--no-progress",
                "--out", D("never")), "bad.hdf5")
        add(f"{label} (info)", "data", 3, USAGE, cli("data", "info", hdf5(**changes)), "bad.hdf5")
    add("zero transitions (build)", "build", 3, USAGE,
        cli("build", "--dataset", hdf5(n=0), "--out", D("o.parquet")), "bad.hdf5")
    add("zero transitions (train bc)", "train", 3, USAGE,
        cli("train", "--dataset", hdf5(n=0), "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress", "--out", D("never")), "bad.hdf5")
    add("two transitions, k 5 (build)", "build", 3, USAGE, cli("build", "--dataset", hdf5(n=2), "--k", 5, "--out", D("o.parquet")), "k must")

    # 4. bad files: tables, checkpoints, config.json, datasets --------------------------------------------------------
    for label, make, says in [
        ("table with a row missing", table_with(lambda t: t.slice(0, N - 1)), "rows"),
        ("table rows and footer n both 299", table_with(lambda t: footer("geo.stats", json.dumps({**json.loads(t.schema.metadata[b"geo.stats"]), "n": N - 1}).encode())(t.slice(0, N - 1))), "transitions"),
        ("footer geo.stats invalid JSON", table_with(footer("geo.stats", b'{"n": 300, ')), "not valid JSON"),
        ("footer without params.lambda_base", table_with(params_edit(lambda p: p.pop("lambda_base"))), "no lambda_base"),
        ("footer lambda_base a string", table_with(params_edit(lambda p: p.update(lambda_base="0.1"))), "lambda_base"),
        ("footer geo.params a list", table_with(footer("geo.params", b"[1, 2]")), "geo.params"),
        ("footer without geo.dataset_fingerprint", table_with(footer("geo.dataset_fingerprint", None)), "missing"),
        ("footer schema version 2", table_with(footer("geo.schema_version", b"2")), "schema version 2"),
        ("pandas-saved table (no footer)", table_with(lambda t: t.replace_schema_metadata({})), "footer"),
        ("column uncertainty missing", table_with(lambda t: t.drop_columns(["uncertainty"])), "uncertainty"),
        ("transition_index shuffled", table_with(lambda t: t.set_column(0, "transition_index", __import__("pyarrow").array(np.roll(np.arange(N), 1), __import__("pyarrow").int64()))), "transition_index"),
        ("data pages damaged", raw_table(damaged_pages), "damaged"),
        ("table truncated", raw_table(lambda raw, t: raw[: len(raw) // 2]), "bad.parquet"),
        ("table empty file", raw_table(lambda raw, t: b""), "bad.parquet"),
        ("table is junk text", raw_table(lambda raw, t: b"penalty\n1\n2\n"), "bad.parquet"),
        ("table is an HDF5 file", lambda c: ["--penalties", c.copy("toy.hdf5", "bad.parquet"), "--dataset", c.copy("toy.hdf5")], "bad.parquet"),
    ]:
        add(label, "train", 4, USAGE, table_train(make)["run"], says.replace("{dir}", "") if "{dir}" in says else says)
    add("table missing", "train", 4, USAGE, table_train(lambda c: ["--penalties", c.dir / "bad.parquet"])["run"], "bad.parquet")
    add("table is a folder", "train", 4, USAGE, table_train(lambda c: ["--penalties", mkdir("bad.parquet")(c)])["run"], "bad.parquet")
    add("table for another dataset (fingerprint)", "train", 4, USAGE,
        table_train(lambda c: ["--penalties", c.table()[0], "--dataset", c.copy("toy2.hdf5")])["run"], "fingerprint")
    add("table for a dataset of another N", "train", 4, USAGE,
        table_train(lambda c: ["--penalties", c.table()[0], "--dataset", hdf5(n=N + 10)(c)])["run"], "fingerprint")
    for kind in ("truncated", "junk", "empty", "not a dict"):
        add(f"every checkpoint {kind}", "train", 4, USAGE, damaged_run(kind, "all"), "latest.pt")
        add(f"latest.pt {kind}: falls back to step_2", "train", 4, OK, damaged_run(kind, "latest"), "resuming from",
            recover=lambda c, r: fallback_ok(c), allow=("run/*",))
    for label, content in [("truncated", b'{"train": {"steps": '), ("empty", b""), ("a list", b"[1, 2]"),
                           ("without settings", b'{"train": {}}'), ("binary", b"\x80\x81\x00")]:
        add(f"config.json {label} on --resume", "train", 4, USAGE, config_json(content), "config.json")
    add("--resume a folder with no run", "train", 4, USAGE, cli("train", "--resume", mkdir("empty"), "--no-progress"), "not a run directory")
    add("--resume a missing folder", "train", 4, USAGE, cli("train", "--resume", D("nowhere"), "--no-progress"), "nowhere")
    add("--resume a file", "train", 4, USAGE, cli("train", "--resume", write("f.txt", "x"), "--no-progress"), "f.txt")
    add("--resume a run with no checkpoints", "train", 4, USAGE,
        cli("train", "--resume", lambda c: (shutil.rmtree(c.copy("stopped", "run") / "checkpoints"), c.dir / "run")[1], "--no-progress"), "latest.pt")
    add("--resume a run with metrics.csv missing", "train", 4, USAGE,
        cli("train", "--resume", lambda c: ((c.copy("stopped", "run") / "metrics.csv").unlink(), c.dir / "run")[1], "--no-progress"), "metrics.csv")
    for label, make in [("missing", lambda c: c.dir / "bad.hdf5"), ("not HDF5", write("bad.hdf5", "not hdf5\n")),
                        ("empty", write("bad.hdf5", b"")), ("truncated", truncated_hdf5),
                        ("without rewards", hdf5(rewards=None)), ("ragged", hdf5(terminals=np.zeros(N - 7, bool))),
                        ("inf observations", hdf5(observations=np.full((N, 3), np.inf, np.float32))),
                        ("3-D actions", hdf5(actions=np.zeros((N, 2, 2), np.float32))),
                        ("string actions", hdf5(actions=np.array([b"a"] * N))),
                        ("timeouts misspelt", hdf5(timeouts=None, timeout=np.arange(N) % 100 == 99))]:
        add(f"dataset {label} (build)", "build", 4 if label != "missing" else 0, USAGE, cli("build", "--dataset", make, "--out", D("o.parquet")),
            "big.hdf5" if label == "truncated" else "bad.hdf5")
    add("dataset truncated (train)", "train", 4, USAGE,
        cli("train", "--dataset", truncated_hdf5, "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress", "--out", D("never")), "big.hdf5")
    add("dataset junk (info)", "data", 4, USAGE, cli("data", "info", write("bad.hdf5", "junk")), "bad.hdf5")
    add("export: every checkpoint junk", "export", 4, USAGE,
        cli("export", lambda c: ([_damage("junk", p, c.dir / "PWNED") for p in (c.copy("short", "run") / "checkpoints").iterdir()], c.dir / "run")[1],
            "--out", D("p.pt")), "")
    add("export: config.json junk", "export", 4, USAGE,
        cli("export", lambda c: ((c.copy("short", "run") / "config.json").write_text("{"), c.dir / "run")[1], "--out", D("p.pt")), "config.json")
    add("export: not a run dir", "export", 4, USAGE, cli("export", mkdir("empty"), "--out", D("p.pt")), "empty")
    add("plot: metrics.csv junk", "plot", 4, USAGE,
        cli("plot", lambda c: ((c.copy("ref8", "run") / "metrics.csv").write_bytes(b"\x00\x01junk,\n1,2"), c.dir / "run")[1],
            "--metric", "actor_loss", "--phase", "train", "--out", D("f.png")), "metrics.csv")
    add("plot: metrics.csv empty", "plot", 4, USAGE,
        cli("plot", lambda c: ((c.copy("ref8", "run") / "metrics.csv").write_bytes(b""), c.dir / "run")[1],
            "--metric", "actor_loss", "--phase", "train", "--out", D("f.png")), "metrics.csv")
    add("plot: not a run dir", "plot", 4, USAGE, cli("plot", mkdir("empty"), "--out", D("f.png")), "metrics.csv")
    add("--config TOML junk", "train", 4, USAGE, train("--config", write("bad.toml", "[iql\nbeta = "), "--out", D("never")), "bad.toml")
    add("--config missing", "train", 4, USAGE, train("--config", D("nope.toml"), "--out", D("never")), "nope.toml")

    # 5. filesystem errors ---------------------------------------------------------------------------------------------
    add("build --out in a read-only folder", "build", 5, USAGE,
        faulted("build", lambda c: ["--dataset", c.copy("toy.hdf5"), "--out", mkdir("ro")(c) / "o.parquet"], ro("ro")), "read-only")
    add("build --out under a file", "build", 5, USAGE, build("--out", lambda c: write("notes.txt", "x")(c) / "o.parquet"), "is a file")
    add("build --out's index path is a folder", "build", 5, USAGE,
        build("--out", D("o.parquet"), pre=lambda c: (mkdir("o.faiss")(c), [])[1]), "o.faiss")
    add("build --out is an existing folder: writes inside", "build", 5, OK,
        build("--out", mkdir("outdir"), "--quiet"), "", allow=("outdir/*",),
        recover=lambda c, r: None if list((c.dir / "outdir").glob("*.parquet")) and list((c.dir / "outdir").glob("*.faiss")) else "no table in the folder")
    add("build: full disk at the table write keeps the earlier output", "build", 5, USAGE, preexisting_output(None, "full_table"), "no space")
    add("build: full disk at the index write keeps the earlier output", "build", 5, USAGE, preexisting_output(None, "full_index"), "no space")
    add("build default out: artifacts is a file", "build", 5, USAGE,
        cli("build", "--dataset", TOY, pre=lambda c: (write("artifacts", "x")(c), [])[1]), "is a file")
    add("train --out in a read-only folder", "train", 5, USAGE,
        faulted("train", lambda c: c.train_args("--out", mkdir("ro")(c) / "run"), ro("ro")), "read-only")
    add("train --out under a file", "train", 5, USAGE, train("--out", lambda c: write("notes.txt", "x")(c) / "run"), "is a file")
    add("train --out is a file", "train", 5, USAGE, train("--out", write("notes.txt", "x")), "notes.txt")
    add("train default run dir: artifacts is a file", "train", 5, USAGE,
        cli("train", lambda c: c.train_args(), pre=lambda c: (write("artifacts", "x")(c), [])[1]), "is a file")
    add("train: full disk at checkpoint 4, then resume", "train", 5, USAGE,
        train("--out", D("run"), fault="full_ckpt:4"), "step_4.pt",
        recover=lambda c, r: then(lambda c2: None if sorted(p.name for p in (c.dir / "run/checkpoints").iterdir()) == ["latest.pt", "step_2.pt"] else "checkpoints after the full disk",
                                  resumes())(c, r), allow=("run*",))
    add("train: full disk appending metrics.csv", "train", 5, USAGE, train("--out", D("run"), fault="full_metrics:3"), "metrics.csv",
        recover=lambda c, r: None if (c.dir / "run/metrics.csv").read_text().endswith("\n") else "a partial row in metrics.csv", allow=("run*",))
    add("info --plot in a read-only folder", "data", 5, USAGE,
        faulted("data", lambda c: ["info", c.copy("toy.hdf5"), "--plot", mkdir("ro")(c) / "f.png"], ro("ro")), "read-only")
    add("info --plot under a file", "data", 5, USAGE, cli("data", "info", TOY, "--plot", lambda c: write("notes.txt", "x")(c) / "f.png"), "is a file")
    add("info --plot is a folder", "data", 5, USAGE, cli("data", "info", TOY, "--plot", mkdir("figs")), "figs")
    add("info --plot on a full disk", "data", 5, USAGE, cli("data", "info", TOY, "--plot", D("f.png"), fault="full_png"), "no space")
    add("export --out in a read-only folder", "export", 5, USAGE,
        faulted("export", lambda c: [c.copy("short", "run"), "--out", mkdir("ro")(c) / "p.pt"], ro("ro")), "read-only")
    add("export --out under a file", "export", 5, USAGE,
        cli("export", C("short", "run"), "--out", lambda c: write("notes.txt", "x")(c) / "p.pt"), "is a file")
    add("export --out is a folder", "export", 5, USAGE, cli("export", C("short", "run"), "--out", mkdir("pdir")), "pdir")
    add("plot --out under a file", "plot", 5, USAGE,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out", lambda c: write("notes.txt", "x")(c) / "f.png"), "is a file")

    # 6. run directories are exclusive ---------------------------------------------------------------------------------
    add("two runs at once on one --out", "train", 6, USAGE, concurrent_same_out, "run", allow=("run*",),
        recover=lambda c, r: no_double_rows(c))
    add("three runs at once, default dirs", "train", 6, OK, concurrent_default_dirs, allow=("artifacts*",))
    add("--run-name taken already", "train", 6, USAGE, same_run_name_twice, "exists already")
    add("--resume a run that is still alive", "train", 6, USAGE, resume_live, "in use by pid", allow=("run*",),
        recover=lambda c, r: no_double_rows(c))
    add("stale lock of a dead pid is taken over", "train", 6, OK, stale_lock_takeover, "stale lock", allow=("run/*",))
    add("new run into a run dir that holds a run", "train", 6, USAGE, train("--out", C("short", "run")), "already holds a run")

    # 7. a wrong FAISS index ---------------------------------------------------------------------------------------------
    add("eval: the right index gives an OOD distance", "train", 7, OK, with_eval(lambda c, t: None), recover=lambda c, r: has_ood(c))
    add("eval: another build's index, same N and dim", "train", 7, OK, with_eval(other_index_same_shape), "sha256",
        recover=lambda c, r: no_ood(c))
    add("eval: a copied table finds its original's index", "train", 7, OK, with_eval(copied_table), recover=lambda c, r: has_ood(c))
    add("eval: a copied table, the original's index another build's", "train", 7, OK, with_eval(copied_table_swapped), "sha256",
        recover=lambda c, r: no_ood(c))
    add("eval: another build's index of another dim", "train", 7, OK, with_eval(other_index), "sha256", recover=lambda c, r: no_ood(c))
    add("eval: junk index", "train", 7, OK, with_eval(junk_index), "sha256", recover=lambda c, r: no_ood(c))
    # An exact (flat) table's index is the embedded data itself: rebuilt from the dataset, the OOD signal is the same.
    add("eval: an exact table's missing index, rebuilt from its data", "train", 7, OK, with_eval(missing_index), "",
        recover=lambda c, r: has_ood(c))

    # 8. geo-data fetch deadlines ------------------------------------------------------------------------------------------
    add("fetch: a trickling server hits --timeout", "data", 8, USAGE, fetch("trickle", "--timeout", "1", "--stall-timeout", "5"), "timeout")
    add("fetch: a silent server hits --stall-timeout", "data", 8, USAGE, fetch("stall", "--timeout", "30", "--stall-timeout", "0.5"), "stall-timeout")
    for value in ("0", "-1", "nan", "inf", "abc"):
        add(f"fetch --timeout {value}", "data", 8, USAGE, fetch("trickle", "--timeout", value), "timeout")
    add("fetch --stall-timeout 0", "data", 8, USAGE, fetch("trickle", "--stall-timeout", "0"), "stall")
    add("fetch an unknown name", "data", 0, USAGE, cli("data", "fetch", "hopper-medum-v2", "--no-progress"), "hopper-medum-v2")

    # 9. debris and messages ------------------------------------------------------------------------------------------------
    add("build killed (-9) in the write: next build cleans the temps", "build", 9, OK, build_killed_then_rebuilt, recover=lambda c, r: tmp_gone(c))
    add("train killed (-9) mid checkpoint write: resume cleans, bit-exact", "train", 9, SIGNAL,
        lambda c: c.cli("train", *reference_args(c.fx, 8), "--out", c.dir / "run", fault="kill_ckpt:6"), code=-9,
        recover=lambda c, r: resumes(same_as("ref8"))(c), allow=("run*",))
    add("a dead writer's temp beside the table: removed", "build", 9, OK,
        stale_tmp_of_dead_pid("o.parquet", lambda c: c.cli("build", "--dataset", c.copy("toy.hdf5"), "--out", c.dir / "o.parquet", "--quiet")),
        recover=lambda c, r: tmp_gone(c), allow=("o.parquet", "o.faiss"))
    add("info hint for a task that cannot be generated", "data", 9, USAGE, cli("data", "info", "ant-expert-v2"), "cannot make ant-expert")
    add("footer schema version the string '1'", "train", 9, USAGE, table_train(table_with(footer("geo.schema_version", b'"1"')))["run"], "string")
    add("float64 penalty column is named as such", "train", 9, USAGE,
        table_train(table_with(penalty_values(lambda p: p, dtype="float64")))["run"], "float64")

    # 10. checkpoints never unpickle code --------------------------------------------------------------------------------------
    add("every checkpoint holds pickled code", "train", 10, USAGE, damaged_run("code", "all"), "latest.pt", recover=lambda c, r: not_executed(c))
    add("latest.pt holds pickled code: falls back", "train", 10, OK, damaged_run("code", "latest"), "resuming from",
        recover=lambda c, r: not_executed(c) or fallback_ok(c), allow=("run/*",))
    add("export: latest.pt holds pickled code", "export", 10, USAGE,
        cli("export", lambda c: ([_damage("code", p, c.dir / "PWNED") for p in (c.copy("short", "run") / "checkpoints").iterdir()], c.dir / "run")[1],
            "--out", D("p.pt")), "", recover=lambda c, r: not_executed(c))

    # signals during training, then resume: bit-exact (item 4's resume, the issue's 81 clean ones) -------------------------------
    for sig, code in (("INT", 130), ("TERM", 143), ("KILL", -9)):
        add(f"SIG{sig} at step 5 (itself), resume bit-exact", "train", 6 if sig == "KILL" else 4, SIGNAL, self_signal(sig), code=code,
            recover=lambda c, r: resumes(same_as("ref8"))(c), allow=("run*",))
    for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGKILL, -9)):
        add(f"{sig.name} from outside mid-run, resume bit-exact", "train", 6 if sig == signal.SIGKILL else 4, SIGNAL,
            external_signal(sig), code=code, recover=lambda c, r: resumes(same_as("ref1000"))(c), allow=("run*",))

    # 0. the usual user mistakes: flag values ---------------------------------------------------------------------------------------
    for args, says in [(("--k", "0"), "k must"), (("--k", "-1"), "k must"), (("--k", str(N)), "k must"), (("--k", "10" * 10), "k must"),
                       (("--k", "abc"), "not a valid integer"), (("--k", "1.5"), "not a valid integer"),
                       (("--alpha", "0"), "alpha"), (("--alpha", "1"), "alpha"), (("--alpha", "nan"), "alpha"), (("--alpha", "-0.1"), "alpha"),
                       (("--alpha", "x"), "not a valid float"), (("--lambda-base", "-1"), "lambda_base"), (("--epsilon", "-1"), "epsilon"),
                       (("--epsilon", "nan"), "epsilon"), (("--epsilon", "inf"), "epsilon"), (("--index", "hnsw"), "--index"),
                       (("--index", "ivf", "--nlist", "0"), "nlist"), (("--index", "ivf", "--nlist", "100000"), "nlist"),
                       (("--nprobe", "0"), "nprobe"), (("--nprobe", "-5"), "nprobe"), (("--bogus",), "No such option")]:
        add(f"build {' '.join(args)}", "build", 0, USAGE, build(*args, "--out", D("o.parquet")), says)
    add("build without --dataset", "build", 0, USAGE, cli("build"), "--dataset")
    add("build an unknown dataset name", "build", 0, USAGE, cli("build", "--dataset", "hoppr-medium-replay-v2"), "hoppr")
    add("build --dataset ''", "build", 0, USAGE, cli("build", "--dataset", ""), "")
    for args, says in [(("--steps", "0"), "--steps"), (("--steps", "-5"), "--steps"), (("--steps", "abc"), "--steps"),
                       (("--seeds", ""), "seed"), (("--seeds", "a,b"), "--seeds"), (("--seeds", "0,0"), "--seeds"),
                       (("--batch-size", "0"), "batch_size"), (("--batch-size", "-1"), "batch_size"),
                       (("--eval-every", "0"), "--eval-every"), (("--log-every", "0"), "--log-every"),
                       (("--checkpoint-every", "0"), "--checkpoint-every"), (("--eval-episodes", "0"), "--eval-episodes"),
                       (("--threads", "0"), "--threads"), (("--threads", "-1"), "--threads"), (("--threads", "abc"), "--threads"),
                       (("--device", "tpu"), "--device"), (("--device", "cuda"), "CUDA"), (("--precision", "fp8"), "--precision"),
                       (("--algo", "foo"), "--algo"), (("--run-name", "../x"), "--run-name"), (("--logger", "foo"), "--logger"),
                       (("--lambda-base", "abc"), "--lambda-base"), (("--set", "iql.nosuchkey=1"), "nosuchkey"),
                       (("--set", "iql.beta"), "--set"), (("--bogus",), "No such option")]:
        add(f"train {' '.join(args) or repr(args)}", "train", 0, USAGE, train(*args, "--out", D("never")), says)
    add("train --steps 10^30", "train", 0, USAGE, train("--steps", "1" + "0" * 30, "--out", D("never")), "--steps")
    add("train --env NoSuchEnv-v0", "train", 0, USAGE,
        cli("train", lambda c: [a for a in c.train_args() if a != "none" and a != "--env"], "--env", "NoSuchEnv-v0", "--out", D("run")), "NoSuchEnv-v0")
    add("train geo-iql without a table", "train", 0, USAGE,
        cli("train", "--dataset", TOY, "--algo", "geo-iql", "--env", "none", "--out", D("never")), "--penalties")
    add("train --resume with --steps", "train", 0, USAGE, cli("train", "--resume", C("short", "run"), "--steps", 5), "--steps")
    add("export --seed 5 (not in the run)", "export", 0, USAGE, cli("export", C("short", "run"), "--seed", 5, "--out", D("p.pt")), "seed 5")
    add("export without --out", "export", 0, USAGE, cli("export", C("short", "run")), "--out")
    add("plot an unknown metric", "plot", 0, USAGE, cli("plot", C("ref8", "run"), "--metric", "nosuch", "--out", D("f.png")), "nosuch")
    add("generate an unknown task", "data", 0, USAGE, cli("data", "generate", "pong-expert", "--no-progress"), "pong-expert")
    add("info a missing file", "data", 0, USAGE, cli("data", "info", D("nope.hdf5")), "nope.hdf5")

    # issue 20: concurrency --------------------------------------------------------------------------------------------
    add("two --resume of one run at once", "train", "20:concurrency", USAGE, concurrent_resumes, "in use by pid",
        recover=lambda c, r: no_double_rows(c) or same_as("ref1000")(c))
    add("two geo-build at once onto one --out (the second refused while the first writes)", "build", "20:concurrency", OK, concurrent_builds,
        recover=lambda c, r: table_and_index_agree(c))
    add("two geo-data export at once onto one --out (the second refused while the first writes)", "data",
        "20:concurrency", OK, concurrent_exports)
    add("plot a run whose metrics.csv logs one value twice", "plot", "20:hostile-files", USAGE,
        cli("plot", loss_logged_twice, "--metric", "actor_loss", "--phase", "train", "--out", D("f.png")), "twice")
    add("a new run onto an interrupted run's --out", "train", "20:outputs", USAGE,
        lambda c: (interrupted(c), c.cli("train", *c.train_args(), "--out", c.dir / "run"))[1], "already holds a run")
    # issue 20: resume over changed inputs ------------------------------------------------------------------------------
    add("resume: the dataset file replaced by another dataset", "train", "20:resume", USAGE,
        resume_after(replace_with("toy.hdf5", "toy2.hdf5")), "fingerprint")
    add("resume: one reward of the dataset edited in place", "train", "20:resume", USAGE, resume_after(edit_reward), "fingerprint")
    add("resume: the table rebuilt with another --k", "train", "20:resume", USAGE,
        resume_after(lambda c: (replace_with("t.parquet", "t_k3.parquet")(c), replace_with("t.faiss", "t_k3.faiss")(c))), "t.parquet")
    add("resume: the table deleted", "train", "20:resume", USAGE, resume_after(lambda c: (c.dir / "t.parquet").unlink()), "t.parquet")
    add("resume: the task file edited (the run keeps its own values)", "train", "20:resume", OK,
        resume_after(lambda c: (c.dir / "tiny.toml").write_text(TINY.replace("batch_size = 32", "batch_size = 8")),
                     config=lambda c: c.copy("tiny.toml")),
        recover=lambda c, r: same_as("ref8")(c), allow=("run*", "tiny.toml"))
    add("resume: the dataset moved, a symlink at its path", "train", "20:resume", OK,
        resume_after(lambda c: ((c.dir / "toy.hdf5").rename(c.dir / "moved.hdf5"), (c.dir / "toy.hdf5").symlink_to(c.dir / "moved.hdf5"))),
        recover=lambda c, r: same_as("ref8")(c), allow=("run*", "toy.hdf5", "moved.hdf5"))
    add("resume with another --threads", "train", "20:resume", OK, resume_after(lambda c: None, 8, None, "--threads", "2"),
        recover=lambda c, r: same_as("ref8")(c), allow=("run*",))
    # issue 20: non-finite ----------------------------------------------------------------------------------------------
    add("rewards of 1e30 (finite, float32)", "train", "20:non-finite", FAULT,
        cli("train", "--dataset", hdf5(rewards=np_().full(N, 1e30, np_().float32)), "--algo", "iql", "--steps", 6, "--env", "none",
            "--config", tiny, "--no-progress", "--checkpoint-every", 2, "--out", D("run")), "non-finite",
        recover=lambda c, r: no_nonfinite_checkpoint(c), allow=("run*",))
    add("export: latest.pt holds a NaN weight", "export", "20:non-finite", USAGE,
        cli("export", lambda c: (c.copy("short", "run"), nan_checkpoint(("latest.pt", "step_4.pt", "step_2.pt"))(c), c.dir / "run")[2],
            "--out", D("p.pt")), "non-finite")
    add("resume from a checkpoint holding a NaN weight", "train", "20:non-finite", USAGE,
        resume_after(nan_checkpoint(("latest.pt", "step_4.pt", "step_2.pt"))), "non-finite")
    # issue 20: outputs the tool does not own ----------------------------------------------------------------------------
    add("train --out a folder of the user's files", "train", "20:outputs", USAGE,
        train("--out", lambda c: (write("mine/metrics.csv", "my,data\n")(c), write("mine/summary.json", "{}")(c), c.dir / "mine")[2]),
        "not a geo-train run directory")
    add("train --out a folder holding only the user's config.json", "train", "20:outputs", USAGE,
        train("--out", lambda c: write("mine/config.json", '{"mine": 1}')(c).parent), "not a geo-train run directory")
    add("build a.parquet, then a.pq of another dataset: a.faiss kept", "build", "20:outputs", OK,
        cli("build", "--dataset", C("toy2.hdf5"), "--k", 5, "--quiet", "--out", D("a.pq"),
            pre=lambda c: (c.copy("t.parquet", "a.parquet"), c.copy("t.faiss", "a.faiss"), [])[2]),
        recover=index_kept, allow=("a.pq", "a.pq.faiss"))
    add("build --out a (no suffix) beside a.parquet", "build", "20:outputs", USAGE,
        cli("build", "--dataset", C("toy2.hdf5"), "--k", 5, "--quiet", "--out", D("a"),
            pre=lambda c: (c.copy("t.parquet", "a.parquet"), c.copy("t.faiss", "a.faiss"), [])[2]), "index of another table")
    add("build --out the user's notes.parquet", "build", "20:outputs", USAGE,
        build("--out", lambda c: write("notes.parquet", "my notes\n")(c)), "not a penalty table geo-build wrote")
    add("plot --out fig.pdf writes a PDF", "plot", "20:outputs", OK,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out", D("fig.pdf")),
        recover=starts_with("fig.pdf", b"%PDF"), allow=("fig.pdf",))
    add("plot --out fig.jpg (no such writer)", "plot", "20:outputs", USAGE,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out", D("fig.jpg")), ".jpg")
    add("plot --out over the user's own file named .png", "plot", "20:outputs", USAGE,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out", lambda c: write("mine.png", "notes")(c)),
        "not a PNG figure matplotlib wrote")
    add("export --out over the user's own file", "export", "20:outputs", USAGE,
        cli("export", C("short", "run"), "--out", lambda c: write("mine.pt", "notes")(c)), "not a policy geo-export wrote")
    add("generate --out over the user's own file", "data", "20:outputs", USAGE,
        cli("data", "generate", "hopper", "--no-progress", "--no-resume", "--out", lambda c: write("mine.hdf5", "notes")(c)),
        "not a dataset geo-data generate made")
    # issue 20: faults inside saves ---------------------------------------------------------------------------------------
    add("disk full writing summary.json at the end: resume finishes", "train", "20:save-faults", FAULT,
        lambda c: c.cli("train", *reference_args(c.fx, 8), "--out", c.dir / "run", fault="full_json:summary.json"), "no space",
        recover=lambda c, r: resumes(same_as("ref8"))(c), allow=("run*",))
    add("disk full writing a new run's config.json", "train", "20:save-faults", USAGE,
        train("--out", D("run"), fault="full_json:config.json"), "no space")
    add("disk full writing the export", "export", "20:save-faults", USAGE,
        cli("export", C("short", "run"), "--out", D("p.pt"), fault="full_export"), "no space")
    # issue 20: typos ----------------------------------------------------------------------------------------------------
    add("task file: batch_sise in [common]", "train", "20:typos", USAGE,
        cli("train", lambda c: [a if a != c.fx / "tiny.toml" else write("typo.toml", TINY.replace("[common]\n", "[common]\nbatch_sise = 64\n"))(c)
                                for a in c.train_args()], "--out", D("never")), "batch_sise")
    add("task file: batch_sise in another algorithm's section", "train", "20:typos", USAGE,
        cli("train", lambda c: [a if a != c.fx / "tiny.toml" else write("typo.toml", TINY + "batch_sise = 64\n")(c) for a in c.train_args()],
            "--out", D("never")), "batch_sise")
    add("task file: a section [iqll]", "train", "20:typos", USAGE,
        cli("train", lambda c: [a if a != c.fx / "tiny.toml" else write("typo.toml", TINY + "[iqll]\nbeta = 3\n")(c) for a in c.train_args()],
            "--algo", "iql", "--out", D("never")), "iqll")
    add("--set common.batch_sise=64", "train", "20:typos", USAGE, train("--set", "common.batch_sise=64", "--out", D("never")), "batch_sise")
    add("GEO_CONFIGS_DIR an empty folder", "train", "20:typos", USAGE,
        cli("train", "--dataset", TOY, "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress", "--out", D("never"),
            pre=lambda c: (mkdir("empty")(c), [])[1], env={"GEO_CONFIGS_DIR": "{dir}/empty"}), "empty")
    add("GEO_CONFIGS_DIR a missing folder", "train", "20:typos", USAGE,
        cli("train", "--dataset", TOY, "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress", "--out", D("never"),
            env={"GEO_CONFIGS_DIR": "{dir}/nope"}), "no such folder")
    add("--config a file that is not TOML", "train", "20:typos", USAGE,
        cli("train", lambda c: [a if a != c.fx / "tiny.toml" else write("bad.toml", "[common\nbatch_size = 3\n")(c) for a in c.train_args()],
            "--out", D("never")), "bad.toml")
    add("python -m geo_reproduce --profile quik", "reproduce", "20:typos", USAGE, cli("reproduce", "--profile", "quik"), "--profile")
    add("python -m geo_reproduce --help still works", "reproduce", "20:typos", OK, cli("reproduce", "--help"), "Usage:")
    add("python -m geo_reproduce.report --run (a prefix)", "report", "20:typos", USAGE, cli("report", "--run", "x"), "--run")
    add("python -m geo_reproduce.report --profile a typo", "report", "20:typos", USAGE,
        cli("report", "--runs", run_with("summary.json", b'{"finished": true}'), "--profile", "cpo", "--tables", D("none"),
            "--out", D("report")), "no runs of profile cpo")
    # issue 20: shared stores ----------------------------------------------------------------------------------------------
    add("list: a store generation's state.pkl holds code", "data", "20:shared-store", OK,
        cli("data", "list", pre=lambda c: hostile_generation(c), env={"GEO_DATASETS_DIR": "{dir}/store"}),
        recover=lambda c, r: not_executed(c))
    add("list: a store generation's progress.json garbled", "data", "20:shared-store", OK,
        cli("data", "list", pre=lambda c: hostile_generation(c, b'{"steps": 4'), env={"GEO_DATASETS_DIR": "{dir}/store"}),
        "checkpoint present", recover=lambda c, r: not_executed(c))
    add("info: a store generation's state.pkl holds code", "data", "20:shared-store", USAGE,
        cli("data", "info", "hopper-medium-replay-gen", pre=lambda c: hostile_generation(c), env={"GEO_DATASETS_DIR": "{dir}/store"}),
        "hopper-medium-replay-gen", recover=lambda c, r: not_executed(c))
    add("a junk file under a D4RL name in the store", "build", "20:shared-store", USAGE,
        cli("build", "--dataset", "hopper-medium-v2", "--out", D("o.parquet"),
            pre=lambda c: (in_store("hopper_medium-v2.hdf5", b"junk" * 10)(c), [])[1], env={"GEO_DATASETS_DIR": "{dir}/store"}),
        "not an HDF5 file")
    add("a garbled manifest.json in the store", "build", "20:shared-store", USAGE,
        cli("build", "--dataset", lambda c: in_store("x.hdf5", manifest=b'{"files": ')(c), "--out", D("o.parquet"),
            env={"GEO_DATASETS_DIR": "{dir}/store"}), "manifest")
    add("a store file whose manifest sha256 differs", "build", "20:shared-store", USAGE,
        cli("build", "--dataset", lambda c: in_store("x.hdf5", manifest=json.dumps({"files": {"x.hdf5": {
            "sha256": "0" * 64, "bytes": (c.fx / "toy.hdf5").stat().st_size}}}).encode())(c), "--out", D("o.parquet"),
            env={"GEO_DATASETS_DIR": "{dir}/store"}), "sha256")
    add("GEO_DATASETS_DIR a missing folder: list still works", "data", "20:shared-store", OK,
        cli("data", "list", env={"GEO_DATASETS_DIR": "{dir}/nope"}))
    # issue 20: hostile files ------------------------------------------------------------------------------------------------
    for key, value in (("terminals", 0.5), ("terminals", float("nan")), ("timeouts", float("nan")), ("terminals", 2.0)):
        add(f"float {key} holding {value}", "build", "20:hostile-files", USAGE,
            cli("build", "--dataset", flags_hdf5(key, value), "--out", D("o.parquet")), f"{key} must be 0 or 1")
    add("report: a truncated summary.json", "report", "20:hostile-files", USAGE,
        cli("report", "--runs", run_with("summary.json", b'{"finished": tr'), "--tables", D("none"), "--out", D("report")), "summary.json")
    add("report: a reproduce.json that is a list", "report", "20:hostile-files", USAGE,
        cli("report", "--runs", run_with("reproduce.json", b"[1, 2]"), "--tables", D("none"), "--out", D("report")), "reproduce.json")
    add("plot: a config.json that is a list", "plot", "20:hostile-files", USAGE,
        cli("plot", lambda c: run_with("config.json", b"[1, 2]")(c) / "a", "--metric", "actor_loss", "--phase", "train",
            "--out", D("f.png")), "config.json")
    add("plot: a metrics.csv row of junk", "plot", "20:hostile-files", USAGE,
        cli("plot", lambda c: (c.copy("ref8", "run"), (c.dir / "run" / "metrics.csv").open("a").write("x,y\n"), c.dir / "run")[2],
            "--metric", "actor_loss", "--phase", "train", "--out", D("f.png")), "metrics.csv")
    add("reproduce: a garbled speed.json", "reproduce", "20:hostile-files", USAGE,
        cli("reproduce", "--profile", "quick", "--dry-run", "--tasks", "hopper", "--artifacts", D("art"),
            pre=lambda c: (write("art/reproduce/speed.json", '{"machine": ')(c), [])[1]), "speed.json")
    add("resume: config.json a JSON list", "train", "20:hostile-files", USAGE, config_json(b"[1, 2]"), "config.json")
    # issue 44: a resume records what it may change, with its step, and refuses the rest --------------------------------
    add("resume with --threads 2: recorded from step 5", "train", "44:resume-record", OK,
        resume_after(lambda c: None, 8, None, "--threads", "2"), "it continues with 2",
        recover=lambda c, r: resumed_with("threads", 1, 2)(c) or same_as("ref8")(c), allow=("run*",))
    add("resume with --device cpu (its own): a record, nothing changed", "train", "44:resume-record", OK,
        resume_after(lambda c: None, 8, None, "--device", "cpu"),
        recover=lambda c, r: None if json.loads((c.dir / "run/config.json").read_text())["resumes"][-1]["changed"] == {}
        else "a change recorded where there was none", allow=("run*",))
    for flag, value in (("--eval-episodes", "3"), ("--lambda-base", "0.5"), ("--seed", "1"), ("--config", "tiny.toml"),
                        ("--logger", "csv"), ("--precision", "fp32")):
        add(f"resume with {flag}: refused", "train", "44:resume-record", USAGE, resume_after(lambda c: None, 8, None, flag, value),
            f"drop {flag}")
    add("resume: config.json's resumes a string", "train", "44:resume-record", USAGE,
        resume_after(edit_json("config.json", lambda c: c.__setitem__("resumes", "junk"))), "resumes")
    add("resume: a resume record without its step", "train", "44:resume-record", USAGE,
        resume_after(edit_json("config.json", lambda c: c.__setitem__("resumes", [{"changed": {}}]))), "resumes")
    # issue 46: a run keeps one precision (what this machine computes for its request is the one it recorded) -------
    # (the run asked fp32, which every machine computes: the recorded bf16 is another precision wherever this runs)
    asked_fp32 = lambda c: c["train"].__setitem__("precision", "fp32")  # noqa: E731
    add("resume: config.json records bf16 where the run's --precision computes fp32", "train", "46:precision", USAGE,
        resume_after(edit_json("config.json", lambda c: (asked_fp32(c), c.__setitem__("precision", "bf16")))),
        "keeps one precision")
    add("resume: config.json's resume record changed its precision to bf16-tensors", "train", "46:precision", USAGE,
        resume_after(edit_json("config.json", lambda c: (asked_fp32(c), c.__setitem__("resumes", [
            {"step": 2, "when": "2026-12-24T00:00:00+00:00", "machine": "x",
             "changed": {"precision": ["fp32", "bf16-tensors"]}}])))), "keeps one precision")
    # issue 44: a finished run is read-only ---------------------------------------------------------------------------
    add("resume a finished run: no byte changes", "train", "44:finished-read-only", OK, finished_resume(), "finished already")
    add("resume a finished run with --threads 2: no byte changes", "train", "44:finished-read-only", OK,
        finished_resume("--threads", "2"), "finished already")
    add("resume a finished run whose metrics.csv ends rows in CRLF", "train", "44:finished-read-only", OK,
        finished_resume(change=crlf_metrics), "finished already")
    add("resume a finished run whose checkpoints are gone", "train", "44:finished-read-only", OK,
        finished_resume(change=lambda c: shutil.rmtree(c.dir / "run" / "checkpoints")), "finished already")
    add("resume a finished run over a stale lock of a dead pid", "train", "44:finished-read-only", OK,
        finished_resume(change=lambda c: (c.dir / "run" / ".lock").write_text("999999 elsewhere\n")), "finished already")
    add("resume a run stopped before its final summary: finished", "train", "44:finished-read-only", OK,
        cli("train", "--resume", C("stopped", "run"), "--no-progress"),
        recover=lambda c, r: None if json.loads((c.dir / "run/summary.json").read_text())["finished"]
        and (c.dir / "run/metrics.csv").read_bytes() == (c.fx / "short/metrics.csv").read_bytes() else "not finished as the short run",
        allow=("run/summary.json", "run/config.json"))
    # issue 44: a policy of an unfinished or failed run is never exported silently -----------------------------------------
    add("export an interrupted run: warns, names its step", "export", "44:failed-export", OK,
        lambda c: (interrupted(c), c.cli("export", c.dir / "run", "--seed", 0, "--out", c.dir / "p.pt"))[1],
        "is unfinished (interrupted, or still training): step 5 of 8", allow=("p.pt",))
    add("export a run stopped on a NaN loss: warns, names both steps", "export", "44:failed-export", OK,
        lambda c: (failed_run(c), c.cli("export", c.dir / "run", "--out", c.dir / "p.pt"))[1],
        "failed: non-finite loss", recover=lambda c, r: None if "last finite checkpoint's, step 2" in r.err else "no step named",
        allow=("p.pt",))
    add("export a finished run: no warning", "export", "44:failed-export", OK,
        lambda c: c.cli("export", c.copy("short", "run"), "--out", c.dir / "p.pt"),
        recover=lambda c, r: "a warning for a finished run" if "warning:" in r.err else None, allow=("p.pt",))
    add("export seed 1 of a two-seed CQL run: one seed's actor", "export", "44:failed-export", OK,
        lambda c: (cql_run(c), c.cli("export", c.dir / "run", "--seed", 1, "--out", c.dir / "p.pt"))[1],
        recover=one_seed_export, allow=("p.pt",))
    # issue 44: every checkpoint load is checked against config.json -----------------------------------------------------
    for label, change, says in (
        ("hidden sizes edited", setting("hyperparameters", "hidden", [32, 32]), "hyperparameters.hidden is [32, 32] in config.json"),
        ("a learning rate edited", setting("hyperparameters", "actor_lr", 0.01), "hyperparameters.actor_lr is 0.01 in config.json"),
        ("the batch size edited", setting("settings", "batch_size", 8), "settings.batch_size is 8 in config.json"),
        ("the seeds edited", setting("train", "seeds", [0, 1, 2]), "does not fit"),
        ("the algorithm edited", setting("train", "algo", "iql"), "algo is 'iql' in config.json"),
        ("hidden sizes edited, an older checkpoint", lambda c: (unrecorded(c), setting("hyperparameters", "hidden", [32, 32])(c)),
         "[4, 5, 16] float32 in the checkpoint, [4, 5, 32] float32 by config.json")):
        add(f"resume: {label}", "train", "44:checkpoint-config", USAGE, resume_after(change), says)
    add("export: hidden sizes edited", "export", "44:checkpoint-config", USAGE,
        lambda c: (interrupted(c), setting("hyperparameters", "hidden", [32, 32])(c),
                   c.cli("export", c.dir / "run", "--seed", 0, "--out", c.dir / "p.pt"))[2], "does not fit")
    add("export: the dataset's obs_dim edited", "export", "44:checkpoint-config", USAGE,
        lambda c: (c.copy("short", "run"), setting("dataset", "obs_dim", 4)(c),
                   c.cli("export", c.dir / "run", "--out", c.dir / "p.pt"))[2], "does not fit")
    # issue 44: a tool replaces only what it made -------------------------------------------------------------------------
    add("generate --out over the user's D4RL-layout file", "data", "44:outputs", USAGE,
        cli("data", "generate", "hopper", "--no-progress", "--out", C("toy.hdf5", "mine.hdf5")), "not a dataset geo-data generate made")
    add("generate --no-resume --out over the user's D4RL-layout file", "data", "44:outputs", USAGE,
        cli("data", "generate", "hopper", "--no-progress", "--no-resume", "--out", C("toy.hdf5", "mine.hdf5")),
        "not a dataset geo-data generate made")
    add("publish the user's D4RL-layout file", "data", "44:outputs", USAGE,
        cli("data", "publish", C("toy.hdf5", "mine.hdf5"), "--made-by", "me"), "not a dataset geo-data generate made")
    add("build --out over the user's own Parquet file", "build", "44:outputs", USAGE,
        build("--out", users_parquet), "not a penalty table geo-build wrote")
    add("build --out whose index path holds the user's file", "build", "44:outputs", USAGE,
        build("--out", D("o.parquet"), pre=lambda c: (write("o.faiss", "my notes\n")(c), [])[1]), "not a FAISS index geo-build wrote")
    add("build --out over a copy of a FAISS index of another table's name", "build", "44:outputs", OK,
        build("--out", D("o.parquet"), "--quiet", pre=lambda c: (c.copy("t.faiss", "o.faiss"), [])[1]), allow=("o.parquet", "o.faiss"))
    add("export --out over the user's TorchScript file", "export", "44:outputs", USAGE,
        cli("export", C("short", "run"), "--out", users_torchscript), "not a policy geo-export wrote")
    add("export --out over the user's torch checkpoint (a zip)", "export", "44:outputs", USAGE,
        cli("export", C("short", "run"), "--out", users_checkpoint), "not a policy geo-export wrote")
    add("export --out over its own export: replaced", "export", "44:outputs", OK,
        lambda c: (c.prepare("export", c.copy("short", "run"), "--out", c.dir / "p.pt"),
                   c.cli("export", c.dir / "run", "--out", c.dir / "p.pt"))[1], allow=("p.pt",))
    add("plot --out over a PNG another program wrote", "plot", "44:outputs", USAGE,
        cli("plot", C("ref8", "run"), "--metric", "actor_loss", "--phase", "train", "--out",
            write("photo.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)), "not a PNG figure matplotlib wrote")
    add("report --out a folder of the user's files", "report", "44:outputs", USAGE,
        cli("report", "--runs", run_with("summary.json", b'{"finished": true}'), "--tables", D("none"), "--out",
            lambda c: write("mine/table1.csv", "my,own\n")(c).parent), "no report of ours")
    # issue 47: geo-data export, a penalised copy for another library ----------------------------------------------------
    export_args = lambda *extra, data=TOY, table="t.parquet": cli(  # noqa: E731
        "data", "export", data, "--penalties", C(table), *extra)
    add("export --out is the dataset itself", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--out", D("toy.hdf5")), "an input of this command")
    add("export --out is the table", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--out", D("t.parquet")), "an input of this command")
    add("export with another dataset's table", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--out", D("c.hdf5"), data=C("toy2.hdf5")), "fingerprint")
    add("export without --lambda-base", "data", "47:export", USAGE, export_args("--out", D("c.hdf5")), "--lambda-base")
    for value in ("nan", "inf", "-1"):
        add(f"export --lambda-base {value}", "data", "47:export", USAGE,
            export_args("--lambda-base", value, "--out", D("c.hdf5")), "lambda")
    add("export --out over the user's D4RL-layout file", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--out", C("toy2.hdf5", "mine.hdf5")), "geo-data export did not write")
    add("export --penalties is the dataset, not a table", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--out", D("c.hdf5"), table="toy2.hdf5"), "not a Parquet penalty table")
    add("export --format minari onto a file", "data", "47:export", USAGE,
        export_args("--lambda-base", "0.3", "--format", "minari", "--out", write("m.hdf5", "notes")), "did not write")
    add("export over its own copy: replaced", "data", "47:export", OK,
        lambda c: (c.prepare("data", "export", c.copy("toy.hdf5"), "--penalties", c.copy("t.parquet"), "--lambda-base", 0.3,
                             "--out", c.dir / "c.hdf5"),
                   c.cli("data", "export", c.dir / "toy.hdf5", "--penalties", c.dir / "t.parquet", "--lambda-base", 0.5,
                         "--out", c.dir / "c.hdf5"))[1], allow=("c.hdf5",))
    # An outside sweep (2026-12-24): compare_runs and peers followed argparse's rules, not the CLIs'; modes that
    # silently lost to another; a README the block cannot be made for -------------------------------------------------
    add("compare_runs: a damaged config.json", "compare", "outside:cli", USAGE,
        cli("compare", lambda c: f"a={c.copy('ref8', 'run')}", lambda c: f"b={run_with('config.json', b'{')(c) / 'a'}",
            "--out", D("cmp")), "config.json")
    add("compare_runs: one label twice", "compare", "outside:cli", USAGE,
        cli("compare", lambda c: f"a={c.copy('ref8', 'run')}", lambda c: f"a={c.copy('short', 'run2')}", "--out", D("cmp")),
        "given twice")
    add("compare_runs --out a folder of the user's files", "compare", "outside:cli", USAGE,
        cli("compare", lambda c: f"a={c.copy('ref8', 'run')}", "--out", lambda c: write("mine/runs.json", "notes")(c).parent),
        "no comparison of ours")
    add("compare_runs --stepp (a typo)", "compare", "outside:cli", USAGE,
        cli("compare", lambda c: f"a={c.copy('ref8', 'run')}", "--stepp", "3"), "--stepp")
    add("peers --steps abc", "peers", "outside:cli", USAGE, cli("peers", "--steps", "abc", "--out", D("o")), "--steps")
    add("peers --step (a prefix of --steps)", "peers", "outside:cli", USAGE, cli("peers", "--step", "5", "--out", D("o")), "--step")
    add("peers --out a folder of the user's files", "peers", "outside:cli", USAGE,
        cli("peers", "--out", lambda c: write("mine/REPORT.md", "notes")(c).parent), "no comparison of ours")
    add("reproduce --report-only --park", "reproduce", "outside:cli", USAGE,
        cli("reproduce", "--profile", "smoke", "--report-only", "--park", "--artifacts", D("art")), "--report-only and --park")
    add("reproduce --tasks ''", "reproduce", "outside:cli", USAGE,
        cli("reproduce", "--profile", "smoke", "--tasks", "", "--dry-run", "--artifacts", D("art")), "choose from")
    readme = "# notes\n<!-- results: written by `make results` from the committed runs (geo_reproduce/report/readme.py); do not edit -->\nold\n<!-- /results -->\n"
    add("report --readme outside the repository (no committed runs)", "report", "outside:cli", USAGE,
        cli("report", "--readme", write("README.md", readme)), "no committed runs")
    add("report --readme of a file that is not UTF-8", "report", "outside:cli", USAGE,
        cli("report", "--readme", write("README.md", b"hello \xff\xfe\n")), "not UTF-8")
    add("report --readme with --out", "report", "outside:cli", USAGE,
        cli("report", "--readme", write("README.md", readme), "--out", D("r")), "would be ignored")
    # The same day's second outside sweep (the Python API and flag combinations): what would silently be another run
    add("train --penalties '' (an unset variable): not IQL without a table", "train", "outside:cli", USAGE,
        cli("train", "--dataset", TOY, "--penalties", "", "--steps", 2, "--env", "none", "--no-progress", "--out", D("never")),
        "--penalties is empty")
    add("train --algo iql --lambda-base 0.7: a penalty setting without a penalty", "train", "outside:cli", USAGE,
        train("--algo", "iql", "--lambda-base", "0.7", "--out", D("never")), "--lambda-base: sets Geo-IQL's penalty")
    add("train --set iql.beta=-3", "train", "outside:cli", USAGE, train("--set", "iql.beta=-3", "--out", D("never")),
        "beta must be a number >= 0")
    add("train --set iql.log_std_min=5 (above log_std_max)", "train", "outside:cli", USAGE,
        train("--set", "iql.log_std_min=5", "--out", D("never")), "log_std_min must be <= log_std_max")
    add("build --index flat --nlist 50", "build", "outside:cli", USAGE,
        build("--index", "flat", "--nlist", "50", "--out", D("o.parquet")), "index flat searches exactly")
    add("export --out p.onnx in TorchScript", "export", "outside:cli", USAGE,
        cli("export", C("short", "run"), "--out", D("p.onnx")), "a .onnx name for a torchscript file")
    # A third (geo-data, geo-plot, reproduce's publish): arguments SAC would fail on, clamp or never stop with
    add("generate --seed -1", "data", "outside:cli", USAGE,
        cli("data", "generate", "hopper-medium-replay", "--seed", "-1", "--out", D("g.hdf5"), "--no-progress"), "--seed -1")
    add("generate --target-score nan", "data", "outside:cli", USAGE,
        cli("data", "generate", "hopper-medium-replay", "--target-score", "nan", "--out", D("g.hdf5"), "--no-progress"),
        "--target-score nan")
    add("generate --out x.csv (HDF5 under another loader's suffix)", "data", "outside:cli", USAGE,
        cli("data", "generate", "hopper-medium-replay", "--out", D("x.csv"), "--no-progress"), "name it .hdf5 or .h5")
    # A second outside sweep (2026-12-25): a penalty counted twice, writes into a run, paths and devices ---------------
    add("build on a penalised copy (P twice)", "data", "outside:runs", USAGE,
        lambda c: (c.prepare("data", "export", c.copy("toy.hdf5"), "--penalties", c.copy("t.parquet"), "--lambda-base", 0.3,
                             "--out", c.dir / "c.hdf5"),
                   c.cli("build", "--dataset", c.dir / "c.hdf5", "--out", c.dir / "o.parquet"))[1],
        "is a penalised copy", allow=("c.hdf5",))
    add("export --out a new file in a run's checkpoints/", "export", "outside:runs", USAGE,
        cli("export", C("short", "run"), "--out", D("run/checkpoints/step_99.pt")), "is inside the run directory")
    add("train --out under another run", "train", "outside:runs", USAGE,
        cli("train", "--dataset", TOY, "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress",
            "--out", lambda c: c.copy("short", "run") / "checkpoints" / "sub"), "is inside the run directory")
    add("train --device cpu:1", "train", "outside:runs", USAGE,
        cli("train", "--dataset", TOY, "--algo", "bc", "--steps", 2, "--env", "none", "--no-progress", "--device", "cpu:1",
            "--out", D("never")), "cpu takes no index")
    add("report --out an existing file", "report", "outside:runs", USAGE,
        cli("report", "--runs", D("none"), "--out", write("notes.txt", "mine\n")), "it is a file")
    # A third (2026-12-25, later): a moved input given to a resume, and the other commands' writes into a run ---------
    add("build --out inside a run", "build", "outside:resume", USAGE,
        build("--k", 5, "--out", lambda c: c.copy("short", "run") / "t.parquet"), "is inside the run directory")
    add("data export --out inside a run", "data", "outside:resume", USAGE,
        cli("data", "export", TOY, "--penalties", C("t.parquet"), "--lambda-base", 0.3,
            "--out", lambda c: c.copy("short", "run") / "checkpoints" / "c.hdf5"), "is inside the run directory")
    add("resume --penalties another dataset's table", "train", "outside:resume", USAGE,
        cli("train", "--resume", C("stopped", "run"), "--penalties", C("t2.parquet"), "--no-progress"),
        "not the run's own file")
    add("resume --penalties a rebuild with another k", "train", "outside:resume", USAGE,
        cli("train", "--resume", C("stopped", "run"), "--penalties", C("t_k3.parquet"), "--no-progress"),
        "not the run's own file")
    return L


QUICK = {1: "out is the input dataset", 2: "loss goes NaN at step 3", 3: "action dim 0 (train iql)",
         4: "latest.pt junk: falls back to step_2", 5: "build --out in a read-only folder", 6: "--resume a run that is still alive",
         7: "eval: another build's index, same N and dim", 8: "fetch: a silent server hits --stall-timeout",
         9: "a dead writer's temp beside the table: removed", 10: "every checkpoint holds pickled code"}


def _worker(args):
    case_name, fixtures = args
    case = next(c for c in cases() if c.name == case_name)
    return run_case(case, Path(fixtures))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="artifacts/bad-inputs", help="where results.csv and results.md go")
    parser.add_argument("--only", help="glob over 'tool/case name' (e.g. 'train/*checkpoint*')")
    parser.add_argument("--cause", help="glob over the cases' root cause (e.g. '20:*': issue 20's)")
    parser.add_argument("--quick", action="store_true", help="one case per root cause")
    parser.add_argument("--keep", action="store_true", help="keep the fixtures folder")
    parser.add_argument("--jobs", type=int, default=1, help="cases at once, each in its own process (default 1: CPU is scarce)")
    opts = parser.parse_args()

    selected = cases()
    names = [c.name for c in selected]
    assert len(names) == len(set(names)), [n for n in names if names.count(n) > 1]
    if opts.quick:
        selected = [c for c in selected if c.name in QUICK.values()]
    if opts.only:
        selected = [c for c in selected if fnmatch.fnmatch(f"{c.tool}/{c.name}", opts.only)]
    if opts.cause:
        selected = [c for c in selected if fnmatch.fnmatch(str(c.cause), opts.cause)]
    work = Path(tempfile.mkdtemp(prefix="geo-bad-inputs-"))
    fixtures = work / "fixtures"
    t0 = time.time()
    print(f"fixtures in {fixtures} ...", flush=True)
    build_fixtures(fixtures)
    print(f"fixtures: {time.time() - t0:.0f} s; {len(selected)} cases", flush=True)
    results = []
    import multiprocessing

    # spawn: a forked worker of a parent that ran FAISS (OpenMP) can deadlock
    with concurrent.futures.ProcessPoolExecutor(max_workers=opts.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for result in pool.map(_worker, [(c.name, str(fixtures)) for c in selected]):
            results.append(result)
            mark = "clean" if result["clean"] else "DEFECT"
            print(f"{mark:6}  {result['tool']:6}  [{result['cause']:2}]  {result['case'][:58]:58}  {result['expected']:>8} -> "
                  f"{result['got']:<8} {result['seconds']:5.1f}s  {result['problems']}", flush=True)
    if not opts.keep:
        shutil.rmtree(work, ignore_errors=True)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ["case", "tool", "cause", "expected", "got", "clean", "problems", "detail", "seconds"]
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(results)
    clean = sum(r["clean"] for r in results)
    summary = f"{len(results)} cases, {clean} clean, {len(results) - clean} defects"
    by_cause = {}
    for r in results:
        n, k = by_cause.get(r["cause"], (0, 0))
        by_cause[r["cause"]] = (n + 1, k + r["clean"])
    lines = ["# Bad-input sweep (issues 13 and 20)", "", summary, "", "| root cause | cases | clean |", "| --- | --- | --- |"]
    lines += [f"| {c or 'other user mistakes'} | {n} | {k} |" for c, (n, k) in sorted(by_cause.items(), key=lambda x: str(x[0]))]
    lines += ["", "| case | tool | cause | expected | got | clean? | problems | stderr's last line |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")
    lines += [f"| {esc(r['case'])} | {r['tool']} | {r['cause']} | {r['expected']} | {r['got']} | {'yes' if r['clean'] else '**no**'} | "
              f"{esc(r['problems'])} | {esc(r['detail'])} |" for r in results]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\nper root cause: " + ", ".join(f"{c}: {k}/{n}" for c, (n, k) in sorted(by_cause.items(), key=lambda x: str(x[0]))))
    print(f"{summary}  ({time.time() - t0:.0f} s; {out / 'results.md'})")
    return 0 if clean == len(results) else 1


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[4:] if sys.argv[3:4] == ["--"] else sys.argv[3:])
    sys.exit(main())

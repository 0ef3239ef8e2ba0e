"""The run directory: config.json, metrics.csv (long format, appended), summary.json, checkpoints.

    DIR/config.json                 every hyperparameter, fingerprints, versions, device
    DIR/metrics.csv                 step,seed,phase,metric,value   (phase: train | eval)
    DIR/summary.json                per-seed last/best, mean ± std over seeds (sample std, ddof 1; null for one seed)
    DIR/checkpoints/step_<N>.pt     every --checkpoint-every steps, at the end, and on SIGINT/SIGTERM
    DIR/checkpoints/latest.pt       the newest of them: what --resume reads (a damaged one: the newest intact step_<N>.pt)
    DIR/.lock                       while a process writes the run: its pid and host (RunLock)

summary.json is derived from metrics.csv, so a resumed run's summary covers the whole run.
Every file but metrics.csv is written to a temp file and renamed.
"""
from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import math
import os
import re
import shutil
import sys
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np

from geo_common import cpu
from geo_common.atomic import atomic_path, write_error, write_text_atomic
from geo_common.errors import UserError
from geo_common.jsonfile import read_json
from geo_common.run_dirs import RESUMES, is_run_dir, malformed_sections, mistyped_sections, refuse_inside_run, resumes_malformed
from trainer.runlock import RunLock

METRICS_HEADER = ("step", "seed", "phase", "metric", "value")
CHECKPOINT_FORMAT = 1


REPRODUCE_RECORD = "reproduce.json"  # python -m geo_reproduce's record of a run, written before the run (geo_reproduce/stages.py)
CHECKPOINT_KEYS = ("format", "step", "algo", "sample_generators", "device_type", "train_time_s", "wall_time_s")


def default_run_dir(root: Path, dataset: str, algo: str) -> Path:
    """root/dataset/algo/<UTC timestamp>[-<n>], created here: mkdir is atomic, so two runs started
    in the same second (or two processes at once) never get the same folder."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    parent = root / dataset / algo
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(parent, exc, "no run directory could be made; pick another --out") from None
    suffix = 0
    while True:
        path = parent / (stamp if suffix == 0 else f"{stamp}-{suffix}")
        try:
            path.mkdir(exist_ok=False)
            return path
        except FileExistsError:
            suffix += 1
        except OSError as exc:
            raise write_error(path, exc, "no run directory could be made; pick another --out") from None


# Absolute paths in a run record are written against one of these bases, so a committed record reads the same on
# every machine: {run}/ (inside the run directory), {store}/ (the dataset store), {configs}/ (the task files),
# {checkout}/ (the repository the code ran from). A file outside them all keeps its absolute path: no base holds it.
def _bases(run_dir: Path) -> list[tuple[str, Path]]:
    from geo_data.registry import checkout_dir, store_dir
    from trainer.task_files import configs_dir

    bases = [("run", run_dir), ("store", store_dir())]
    with contextlib.suppress(UserError, TypeError):  # a bad $GEO_CONFIGS_DIR was refused earlier
        bases.append(("configs", Path(str(configs_dir()))))
    if checkout_dir() is not None:
        bases.append(("checkout", checkout_dir()))
    return [(name, Path(os.path.abspath(folder))) for name, folder in bases]


def portable_path(text: str, run_dir: Path) -> str:
    """An absolute path as {base}/relative, the first base (_bases) that holds it; anything else as it is."""
    if not os.path.isabs(text):
        return text
    path = Path(os.path.abspath(text))
    for name, folder in _bases(run_dir):
        if path == folder or folder in path.parents:
            rel = path.relative_to(folder).as_posix()
            return f"{{{name}}}" if rel == "." else f"{{{name}}}/{rel}"
    return text


def resolved_path(text: str, run_dir: Path) -> str:
    """portable_path's inverse on this machine; an older record's absolute path (or a name) as it is."""
    for name, folder in _bases(run_dir):
        prefix = f"{{{name}}}"
        if text == prefix or text.startswith(prefix + "/"):
            return os.path.normpath(folder / text[len(prefix) + 1:])
    return text


def _program(argv0: str) -> str:
    """The command's program as typed on any machine: `geo-train`, or `python -m geo_reproduce` for a package's __main__.py."""
    path = Path(argv0)
    return f"python -m {path.parent.name}" if path.name == "__main__.py" else path.name


def portable_record(config: dict, run_dir: Path) -> dict:
    """config.json with its paths portable (portable_path): the dataset's `where`, the table's `path`, the task files
    read (`config_files`, `config_sources`) and the command line (its program by name). `train` keeps the flags as
    given: a resume reads them."""
    out = dict(config)
    if isinstance(config.get("dataset"), dict) and not config["dataset"].get("in_memory") and config["dataset"].get("where"):
        out["dataset"] = {**config["dataset"], "where": portable_path(config["dataset"]["where"], run_dir)}
    if isinstance(config.get("table"), dict):
        out["table"] = {**config["table"], "path": portable_path(config["table"]["path"], run_dir)}
    out["config_files"] = [portable_path(f, run_dir) for f in config.get("config_files", [])]
    if isinstance(config.get("config_sources"), dict):  # "PATH [section]", "--flag" or "default"
        out["config_sources"] = {key: _portable_source(str(v), run_dir) for key, v in config["config_sources"].items()}
    if isinstance(config.get("command"), list) and config["command"]:
        first, *rest = map(str, config["command"])
        out["command"] = [_program(first), *(portable_path(a, run_dir) for a in rest)]
    return out


def _portable_source(source: str, run_dir: Path) -> str:
    """A config_sources value: "PATH [section]" with PATH portable; a flag or "default" as it is."""
    path, sep, section = source.partition(" [")
    return portable_path(path, run_dir) + sep + section


# What a resume may run under other than the run began with, each read from where config.json records its start. A resume
# appends a record to config.json's "resumes" ({step, when, machine, changed: {option: [before, now]}}); config.json's own
# values stay those the run began under, but for where its inputs are now (table.path, dataset.where: record_resume).
STARTED = {
    "device": lambda config: config.get("device", "cpu"),  # trainer.device.label
    "precision": lambda config: config.get("precision", (config.get("train") or {}).get("precision", "fp32")),
    "threads": lambda config: config.get("torch_threads"),
    "progress": lambda config: (config.get("train") or {}).get("progress", True),
    "cpu": lambda config: (config.get("device_info") or {}).get("cpu", "(not recorded)"),
    "versions": lambda config: config.get("versions", {}),
    "code": lambda config: config.get("code", "(not recorded)"),  # the commit (trainer.loop.run_code)
}
# How a warning says each change (progress only draws a bar: recorded, not said).
SAID = {
    "device": "trained on {before} up to step {step}; it continues on {now}",
    "cpu": "trained on {before} up to step {step}; it continues on {now}",
    "threads": "trained with {before} torch threads up to step {step}; it continues with {now} (results are exact per thread count)",
    "versions": "continues at step {step} with {changes}",
    "code": "trained on code {before} up to step {step}; it continues on {now}",
}


def history(config: dict, option: str) -> list[tuple[int, Any]]:
    """(step, value) of one of STARTED's options over a run: its start, then each resume's change. Versions before
    issue 44 kept changes as "<option>_from_step", {step: value}, the first entry the run's own."""
    older = config.get(f"{option}_from_step") or {}
    found = [(int(step), value) for step, value in older.items()] or [(0, STARTED[option](config))]
    return found + [(r["step"], r["changed"][option][1]) for r in config.get(RESUMES) or [] if option in r["changed"]]


def cpu_history(config: dict) -> list[tuple[int, str]]:
    """(step, CPU) of each stretch of a run on one CPU: history's "cpu", neighbours that name one CPU (geo_common.cpu
    .same: one recorded before family and model were named) merged, the later, precise name kept."""
    records = history(config, "cpu")
    return [(records[i][0], name) for i, name in cpu.stretches(str(name) for _, name in records)]


def run_state(path: Path) -> str:
    """finished | resume (a checkpoint to continue from) | restart (begun, nothing to continue) | new."""
    run = RunDir(path)
    if run.read_summary().get("finished"):
        return "finished"
    if run.has_checkpoint:
        return "resume"
    return "restart" if run.path.exists() else "new"


class Curve(NamedTuple):
    steps: np.ndarray  # [T]
    values: np.ndarray  # [T, seeds], NaN where a seed has no value
    seeds: list[int]


class DamagedCheckpoint(Exception):
    """A checkpoint file that cannot be read back (truncated, junk, empty, not a geo-train checkpoint)."""


def _load_checkpoint(path: Path, map_location) -> dict:
    if path.stat().st_size == 0:
        raise DamagedCheckpoint("empty file")
    try:
        import torch

        # weights_only: tensors, numbers, strings and containers only, so a run directory cannot run code
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated, junk or code: EOFError, RuntimeError, UnpicklingError, ... have no common base
        first = (str(exc).strip().splitlines() or [""])[0]
        raise DamagedCheckpoint(f"{type(exc).__name__}: {first}" if first else type(exc).__name__) from None
    if not isinstance(state, dict):
        raise DamagedCheckpoint(f"holds a {type(state).__name__}, not a geo-train checkpoint")
    if missing := [key for key in CHECKPOINT_KEYS if key not in state]:
        raise DamagedCheckpoint(f"not a geo-train checkpoint (no {', '.join(missing)})")
    return state


def _json_default(value: Any):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.ndarray,)):
        return value.tolist()
    # torch is imported where it is needed, never here: geo-plot's and geo_reproduce's --help read this module, and
    # nothing is one of torch's types before torch has loaded
    torch = sys.modules.get("torch")
    if isinstance(value, Path) or (torch is not None and isinstance(value, torch.device)):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def non_finite(state: Any) -> str:
    """The first dotted names of the floating tensors in a (nested) state dict that hold NaN or ±inf; "" if none."""
    bad = _non_finite(state, "")
    return ", ".join(bad[:3]) + (", ..." if len(bad) > 3 else "")


def _non_finite(state: Any, name: str) -> list[str]:
    if isinstance(state, dict):
        return [bad for key, value in state.items() for bad in _non_finite(value, f"{name}{key}.")]
    if isinstance(state, (list, tuple)):
        return [bad for i, value in enumerate(state) for bad in _non_finite(value, f"{name}{i}.")]
    torch = sys.modules.get("torch")  # as in _json_default: no tensor exists before torch has loaded
    if torch is not None and isinstance(state, torch.Tensor) and state.is_floating_point() and not bool(torch.isfinite(state).all()):
        return [name.rstrip(".")]
    return []


class RunDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.metrics_path = self.path / "metrics.csv"
        self.summary_path = self.path / "summary.json"
        self.checkpoints = self.path / "checkpoints"

    @property
    def has_checkpoint(self) -> bool:
        """checkpoints/latest.pt or a step_<N>.pt is there, as load_latest resumes from (a run killed between a
        first checkpoint's two writes has only the step one); a run published without its checkpoints has none."""
        return (self.checkpoints / "latest.pt").is_file() or bool(self.step_checkpoints())

    # -- creation and config ------------------------------------------------------------------
    def is_run(self) -> bool:
        """A run directory geo-train made (geo_common.run_dirs.is_run_dir)."""
        return is_run_dir(self.path)

    def check_new(self) -> None:
        """Before a new run writes anything (its lock included): the folder is new, empty, or a run of geo-train's
        (then create() refuses it); a folder of someone else's files is never written into, nor one inside a run."""
        refuse_inside_run(self.path, "--out")
        if not self.path.is_dir() or self.is_run():
            return
        theirs = sorted(p.name for p in self.path.iterdir() if not self._ours(p))
        if theirs:
            shown = ", ".join(theirs[:4]) + (", ..." if len(theirs) > 4 else "")
            raise UserError(f"{self.path} is not empty and not a geo-train run directory (it holds {shown}); "
                            "geo-train writes only into a new folder or its own run directory: pick another --out")

    def _ours(self, path: Path) -> bool:
        """What a run of ours killed before its config.json leaves (the lock, temp files, an empty checkpoints/), and
        what `python -m geo_reproduce` writes before it starts the run (reproduce.json)."""
        if path == self.checkpoints:
            return path.is_dir() and not any(path.iterdir())
        return path.name in (RunLock.NAME, REPRODUCE_RECORD) or (path.name.startswith(".") and path.name.endswith(".tmp"))

    def create(self, config: dict) -> None:
        if self.config_path.exists():
            raise UserError(f"{self.path} already holds a run; continue it with --resume {self.path} or pick another --out")
        made = not self.checkpoints.exists()
        self._mkdir(self.checkpoints)
        try:
            record = portable_record(config, self.path)
            write_text_atomic(self.config_path, json.dumps(record, indent=2, default=_json_default) + "\n")
            with atomic_path(self.metrics_path) as tmp:
                tmp.write_text(_csv_text([METRICS_HEADER]))
        except UserError:
            with contextlib.suppress(OSError):
                self.config_path.unlink(missing_ok=True)
                if made:
                    self.checkpoints.rmdir()  # a new run's folder is then empty again: RunLock removes it
            raise

    def read_config(self) -> dict:
        if not self.config_path.is_file():
            raise UserError(f"{self.path}: not a run directory (no config.json)")
        try:
            config = json.loads(self.config_path.read_text())
        except (OSError, ValueError) as exc:  # ValueError: JSONDecodeError, UnicodeDecodeError
            raise UserError(f"{self.config_path}: not a readable run config ({exc}); "
                            "the run cannot be resumed, start a new one") from None
        if bad := malformed_sections(config) + mistyped_sections(config):
            raise UserError(f"{self.config_path}: a damaged run config ({', '.join(bad)} missing or malformed); "
                            "the run cannot be resumed, start a new one")
        return config

    def recorded_config(self) -> dict:
        """config.json as written, {} where there is none: for readers that only report (a resume uses read_config).
        Its resume records are checked: every reader of what a run ran under walks them (history)."""
        config = read_json(self.config_path, "run config", missing={})
        if resumes_malformed(config):
            raise UserError(f"{self.config_path}: a damaged run config (its {RESUMES} malformed); the rest of the run "
                            "(metrics.csv, summary.json) is intact")
        return config

    @staticmethod
    def precision(config: dict) -> str:
        """What the run computes in now: its last precision change, else config.json's "precision", else (a run from
        before both were recorded) what it was asked."""
        return history(config, "precision")[-1][1]

    @staticmethod
    def device(config: dict) -> str:
        """The device the run trains on now (trainer.device.label): its last device change, else config.json's."""
        return history(config, "device")[-1][1]

    def record_resume(self, step: int, now: dict[str, Any], table: str | None = None, dataset: str | None = None) -> None:
        """config.json gains this resume's record: the step it continues at, when, the machine (`now["cpu"]`), and
        each of `now` (what it runs under, STARTED's options) that differs from what the run last ran under; each
        change is said in a warning (SAID). Its numbers from `step` on are those of what it runs under now.
        `table`, `dataset`: the files of the run's inputs where they are now (the same by sha256 and fingerprint:
        prepare checked them), so the next resume finds them there untold (geo-train --resume DIR --penalties PATH)."""
        config = self.read_config()
        for section, key, path in (("table", "path", table), ("dataset", "where", dataset)):
            if path is not None and os.path.isfile(path) and isinstance(config.get(section), dict):
                config[section][key] = portable_path(os.path.abspath(path), self.path)
        changed = {option: [before, value] for option, value in now.items() if (before := history(config, option)[-1][1]) != value}
        for option, (before, value) in changed.items():
            if option == "cpu" and cpu.same(str(before), str(value)):  # the same CPU, now named precisely: recorded only
                continue
            if option in SAID:
                changes = ", ".join(f"{name} {before.get(name)} → {v}" for name, v in value.items() if before.get(name) != v) \
                    if option == "versions" else ""
                said = SAID[option].format(before=before, now=value, step=step, changes=changes)
                warnings.warn(f"{self.path} {said} (recorded in config.json)", stacklevel=2)
        record = {"step": step, "when": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": now["cpu"], "changed": changed}
        config[RESUMES] = [*config.get(RESUMES, []), record]
        write_text_atomic(self.config_path, json.dumps(config, indent=2, default=_json_default) + "\n")

    def read_summary(self) -> dict:
        """summary.json, {} before the run has written one."""
        return read_json(self.summary_path, "run summary", "a damaged run record (metrics.csv holds what it summarises)",
                         missing={})

    def lock(self, remove_if_unused: bool = False) -> RunLock:
        """The run's exclusive lock (a context manager), taken now; the folder is created if need be."""
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"{self.path} is a file, not a folder; a run directory is a folder (pick another --out)")
        self._mkdir(self.path)
        lock = RunLock(self.path, remove_if_unused=remove_if_unused)
        lock.acquire()
        return lock

    def _mkdir(self, folder: Path) -> None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise write_error(folder, exc) from None

    def _stopped(self, step: int | None = None) -> str:
        at = f" at step {step}" if step is not None else ""
        return f"the run stopped{at}; make room (or fix the folder) and continue it with geo-train --resume {self.path}"

    # -- metrics ----------------------------------------------------------------------------------
    def append_metrics(self, step: int, seeds: list[int], phase: str, values: dict[str, np.ndarray]) -> None:
        """Append whole rows or none: a failed write (disk full) is cut back to the rows before it."""
        text = _csv_text((step, seed, phase, name, repr(float(value))) for name, per_seed in values.items()
                         for seed, value in zip(seeds, np.asarray(per_seed, dtype=np.float64).reshape(-1)))
        try:
            with self.metrics_path.open("a", newline="") as f:
                size = f.tell()
                try:
                    f.write(text)
                    f.flush()
                except OSError:
                    with contextlib.suppress(OSError):
                        f.truncate(size)
                    raise
        except OSError as exc:
            raise write_error(self.metrics_path, exc, self._stopped(step)) from None

    def read_metrics(self) -> list[dict]:
        """metrics.csv's rows; a missing or foreign file is a UserError naming it."""
        try:
            with self.metrics_path.open(newline="") as f:
                reader = csv.DictReader(f)
                if tuple(reader.fieldnames or ()) != METRICS_HEADER:
                    raise UserError(f"{self.metrics_path}: not a metrics.csv (its header is not {','.join(METRICS_HEADER)})")
                rows = list(reader)
        except FileNotFoundError:
            raise UserError(f"{self.metrics_path} is missing: this run's metrics are gone") from None
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise UserError(f"{self.metrics_path}: unreadable ({exc})") from None
        if any(None in row or None in row.values() for row in rows):
            raise UserError(f"{self.metrics_path}: a row has more or fewer than {len(METRICS_HEADER)} fields")
        return rows

    def curve(self, metric: str, phase: str | None = "eval", seeds: list[int] | None = None) -> Curve | None:
        """One metric from metrics.csv, for `seeds` (default: those logged); None if never logged (or no metrics.csv)."""
        if not self.metrics_path.is_file():
            return None
        by_step: dict[int, dict[int, float]] = {}
        for row in self.read_metrics():
            if row["metric"] == metric and (phase is None or row["phase"] == phase):
                try:
                    step, seed, value = int(float(row["step"])), int(row["seed"]), float(row["value"])
                except (ValueError, OverflowError):  # OverflowError: an infinite step (1e400, inf)
                    raise UserError(f"{self.metrics_path}: a {metric} row is not numbers: {row}") from None
                at = by_step.setdefault(step, {})
                if seed in at:  # geo-train logs each once (a resume drops the rows past its checkpoint first)
                    raise UserError(f"{self.metrics_path}: {metric} of seed {seed} at step {step:,} is there twice "
                                    f"({at[seed]!r}, {value!r}): the record was edited or damaged (geo-train logs each once)")
                at[seed] = value
        if not by_step:
            return None
        seeds = seeds or sorted({s for values in by_step.values() for s in values})
        steps = np.array(sorted(by_step))
        return Curve(steps, np.array([[by_step[t].get(s, np.nan) for s in seeds] for t in steps], dtype=np.float64), seeds)

    def metric_names(self, phase: str) -> set[str]:
        """The metrics logged in `phase` (train | eval)."""
        return {row["metric"] for row in self.read_metrics() if row["phase"] == phase}

    def truncate_metrics(self, last_step: int) -> None:
        """Drop rows logged after the checkpoint a resume starts from (a hard kill can leave some). The file is
        rewritten only where that changes it (older versions ended rows in \\r\\n: those files get \\n throughout)."""
        try:
            rows = [tuple(r.values()) for r in self.read_metrics() if int(r["step"]) <= last_step]
        except ValueError:
            raise UserError(f"{self.metrics_path}: a step is not a whole number") from None
        text = _csv_text([METRICS_HEADER, *rows])
        if self.metrics_path.read_bytes() != text.encode():
            with atomic_path(self.metrics_path) as tmp:
                tmp.write_bytes(text.encode())

    # -- checkpoints ------------------------------------------------------------------------------
    def save_checkpoint(self, state: dict, step: int) -> Path:
        self._mkdir(self.checkpoints)
        target = self.checkpoints / f"step_{step}.pt"
        try:
            with atomic_path(target) as tmp:
                try:
                    import torch

                    torch.save({"format": CHECKPOINT_FORMAT, "step": step, **state}, tmp)
                except RuntimeError as exc:  # torch's writer reports a failed write (disk full) as a RuntimeError
                    if "writ" not in str(exc).lower():
                        raise
                    raise OSError(errno.EIO, (str(exc).strip().splitlines() or ["write failed"])[-1]) from None
            with atomic_path(self.checkpoints / "latest.pt") as tmp:
                shutil.copyfile(target, tmp)
        except UserError as exc:
            raise UserError(f"{exc}; {self._stopped(step)}") from None
        return target

    def step_checkpoints(self) -> list[Path]:
        """checkpoints/step_<N>.pt, newest (largest N) first."""
        found = [(int(m.group(1)), p) for p in self.checkpoints.glob("step_*.pt") if (m := re.fullmatch(r"step_(\d+)\.pt", p.name))]
        return [p for _, p in sorted(found, reverse=True)]

    def load_latest(self, map_location) -> tuple[Path, dict]:
        """(path, state) of checkpoints/latest.pt; if it is damaged or missing, of the newest intact step_<N>.pt (a
        warning on stderr). What loads it into an algorithm checks it first (trainer.trained.load_checked)."""
        latest = self.checkpoints / "latest.pt"
        steps = self.step_checkpoints()
        if not latest.is_file() and not steps:
            raise UserError(f"{self.path}: no checkpoints/latest.pt to resume or act from")
        problem = "is missing"
        for path in ([latest] if latest.is_file() else []) + steps:
            try:
                state = _load_checkpoint(path, map_location)
            except DamagedCheckpoint as exc:
                if path == latest:
                    problem = f"is damaged ({exc})"
                continue
            if state["format"] != CHECKPOINT_FORMAT:
                raise UserError(f"{path}: checkpoint format {state['format']!r} is not {CHECKPOINT_FORMAT}")
            if bad := non_finite(state["algo"]):  # geo-train never writes one: resumed, it would train on NaN; loaded, act NaN
                raise UserError(f"{self.checkpoints}: the step {state['step']} checkpoint holds non-finite values ({bad}); "
                                "this run has no usable state to resume or act from")
            if path != latest:
                print(f"warning: {latest} {problem}; resuming from (or acting with) {path} (step {state['step']}), "
                      "the newest intact checkpoint", file=sys.stderr)
            return path, state
        raise UserError(f"{latest} {problem}, and no checkpoints/step_<N>.pt is intact to resume or act from; "
                        "the run cannot be resumed nor its policy loaded: start a new one")

    def table_where(self, config: dict) -> str | None:
        """Where the run's penalty table is on this machine: config.json's table `path` (portable_path's form, or
        as recorded); None for a run without a table."""
        path = (config.get("table") or {}).get("path")
        return None if not path else resolved_path(str(path), self.path)

    def dataset_where(self, config: dict) -> str:
        """Where the run's dataset is on this machine: config.json's dataset `where` (portable_path's form, or an
        older run's absolute path, or a name)."""
        return resolved_path(str((config.get("dataset") or {}).get("where") or ""), self.path)

    # -- summary ----------------------------------------------------------------------------------
    def write_summary(self, base: dict, seeds: list[int], maximise: Iterable[str], reference: dict | None) -> dict:
        """Final-evaluation value and, for maximised metrics, the best over evaluations; per seed."""
        evals: dict[str, dict[int, dict[int, float]]] = {}
        for row in self.read_metrics():
            if row["phase"] == "eval":
                evals.setdefault(row["metric"], {}).setdefault(int(row["seed"]), {})[int(row["step"])] = float(row["value"])
        metrics = {}
        for name, by_seed in evals.items():
            if not all(s in by_seed for s in seeds):
                continue
            last = np.array([by_seed[s][max(by_seed[s])] for s in seeds])
            metrics[name] = _stats(last)
            if name in maximise:
                metrics[f"{name}_best"] = _stats(np.array([max(by_seed[s].values()) for s in seeds]))
        summary = {**base, "seeds": list(seeds), "metrics": metrics, "reference": reference or {}}
        try:
            write_text_atomic(self.summary_path, json.dumps(summary, indent=2, default=_json_default) + "\n")
        except UserError as exc:
            raise UserError(f"{exc}; {self._stopped(base.get('steps_done'))}") from None
        return summary


def _csv_text(rows: Iterable[Iterable]) -> str:
    """metrics.csv's lines, each ended by \\n (csv's default is \\r\\n): every writer of the file goes through here."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    return buffer.getvalue()


def _stats(values: np.ndarray) -> dict:
    return {
        "per_seed": [_finite(v) for v in values],
        "mean": _finite(float(np.mean(values))),
        "std": _finite(float(np.std(values, ddof=1))) if len(values) > 1 else None,  # what papers mean by ± over seeds
    }


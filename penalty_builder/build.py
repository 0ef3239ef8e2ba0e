"""Stage 1 end to end: Transitions → φ(s, a) → FAISS kNN → robust standardisation → penalty table.

    result = build_penalties(transitions, k=10, alpha=0.3)      # arrays + metadata, nothing written
    path = build_table("hopper-medium-replay-v2")               # artifacts/hopper-medium-replay-v2-k10-a0.3.parquet
                                                                # + the FAISS index beside it (.faiss)

Default λ_base = 0.1 assumes rewards of order 1 per step (D4RL MuJoCo: hopper ≈ 3, walker2d ≈ 3,
halfcheetah ≈ 5 per step). It follows from the distribution of U, which the robust standardisation
makes much the same across datasets (σ_MAD = median|Ũ − τ|): on the benchmark's manifold data and
on icu-sepsis-v2, U has median ≈ 0.7, 90th percentile ≈ 3 and 99th ≈ 6-8. With
P = λ_base(2 − 1.5ρ)U that puts the median penalty at ≈ 0.8 λ_base (0.08: a few percent of a
step's reward, a nudge inside the data), the 90th percentile at ≈ 5 λ_base (0.5) and the 99th at
≈ 10-15 λ_base (1-1.5: a whole step's reward, which the critic cannot ignore). For other reward
scales (sparse terminal rewards, e.g. sepsis) scale λ_base with them; P is linear in λ_base, so
a trainer may also rescale a built table without rebuilding it.

A dataset with a split (`extras["split"]`: 0 train, 1 validation, 2 test, by patient) has every
statistic fitted on its training rows alone, so no held-out patient shapes the penalty: φ's μ, σ,
the FAISS index (split-0 points only), τ and σ_MAD. A split-0 row's Ũ is its mean distance to its k
nearest other split-0 rows; any other row is scored against the same index, as a new point
(penalty_builder.scoring), with the k nearest split-0 rows. The table still has one row per
transition; `stats["fit_rows"]` and `stats["n_fit"]` record the fit.
"""
from __future__ import annotations

import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from geo_common.atomic import atomic_path, begins_with, check_writable, refuse_foreign
from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_common.fields import is_int, is_real
from geo_common.lock import output_lock
from geo_common.run_dirs import refuse_inside_run
from geo_common.versions import versions
from geo_data.registry import known, load_dataset
from geo_data.table import INDEX_MAGICS, index_path_for, is_table, read_meta, valid_lambda_base, write_table
from geo_data.transitions import STATE_STD_EPS, Transitions
from penalty_builder import knn
from penalty_builder import penalty as pm

DEFAULT_K = 10
DEFAULT_ALPHA = 0.3
DEFAULT_LAMBDA_BASE = 0.1  # for rewards of order 1 per step; see the module docstring
DEFAULT_EPSILON = pm.DEFAULT_EPSILON
# An approximate (IVF) search is checked on this many seeded rows against an exact one over the same points, and the
# result recorded (stats["index_check"]): ≈ 0.2 s at 400k rows.
INDEX_CHECK_ROWS = 2_000
ARTIFACTS = Path("artifacts")
PENALTY_QUANTILES = (0.5, 0.9, 0.99, 1.0)
METRIC = "euclidean"  # FAISS searches squared L2; Ũ takes the root


@dataclass
class BuildResult:
    columns: dict[str, np.ndarray]  # the table's float32 columns (transition_index is added on write)
    meta: dict[str, Any]  # dataset, dataset_fingerprint, params, stats, embedding, versions
    index: faiss.Index  # the fitted index over φ of every transition (with a split: of the split-0 rows)
    timings: dict[str, float]  # seconds per stage
    neighbours: knn.KnnResult = field(repr=False)  # the raw k+1 search of every row (squared distances, ids = rows)

    @property
    def stats(self) -> dict[str, Any]:
        return self.meta["stats"]


def validate_params(n: int | None, k: int, alpha: float, lambda_base: float, epsilon: float,
                    index: str, nlist: int | None, nprobe: int | None) -> None:
    """A clear UserError for each parameter outside its domain (n: the number of transitions; None: not known yet)."""
    for name, value, whole in (("k", k, True), ("alpha", alpha, False), ("lambda_base", lambda_base, False),
                               ("epsilon", epsilon, False), ("nlist", nlist, True), ("nprobe", nprobe, True)):
        if value is None and name in ("nlist", "nprobe"):
            continue
        if not (is_int(value) if whole else is_real(value)):
            # k=True would build with k = 1, nprobe=2.5 with 2, alpha="0.3" fail in a comparison that names nothing
            raise UserError(f"{name} must be {'a whole number' if whole else 'a number'}, got {value!r}")
    if index == "flat" and (nlist is not None or nprobe is not None):
        raise UserError("nlist and nprobe set an IVF index's cells; index flat searches exactly: drop them, or index ivf")
    if k < 1 or (n is not None and k >= n):
        raise UserError(f"k must satisfy 1 <= k < N (the number of transitions{f', {n}' if n is not None else ''}), got k = {k}")
    if not 0.0 < alpha < 1.0:
        raise UserError(f"alpha must lie strictly between 0 and 1, got {alpha}")
    if not valid_lambda_base(lambda_base):
        raise UserError(f"lambda_base must be a finite number >= 0, got {lambda_base}")
    if not epsilon >= 0.0 or not np.isfinite(epsilon):
        raise UserError(f"epsilon must be a finite number >= 0, got {epsilon}")
    if index not in knn.INDEX_KINDS:
        raise UserError(f"index must be one of {', '.join(knn.INDEX_KINDS)}, got {index!r}")
    if nlist is not None and (nlist < 1 or (n is not None and nlist > n)):
        raise UserError(f"nlist must satisfy 1 <= nlist <= N{f' = {n}' if n is not None else ''}, got {nlist}")
    if nprobe is not None and nprobe < 1:
        raise UserError(f"nprobe must be >= 1, got {nprobe}")


def _quantiles(x: np.ndarray) -> dict[str, float]:
    return {f"{q:g}": float(v) for q, v in zip(PENALTY_QUANTILES, np.quantile(x, PENALTY_QUANTILES))}


def build_penalties(
    transitions: Transitions,
    k: int = DEFAULT_K,
    alpha: float = DEFAULT_ALPHA,
    lambda_base: float = DEFAULT_LAMBDA_BASE,
    epsilon: float = DEFAULT_EPSILON,
    index: str = "auto",
    nlist: int | None = None,
    nprobe: int | None = None,
    progress: bool = True,
) -> BuildResult:
    """Every column of the penalty table for `transitions`, in its row order (paper, section 4).

    A DegenerateSpreadWarning (penalty.robust_standardise) is issued when the kNN distances have
    ~no spread; `stats["standardisation"]` records which rule was used.

    With a split (`extras["split"]`) every statistic is fitted on the split-0 rows (module docstring);
    the summaries in `stats` (fraction penalised, quantiles, mean) are then over those rows too.
    """
    n = len(transitions)
    transitions.refuse_penalised_copy("a penalty table of it")
    validate_params(n, k, alpha, lambda_base, epsilon, index, nlist, nprobe)
    k, alpha, lambda_base, epsilon = int(k), float(alpha), float(lambda_base) + 0.0, float(epsilon)  # numpy's: JSON's; −0 → 0
    fit = transitions.training_rows()  # None: every row
    n_fit = n if fit is None else len(fit)
    if fit is not None and k >= n_fit:
        raise UserError(f"k must be below the number of split-0 (training) transitions the index holds, {n_fit}, got k = {k}")
    if fit is not None and nlist is not None and nlist > n_fit:
        raise UserError(f"nlist must not exceed the number of split-0 (training) transitions the index holds, {n_fit}, got {nlist}")
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    mean, std = pm.state_stats(transitions.observations if fit is None else transitions.observations[fit])
    z = pm.embed(transitions.observations, transitions.action_features(), mean, std)  # eq. 1
    timings["embed"] = time.perf_counter() - t0

    spec = knn.choose_index(n_fit, index, nlist, nprobe)
    if spec.kind == "flat" and (nlist is not None or nprobe is not None):
        warnings.warn(f"index auto chose flat (exact) for {n_fit:,} points (IVF from {knn.AUTO_IVF_MIN_N:,}): nlist and "
                      "nprobe are unused; index ivf to use them", stacklevel=2)
    found = knn.self_search(z, k, spec, progress=progress, fit_rows=fit)
    timings.update(found.timings)
    if (found.ids < 0).any():
        short = int((found.ids < 0).any(axis=1).sum())
        raise UserError(f"the IVF search found fewer than k+1 = {k + 1} neighbours for {short} points "
                        f"(nlist {spec.nlist}, nprobe {spec.nprobe}); raise --nprobe or use --index flat")

    t0 = time.perf_counter()
    if fit is None:
        u_tilde = pm.mean_knn_distance(found.sq_distances, found.ids)  # eq. 2
        standard = pm.robust_standardise(u_tilde, alpha, epsilon)  # eqs. 3-4
        u = standard.uncertainty
    else:
        u_tilde = pm.mean_knn_distance(found.sq_distances, found.ids, knn.query_ids(n, fit))  # eq. 2
        standard = pm.robust_standardise(u_tilde[fit], alpha, epsilon)  # eqs. 3-4, on split 0 alone
        u = (u_tilde - standard.tau) / standard.sigma_mad  # held-out rows: as ManifoldScorer scores new points
        u[fit] = standard.uncertainty  # the same numbers, but also the "constant" rule's zeros
    rho = pm.density(u)  # eq. 5
    lam = pm.lambda_adapt(rho, lambda_base)  # eq. 6
    p = pm.penalty(u, lam)  # eq. 8
    if p.max() > 0 and not p.astype(np.float32).max() > 0:  # the table's float32 column would hold no penalty at all
        raise UserError(f"lambda_base {lambda_base:g} is too small for float32: every penalty rounds to 0 "
                        f"(the largest is {p.max():.3g}); give a larger one")
    with np.errstate(over="ignore"):
        overflows = not np.isfinite(p.astype(np.float32)).all()
    if overflows:  # a table every reader refuses ("infinite penalties"): said before it is written
        raise UserError(f"lambda_base {lambda_base:g} is too large for float32: penalties overflow (the largest is "
                        f"{p.max():.3g}); give a smaller one")
    timings["penalty"] = time.perf_counter() - t0
    p_fit, u_fit = (p, u) if fit is None else (p[fit], u[fit])
    check = ({} if spec.kind == "flat" else
             {"index_check": index_check(z, fit, u_tilde, p, k, standard, lambda_base, rows=min(INDEX_CHECK_ROWS, n))})

    columns = {
        "knn_distance": u_tilde.astype(np.float32),
        "uncertainty": u.astype(np.float32),
        "density": rho.astype(np.float32),
        "lambda_adapt": lam.astype(np.float32),
        "penalty": p.astype(np.float32),
    }
    meta = {
        "dataset": transitions.name,
        "dataset_fingerprint": transitions.fingerprint,
        "params": {"k": k, "alpha": alpha, "lambda_base": lambda_base, "epsilon": epsilon, "metric": METRIC,
                   "index_requested": index, **spec.as_dict()},
        "stats": {
            "n": n,
            "tau": standard.tau,
            "sigma_mad": standard.sigma_mad,
            "standardisation": standard.rule,
            "fraction_penalised": float(np.mean(p_fit > 0)),
            "penalty_quantiles": _quantiles(p_fit),
            "uncertainty_quantiles": _quantiles(u_fit),
            "penalty_mean": float(p_fit.mean()),
            "timings_s": {key: round(v, 4) for key, v in timings.items()},
            **check,
            # With a split: the rows every statistic (μ, σ, index, τ, σ_MAD, the summaries) was fitted on.
            **({} if fit is None else {"fit_rows": "split == 0", "n_fit": n_fit}),
        },
        "embedding": {
            "state_mean": mean.tolist(),
            "state_std": std.tolist(),
            "state_std_eps": STATE_STD_EPS,
            "obs_dim": transitions.obs_dim,
            "action_kind": transitions.action_kind,
            "n_actions": transitions.n_actions,
            "action_encoding": transitions.action_encoding,
            "action_features": z.shape[1] - transitions.obs_dim,
            "dim": z.shape[1],
        },
        "versions": versions({"numpy": "numpy", "faiss": "faiss-cpu", "pyarrow": "pyarrow", "geo-pessimism": "geo-pessimism"}),
    }
    return BuildResult(columns, meta, found.index, timings, found)


def index_check(z: np.ndarray, fit: np.ndarray | None, u_tilde: np.ndarray, p: np.ndarray, k: int,
                standard: pm.Standardised, lambda_base: float, rows: int, seed: int = 0) -> dict[str, float]:
    """How far an approximate search's Ũ and P are from the exact ones, on `rows` seeded rows: each searched again
    against an exact index over the same points, scored with the same τ and σ_MAD. A missed neighbour is replaced by a
    farther one, so the error is one-sided: Ũ and P can only come out higher than exact (the paper's kNN is exact)."""
    fitted = z if fit is None else z[fit]
    sample = np.sort(np.random.default_rng(seed).choice(len(z), size=rows, replace=False))
    sq, ids = knn.search(knn.build_index(fitted, knn.IndexSpec("flat")), z[sample], k + 1, progress=False)
    if fit is not None:
        ids = fit[ids]  # index positions → rows of z, as self_search gives them
    exact = pm.mean_knn_distance(sq, ids, knn.query_ids(len(z), fit)[sample])
    p_exact = pm.penalty(u := (exact - standard.tau) / standard.sigma_mad, pm.lambda_adapt(pm.density(u), lambda_base))
    if standard.rule == "constant":  # every Ũ equal: nothing penalised, whatever the search found
        p_exact = np.zeros_like(p_exact)
    excess = u_tilde[sample] - exact  # in Ũ's units: duplicated points have an exact Ũ of 0, so no ratio
    return {"rows": rows, "rows_exact": float(np.mean(excess <= 1e-6 + 1e-5 * exact)),
            "knn_distance_excess_max": float(excess.max()),
            "penalty_error_max": float(np.abs(p[sample] - p_exact).max()),
            "penalty_error_mean": float(np.abs(p[sample] - p_exact).mean())}


def default_table_path(dataset_name: str, k: int, alpha: float) -> Path:
    """artifacts/<dataset>-k<k>-a<alpha>.parquet, e.g. artifacts/icu-sepsis-v2-k10-a0.3.parquet."""
    return ARTIFACTS / f"{dataset_name}-k{k}-a{alpha:g}.parquet"


def refuse_other_data_at_default(table_path: Path, transitions: Transitions) -> None:
    """The default path is named by the dataset's name alone: a sample of icu-sepsis-v2 (sample_icu_sepsis(50)), or a
    dataset edited under its name, would replace the table of the data itself there, unasked. Refused: say --out."""
    if is_table(table_path) and (there := read_meta(table_path).get("dataset_fingerprint")) != transitions.fingerprint:
        raise UserError(f"{table_path} holds the table of other data named {transitions.name} (fingerprint {str(there)[:12]}…, "
                        f"this one's {transitions.fingerprint[:12]}…); nothing was written: give --out (out=) for this "
                        "one, or remove that table")


def _load(dataset: str | Path | Transitions) -> tuple[Transitions, str]:
    """The transitions and how the table names them: a registry name, or a file's absolute path."""
    if isinstance(dataset, Transitions):
        return dataset, dataset.name
    path = Path(dataset).expanduser()
    label = str(path.resolve()) if path.is_file() else str(dataset)
    return load_dataset(dataset), label


def _input_files(dataset: str | Path | Transitions) -> set[Path]:
    """The resolved files a dataset is read from, as far as known without loading it (as load_dataset finds them)."""
    if isinstance(dataset, Transitions):
        candidates = [dataset.source]
    else:
        info = None if Path(dataset).expanduser().is_file() else known().get(str(dataset))
        candidates = [dataset, info.locate() if info else None]
    return {Path(c).expanduser().resolve() for c in candidates if c and Path(c).expanduser().is_file()}


def check_outputs(table_path: Path, inputs: set[Path]) -> None:
    """Refuse outputs that would destroy data: the table or its index replacing an input, or the index the table."""
    table, index = table_path.resolve(), index_path_for(table_path).resolve()
    if table.suffix == ".faiss":  # it would pass for (and be replaced as) another table's index
        raise UserError(f"{table_path}: the table would be its own FAISS index or another table's; "
                        "give it another suffix, e.g. .parquet")
    for what, path in (("table", table), ("FAISS index", index)):
        if path in inputs:
            raise UserError(f"{table_path}: the {what} would overwrite the input dataset {path}; choose another --out")
    refuse_foreign(table_path, is_table, "a penalty table geo-build wrote", "--out")  # geo-build replaces only its own files
    refuse_foreign(index_path_for(table_path), lambda p: begins_with(p, *INDEX_MAGICS), "a FAISS index geo-build wrote", "--out")
    if index.exists() and (owner := _index_owner(index, table)) is not None:
        raise UserError(f"{table_path}: its FAISS index {index_path_for(table_path)} is the index of another table, "
                        f"{owner}; choose another --out")


def _index_owner(index: Path, table: Path) -> Path | None:
    """Another existing table whose index is `index` (the names index_path_for maps to it), or None."""
    stem = index.with_suffix("")
    candidates = (stem.with_name(stem.name + ".parquet"), stem)
    return next((c for c in candidates if c.resolve() != table and c.is_file() and index_path_for(c).resolve() == index), None)


def write_result(result: BuildResult, table_path: str | Path) -> Path:
    """Write the table and, beside it, the FAISS index; each atomically (temp file + rename)."""
    table_path = Path(table_path)
    index_path = index_path_for(table_path)
    result.meta["params"]["index_file"] = index_path.name
    with atomic_path(index_path) as tmp:  # renamed only once the table itself is in place
        try:
            faiss.write_index(result.index, str(tmp))
        except RuntimeError as exc:  # faiss reports a failed fwrite (disk full, ...) as a RuntimeError
            raise UserError(f"cannot write {index_path} ({_faiss_reason(exc)})") from None
        result.meta["params"]["index_sha256"] = file_sha256(tmp)  # ManifoldScorer.from_table takes no other index
        write_table(table_path, result.columns, result.meta)
    return table_path


def _faiss_reason(exc: BaseException) -> str:
    """faiss's message ends with the C library's reason, e.g. "... write error in f: 0 != 1 (No space left on device)"."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return f"the FAISS index write failed: {lines[-1]}" if lines else "the FAISS index write failed"


def check_writable_outputs(table_path: Path) -> None:
    """Before any work: the table and its index can be created in their folder (module atomic's probe)."""
    what = "nothing was built"
    check_writable(table_path, what)
    check_writable(index_path_for(table_path), what)


def estimated_bytes(transitions: Transitions) -> int:
    """A generous estimate of table + index size: 28 bytes a row, 4 a float of φ, 1 MiB of headroom."""
    dim = transitions.obs_dim + max(transitions.action_dim or 0, transitions.n_actions or 0)
    return len(transitions) * (28 + 4 * dim) + (1 << 20)


def check_free_space(table_path: Path, transitions: Transitions) -> None:
    folder = table_path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # unknown: the write itself will say
    need = estimated_bytes(transitions)
    if free < need:
        raise UserError(f"cannot write {table_path} (no space left on the device: about {need / 2**20:.1f} MiB needed "
                        f"for the table and its index, {free / 2**20:.1f} MiB free in {folder}); nothing was built")


def build_and_write(dataset: str | Path | Transitions, out: str | Path | None = None,
                    **params) -> tuple[Path, BuildResult]:
    """build_table, also returning the BuildResult (timings include "load" and "write")."""
    checked = {"k": DEFAULT_K, "alpha": DEFAULT_ALPHA, "lambda_base": DEFAULT_LAMBDA_BASE, "epsilon": DEFAULT_EPSILON,
               "index": "auto", "nlist": None, "nprobe": None}
    checked.update({key: v for key, v in params.items() if key in checked})
    validate_params(None, **checked)  # before a possibly slow load; N-dependent checks follow in the build
    out_path = None if out is None else Path(out).expanduser()
    folder = out_path is not None and (out_path.is_dir() or str(out).endswith(("/", os.sep)))
    inputs = _input_files(dataset)
    if out_path is not None and not folder:
        check_outputs(out_path, inputs)  # before any work; a folder's or the default's file name needs the dataset's name
        check_writable_outputs(out_path)
    elif out_path is not None:
        check_writable(out_path, "nothing was built", folder=True)
    t0 = time.perf_counter()
    transitions, label = _load(dataset)
    load_s = time.perf_counter() - t0
    default = default_table_path(transitions.name, checked["k"], checked["alpha"])
    table_path = default if out_path is None else out_path / default.name if folder else out_path
    refuse_inside_run(table_path, "--out")
    check_outputs(table_path, inputs | _input_files(transitions))  # before the build (and the lock's folder)
    if out_path is None:
        refuse_other_data_at_default(table_path, transitions)
    check_writable_outputs(table_path)
    busy = "wait for that build to end (or stop it): a table and its index are written by one process at a time"
    with output_lock(table_path, busy), output_lock(index_path_for(table_path), busy):  # `a` and `a.parquet` share a.faiss
        check_free_space(table_path, transitions)
        result = build_penalties(transitions, **params)
        result.timings = {"load": load_s, **result.timings}
        result.meta["dataset"] = label
        result.meta["stats"]["timings_s"] = {key: round(v, 4) for key, v in result.timings.items()}

        t0 = time.perf_counter()
        write_result(result, table_path)
        result.timings["write"] = time.perf_counter() - t0
    return table_path, result


def build_table(dataset: str | Path | Transitions, out: str | Path | None = None, **params) -> Path:
    """Load a dataset (name, path or Transitions), build its penalties, write table + index; the table's path.

    `params` are build_penalties' keyword arguments. `out` is a file path, or a folder (existing, or ending in /);
    by default artifacts/<dataset>-k<k>-a<alpha>.parquet.
    """
    return build_and_write(dataset, out, **params)[0]

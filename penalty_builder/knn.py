"""FAISS k-nearest-neighbour search of the embedded dataset against itself.

`flat` is exact (IndexFlatL2). `ivf` (IndexIVFFlat) partitions the points into `nlist` k-means
cells and scans the `nprobe` cells nearest to each query: approximate, but on the locally
low-dimensional manifolds of RL datasets it finds >99.5% of the exact neighbours at a small
fraction of the cost (bench/bench_build.py measures both). `auto` picks flat up to
AUTO_IVF_MIN_N points (exact and still only seconds) and IVF above it. A row whose neighbours are not all found gets
a larger Ũ, never a smaller one: on the D4RL-sized buffers 2–15% of rows (docs/penalties.md), which every IVF table
records (penalty_builder.build.index_check).

FAISS returns *squared* L2 distances; `penalty.mean_knn_distance` takes the root and drops self.
With a training split only its rows are indexed (`fit_rows`) and every row is searched against them.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import faiss
import numpy as np
from tqdm.auto import tqdm

from geo_common.threads import usable_cores

INDEX_KINDS = ("auto", "flat", "ivf")
# Below this many points `auto` uses the exact flat index: a flat self-search of 100k points
# takes a few seconds on 2 cores, and exactness is worth that.
AUTO_IVF_MIN_N = 100_000
# A query costs ≈ nlist (coarse search) + nprobe·N/nlist (cell scans) distances, least at
# nlist ≈ sqrt(nprobe·N); recall depends on the data's local geometry, not on N, so nprobe is
# a constant. 16 probes of 4·sqrt(N) cells (≈ 2500 cells of 160 points at 400k, ≈ 5700 of 350
# at 2M) reached recall@10 ≥ 0.997 on the benchmark's manifold data (bench/bench_build.py).
IVF_CELLS_PER_SQRT_N = 4.0
IVF_NPROBE = 16
# k-means is trained on a random sample of this many points per cell: FAISS warns below 39, and
# IVF only needs a reasonable partition, so more points (training time) buys little recall.
IVF_TRAIN_POINTS_PER_CELL = 40
IVF_TRAIN_ITERATIONS = 10
QUERY_BATCH = 16_384  # queries per FAISS call: big enough for BLAS, small enough for a smooth progress bar


@dataclass(frozen=True)
class IndexSpec:
    kind: str  # "flat" | "ivf" (auto already resolved)
    nlist: int | None = None
    nprobe: int | None = None

    def as_dict(self) -> dict:
        settings = {"index": self.kind}
        if self.kind == "ivf":
            settings.update(nlist=self.nlist, nprobe=self.nprobe, train_points_per_cell=IVF_TRAIN_POINTS_PER_CELL,
                            train_iterations=IVF_TRAIN_ITERATIONS)
        return settings


@dataclass
class KnnResult:
    sq_distances: np.ndarray  # float32 [N, k+1], ascending
    ids: np.ndarray  # int64 [N, k+1]
    index: faiss.Index
    spec: IndexSpec
    timings: dict[str, float] = field(default_factory=dict)  # seconds: "index" (train + add), "search"
    fit_rows: np.ndarray | None = None  # the rows in the index (None: every row)


def set_threads() -> int:
    """Use every core this process may run on."""
    n = usable_cores()
    faiss.omp_set_num_threads(n)
    return n


def choose_index(n: int, index: str = "auto", nlist: int | None = None, nprobe: int | None = None) -> IndexSpec:
    """Resolve `auto` and fill IVF's nlist / nprobe from N unless given (an explicit value always wins)."""
    if index not in INDEX_KINDS:
        raise ValueError(f"index must be one of {INDEX_KINDS}, got {index!r}")
    kind = ("ivf" if n >= AUTO_IVF_MIN_N else "flat") if index == "auto" else index
    if kind == "flat":
        return IndexSpec("flat")
    nlist = nlist or max(1, min(round(IVF_CELLS_PER_SQRT_N * math.sqrt(n)), n // 39))  # ≥ 39 points a cell (FAISS)
    nprobe = nprobe or IVF_NPROBE
    return IndexSpec("ivf", nlist=int(nlist), nprobe=int(min(nprobe, nlist)))


def build_index(z: np.ndarray, spec: IndexSpec, seed: int = 0) -> faiss.Index:
    """A FAISS index over the rows of z (float32 [N, d]), trained (IVF) and filled."""
    z = np.ascontiguousarray(z, dtype=np.float32)
    d = z.shape[1]
    if spec.kind == "flat":
        index = faiss.IndexFlatL2(d)
    else:
        index = faiss.IndexIVFFlat(faiss.IndexFlatL2(d), d, spec.nlist, faiss.METRIC_L2)
        index.cp.niter = IVF_TRAIN_ITERATIONS
        index.cp.seed = seed
        index.cp.max_points_per_centroid = IVF_TRAIN_POINTS_PER_CELL  # FAISS trains on a seeded sample of this size
        index.train(z)
        index.nprobe = spec.nprobe
    index.add(z)
    return index


def search(index: faiss.Index, queries: np.ndarray, k: int, progress: bool = True, desc: str = "kNN search") -> tuple[np.ndarray, np.ndarray]:
    """k nearest indexed points of each query row, in batches: (squared L2 float32 [M, k], ids int64 [M, k])."""
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    m = len(queries)
    sq = np.empty((m, k), dtype=np.float32)
    ids = np.empty((m, k), dtype=np.int64)
    with tqdm(total=m, desc=desc, unit="pt", unit_scale=True, disable=not progress, leave=False) as bar:
        for start in range(0, m, QUERY_BATCH):
            stop = min(start + QUERY_BATCH, m)
            sq[start:stop], ids[start:stop] = index.search(queries[start:stop], k)
            bar.update(stop - start)
    return sq, ids


def cell_order(index: faiss.Index, z: np.ndarray) -> np.ndarray:
    """Row order that groups points by IVF cell: consecutive queries then probe the same cells,
    which stay in cache (≈ 30 % less search time than the data's own order)."""
    if not isinstance(index, faiss.IndexIVF):
        return np.arange(len(z))
    lists = index.invlists  # the ids of each cell, as `add` assigned them: no second coarse search
    return np.concatenate([faiss.rev_swig_ptr(lists.get_ids(c), lists.list_size(c)) for c in range(index.nlist)])


def self_search(z: np.ndarray, k: int, spec: IndexSpec, progress: bool = True,
                fit_rows: np.ndarray | None = None) -> KnnResult:
    """Search every point of z against z itself for k+1 neighbours (self included, dropped later).

    `fit_rows` (sorted row numbers, e.g. a dataset's training split): only those rows are indexed
    (and train IVF's k-means); every row of z is still searched, for k+1 neighbours among them.
    `ids` are then rows of z (so an indexed row still finds itself and a held-out row never does);
    `penalty.mean_knn_distance` with query_ids = `query_ids(len(z), fit_rows)` drops self where
    there is one and keeps the k nearest otherwise.
    """
    set_threads()
    z = np.ascontiguousarray(z, dtype=np.float32)
    t0 = time.perf_counter()
    if fit_rows is None:
        index = build_index(z, spec)
        t1 = time.perf_counter()
        order = cell_order(index, z)
    else:
        fit_rows = np.asarray(fit_rows, dtype=np.int64)
        index = build_index(z[fit_rows], spec)
        t1 = time.perf_counter()
        held_out = np.setdiff1d(np.arange(len(z)), fit_rows, assume_unique=True)
        order = np.concatenate([fit_rows[cell_order(index, z[fit_rows])], held_out])
    sq, ids = np.empty((len(z), k + 1), np.float32), np.empty((len(z), k + 1), np.int64)
    sq[order], ids[order] = search(index, z[order], k + 1, progress=progress)
    if fit_rows is not None:
        ids = np.where(ids >= 0, fit_rows[np.maximum(ids, 0)], ids)  # index positions → rows of z (−1: none found)
    t2 = time.perf_counter()
    return KnnResult(sq, ids, index, spec, {"index": t1 - t0, "search": t2 - t1}, fit_rows)


def query_ids(n: int, fit_rows: np.ndarray | None) -> np.ndarray:
    """Each row's own id in a `self_search` result: the row itself if it is indexed, else −1."""
    if fit_rows is None:
        return np.arange(n, dtype=np.int64)
    own = np.full(n, -1, dtype=np.int64)
    own[fit_rows] = fit_rows
    return own


def recall_at_k(ids_approx: np.ndarray, ids_exact: np.ndarray, query_ids: np.ndarray | None = None) -> float:
    """Share of each query's exact neighbours (self excluded) that the approximate search also found."""
    n = len(ids_exact)
    own = (np.arange(n) if query_ids is None else np.asarray(query_ids))[:, None]
    exact = np.where(ids_exact == own, -2, ids_exact)  # self never counts as a found neighbour
    hits = (exact[:, :, None] == ids_approx[:, None, :]).any(axis=2)
    return float(hits.sum() / (exact != -2).sum())

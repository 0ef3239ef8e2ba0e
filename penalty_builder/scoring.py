"""U of new (s, a) pairs against the manifold of a built table (its saved FAISS index).

The trainer scores a policy's own actions at evaluation with it:

    scorer = ManifoldScorer.from_table("artifacts/hopper-medium-replay-v2-k10-a0.3.parquet")
    u = scorer.uncertainty(observations, actions)     # raw observations, raw action features

A new point is not in the index, so nothing is dropped: Ũ is the mean distance to its k nearest
data points, and U = (Ũ − τ)/σ_MAD with the table's own τ and σ_MAD, so U = 0 means "as familiar
as the α-quantile of the data" on the same scale as the table's `uncertainty` column. (A table
whose standardisation rule is "constant", all Ũ equal, has σ_MAD = ε: any new point off the data
then scores a huge U, which is what it is relative to data with no spread at all.)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from geo_common.digest import file_sha256
from geo_common.errors import UserError
from geo_data.table import index_path_for, read_meta
from geo_data.transitions import Transitions, encode_actions
from penalty_builder import knn
from penalty_builder import penalty as pm


class MissingIndex(UserError):
    """No FAISS index file where a table names one (a copied or committed table travels without its index)."""


def find_index(table_path: Path, params: dict) -> Path:
    """The table's FAISS index: beside it (geo_data.table.index_path_for) first, then the file it records (geo.params.index_file,
    a name beside the table it was built as: what a renamed or copied table still points at).

    geo-build records the index's sha256 (geo.params.index_sha256): only a file with that checksum is taken, so
    another build's index of the same N and dimension is refused, not used silently. A table built before the
    checksum was recorded is not checked: the first file found is used as it is.
    """
    beside = index_path_for(table_path)
    candidates = [beside]
    if isinstance(params.get("index_file"), str) and params["index_file"]:
        candidates.append(table_path.parent / params["index_file"])
    found = list(dict.fromkeys(p for p in candidates if p.is_file()))
    if not found:
        named = " or ".join(dict.fromkeys(str(p) for p in candidates))
        raise MissingIndex(f"{named}: the FAISS index of {table_path} is missing; rebuild the table with geo-build")
    expected = params.get("index_sha256")
    if not expected:
        return found[0]
    sums = {path: file_sha256(path) for path in found}
    for path, digest in sums.items():
        if digest == expected:
            return path
    got = "; ".join(f"{path} has sha256 {digest[:16]}…" for path, digest in sums.items())
    raise UserError(f"{table_path}: no FAISS index with the sha256 {expected[:16]}… it records ({got}): "
                    "an index of another build; rebuild the table with geo-build")


def embedding_stats(embedding: dict) -> tuple[np.ndarray, np.ndarray]:
    """The μ and σ a table's φ was built with (its footer's embedding section)."""
    mean, std = (np.asarray(embedding[key], dtype=np.float64) for key in ("state_mean", "state_std"))
    return mean, std


def embed_dataset(dataset: Transitions, embedding: dict) -> np.ndarray:
    """φ of every row of the table's own dataset, as geo-build embedded it."""
    return pm.embed(dataset.observations, dataset.action_features(), *embedding_stats(embedding))


def flat_index(dataset: Transitions, embedding: dict) -> faiss.Index:
    """The exact index geo-build fitted, from the data and the table's embedding (μ, σ): φ of the fitted rows."""
    z = embed_dataset(dataset, embedding)
    fit = dataset.training_rows()
    return knn.build_index(z if fit is None else z[fit], knn.IndexSpec("flat"))


@dataclass
class ManifoldScorer:
    index: faiss.Index
    state_mean: np.ndarray
    state_std: np.ndarray
    k: int
    tau: float
    sigma_mad: float
    action_kind: str = "continuous"
    action_encoding: str = "raw"

    @classmethod
    def from_table(cls, table_path: str | Path, meta: dict | None = None, dataset: Transitions | None = None) -> "ManifoldScorer":
        """Load the table's FAISS index (find_index: checked against its recorded sha256) and its statistics.
        meta: the table's footer (read_meta), where the caller has read it already. dataset: the table's own data
        (its fingerprint), from which an exact (flat) table's missing index is rebuilt: a flat index is the embedded
        points themselves, so the rebuild is the same index (an IVF one is not rebuilt: its cells are a k-means')."""
        table_path = Path(table_path)
        meta = read_meta(table_path) if meta is None else meta
        params, stats, emb = meta["params"], meta["stats"], meta["embedding"]
        fitted = stats.get("n_fit", stats["n"])  # a split table's index holds its training rows only
        try:
            index_path = find_index(table_path, params)
        except MissingIndex:
            if dataset is None or params.get("index") != "flat" or dataset.fingerprint != meta.get("dataset_fingerprint"):
                raise
            index_path, index = table_path, flat_index(dataset, emb)
        else:
            try:
                index = faiss.read_index(str(index_path))
            except RuntimeError as exc:
                raise UserError(f"{index_path}: not a readable FAISS index ({str(exc).splitlines()[0]})") from None
        if index.ntotal != fitted or index.d != emb["dim"]:
            raise UserError(f"{index_path}: index holds {index.ntotal} points of dimension {index.d}, "
                            f"but {table_path} was fitted on {fitted} points of dimension {emb['dim']}; rebuild it")
        if params.get("nprobe"):
            index.nprobe = int(params["nprobe"])
        knn.set_threads()
        return cls(index, np.asarray(emb["state_mean"]), np.asarray(emb["state_std"]), int(params["k"]),
                   float(stats["tau"]), float(stats["sigma_mad"]), emb["action_kind"], emb["action_encoding"])

    def action_features(self, actions: np.ndarray) -> np.ndarray:
        """Actions (continuous vectors, or discrete indices) as the embedding's numbers."""
        return encode_actions(np.asarray(actions), self.action_kind, self.action_encoding)

    def knn_distance(self, observations: np.ndarray, action_features: np.ndarray) -> np.ndarray:
        """Ũ of new points: mean Euclidean distance to the k nearest data points (float64 [M])."""
        obs, acts = self._pairs(observations, action_features)
        z = pm.embed(obs, acts, self.state_mean, self.state_std)
        sq, ids = knn.search(self.index, z, self.k, progress=False)
        distance = np.sqrt(np.maximum(sq.astype(np.float64), 0.0)).mean(axis=1)
        return np.where((ids < 0).any(axis=1), np.inf, distance)  # fewer than k found in the probed cells: far

    def _pairs(self, observations: np.ndarray, action_features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[M, ds] and [M, da] float64 of one pair ([ds], [da]) or M; a shape the index was not built for (another
        dataset's pairs, transposed observations) or a non-finite value is a UserError, never a score."""
        ds, da = len(self.state_mean), self.index.d - len(self.state_mean)
        obs, acts = np.asarray(observations, dtype=np.float64), np.asarray(action_features, dtype=np.float64)
        if obs.ndim == 1 and obs.shape == (ds,):
            obs = obs[None]
        if acts.ndim == 1 and ((len(obs) == 1 and acts.size == da) or (da == 1 and acts.size == len(obs))):
            acts = acts.reshape(len(obs), da)  # one pair's action, or M one-wide ones
        if obs.ndim != 2 or obs.shape[1] != ds or acts.shape != (len(obs), da):
            raise UserError(f"the scorer's pairs are observations [M, {ds}] and action features [M, {da}] (its table's "
                            f"dataset), got {obs.shape} and {acts.shape}")
        if not (np.isfinite(obs).all() and np.isfinite(acts).all()):
            raise UserError("observations or action features hold NaN or inf: no distance to score")
        return obs, acts

    def uncertainty(self, observations: np.ndarray, action_features: np.ndarray) -> np.ndarray:
        """U = (Ũ − τ)/σ_MAD of new (s, a) pairs, with the table's τ and σ_MAD (float64 [M])."""
        return (self.knn_distance(observations, action_features) - self.tau) / self.sigma_mad

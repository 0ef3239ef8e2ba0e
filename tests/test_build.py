"""build_penalties / build_table end to end against an independent numpy computation; the table
contract; atomic writes; ManifoldScorer on new points."""
import json
import warnings

import faiss
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from geo_data import Transitions, UserError
from geo_data import table as table_mod
from geo_data.table import COLUMNS, META_KEYS, read_table
from penalty_builder import build as B
from penalty_builder.penalty import DegenerateSpreadWarning
from penalty_builder.scoring import ManifoldScorer


def toy(n=600, ds=4, da=2, seed=0, name="toy") -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, ds)) * [1.0, 10.0, 0.1, 3.0][:ds] + 5.0
    return Transitions(observations=obs, actions=rng.uniform(-1, 1, (n, da)), rewards=rng.normal(size=n),
                       next_observations=obs + 0.01, terminals=np.zeros(n, bool), episode_ends=np.arange(n) % 50 == 49,
                       name=name)


def reference_columns(t: Transitions, k: int, alpha: float, lam: float, eps: float) -> dict[str, np.ndarray]:
    """Section 4 by hand, from a full distance matrix (float64 throughout)."""
    s = t.observations.astype(np.float64)
    phi = np.hstack([(s - s.mean(0)) / (s.std(0) + 1e-3), t.actions.astype(np.float64)])
    d = np.sqrt(((phi[:, None, :] - phi[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    u_tilde = np.sort(d, axis=1)[:, :k].mean(axis=1)
    tau = np.quantile(u_tilde, alpha)
    sigma = np.median(np.abs(u_tilde - tau)) + eps
    u = (u_tilde - tau) / sigma
    rho = 1 / (1 + np.clip(u, 0, None))
    lam_adapt = lam * (2 - 1.5 * rho)
    return {"knn_distance": u_tilde, "uncertainty": u, "density": rho, "lambda_adapt": lam_adapt,
            "penalty": lam_adapt * np.clip(u, 0, None), "tau": tau, "sigma": sigma}


@pytest.mark.parametrize("index, nlist, nprobe", [("flat", None, None), ("ivf", 8, 8)])
def test_every_column_matches_an_independent_computation(index, nlist, nprobe):
    t = toy()
    k, alpha, lam, eps = 7, 0.3, 0.25, 1e-6
    result = B.build_penalties(t, k=k, alpha=alpha, lambda_base=lam, epsilon=eps, index=index, nlist=nlist,
                               nprobe=nprobe, progress=False)
    ref = reference_columns(t, k, alpha, lam, eps)
    assert result.stats["tau"] == pytest.approx(ref["tau"], rel=1e-5)
    assert result.stats["sigma_mad"] == pytest.approx(ref["sigma"], rel=1e-4)
    for name in ("knn_distance", "uncertainty", "density", "lambda_adapt", "penalty"):
        assert result.columns[name].dtype == np.float32
        np.testing.assert_allclose(result.columns[name], ref[name], rtol=1e-4, atol=1e-4, err_msg=name)
    assert result.stats["fraction_penalised"] == pytest.approx(np.mean(ref["penalty"] > 0))
    assert result.stats["penalty_quantiles"]["0.99"] == pytest.approx(np.quantile(ref["penalty"], 0.99), rel=1e-4)
    assert result.meta["params"]["index"] == index and result.index.ntotal == len(t)


def test_table_contract_and_round_trip(tmp_path):
    t = toy()
    path, result = B.build_and_write(t, tmp_path / "toy.parquet", k=5, progress=False)
    schema = pq.read_schema(path)
    assert [f.name for f in schema] == list(COLUMNS)
    assert all(schema.field(name).type == dtype for name, dtype in COLUMNS.items())
    footer = {key.decode(): json.loads(v) for key, v in schema.metadata.items() if key.startswith(b"geo.")}
    assert set(footer) == {f"geo.{key}" for key in META_KEYS}
    assert footer["geo.schema_version"] == 1 and footer["geo.dataset_fingerprint"] == t.fingerprint
    params, stats, emb = footer["geo.params"], footer["geo.stats"], footer["geo.embedding"]
    assert {"k", "alpha", "lambda_base", "epsilon", "metric", "index", "index_file"} <= set(params)
    assert params["k"] == 5 and params["lambda_base"] == B.DEFAULT_LAMBDA_BASE and params["index_file"] == "toy.faiss"
    assert {"tau", "sigma_mad", "standardisation", "n", "fraction_penalised", "penalty_quantiles", "timings_s"} <= set(stats)
    assert set(stats["timings_s"]) == {"load", "embed", "index", "search", "penalty"}
    np.testing.assert_allclose(emb["state_mean"], t.observations.astype(np.float64).mean(0), rtol=1e-6)
    np.testing.assert_allclose(emb["state_std"], t.observations.astype(np.float64).std(0), rtol=1e-6)
    assert {"numpy", "faiss", "pyarrow", "geo-pessimism"} <= set(footer["geo.versions"])

    table = read_table(path, fingerprint=t.fingerprint)
    np.testing.assert_array_equal(table.columns["transition_index"], np.arange(len(t)))
    for name, values in result.columns.items():
        np.testing.assert_array_equal(table.columns[name], values)
    index = faiss.read_index(str(tmp_path / "toy.faiss"))
    assert index.ntotal == len(t) and index.d == emb["dim"] == 6


def test_default_path_and_folder_out(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    t = toy(name="icu-sepsis-v2")
    assert B.build_table(t, progress=False) == B.ARTIFACTS / "icu-sepsis-v2-k10-a0.3.parquet"
    assert (tmp_path / "artifacts" / "icu-sepsis-v2-k10-a0.3.faiss").is_file()
    assert B.build_table(t, out=f"{tmp_path}/elsewhere/", k=3, alpha=0.25, progress=False) == tmp_path / "elsewhere" / "icu-sepsis-v2-k3-a0.25.parquet"


def test_failed_write_leaves_no_file_and_no_temp(tmp_path, monkeypatch):
    def broken_write(table, where, **kwargs):
        with open(where, "wb") as f:
            f.write(b"PAR1 half a table")
        raise OSError("disk full")

    monkeypatch.setattr(table_mod.pq, "write_table", broken_write)
    with pytest.raises(OSError, match="disk full"):
        B.build_table(toy(), out=tmp_path / "t.parquet", progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the table, nor the index, nor a temp file


@pytest.mark.parametrize("params, message", [
    ({"k": 0}, "k must satisfy"), ({"k": 600}, "k must satisfy"), ({"alpha": 0.0}, "alpha"), ({"alpha": 1.0}, "alpha"),
    ({"lambda_base": -0.1}, "lambda_base"), ({"epsilon": -1.0}, "epsilon"), ({"index": "hnsw"}, "index"),
    ({"index": "ivf", "nlist": 601}, "nlist"), ({"nprobe": 0}, "nprobe"),
])
def test_bad_parameters_are_user_errors(params, message):
    with pytest.raises(UserError, match=message):
        B.build_penalties(toy(), progress=False, **params)


def test_degenerate_spread_warns_and_records_its_rule():
    # 70 % of the points in 4-fold duplicate groups: their Ũ is 0, median |Ũ − τ| is 0.
    rng = np.random.default_rng(3)
    base = rng.normal(size=(105, 2))
    obs = np.vstack([np.repeat(base, 4, axis=0), rng.normal(size=(180, 2)) * 5])
    t = Transitions(observations=obs, actions=np.zeros((len(obs), 1)), rewards=np.zeros(len(obs)), next_observations=obs,
                    terminals=np.zeros(len(obs), bool), episode_ends=np.zeros(len(obs), bool), name="dup")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = B.build_penalties(t, k=3, progress=False)
    assert any(issubclass(w.category, DegenerateSpreadWarning) for w in caught)
    assert result.stats["standardisation"] == "mean-absolute-deviation"
    assert np.isfinite(result.columns["penalty"]).all() and result.columns["penalty"].max() < 1e3


def test_manifold_scorer_far_point_is_uncertain_data_point_is_familiar(tmp_path):
    t = toy()
    k = 5
    path = B.build_table(t, out=tmp_path / "toy.parquet", k=k, progress=False)
    table = read_table(path)
    scorer = ManifoldScorer.from_table(path)
    far = t.observations[:3] + 50 * t.observations.std(0)
    u_far = scorer.uncertainty(far, t.actions[:3])
    assert np.all(u_far > 10 * table.columns["uncertainty"].max())

    rows = np.arange(0, 600, 60)
    u_tilde = scorer.knn_distance(t.observations[rows], t.actions[rows])
    # a data point scored as a new point finds itself (distance 0) among its k nearest
    s = t.observations.astype(np.float64)
    phi = np.hstack([(s - s.mean(0)) / (s.std(0) + 1e-3), t.actions])
    d = np.sqrt(((phi[rows, None, :] - phi[None, :, :]) ** 2).sum(-1))
    np.testing.assert_allclose(u_tilde, np.sort(d, axis=1)[:, :k].mean(axis=1), rtol=1e-4, atol=1e-5)
    u = scorer.uncertainty(t.observations[rows], t.actions[rows])
    np.testing.assert_allclose(u, (u_tilde - table.meta["stats"]["tau"]) / table.meta["stats"]["sigma_mad"], rtol=1e-6)
    assert np.all(u <= table.columns["uncertainty"][rows] + 1e-4)  # ≈ its own U, a little less (self counted)


def test_manifold_scorer_needs_its_index(tmp_path):
    path = B.build_table(toy(), out=tmp_path / "toy.parquet", progress=False)
    (tmp_path / "toy.faiss").unlink()
    with pytest.raises(UserError, match="index"):
        ManifoldScorer.from_table(path)


def _rewritten(src, dst, penalty=None, rows=None):
    """A copy of the table at `src`, footer kept, with another penalty column or only its first `rows` rows."""
    t = pq.read_table(src)
    if penalty is not None:
        t = t.set_column(t.column_names.index("penalty"), "penalty", penalty)
    pq.write_table(t if rows is None else t.slice(0, rows), dst)
    return dst


@pytest.mark.parametrize("change, message", [
    (lambda p: {"penalty": pa.array(np.where(np.isin(np.arange(len(p)), [1, 5, 9]), np.nan, p), pa.float32())}, "3 NaN penalties"),
    (lambda p: {"penalty": pa.array(np.where(np.arange(len(p)) == 7, np.inf, p), pa.float32())}, "1 infinite penalty"),
    (lambda p: {"penalty": pa.array(p, pa.float32(), mask=np.arange(len(p)) < 2)}, "2 null penalties"),
    (lambda p: {"penalty": pa.array(np.where(np.arange(len(p)) < 4, -0.5, p), pa.float32())}, "4 negative penalties"),
    (lambda p: {"penalty": pa.array(p, pa.float64())}, "'penalty' is double"),
    (lambda p: {"rows": len(p) - 10}, "590 rows"),
])
def test_read_table_refuses_bad_penalty_columns(tmp_path, change, message):
    t = toy()
    path = B.build_table(t, out=tmp_path / "good.parquet", k=5, progress=False)
    bad = _rewritten(path, tmp_path / "bad.parquet", **change(read_table(path).penalty.astype(np.float64)))
    with pytest.raises(UserError, match=message) as info:
        read_table(bad, fingerprint=t.fingerprint)
    assert str(bad) in str(info.value)

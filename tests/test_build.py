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


def test_an_approximate_search_records_how_far_it_is_from_exact():
    """nprobe 1 of 12 cells misses neighbours: the table must say on how many rows, and by how much P is off, as an
    independent exact computation finds; an exact build records no such check."""
    t = toy()
    k, alpha, lam = 7, 0.3, 0.25
    result = B.build_penalties(t, k=k, alpha=alpha, lambda_base=lam, index="ivf", nlist=12, nprobe=1, progress=False)
    check, st = result.stats["index_check"], result.stats
    ref = reference_columns(t, k, alpha, lam, 1e-6)
    u_ivf = result.columns["knn_distance"].astype(np.float64)
    excess = u_ivf - ref["knn_distance"]
    assert excess.min() > -1e-5  # a missed neighbour is replaced by a farther one: never nearer than exact
    assert check["rows"] == len(t)  # fewer rows than INDEX_CHECK_ROWS: every row checked
    assert check["rows_exact"] == pytest.approx(np.mean(excess <= 1e-5 * ref["knn_distance"])) and 0.05 < check["rows_exact"] < 0.95
    assert check["knn_distance_excess_max"] == pytest.approx(excess.max(), rel=1e-4)
    u = (ref["knn_distance"] - st["tau"]) / st["sigma_mad"]  # exact Ũ, scored with the table's own τ and σ_MAD
    p_exact = lam * (2 - 1.5 / (1 + np.clip(u, 0, None))) * np.clip(u, 0, None)
    error = np.abs(result.columns["penalty"] - p_exact)
    assert check["penalty_error_max"] == pytest.approx(error.max(), rel=1e-3) and check["penalty_error_max"] > 0
    assert check["penalty_error_mean"] == pytest.approx(error.mean(), rel=1e-3)
    assert "index_check" not in B.build_penalties(t, k=k, index="flat", progress=False).stats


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
    with pytest.raises(UserError, match=r"cannot write .*t\.parquet \(disk full\)"):  # one line naming the table
        B.build_table(toy(), out=tmp_path / "t.parquet", progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the table, nor the index, nor a temp file


@pytest.mark.parametrize("params, message", [
    ({"k": 0}, "k must satisfy"), ({"k": 600}, "k must satisfy"), ({"alpha": 0.0}, "alpha"), ({"alpha": 1.0}, "alpha"),
    ({"lambda_base": -0.1}, "lambda_base"), ({"epsilon": -1.0}, "epsilon"), ({"index": "hnsw"}, "index"),
    ({"index": "ivf", "nlist": 601}, "nlist"), ({"nprobe": 0}, "nprobe"),
    ({"k": "5"}, "k must be a whole number, got '5'"), ({"k": True}, "k must be a whole number, got True"),
    ({"alpha": "0.3"}, "alpha must be a number"), ({"index": "ivf", "nprobe": 2.5}, "nprobe must be a whole number"),
    ({"index": "flat", "nlist": 50}, "index flat searches exactly"), ({"index": "flat", "nprobe": 3}, "index flat"),
])
def test_bad_parameters_are_user_errors(params, message):
    with pytest.raises(UserError, match=message):
        B.build_penalties(toy(), progress=False, **params)


def test_numpy_numbers_are_recorded_as_json_numbers_and_auto_says_what_it_did_not_use():
    import json

    result = B.build_penalties(toy(), k=np.int64(5), alpha=np.float32(0.25), progress=False)
    params = json.loads(json.dumps(result.meta["params"]))  # the footer's own form
    assert params["k"] == 5 and params["alpha"] == pytest.approx(0.25)
    with pytest.warns(UserWarning, match="index auto chose flat .* nlist and nprobe are unused"):
        B.build_penalties(toy(), nprobe=3, progress=False)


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
    one = scorer.uncertainty(t.observations[0], t.actions[0])  # one pair, unbatched
    np.testing.assert_allclose(one, scorer.uncertainty(t.observations[:1], t.actions[:1]))
    for obs, act, said in ((t.observations[:8].T, t.actions[:4], "observations \\[M, 4\\]"),  # transposed: no score
                           (np.zeros((4, 2)), np.zeros((4, 1)), "got \\(4, 2\\)"),  # another dataset's pairs
                           (t.observations[:4], np.zeros((4, 3)), "action features \\[M, 2\\]"),
                           (np.full((2, 4), np.nan), t.actions[:2], "NaN or inf")):
        with pytest.raises(UserError, match=said):
            scorer.uncertainty(obs, act)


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
    (lambda p: {"penalty": pa.array(p, pa.float64())}, "'penalty' is float64, expected float32"),
    (lambda p: {"rows": len(p) - 10}, "590 rows"),
])
def test_read_table_refuses_bad_penalty_columns(tmp_path, change, message):
    t = toy()
    path = B.build_table(t, out=tmp_path / "good.parquet", k=5, progress=False)
    bad = _rewritten(path, tmp_path / "bad.parquet", **change(read_table(path).penalty.astype(np.float64)))
    with pytest.raises(UserError, match=message) as info:
        read_table(bad, fingerprint=t.fingerprint)
    assert str(bad) in str(info.value)


# --- A dataset with a split (sepsis, MIMIC CSVs): every statistic fitted on split 0 alone ---

def with_split(t: Transitions, split: np.ndarray, observations: np.ndarray | None = None) -> Transitions:
    obs = t.observations if observations is None else observations
    return Transitions(observations=obs, actions=t.actions, rewards=t.rewards, next_observations=obs + 0.01,
                       terminals=t.terminals, episode_ends=t.episode_ends, name=t.name, extras={"split": split})


def toy_split(n=300, seed=0):
    split = np.random.default_rng(seed + 1).choice([0, 1, 2], size=n, p=[0.7, 0.1, 0.2])
    return with_split(toy(n=n, seed=seed), split)


def reference_split_columns(t: Transitions, k: int, alpha: float, lam: float, eps: float) -> dict[str, np.ndarray]:
    """Section 4 by hand with the statistics fitted on split 0: a full [N, N_train] distance matrix (float64)."""
    train = np.flatnonzero(t.extras["split"] == 0)
    s = t.observations.astype(np.float64)
    mu, sd = s[train].mean(0), s[train].std(0)
    phi = np.hstack([(s - mu) / (sd + 1e-3), t.actions.astype(np.float64)])
    d = np.sqrt(((phi[:, None, :] - phi[None, train, :]) ** 2).sum(-1))  # every row to every split-0 row
    d[train, np.arange(len(train))] = np.inf  # a split-0 row is not its own neighbour
    u_tilde = np.sort(d, axis=1)[:, :k].mean(axis=1)
    tau = np.quantile(u_tilde[train], alpha)
    sigma = np.median(np.abs(u_tilde[train] - tau)) + eps
    u = (u_tilde - tau) / sigma
    rho = 1 / (1 + np.clip(u, 0, None))
    lam_adapt = lam * (2 - 1.5 * rho)
    return {"knn_distance": u_tilde, "uncertainty": u, "density": rho, "lambda_adapt": lam_adapt,
            "penalty": lam_adapt * np.clip(u, 0, None), "tau": tau, "sigma": sigma, "mean": mu, "std": sd,
            "train": train}


@pytest.mark.parametrize("index, nlist, nprobe", [("flat", None, None), ("ivf", 4, 4)])
def test_split_every_statistic_is_fitted_on_split_0_alone(index, nlist, nprobe):
    t = toy_split()
    k, alpha, lam, eps = 5, 0.3, 0.25, 1e-6
    result = B.build_penalties(t, k=k, alpha=alpha, lambda_base=lam, epsilon=eps, index=index, nlist=nlist,
                               nprobe=nprobe, progress=False)
    ref = reference_split_columns(t, k, alpha, lam, eps)
    train = ref["train"]
    assert 150 < len(train) < len(t)
    # Split-0 rows: mean distance to their k nearest *other* split-0 rows; the rest: to their k nearest split-0 rows.
    for name in ("knn_distance", "uncertainty", "density", "lambda_adapt", "penalty"):
        assert len(result.columns[name]) == len(t)  # still one row per transition
        np.testing.assert_allclose(result.columns[name], ref[name], rtol=1e-4, atol=1e-4, err_msg=name)
    # τ and σ_MAD: the numpy quantile and MAD over split-0 rows only.
    assert result.stats["tau"] == pytest.approx(ref["tau"], rel=1e-5)
    assert result.stats["sigma_mad"] == pytest.approx(ref["sigma"], rel=1e-4)
    u0 = result.columns["knn_distance"][train].astype(np.float64)
    assert result.stats["tau"] == pytest.approx(np.quantile(u0, alpha), rel=1e-6)
    assert result.stats["sigma_mad"] == pytest.approx(np.median(np.abs(u0 - np.quantile(u0, alpha))) + eps, rel=1e-5)
    # φ's μ, σ from split 0; the index holds the split-0 points alone; the metadata says so.
    np.testing.assert_allclose(result.meta["embedding"]["state_mean"], ref["mean"], rtol=1e-6)
    np.testing.assert_allclose(result.meta["embedding"]["state_std"], ref["std"], rtol=1e-6)
    assert result.index.ntotal == len(train)
    assert result.stats["fit_rows"] == "split == 0" and result.stats["n_fit"] == len(train) and result.stats["n"] == len(t)
    assert result.stats["fraction_penalised"] == pytest.approx(np.mean(ref["penalty"][train] > 0))
    # Neighbour ids are rows of the dataset, all in split 0; a split-0 row finds itself (then dropped), no other row does.
    ids = result.neighbours.ids
    assert np.isin(ids, train).all()
    found_self = (ids == np.arange(len(t))[:, None]).any(axis=1)
    np.testing.assert_array_equal(found_self, t.extras["split"] == 0)


def test_split_moving_a_test_row_changes_nothing_for_split_0():
    t = toy_split()
    train, test = np.flatnonzero(t.extras["split"] == 0), np.flatnonzero(t.extras["split"] == 2)
    moved_obs = t.observations.copy()
    moved_obs[test[:3]] += 1e3 * t.observations.std(0)  # three test patients' records, far off
    moved = with_split(t, t.extras["split"], moved_obs)
    a, b = (B.build_penalties(x, k=5, index="flat", progress=False) for x in (t, moved))
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name][train], b.columns[name][train], err_msg=name)
    for key in ("tau", "sigma_mad", "fraction_penalised", "penalty_quantiles", "uncertainty_quantiles", "penalty_mean"):
        assert a.stats[key] == b.stats[key], key
    assert a.meta["embedding"]["state_mean"] == b.meta["embedding"]["state_mean"]
    assert a.meta["embedding"]["state_std"] == b.meta["embedding"]["state_std"]
    # The moved rows themselves are now far from the (unchanged) training manifold.
    assert (b.columns["uncertainty"][test[:3]] > 100 * a.columns["uncertainty"].max()).all()


def test_split_all_train_is_bit_identical_to_no_split():
    t = toy(n=300)
    plain = B.build_penalties(t, k=5, index="flat", progress=False)
    split = B.build_penalties(with_split(t, np.zeros(len(t), np.int64)), k=5, index="flat", progress=False)
    for name in plain.columns:
        np.testing.assert_array_equal(plain.columns[name], split.columns[name], err_msg=name)
    np.testing.assert_array_equal(plain.neighbours.ids, split.neighbours.ids)
    assert "fit_rows" not in plain.stats and "n_fit" not in plain.stats
    extra = {key: split.stats.pop(key) for key in ("fit_rows", "n_fit")}
    assert extra == {"fit_rows": "split == 0", "n_fit": len(t)}
    for key in ("timings_s",):
        plain.stats.pop(key), split.stats.pop(key)
    assert plain.stats == split.stats and plain.meta["embedding"] == split.meta["embedding"]


def test_split_table_round_trip_and_errors(tmp_path):
    t = toy_split()
    path, result = B.build_and_write(t, tmp_path / "split.parquet", k=5, progress=False)
    table = read_table(path, fingerprint=t.fingerprint, n=len(t))
    np.testing.assert_array_equal(table.columns["transition_index"], np.arange(len(t)))
    np.testing.assert_array_equal(table.penalty, result.columns["penalty"])
    assert table.meta["stats"]["fit_rows"] == "split == 0" and table.meta["stats"]["n_fit"] == result.index.ntotal
    assert faiss.read_index(str(tmp_path / "split.faiss")).ntotal == table.meta["stats"]["n_fit"]
    n_fit = int((t.extras["split"] == 0).sum())
    with pytest.raises(UserError, match="split-0"):
        B.build_penalties(t, k=n_fit, progress=False)
    with pytest.raises(UserError, match="split == 0"):
        B.build_penalties(with_split(t, np.ones(len(t), np.int64)), progress=False)


def test_split_duplicates_count_as_neighbours_only_the_row_itself_is_dropped():
    base = toy_split()
    split = base.extras["split"].copy()
    train, test = np.flatnonzero(split == 0), np.flatnonzero(split == 2)
    obs, acts = base.observations.copy(), base.actions.copy()
    obs[test[:4]], acts[test[:4]] = obs[train[:4]], acts[train[:4]]  # test records identical to training ones
    obs[train[5:8]], acts[train[5:8]] = obs[train[4]], acts[train[4]]  # a 4-fold duplicate inside split 0
    t = Transitions(observations=obs, actions=acts, rewards=base.rewards, next_observations=obs, terminals=base.terminals,
                    episode_ends=base.episode_ends, name="dup-split", extras={"split": split})
    result = B.build_penalties(t, k=5, index="flat", progress=False)
    ref = reference_split_columns(t, 5, 0.3, B.DEFAULT_LAMBDA_BASE, B.DEFAULT_EPSILON)
    np.testing.assert_allclose(result.columns["knn_distance"], ref["knn_distance"], rtol=1e-4, atol=1e-4)
    assert result.neighbours.sq_distances[test[:4], 0].max() == 0.0  # the copy is the nearest, at distance 0, and kept


def _with_footer(src, dst, changes: dict):
    """A copy of the table at `src` with footer entries replaced (bytes) or dropped (None)."""
    t = pq.read_table(src)
    meta = dict(t.schema.metadata)
    for key, value in changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    pq.write_table(t.replace_schema_metadata(meta), dst)
    return dst


def _params_without(path, *keys) -> bytes:
    params = json.loads(pq.read_schema(path).metadata[b"geo.params"])
    return json.dumps({key: v for key, v in params.items() if key not in keys}).encode()


@pytest.mark.parametrize("change, message", [
    (lambda path: {b"geo.stats": b'{"n": 600, "tau": '}, "geo.stats is not valid JSON"),
    (lambda path: {b"geo.params": b"\xff\xfe not utf-8"}, "geo.params is not valid JSON"),
    (lambda path: {b"geo.embedding": b"[1, 2]"}, "geo.embedding is list, not a JSON object"),
    (lambda path: {b"geo.params": _params_without(path, "lambda_base")}, "geo.params has no lambda_base"),
])
def test_a_damaged_footer_is_a_user_error_naming_the_table(tmp_path, change, message):
    path = B.build_table(toy(), out=tmp_path / "good.parquet", k=5, progress=False)
    bad = _with_footer(path, tmp_path / "bad.parquet", change(path))
    for read in (table_mod.read_meta, read_table, ManifoldScorer.from_table):
        with pytest.raises(UserError, match=message) as info:
            read(bad)
        assert str(bad) in str(info.value)


def _chunk(path, column: str) -> tuple[int, int]:
    """(first byte, size) of a column's only column chunk."""
    md = pq.read_metadata(path)
    chunk = md.row_group(0).column(md.schema.names.index(column))
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    return start, chunk.total_compressed_size


@pytest.mark.parametrize("damage", ["flipped-bit", "junk-page-header", "junk-page-header-old-table"])
def test_corrupted_data_pages_are_a_user_error_naming_the_table(tmp_path, damage):
    path = B.build_table(toy(), out=tmp_path / "good.parquet", k=5, progress=False)
    if damage.endswith("old-table"):  # written before tables had page checksums
        pq.write_table(pq.read_table(path), tmp_path / "old.parquet")
        path = tmp_path / "old.parquet"
        assert read_table(path).penalty.shape == (600,)
    raw = bytearray(path.read_bytes())
    start, size = _chunk(path, "penalty")
    bad = tmp_path / "bad.parquet"
    if damage == "flipped-bit":  # a bit of the values that still decodes, to other numbers: only the page's CRC tells
        good = pq.read_table(path).column("penalty").to_numpy()
        for at in range(start + size - 1, start, -1):
            raw[at] ^= 0x01
            bad.write_bytes(bytes(raw))
            try:
                if not np.array_equal(pq.read_table(bad).column("penalty").to_numpy(), good):
                    break
            except (pa.ArrowException, OSError):
                pass
            raw[at] ^= 0x01
        else:
            pytest.fail("no bit of the penalty column decodes to other values")
    else:
        raw[start:start + 16] = b"\xff" * 16
        bad.write_bytes(bytes(raw))
    assert table_mod.read_meta(bad)["stats"]["n"] == 600  # the footer is intact
    with pytest.raises(UserError, match="data is unreadable, the file is damaged") as info:
        read_table(bad)
    assert str(bad) in str(info.value)


def _two_tables(tmp_path):
    """Tables of two datasets of the same N and dimension: each index fits the other's shape."""
    a = B.build_table(toy(seed=0), out=tmp_path / "a.parquet", k=5, progress=False)
    b = B.build_table(toy(seed=1), out=tmp_path / "other" / "b.parquet", k=5, progress=False)
    return a, b


def test_the_index_checksum_is_recorded_and_a_wrong_index_refused(tmp_path):
    from geo_common.digest import file_sha256

    a, b = _two_tables(tmp_path)
    params = read_table(a).meta["params"]
    assert params["index_sha256"] == file_sha256(tmp_path / "a.faiss")
    assert len(params["index_sha256"]) == 64
    ManifoldScorer.from_table(a)
    (tmp_path / "a.faiss").write_bytes((tmp_path / "other" / "b.faiss").read_bytes())  # same N, same dimension
    with pytest.raises(UserError, match="no FAISS index with the sha256") as info:
        ManifoldScorer.from_table(a)
    assert str(a) in str(info.value) and str(tmp_path / "a.faiss") in str(info.value)


def test_the_trainer_turns_a_wrong_index_into_a_warning(tmp_path):
    from trainer.setup import _manifold_scorer

    a, b = _two_tables(tmp_path)
    (tmp_path / "a.faiss").write_bytes((tmp_path / "other" / "b.faiss").read_bytes())
    with pytest.warns(UserWarning, match="no OOD signal: .*sha256"):
        assert _manifold_scorer(str(a)) is None


def test_a_copied_table_reads_its_own_index_first_then_the_recorded_one(tmp_path):
    import shutil

    from penalty_builder.scoring import find_index

    a, b = _two_tables(tmp_path)
    copy = tmp_path / "copy.parquet"
    shutil.copyfile(a, copy)
    params = read_table(copy).meta["params"]
    assert params["index_file"] == "a.faiss"
    assert find_index(copy, params) == tmp_path / "a.faiss"  # no copy.faiss: the recorded index, checksum and all
    shutil.copyfile(tmp_path / "a.faiss", tmp_path / "copy.faiss")
    (tmp_path / "a.faiss").write_bytes((tmp_path / "other" / "b.faiss").read_bytes())  # the original's index replaced
    assert find_index(copy, params) == tmp_path / "copy.faiss"
    scorer = ManifoldScorer.from_table(copy)
    assert scorer.index.ntotal == 600
    with pytest.raises(UserError, match="sha256"):
        ManifoldScorer.from_table(a)


def test_an_exact_tables_missing_index_is_rebuilt_from_its_own_data_only(tmp_path):
    """A committed table travels without its .faiss: the flat index is the embedded data, so the scorer rebuilds it
    from the table's own dataset and scores exactly as with the file; never from another dataset, never for IVF."""
    import warnings as w

    from trainer.setup import _manifold_scorer

    a, b = _two_tables(tmp_path)
    rng = np.random.default_rng(5)
    obs, acts = rng.normal(size=(50, 4)) * 3 + 5, rng.uniform(-1, 1, (50, 2))
    with_file = ManifoldScorer.from_table(a).uncertainty(obs, acts)
    (tmp_path / "a.faiss").unlink()
    with pytest.raises(UserError, match="the FAISS index of .* is missing"):
        ManifoldScorer.from_table(a)
    np.testing.assert_array_equal(ManifoldScorer.from_table(a, dataset=toy(seed=0)).uncertainty(obs, acts), with_file)
    with pytest.raises(UserError, match="missing"):
        ManifoldScorer.from_table(a, dataset=toy(seed=1))  # another dataset's points are not this table's index
    with w.catch_warnings():
        w.simplefilter("error")  # the trainer's "no OOD signal" warning would fail here
        assert _manifold_scorer(str(a), None, toy(seed=0)) is not None
    ivf = B.build_table(toy(seed=0), out=tmp_path / "ivf.parquet", k=5, index="ivf", nlist=8, nprobe=8, progress=False)
    (tmp_path / "ivf.faiss").unlink()
    with pytest.raises(UserError, match="missing"):
        ManifoldScorer.from_table(ivf, dataset=toy(seed=0))  # k-means cells are not rebuilt from the data


def test_a_table_without_an_index_checksum_still_loads_unchecked(tmp_path):
    from penalty_builder.scoring import find_index

    a, b = _two_tables(tmp_path)
    old = _with_footer(a, tmp_path / "old.parquet", {b"geo.params": _params_without(a, "index_sha256")})
    params = read_table(old).meta["params"]
    assert "index_sha256" not in params
    assert find_index(old, params) == tmp_path / "a.faiss"  # no old.faiss: the recorded name
    ManifoldScorer.from_table(old)
    (tmp_path / "a.faiss").write_bytes((tmp_path / "other" / "b.faiss").read_bytes())
    ManifoldScorer.from_table(old)  # nothing to check it against: used as before
    (tmp_path / "old.faiss").write_bytes((tmp_path / "other" / "b.faiss").read_bytes())
    assert find_index(old, params) == tmp_path / "old.faiss"  # beside the table first


def test_a_string_schema_version_is_named_as_a_string(tmp_path):
    path = B.build_table(toy(), out=tmp_path / "good.parquet", k=5, progress=False)
    t = pq.read_table(path)
    footer = dict(t.schema.metadata)
    footer[b"geo.schema_version"] = b'"1"'
    pq.write_table(t.replace_schema_metadata(footer), tmp_path / "bad.parquet")
    with pytest.raises(UserError) as info:
        read_table(tmp_path / "bad.parquet")
    message = str(info.value)
    assert "is the string '1', not the number 1" in message and "this reader knows 1" not in message


def test_a_negative_zero_lambda_base_is_recorded_as_zero():
    import math

    lam = B.build_penalties(toy(), k=5, lambda_base=-0.0, progress=False).meta["params"]["lambda_base"]
    assert lam == 0.0 and math.copysign(1.0, lam) == 1.0  # "-0" in a footer reads as a sign that means nothing


def test_the_default_path_never_takes_the_table_of_other_data_of_the_same_name(tmp_path, monkeypatch):
    """The default out is named by the dataset's name alone: a 50-patient sample of icu-sepsis-v2 replaced the full
    dataset's table there (and its index), unasked. Refused; the same data rebuilds; --out writes it elsewhere."""
    from penalty_builder import build_table

    monkeypatch.chdir(tmp_path)
    first = build_table(toy(), k=5, progress=False)
    before = first.read_bytes()
    with pytest.raises(UserError, match=r"holds the table of other data named toy .*; nothing was written: give --out"):
        build_table(toy(seed=1), k=5, progress=False)
    assert first.read_bytes() == before
    assert build_table(toy(), k=5, progress=False) == first  # the same data: rebuilt in place
    assert build_table(toy(seed=1), k=5, out=tmp_path / "other.parquet", progress=False).is_file()

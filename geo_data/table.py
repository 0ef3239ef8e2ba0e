"""The penalty-table contract (schema version 1): one Parquet row per transition, JSON footer metadata.

Stage 1 writes it, stage 2 reads it; neither looks at the other's internals.
"""
from __future__ import annotations

import functools
import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geo_common.atomic import atomic_path, begins_with
from geo_common.digest import file_sha256
from geo_common.errors import UserError

SCHEMA_VERSION = 1
COLUMNS: dict[str, pa.DataType] = {
    "transition_index": pa.int64(),
    "knn_distance": pa.float32(),  # Ũ
    "uncertainty": pa.float32(),  # U
    "density": pa.float32(),  # ρ
    "lambda_adapt": pa.float32(),  # λ_adapt
    "penalty": pa.float32(),  # P
}
META_KEYS = ("schema_version", "dataset", "dataset_fingerprint", "params", "stats", "embedding", "versions")
SCHEMA = pa.schema([pa.field(name, dtype, nullable=False) for name, dtype in COLUMNS.items()])
PARQUET_MAGIC = b"PAR1"  # the first (and last) bytes of every Parquet file
INDEX_MAGICS = (b"IxF2", b"IwFl")  # the first bytes of the FAISS indexes geo-build writes: IndexFlatL2, IndexIVFFlat


def valid_lambda_base(value: Any) -> bool:
    """λ_base is a finite number >= 0 (NaN passes `< 0`; a bool is no number): geo-build's flag, a table's footer
    and geo-train's setting are checked by this one rule."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


def rescaled_penalty(penalty: np.ndarray, lambda_table: float, lambda_base: float | None) -> np.ndarray:
    """P·λ_new/λ_table in float32, the P (or λ_adapt) a table built with λ_new would hold: both are linear in λ_base
    (P = λ_base·(2 − 1.5ρ)·max(0, U)). None or λ_table itself: P as it is."""
    penalty = np.asarray(penalty, dtype=np.float32)
    if lambda_base is None or lambda_base == lambda_table:
        return penalty
    if lambda_table == 0:
        raise ValueError("a table built with lambda_base = 0 holds no penalty to rescale; rebuild it")
    if not penalty.any():  # no penalty at all (nothing penalised): zeros at any λ, never 0 × an overflowed ratio's NaN
        return penalty
    with np.errstate(over="ignore", invalid="ignore"):  # said below, in words
        scaled = (penalty * np.float32(lambda_base / lambda_table)).astype(np.float32)
    if not np.isfinite(scaled).all():  # float32 overflows past ≈ 3.4e38: r − P would be −inf or NaN
        raise ValueError(f"lambda_base {lambda_base:g} makes the penalty overflow float32 (its largest P "
                         f"{float(penalty.max()):g} at lambda_base {lambda_table:g}); give a smaller one")
    return scaled


@dataclass
class PenaltyTable:
    columns: dict[str, np.ndarray]
    meta: dict[str, Any]  # keys of META_KEYS, without the "geo." prefix
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.columns["penalty"])

    @functools.cached_property
    def sha256(self) -> str:
        """The file's sha256, hashed once: what config.json and every checkpoint of a run record of its table."""
        assert self.path is not None, "a table in memory has no file to hash"
        return file_sha256(self.path)

    @property
    def penalty(self) -> np.ndarray:
        return self.columns["penalty"]

    @property
    def lambda_base(self) -> float:
        return float(self.meta["params"]["lambda_base"])

    def rescaled(self, lambda_base: float | None) -> PenaltyTable:
        """The table `lambda_base` would have given (this one for None or its own λ_base): P and λ_adapt rescaled,
        the other columns do not depend on λ_base."""
        if lambda_base is not None and not valid_lambda_base(lambda_base):  # −1 gave negative penalties, True ×10
            raise UserError(f"{self.path}: lambda_base {lambda_base!r}: λ_base must be a finite number >= 0")
        if lambda_base is None or lambda_base == self.lambda_base:
            return self
        try:
            columns = {**self.columns, **{name: rescaled_penalty(self.columns[name], self.lambda_base, lambda_base)
                                          for name in ("penalty", "lambda_adapt") if name in self.columns}}
        except ValueError as exc:
            raise UserError(f"{self.path}: {exc}") from None
        meta = {**self.meta, "params": {**self.meta["params"], "lambda_base": lambda_base}}
        return PenaltyTable(columns, meta, self.path)

    def check_fingerprint(self, fingerprint: str, dataset_where: str) -> None:
        if fingerprint != self.meta["dataset_fingerprint"]:
            raise UserError(
                f"{self.path}: the table was built for dataset fingerprint {self.meta['dataset_fingerprint']}, "
                f"but {dataset_where} has fingerprint {fingerprint}; rebuild it with geo-build"
            )


def index_path_for(table_path: str | Path) -> Path:
    """The FAISS index beside its table: `x.parquet` → `x.faiss`; any other name keeps it whole, `x.pq` → `x.pq.faiss`,
    so two tables of one stem (`a.parquet`, `a.pq`) never share an index (the one clash left, `a` beside
    `a.parquet`, geo-build refuses: penalty_builder.build.check_outputs)."""
    path = Path(table_path)
    return path.with_suffix(".faiss") if path.suffix == ".parquet" else path.with_name(path.name + ".faiss")


def write_table(path: str | Path, columns: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write the table atomically. `meta` holds every key of META_KEYS but schema_version (set here)."""
    missing = set(META_KEYS) - {"schema_version"} - set(meta)
    if missing:
        raise ValueError(f"table metadata is missing {sorted(missing)}")
    n = len(columns["penalty"])
    arrays = {"transition_index": np.arange(n, dtype=np.int64), **columns}
    table = pa.Table.from_pydict(
        {name: pa.array(np.asarray(arrays[name]), type=dtype) for name, dtype in COLUMNS.items()}, schema=SCHEMA
    )
    footer = {f"geo.{k}": json.dumps(v) for k, v in {**meta, "schema_version": SCHEMA_VERSION}.items()}
    table = table.replace_schema_metadata(footer)
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, write_page_checksum=True)  # read_table verifies each data page's CRC
    return path


def is_table(path: Path) -> bool:
    """Whether `path` is a penalty table geo-build wrote, of any schema version: a Parquet file whose footer holds
    geo.schema_version (a Parquet file of someone else's does not)."""
    try:
        return begins_with(path, PARQUET_MAGIC) and b"geo.schema_version" in (pq.read_schema(path).metadata or {})
    except (pa.ArrowException, OSError):
        return False


def read_meta(path: str | Path) -> dict[str, Any]:
    """The footer metadata alone (cheap: no column is read)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such penalty table")
    try:
        raw = pq.read_schema(path).metadata or {}
    except (pa.ArrowException, OSError) as exc:
        raise UserError(f"{path}: not a Parquet penalty table ({_first_line(exc)})") from None
    meta = {}
    for key, value in raw.items():
        if key.startswith(b"geo."):
            name = key.decode(errors="replace")[4:]
            try:
                meta[name] = json.loads(value)
            except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
                raise UserError(f"{path}: the footer's geo.{name} is not valid JSON ({exc}); "
                                "the table is damaged, rebuild it with geo-build") from None
    version = meta.get("schema_version")
    if isinstance(version, str) and version.strip().isdigit():
        raise UserError(f"{path}: the footer's geo.schema_version is the string {version!r}, not the number "
                        f"{SCHEMA_VERSION}; the table was not written by geo-build (rebuild it with geo-build)")
    if version is None and not any(key.startswith(b"geo.") for key in raw):
        raise UserError(f"{path}: a Parquet file without a penalty table's geo.* footer; if it was saved with pandas "
                        "(DataFrame.to_parquet drops that footer), rebuild it with geo-build, or read tables with "
                        "penalty_builder.read_dataframe, which keeps the metadata in df.attrs")
    if version != SCHEMA_VERSION:
        raise UserError(f"{path}: penalty table schema version {version!r} is not supported (this reader knows {SCHEMA_VERSION})")
    missing = set(META_KEYS) - set(meta)
    if missing:
        raise UserError(f"{path}: penalty table metadata is missing {sorted(missing)}")
    for name in ("params", "stats", "embedding", "versions"):
        if not isinstance(meta[name], dict):
            raise UserError(f"{path}: the footer's geo.{name} is {type(meta[name]).__name__}, not a JSON object; "
                            "the table is damaged, rebuild it with geo-build")
    if "lambda_base" not in meta["params"]:
        raise UserError(f"{path}: the footer's geo.params has no lambda_base; the table is damaged, rebuild it with geo-build")
    lam = meta["params"]["lambda_base"]
    if not valid_lambda_base(lam):
        raise UserError(f"{path}: the footer's geo.params.lambda_base is {lam!r}, not a finite number >= 0; "
                        "the table is damaged, rebuild it with geo-build")
    return meta


def _type_name(dtype: pa.DataType) -> str:
    """numpy's names (float64, float32, int64), which say the width; pyarrow's own say "double", "float"."""
    try:
        return str(np.dtype(dtype.to_pandas_dtype()))
    except (NotImplementedError, TypeError):
        return str(dtype)


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _read_data(path: Path) -> pa.Table:
    """Every column, decoded; the pages' CRCs verified where the writer stored them (write_table does)."""
    try:
        return pq.read_table(path, memory_map=True, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as exc:
        raise UserError(f"{path}: the table's data is unreadable, the file is damaged ({_first_line(exc)}); "
                        "rebuild it with geo-build") from None


def read_table(path: str | Path, fingerprint: str | None = None, dataset_where: str = "the dataset",
               n: int | None = None, meta: dict[str, Any] | None = None) -> PenaltyTable:
    """Read (memory-mapped) and check a table: schema version, columns, keys 0..N-1, penalties finite and >= 0,
    one row per transition (n: the dataset's count, else the footer's), fingerprint if given.
    meta: the footer as read_meta returned it, where the caller has read it already."""
    path = Path(path)
    meta = read_meta(path) if meta is None else meta
    table = _read_data(path)
    for name, dtype in COLUMNS.items():
        if name not in table.column_names:
            raise UserError(f"{path}: column {name!r} of type {dtype} is missing")
        if table.schema.field(name).type != dtype:
            raise UserError(f"{path}: column {name!r} is {_type_name(table.schema.field(name).type)}, expected "
                            f"{_type_name(dtype)}; rebuild the table with geo-build")

    def bad_penalties(count: int, what: str) -> UserError:
        return UserError(f"{path}: {count} {what} {'penalty' if count == 1 else 'penalties'}; "
                         "P must be finite and >= 0 (rebuild the table with geo-build)")

    # Every reward becomes r − P: one NaN, infinite or negative P trains on garbage. Nulls would read back as NaN.
    if nulls := table.column("penalty").null_count:
        raise bad_penalties(nulls, "null")
    columns = {name: table.column(name).to_numpy() for name in COLUMNS}
    p = columns["penalty"]
    for bad, what in ((np.isnan(p), "NaN"), (np.isinf(p), "infinite"), (p < 0, "negative")):
        if bad.any():
            raise bad_penalties(int(bad.sum()), what)
    if not np.array_equal(columns["transition_index"], np.arange(len(table))):
        raise UserError(f"{path}: transition_index is not 0..N-1 in order")
    declared = meta["stats"].get("n")
    if declared is not None and declared != len(table):
        raise UserError(f"{path}: {len(table)} rows for the {declared} transitions its metadata names; a table has one row per transition")
    result = PenaltyTable(columns=columns, meta=meta, path=path)
    if fingerprint is not None:
        result.check_fingerprint(fingerprint, dataset_where)
    if n is not None and n != len(table):
        raise UserError(f"{path}: {len(table)} rows, but {dataset_where} has {n} transitions; a table has one row per transition")
    return result


def read_dataframe(path: str | Path):
    """The table as a pandas DataFrame indexed by transition_index, every check of read_table done and the
    footer's metadata in `df.attrs` (pandas' own Parquet round trip drops that footer)."""
    table = read_table(path)
    frame = pq.read_table(table.path).to_pandas().set_index("transition_index")
    frame.attrs.update(table.meta)
    return frame

"""The item catalog (``items.parquet``), its normalisation and its faiss index.

Row position ``p`` (0..N-1) is the *action index* used by envs and agents;
``catalog.item_ids[p]`` is the user-facing id and the faiss id stored in the
index, so ``index.faiss`` is usable by any faiss program.

Reading validates the file and names the file, the column and the first bad
row of every problem (``items.parquet: column 'embedding' row 17 has 29
values, expected 30``); nothing is silently dropped.

Distances follow faiss: *squared* L2 for ``metric="l2"``, inner products for
``metric="ip"``; ids are ``-1`` (and distances +/-inf-like sentinels) where
fewer than ``n`` items exist.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from flair_rec.errors import CatalogError, UsageError
from flair_rec.utils import atomic_path, atomic_write_json, sha256_arrays

NORMALIZATIONS = ("minmax", "zscore", "l2", "none")
INDEX_KINDS = ("auto", "flat", "hnsw", "ivf")
METRICS = ("l2", "ip")

# `auto` uses exact search below this many items, HNSW at and above it (the one rule, for
# `flair-rec catalog index`, the agents' retrieval and exported bundles).
AUTO_FLAT_MAX_ITEMS = 50_000
# Defaults tuned (tests/test_catalog.py, benchmarks/bench_retrieval.py) so that recall@1 >= 0.95
# on clustered catalogs with perturbed-item queries.
HNSW_DEFAULTS = {"M": 32, "efConstruction": 80, "efSearch": 64}
IVF_TRAIN_POINTS_PER_LIST = 64
INDEX_FORMAT_VERSION = 1


# ----------------------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension normalisation of representations, fitted on the catalog.

    The same object (stored in manifests through ``to_dict``) is applied to
    queries, so catalog and queries live in one space.
    """

    kind: str
    """``"minmax"`` (per dimension to [0, 1], the paper's choice), ``"zscore"``, ``"l2"`` or
    ``"none"``."""
    params: dict[str, list[float]] = field(default_factory=dict)
    """Fitted parameters: ``low``/``high`` (minmax), ``mean``/``std`` (zscore); empty otherwise."""

    @classmethod
    def fit(cls, x: np.ndarray, kind: str) -> Normalizer:
        """Fit on ``x`` (N, D)."""
        _check_choice("normalization", kind, NORMALIZATIONS)
        x = np.asarray(x, dtype=np.float32)
        if kind == "minmax":
            low, high = x.min(axis=0), x.max(axis=0)  # (D,)
            return cls(kind, {"low": _floats(low), "high": _floats(high)})
        if kind == "zscore":
            mean = x.mean(axis=0, dtype=np.float64)
            std = x.std(axis=0, dtype=np.float64)
            return cls(kind, {"mean": _floats(mean), "std": _floats(std)})
        return cls(kind, {})

    @property
    def dim(self) -> int | None:
        """Dimension the parameters were fitted on (``None`` for kinds without parameters)."""
        for values in self.params.values():
            return len(values)
        return None

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Normalise ``x`` (..., D) -> (..., D) float32."""
        x = np.asarray(x, dtype=np.float32)
        dim = self.dim
        if dim is not None and x.shape[-1] != dim:
            raise CatalogError(
                f"normalizer ({self.kind}): input has dimension {x.shape[-1]}, expected {dim}"
            )
        if self.kind == "minmax":
            low = np.asarray(self.params["low"], dtype=np.float32)
            span = np.asarray(self.params["high"], dtype=np.float32) - low
            # Constant dimensions carry no information: map them to 0 rather than divide by 0.
            span = np.where(span > 0, span, np.float32(1.0))
            return ((x - low) / span).astype(np.float32, copy=False)
        if self.kind == "zscore":
            mean = np.asarray(self.params["mean"], dtype=np.float32)
            std = np.asarray(self.params["std"], dtype=np.float32)
            std = np.where(std > 0, std, np.float32(1.0))
            return ((x - mean) / std).astype(np.float32, copy=False)
        if self.kind == "l2":
            norms = np.linalg.norm(x, axis=-1, keepdims=True)
            return (x / np.maximum(norms, np.float32(1e-12))).astype(np.float32, copy=False)
        return x.copy()

    def to_dict(self) -> dict:
        """JSON-ready ``{"kind", "params"}`` (what index manifests and bundles store)."""
        return {"kind": self.kind, "params": {k: list(v) for k, v in self.params.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        """The inverse of :meth:`to_dict`; CatalogError on a malformed record."""
        try:
            kind = d["kind"]
            params = {str(k): [float(v) for v in vs] for k, vs in d.get("params", {}).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise CatalogError(f"bad normalization record {d!r}: {exc}") from None
        _check_choice("normalization", kind, NORMALIZATIONS)
        return cls(kind, params)


def _floats(values: np.ndarray) -> list[float]:
    # float32 -> python float is exact, so a JSON round trip restores the same float32 values.
    return [float(v) for v in np.asarray(values, dtype=np.float32)]


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise UsageError(f"{name} {value!r} is not one of {', '.join(choices)}")


# ----------------------------------------------------------------------------- catalog


class ItemCatalog:
    """Items: ids, raw embeddings, normalised representations, optional features and metadata."""

    def __init__(
        self,
        *,
        item_ids: np.ndarray,
        embeddings: np.ndarray,
        normalizer: Normalizer,
        features: np.ndarray | None = None,
        string_ids: list[str] | None = None,
        metadata: pa.Table | None = None,
        source: Path | None = None,
        read_options: dict[str, Any] | None = None,
    ) -> None:
        self.item_ids = np.ascontiguousarray(item_ids, dtype=np.int64)  # (N,)
        self.embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)  # (N, D)
        assert self.embeddings.ndim == 2 and len(self.item_ids) == len(self.embeddings)
        self.normalizer = normalizer
        self.representations = np.ascontiguousarray(normalizer.transform(self.embeddings))
        self.features = None if features is None else np.ascontiguousarray(features, np.float32)
        self.string_ids = string_ids
        self.metadata = metadata
        self.source = None if source is None else Path(source)
        # how the file was read (``id_col``, the resolved ``embedding_cols``): recorded by
        # training so that export, collect and evaluation read the same catalog the same way
        self.read_options: dict[str, Any] = dict(read_options or {"id_col": "item_id",
                                                                  "embedding_cols": []})
        hashed = [self.item_ids, self.embeddings]
        if string_ids is not None:
            hashed.append(np.asarray(string_ids, dtype=np.str_))
        self.sha256 = sha256_arrays(*hashed)
        self._identity_ids = bool(np.array_equal(self.item_ids, np.arange(len(self.item_ids))))
        self._sorted_order: np.ndarray | None = None

    @property
    def num_items(self) -> int:
        return int(self.embeddings.shape[0])

    @property
    def item_keys(self) -> np.ndarray | None:
        """``(N,)`` the original string ids of a string-id catalog (row ``p`` is item
        ``item_ids[p]``), None for an integer-id catalog."""
        if self.string_ids is None:
            return None
        return np.asarray(self.string_ids, dtype=object)

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def __repr__(self) -> str:
        return (
            f"ItemCatalog(num_items={self.num_items}, dim={self.dim}, "
            f"normalization={self.normalizer.kind!r}, source={self.source})"
        )

    def summary(self) -> str:
        """One line: items, dim, id type, features, metadata columns, normaliser."""
        id_type = "string (mapped to 0..N-1)" if self.string_ids is not None else "int64"
        features = "none" if self.features is None else f"{self.features.shape[1]}-d"
        meta = ",".join(self.metadata.column_names) if self.metadata is not None else ""
        return (
            f"items={self.num_items} dim={self.dim} ids={id_type} features={features} "
            f"metadata=[{meta}] normalization={self.normalizer.kind} sha256={self.sha256[:12]}"
        )

    def record(self) -> dict[str, Any]:
        """What a run's ``config.toml`` records of its catalog (``[catalog]`` table)."""
        return {
            "path": "" if self.source is None else str(self.source.resolve()),
            "num_items": self.num_items,
            "dim": self.dim,
            "ids": "string" if self.string_ids is not None else "int64",
            "id_col": str(self.read_options.get("id_col", "item_id")),
            "embedding_cols": list(self.read_options.get("embedding_cols", [])),
            "normalization": self.normalizer.kind,
            "sha256": self.sha256,
        }

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def read(
        cls,
        path: str | os.PathLike,
        *,
        embedding_cols: list[str] | str | None = None,
        normalization: str = "minmax",
        expected_dim: int | None = None,
        id_col: str | None = None,
    ) -> ItemCatalog:
        """Read and validate ``items.parquet`` (docs/catalog.md); errors name file, column, row.

        ``embedding_cols``: numeric columns forming the embedding, each a name or a glob
        (``emb_*``; see :func:`expand_embedding_cols`). ``id_col``: the id column (default
        ``item_id``). ``expected_dim`` (optional) rejects embeddings of another dimension.
        """
        import pyarrow.parquet as pq

        _check_choice("normalization", normalization, NORMALIZATIONS)
        path = Path(path)
        if not path.exists():
            raise CatalogError(f"{path}: no such file")
        if path.is_dir():
            raise CatalogError(f"{path}: is a directory, expected a Parquet file")
        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CatalogError(f"{path}: not a readable Parquet file ({reason})") from None
        return cls.from_table(
            table,
            embedding_cols=embedding_cols,
            normalization=normalization,
            expected_dim=expected_dim,
            source=path,
            id_col=id_col,
        )

    @classmethod
    def from_table(
        cls,
        table: pa.Table,
        *,
        embedding_cols: list[str] | str | None = None,
        normalization: str = "minmax",
        expected_dim: int | None = None,
        source: str | os.PathLike | None = None,
        id_col: str | None = None,
    ) -> ItemCatalog:
        """Validate an in-memory table with the ``items.parquet`` schema (see ``read``)."""
        _check_choice("normalization", normalization, NORMALIZATIONS)
        name = str(source) if source is not None else "<table>"
        id_col = id_col or "item_id"
        if table.num_rows == 0:
            raise CatalogError(f"{name}: table is empty (0 rows)")
        columns = table.column_names
        if id_col not in columns:
            hint = "" if id_col != "item_id" else "; or name the id column with --id-col"
            raise CatalogError(f"{name}: missing column {id_col!r} (columns: "
                               f"{', '.join(columns)}{hint})")
        item_ids, string_ids = _read_ids(name, table.column(id_col), id_col)
        embedding_cols = expand_embedding_cols(name, columns, embedding_cols)
        if id_col in embedding_cols:
            raise CatalogError(f"{name}: embedding_cols name the id column {id_col!r}")

        if embedding_cols:
            for col in embedding_cols:
                if col not in columns:
                    raise CatalogError(f"{name}: missing column {col!r} (named by embedding_cols)")
            embeddings = np.stack(
                [_read_scalar_column(name, col, table.column(col)) for col in embedding_cols],
                axis=1,
            )
            if expected_dim is not None and embeddings.shape[1] != expected_dim:
                raise CatalogError(
                    f"{name}: embedding_cols name {embeddings.shape[1]} columns, "
                    f"expected {expected_dim}"
                )
            used = {id_col, *embedding_cols}
        else:
            if "embedding" not in columns:
                raise CatalogError(
                    f"{name}: missing column 'embedding' (columns: {', '.join(columns)}; "
                    "or name numeric columns with embedding_cols)"
                )
            embeddings = _read_list_column(name, "embedding", table.column("embedding"),
                                           expected_dim)
            used = {id_col, "embedding"}

        features = None
        if "features" in columns and "features" not in used:
            features = _read_list_column(name, "features", table.column("features"), None)
            used.add("features")
        rest = [c for c in columns if c not in used]
        metadata = table.select(rest) if rest else None
        return cls(
            item_ids=item_ids,
            embeddings=embeddings,
            normalizer=Normalizer.fit(embeddings, normalization),
            features=features,
            string_ids=string_ids,
            metadata=metadata,
            source=None if source is None else Path(source),
            read_options={"id_col": id_col, "embedding_cols": list(embedding_cols)},
        )

    @classmethod
    def from_arrays(
        cls,
        embeddings: np.ndarray,
        *,
        item_ids: np.ndarray | None = None,
        features: np.ndarray | None = None,
        normalization: str = "none",
    ) -> ItemCatalog:
        """A catalog from arrays: ``embeddings`` (N, D); ids default to 0..N-1."""
        _check_choice("normalization", normalization, NORMALIZATIONS)
        embeddings = np.asarray(embeddings, dtype=np.float32)
        if embeddings.ndim != 2 or embeddings.shape[0] == 0 or embeddings.shape[1] == 0:
            raise CatalogError(
                f"embeddings: expected a non-empty (N, D) array, got shape {embeddings.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(embeddings).all(axis=1))
        if len(bad):
            raise CatalogError(f"embeddings: row {bad[0]} has a non-finite value")
        n = embeddings.shape[0]
        if item_ids is None:
            item_ids = np.arange(n, dtype=np.int64)
        item_ids = np.asarray(item_ids)
        if item_ids.shape != (n,) or not np.issubdtype(item_ids.dtype, np.integer):
            raise CatalogError(f"item_ids: expected ({n},) integers, got {item_ids.shape} "
                               f"{item_ids.dtype}")
        _check_ids("item_ids", item_ids.astype(np.int64))
        if features is not None:
            features = np.asarray(features, dtype=np.float32)
            if features.ndim != 2 or features.shape[0] != n:
                raise CatalogError(f"features: expected ({n}, F), got {features.shape}")
        return cls(
            item_ids=item_ids,
            embeddings=embeddings,
            normalizer=Normalizer.fit(embeddings, normalization),
            features=features,
        )

    # -- output / lookups ---------------------------------------------------------------------

    def to_table(self) -> pa.Table:
        """The catalog as an ``items.parquet`` table (raw embeddings, metadata kept)."""
        if self.string_ids is not None:
            ids = pa.array(self.string_ids, type=pa.string())
        else:
            ids = pa.array(self.item_ids, type=pa.int64())
        columns = {"item_id": ids, "embedding": _fixed_size_list(self.embeddings)}
        if self.features is not None:
            columns["features"] = _fixed_size_list(self.features)
        table = pa.table(columns)
        if self.metadata is not None:
            for name in self.metadata.column_names:
                table = table.append_column(name, self.metadata.column(name))
        return table

    def write(self, path: str | os.PathLike) -> None:
        """Atomic Parquet write of ``to_table()``."""
        write_table(self.to_table(), path)

    def positions(self, item_ids: np.ndarray) -> np.ndarray:
        """Item ids (any shape) -> row positions (same shape); ``-1`` stays ``-1``.

        ``CatalogError`` for ids that are not in the catalog.
        """
        ids = np.asarray(item_ids, dtype=np.int64)
        missing = ids == -1
        if self._identity_ids:
            out = ids.copy()
            unknown = (~missing) & ((ids < 0) | (ids >= self.num_items))
        else:
            if self._sorted_order is None:
                self._sorted_order = np.argsort(self.item_ids, kind="stable")
            sorted_ids = self.item_ids[self._sorted_order]
            where = np.searchsorted(sorted_ids, ids)
            where = np.minimum(where, self.num_items - 1)
            out = self._sorted_order[where]
            unknown = (~missing) & (sorted_ids[where] != ids)
        if unknown.any():
            raise CatalogError(f"item id {ids[unknown].flat[0].item()} is not in the catalog")
        out[missing] = -1
        return out

    def display_ids(self, positions: np.ndarray) -> list:
        """User-facing ids (original strings where the file had them) of row positions."""
        positions = np.asarray(positions, dtype=np.int64).ravel()
        if self.string_ids is not None:
            return [self.string_ids[p] if p >= 0 else None for p in positions]
        return [int(self.item_ids[p]) if p >= 0 else None for p in positions]

    def build_index(self, kind: str = "auto", *, metric: str = "l2", **params: Any) -> ItemIndex:
        """A faiss index over ``representations`` with ``item_ids`` as faiss ids."""
        return ItemIndex.build(
            self.representations,
            item_ids=self.item_ids,
            kind=kind,
            metric=metric,
            catalog_sha256=self.sha256,
            normalization=self.normalizer.to_dict(),
            **params,
        )


def write_table(table: pa.Table, path: str | os.PathLike) -> None:
    """Atomic Parquet write (temporary file beside ``path``, then rename)."""
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _fixed_size_list(x: np.ndarray) -> pa.FixedSizeListArray:
    # From one flat float32 buffer: no per-row Python objects.
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def expand_embedding_cols(name: str, columns: list[str],
                          spec: list[str] | str | None) -> list[str]:
    """The embedding columns named by ``spec``: a list (or comma-separated string) of column
    names and globs (``emb_*``, ``f[0-9]*``), each glob expanded to the matching columns in
    the file's column order. CatalogError for a name or glob that matches no column."""
    if spec is None:
        return []
    entries = parse_embedding_cols(spec)
    out: list[str] = []
    for entry in entries:
        if any(ch in entry for ch in "*?["):
            matched = [c for c in columns if fnmatch.fnmatchcase(c, entry)]
            if not matched:
                raise CatalogError(f"{name}: embedding_cols {entry!r} matches no column "
                                   f"(columns: {', '.join(columns)})")
        elif entry not in columns:
            raise CatalogError(f"{name}: missing column {entry!r} (named by embedding_cols)")
        else:
            matched = [entry]
        out.extend(c for c in matched if c not in out)
    return out


def parse_embedding_cols(spec: list[str] | tuple[str, ...] | str) -> list[str]:
    """``"a,b"`` / ``"emb_*"`` / ``["a", "b"]`` -> the list of names and globs."""
    if isinstance(spec, str):
        entries = [part.strip() for part in spec.split(",")]
    elif isinstance(spec, list | tuple) and all(isinstance(e, str) for e in spec):
        entries = [str(e).strip() for e in spec]
    else:
        raise UsageError(f"embedding_cols {spec!r}: expected column names or globs")
    entries = [e for e in entries if e]
    if not entries and spec:
        raise UsageError(f"embedding_cols {spec!r} names no columns")
    return entries


def _read_ids(name: str, column: pa.ChunkedArray,
              id_col: str = "item_id") -> tuple[np.ndarray, list[str] | None]:
    array = column.combine_chunks()
    kind = array.type
    label = f"{name}: column {id_col!r}"
    if array.null_count:
        raise CatalogError(f"{label} row {_first(_nulls(array))} is null")
    if pa.types.is_string(kind) or pa.types.is_large_string(kind):
        strings = np.asarray(array.to_numpy(zero_copy_only=False), dtype=np.str_)
        _check_duplicates(label, strings)
        return np.arange(len(strings), dtype=np.int64), strings.tolist()
    if not pa.types.is_integer(kind):
        raise CatalogError(f"{label} has type {kind}, expected int64 or string")
    ids = array.to_numpy(zero_copy_only=False)
    if pa.types.is_uint64(kind) and (ids > np.iinfo(np.int64).max).any():
        row = _first(ids > np.iinfo(np.int64).max)
        raise CatalogError(f"{label} row {row} has id {ids[row].item()} > int64 max")
    ids = ids.astype(np.int64)
    _check_ids(label, ids)
    return ids, None


def _check_ids(where: str, ids: np.ndarray) -> None:
    if (ids < 0).any():
        row = _first(ids < 0)
        raise CatalogError(
            f"{where} row {row} has negative id {ids[row].item()} (ids must be >= 0; faiss uses -1 "
            "for 'no result')"
        )
    _check_duplicates(where, ids)


def _check_duplicates(label: str, ids: np.ndarray) -> None:
    order = np.argsort(ids, kind="stable")  # equal ids keep row order
    sorted_ids = ids[order]
    dup = sorted_ids[1:] == sorted_ids[:-1]
    if dup.any():
        later_rows = order[1:][dup]
        row = int(later_rows.min())
        first = int(np.flatnonzero(ids == ids[row])[0])
        raise CatalogError(f"{label} row {row} duplicates id {ids[row].item()!r} of row {first}")


def _nulls(array: pa.Array) -> np.ndarray:
    return np.asarray(array.is_null().to_numpy(zero_copy_only=False), dtype=bool)


def _is_numeric(kind: pa.DataType) -> bool:
    return pa.types.is_integer(kind) or pa.types.is_floating(kind)


def _read_list_column(
    name: str, col: str, column: pa.ChunkedArray, expected_dim: int | None
) -> np.ndarray:
    """A list / fixed-size-list column of numbers -> (N, D) float32, validated."""
    array = column.combine_chunks()
    kind = array.type
    is_list = (
        pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind) or pa.types.is_large_list(kind)
    )
    if not is_list:
        raise CatalogError(
            f"{name}: column {col!r} has type {kind}, expected fixed_size_list<float32>[D] or "
            "list<float> (or name D numeric columns with --embedding-cols)"
        )
    if array.null_count:
        raise CatalogError(f"{name}: column {col!r} row {_first(_nulls(array))} is null")
    import pyarrow.compute as pc

    lengths = np.asarray(pc.list_value_length(array).to_numpy(zero_copy_only=False), np.int64)
    if not _is_numeric(kind.value_type):
        row = _first(lengths > 0) if (lengths > 0).any() else 0
        raise CatalogError(
            f"{name}: column {col!r} row {row} has non-numeric values ({kind.value_type}), "
            "expected float"
        )
    if expected_dim is not None:
        dim = int(expected_dim)
    else:
        # The most common length is "the" dimension, so the odd row out is the one reported.
        values, counts = np.unique(lengths, return_counts=True)
        dim = int(values[np.argmax(counts)])
    if (lengths != dim).any():
        row = _first(lengths != dim)
        raise CatalogError(
            f"{name}: column {col!r} row {row} has {lengths[row]} values, expected {dim}"
        )
    if dim == 0:
        raise CatalogError(f"{name}: column {col!r} row 0 has 0 values, expected at least 1")
    flat = array.flatten()  # respects offsets / slicing
    if flat.null_count:
        raise CatalogError(
            f"{name}: column {col!r} row {_first(_nulls(flat)) // dim} has a null value"
        )
    x = np.asarray(flat.to_numpy(zero_copy_only=False)).reshape(len(array), dim)
    with np.errstate(over="ignore"):  # float64 beyond float32 range becomes inf: reported below
        x = x.astype(np.float32)
    finite = np.isfinite(x)
    if not finite.all():
        row = _first(~finite.all(axis=1))
        pos = _first(~finite[row])
        raise CatalogError(
            f"{name}: column {col!r} row {row} has a non-finite value ({x[row, pos].item()}) at "
            f"position {pos}"
        )
    return x


def _read_scalar_column(name: str, col: str, column: pa.ChunkedArray) -> np.ndarray:
    """One numeric column (an ``embedding_cols`` entry) -> (N,) float32, validated."""
    array = column.combine_chunks()
    if not _is_numeric(array.type):
        sample = array[0].as_py() if len(array) else None
        raise CatalogError(
            f"{name}: column {col!r} row 0 has non-numeric value {sample!r} (type {array.type}), "
            "expected a number"
        )
    if array.null_count:
        raise CatalogError(f"{name}: column {col!r} row {_first(_nulls(array))} is null")
    with np.errstate(over="ignore"):
        x = np.asarray(array.to_numpy(zero_copy_only=False)).astype(np.float32)
    if not np.isfinite(x).all():
        row = _first(~np.isfinite(x))
        raise CatalogError(
            f"{name}: column {col!r} row {row} has a non-finite value ({x[row].item()})"
        )
    return x


# ----------------------------------------------------------------------------- synthesis


def nonlinear_item_features(
    representations: np.ndarray, *, seed: int, out_dim: int | None = None, hidden: int = 64
) -> np.ndarray:
    """A fixed random non-linear map ``f = g(c)`` of item representations, in (-1, 1).

    ``c`` (N, D) is standardised with its own per-dimension statistics (so any
    affine normalisation of ``c`` gives the same ``f``), passed through a random
    2-layer tanh MLP seeded by ``seed``, standardised again and squashed with
    ``tanh(0.8 z)``. Returns (N, out_dim) float32 (``out_dim`` defaults to D).
    RecSim uses it for its ``nonlinear`` complexity; ``synthesize_catalog`` for
    the ``features`` column.
    """
    c = np.asarray(representations, dtype=np.float64)  # (N, D)
    dim = c.shape[1]
    out_dim = dim if out_dim is None else int(out_dim)
    rng = np.random.default_rng([seed, 7919])  # independent of any item-generation stream
    c_std = (c - c.mean(axis=0)) / np.maximum(c.std(axis=0), 1e-6)
    w1 = rng.normal(0.0, 1.5 / np.sqrt(dim), size=(dim, hidden))
    b1 = rng.normal(0.0, 0.5, size=hidden)
    w2 = rng.normal(0.0, 1.0 / np.sqrt(hidden), size=(hidden, out_dim))
    z = np.tanh(c_std @ w1 + b1) @ w2  # (N, out_dim)
    z = (z - z.mean(axis=0)) / np.maximum(z.std(axis=0), 1e-6)
    return np.tanh(0.8 * z).astype(np.float32)


def synthesize_catalog(
    num_items: int,
    dim: int,
    *,
    seed: int = 0,
    num_categories: int = 20,
    num_subcategories: int = 5,
    feature_dim: int | None = None,
) -> pa.Table:
    """A generated ``items.parquet`` table: a category / sub-category Gaussian mixture.

    Columns: ``item_id`` (0..N-1), ``embedding`` (D), ``features`` (``feature_dim``, default D:
    the "true" attributes, a noisy view of the same sub-category structure through their own
    centres), ``category``, ``subcategory`` (global id ``category * num_subcategories + s``)
    and ``popularity`` (heavy-tailed, in (0, 1]). Deterministic by ``seed``.
    """
    if num_items <= 0 or dim <= 0 or num_categories <= 0 or num_subcategories <= 0:
        raise UsageError(
            f"synthesize_catalog: num_items={num_items}, dim={dim}, "
            f"num_categories={num_categories}, num_subcategories={num_subcategories} must be > 0"
        )
    feature_dim = dim if feature_dim is None else int(feature_dim)
    if feature_dim <= 0:
        raise UsageError(f"synthesize_catalog: feature_dim={feature_dim} must be > 0")
    rng = np.random.default_rng(seed)
    num_sub = num_categories * num_subcategories
    # Uneven category sizes, as in real catalogs.
    category_weights = rng.dirichlet(np.full(num_categories, 2.0))
    sub_weights = rng.dirichlet(np.full(num_subcategories, 2.0), size=num_categories)
    category = rng.choice(num_categories, size=num_items, p=category_weights)  # (N,)
    # Sub-category within its category: inverse-CDF draw, vectorised over items.
    cdf = np.cumsum(sub_weights, axis=1)  # (C, S)
    u = rng.random(num_items)
    local = (u[:, None] > cdf[category]).sum(axis=1).clip(0, num_subcategories - 1)
    subcategory = category * num_subcategories + local  # (N,)

    category_centres = rng.standard_normal((num_categories, dim), dtype=np.float32)
    sub_offsets = 0.5 * rng.standard_normal((num_sub, dim), dtype=np.float32)
    sub_centres = category_centres[np.arange(num_sub) // num_subcategories] + sub_offsets
    embeddings = sub_centres[subcategory]  # (N, D)
    embeddings += 0.25 * rng.standard_normal((num_items, dim), dtype=np.float32)

    # True attributes: a fixed non-linear function of the embedding (RecSim's
    # "complexity"), so a simulator's users respond to something the agent can
    # learn from the representation, but not by nearest-neighbour matching.
    features = nonlinear_item_features(embeddings, seed=seed, out_dim=feature_dim)

    popularity = rng.lognormal(0.0, 1.0, size=num_items)
    popularity = (popularity / popularity.max()).astype(np.float32)
    return pa.table(
        {
            "item_id": pa.array(np.arange(num_items, dtype=np.int64)),
            "embedding": _fixed_size_list(embeddings),
            "features": _fixed_size_list(features),
            "category": pa.array(category.astype(np.int32)),
            "subcategory": pa.array(subcategory.astype(np.int32)),
            "popularity": pa.array(popularity),
        }
    )


def sample_queries(
    representations: np.ndarray, num_queries: int, *, noise: float = 0.1, seed: int = 0
) -> np.ndarray:
    """Realistic queries: random catalog rows plus Gaussian noise of ``noise`` x per-dim std.

    (num_queries, D) float32, deterministic by ``seed``.
    """
    x = np.asarray(representations, dtype=np.float32)
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(x), size=num_queries)
    scale = noise * x.std(axis=0)  # (D,)
    queries = x[rows] + scale * rng.standard_normal((num_queries, x.shape[1]), dtype=np.float32)
    return queries.astype(np.float32)


# ----------------------------------------------------------------------------- index


@contextlib.contextmanager
def faiss_threads(num_threads: int | None) -> Iterator[None]:
    """Temporarily run faiss with ``num_threads`` OpenMP threads (``None``: all cores)."""
    import faiss

    previous = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(max(1, num_threads or os.cpu_count() or 1))
    try:
        yield
    finally:
        faiss.omp_set_num_threads(previous)


def default_ivf_nlist(count: int) -> int:
    """``~4 sqrt(N)`` inverted lists, at most N/8 so every list gets training points."""
    return int(max(1, min(round(4 * math.sqrt(count)), count // 8)))


def default_ivf_nprobe(nlist: int) -> int:
    """Lists probed per query: ~nlist/64 (>= 8) keeps recall@1 >= 0.95 on clustered data."""
    return int(min(nlist, max(8, math.ceil(nlist / 64))))


def trained_ivf_flat(x: np.ndarray, nlist: int, *, metric: str = "l2", seed: int = 0) -> Any:
    """An empty ``IndexIVFFlat`` with ``nlist`` lists, its coarse quantizer trained on ``x``
    (N, D) float32 (k-means on a sample of ~64 points per list: plenty, and fast at 1M)."""
    import faiss

    count, dim = x.shape
    faiss_metric = faiss.METRIC_L2 if metric == "l2" else faiss.METRIC_INNER_PRODUCT
    quantizer = faiss.IndexFlatL2(dim) if metric == "l2" else faiss.IndexFlatIP(dim)
    index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss_metric)
    index.own_fields = True
    quantizer.this.disown()  # the IVF index owns (and frees) its quantizer
    train_size = min(count, IVF_TRAIN_POINTS_PER_LIST * nlist)
    rows = np.random.default_rng(seed).choice(count, train_size, replace=False)
    index.cp.seed = seed
    index.train(x[np.sort(rows)])
    return index


def resolve_index_kind(kind: str, num_items: int) -> str:
    """``auto`` -> ``flat`` below ``AUTO_FLAT_MAX_ITEMS`` items, else ``hnsw``; other kinds
    as they are."""
    if kind == "auto":
        return "flat" if num_items < AUTO_FLAT_MAX_ITEMS else "hnsw"
    return kind


class ItemIndex:
    """A faiss index over catalog representations; faiss ids are the catalog's item ids."""

    def __init__(
        self,
        index: Any,
        *,
        kind: str,
        metric: str,
        params: dict,
        catalog_sha256: str,
        normalization: dict | None = None,
        build_seconds: float | None = None,
    ) -> None:
        import faiss

        self.index = index
        self.kind = kind
        self.metric = metric
        self.params = dict(params)
        self.dim = int(index.d)
        self.count = int(index.ntotal)
        self.catalog_sha256 = catalog_sha256
        self.normalization = normalization or Normalizer("none").to_dict()
        self.build_seconds = build_seconds
        # With an id map the inner index holds sequential labels == row positions.
        self._has_id_map = isinstance(index, faiss.IndexIDMap | faiss.IndexIDMap2)
        self._inner = faiss.downcast_index(index.index) if self._has_id_map else index
        if self.params:
            self.set_search_params(
                **{k: v for k, v in self.params.items() if k in ("efSearch", "nprobe")}
            )

    def __repr__(self) -> str:
        return (
            f"ItemIndex(kind={self.kind!r}, metric={self.metric!r}, count={self.count}, "
            f"dim={self.dim}, params={self.params})"
        )

    @property
    def normalizer(self) -> Normalizer:
        """The normalisation of the catalog the index was built over (apply it to raw queries)."""
        return Normalizer.from_dict(self.normalization)

    @classmethod
    def build(
        cls,
        representations: np.ndarray,
        *,
        item_ids: np.ndarray | None = None,
        kind: str = "auto",
        metric: str = "l2",
        catalog_sha256: str = "",
        normalization: dict | None = None,
        num_threads: int | None = None,
        seed: int = 0,
        id_map: bool = False,
        **params: Any,
    ) -> ItemIndex:
        """Build over ``representations`` (N, D); builds use all cores unless ``num_threads``.

        ``params``: ``M``, ``efConstruction``, ``efSearch`` (hnsw); ``nlist``, ``nprobe`` (ivf).
        Ids: without ``item_ids`` (or with ``0..N-1``) faiss ids are row positions; other ids
        go into an ``IndexIDMap2``. ``id_map=True`` is what a model bundle needs (faiss ids
        = item ids, removable by id): flat and hnsw always in the id map, IVF with the ids
        in its own inverted lists (an id map over IVF could not remove items: IVF does not
        renumber the rows an id map relies on); ``search_positions`` is then not offered.
        """
        import faiss

        _check_choice("index kind", kind, INDEX_KINDS)
        _check_choice("metric", metric, METRICS)
        x = np.ascontiguousarray(representations, dtype=np.float32)  # (N, D)
        count, dim = x.shape
        kind = resolve_index_kind(kind, count)
        allowed = {"flat": set(), "hnsw": {"M", "efConstruction", "efSearch"},
                   "ivf": {"nlist", "nprobe"}}[kind]
        unknown = set(params) - allowed
        if unknown:
            raise UsageError(
                f"index kind {kind!r} has no parameter(s) {', '.join(sorted(unknown))} "
                f"(allowed: {', '.join(sorted(allowed)) or 'none'})"
            )
        faiss_metric = faiss.METRIC_L2 if metric == "l2" else faiss.METRIC_INNER_PRODUCT
        start = time.perf_counter()
        with faiss_threads(num_threads):
            if kind == "flat":
                index = faiss.IndexFlatL2(dim) if metric == "l2" else faiss.IndexFlatIP(dim)
                resolved: dict = {}
            elif kind == "hnsw":
                resolved = {**HNSW_DEFAULTS, **params}
                index = faiss.IndexHNSWFlat(dim, int(resolved["M"]), faiss_metric)
                index.hnsw.efConstruction = int(resolved["efConstruction"])
            else:
                nlist = int(params.get("nlist", default_ivf_nlist(count)))
                if not 1 <= nlist <= count:
                    raise UsageError(f"ivf nlist={nlist} must be in 1..{count} (the item count)")
                resolved = {"nlist": nlist, "nprobe": int(params.get("nprobe",
                                                                     default_ivf_nprobe(nlist)))}
                index = trained_ivf_flat(x, nlist, metric=metric, seed=seed)
            identity = item_ids is None or np.array_equal(item_ids, np.arange(count))
            ids = np.arange(count, dtype=np.int64) if item_ids is None else np.ascontiguousarray(
                item_ids, dtype=np.int64)
            if id_map and kind == "ivf":
                index.add_with_ids(x, ids)  # IVF keeps the ids in its inverted lists
            elif identity and not id_map:
                index.add(x)
            else:
                index = faiss.IndexIDMap2(index)
                index.add_with_ids(x, ids)
        seconds = time.perf_counter() - start
        return cls(
            index,
            kind=kind,
            metric=metric,
            params=resolved,
            catalog_sha256=catalog_sha256,
            normalization=normalization,
            build_seconds=seconds,
        )

    def set_search_params(self, **params: Any) -> None:
        """``efSearch`` (hnsw) / ``nprobe`` (ivf); recorded in ``params`` and the manifest."""
        import faiss

        for key, value in params.items():
            if key == "efSearch" and self.kind == "hnsw":
                self._inner.hnsw.efSearch = int(value)
            elif key == "nprobe" and self.kind == "ivf":
                faiss.extract_index_ivf(self._inner).nprobe = int(value)
            else:
                raise UsageError(f"index kind {self.kind!r} has no search parameter {key!r}")
            self.params[key] = int(value)

    def _prepare(self, queries: np.ndarray, n: int) -> tuple[np.ndarray, tuple[int, ...]]:
        q = np.asarray(queries, dtype=np.float32)
        if q.ndim == 0 or q.shape[-1] != self.dim:
            raise UsageError(f"queries have shape {q.shape}, expected (..., {self.dim})")
        if n < 1:
            raise UsageError(f"n={n} must be >= 1")
        if not np.isfinite(q).all():
            raise UsageError("queries contain NaN or inf")
        return np.ascontiguousarray(q.reshape(-1, self.dim)), q.shape[:-1]

    def search(self, queries: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Queries (..., D) in representation space -> ``D, I`` (..., n); I are item ids."""
        flat, batch_shape = self._prepare(queries, n)
        distances, ids = self.index.search(flat, n)  # (B*k, n) each
        return distances.reshape(*batch_shape, n), ids.reshape(*batch_shape, n)

    def search_positions(self, queries: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """As ``search`` but I are catalog row positions (the agents' action indices)."""
        flat, batch_shape = self._prepare(queries, n)
        # The inner index's labels are the insertion order, i.e. row positions: no id lookup
        # (and without an id map, ids == positions already).
        distances, positions = self._inner.search(flat, n)
        return distances.reshape(*batch_shape, n), positions.reshape(*batch_shape, n)

    # -- persistence --------------------------------------------------------------------------

    def manifest(self) -> dict:
        """The ``manifest.json`` record of the index (kind, params, counts, catalog hash)."""
        import faiss

        return {
            "format_version": INDEX_FORMAT_VERSION,
            "dimension": self.dim,
            "count": self.count,
            "metric": self.metric,
            "kind": self.kind,
            "parameters": self.params,
            "normalization": self.normalization,
            "catalog_sha256": self.catalog_sha256,
            "id_map": self._has_id_map,
            "faiss_version": faiss.__version__,
            "build_seconds": self.build_seconds,
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def save(self, directory: str | os.PathLike) -> None:
        """Write ``index.faiss`` and ``manifest.json`` (each atomically) into ``directory``."""
        import faiss

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with atomic_path(directory / "index.faiss") as tmp:
            faiss.write_index(self.index, str(tmp))
        atomic_write_json(directory / "manifest.json", self.manifest())

    @classmethod
    def load(cls, directory: str | os.PathLike, catalog: ItemCatalog | None = None) -> ItemIndex:
        """Read a saved index; ``CatalogError`` if it is incomplete or built for another catalog."""
        import faiss

        directory = Path(directory)
        manifest_path = directory / "manifest.json"
        index_path = directory / "index.faiss"
        if not directory.is_dir():
            raise CatalogError(f"{directory}: no such index directory")
        for required in (manifest_path, index_path):
            if not required.exists():
                raise CatalogError(f"{directory}: missing {required.name}")
        try:
            manifest = json.loads(manifest_path.read_text())
            fields = {k: manifest[k] for k in ("dimension", "count", "metric", "kind",
                                               "catalog_sha256")}
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise CatalogError(f"{manifest_path}: not a valid index manifest ({exc})") from None
        try:
            index = faiss.read_index(str(index_path))
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else "read failed"
            raise CatalogError(f"{index_path}: not a readable faiss index ({first})") from None
        if index.d != fields["dimension"] or index.ntotal != fields["count"]:
            raise CatalogError(
                f"{index_path}: holds {index.ntotal} x {index.d} vectors, manifest says "
                f"{fields['count']} x {fields['dimension']}"
            )
        loaded = cls(
            index,
            kind=fields["kind"],
            metric=fields["metric"],
            params=manifest.get("parameters", {}),
            catalog_sha256=fields["catalog_sha256"],
            normalization=manifest.get("normalization"),
            build_seconds=manifest.get("build_seconds"),
        )
        if catalog is not None:
            loaded.check_catalog(catalog, directory)
        return loaded

    def check_catalog(self, catalog: ItemCatalog, where: str | os.PathLike = "index") -> None:
        """``CatalogError`` unless this index was built over ``catalog`` (content, normaliser)."""
        if catalog.sha256 != self.catalog_sha256:
            raise CatalogError(
                f"{where}: index was built for catalog sha256 {self.catalog_sha256[:12]}, but "
                f"{catalog.source or 'the catalog'} has sha256 {catalog.sha256[:12]} "
                "(rebuild the index)"
            )
        built_with = self.normalization.get("kind")
        if built_with != catalog.normalizer.kind:
            raise CatalogError(
                f"{where}: index was built with normalization {built_with!r}, "
                f"catalog read with {catalog.normalizer.kind!r}"
            )


def recall_at(index: ItemIndex, exact: ItemIndex, queries: np.ndarray, n: int = 1) -> float:
    """Recall@n of ``index`` against exact search ``exact`` over the same items.

    Tie-tolerant: a returned item counts when its distance is within the exact n-th
    distance (faiss flat-storage indexes return exact distances), so equidistant items
    are not misses.
    """
    q = np.asarray(queries, dtype=np.float32).reshape(-1, exact.dim)
    approx_d, approx_i = index.search(q, n)  # (Q, n)
    exact_d, exact_i = exact.search(q, n)
    return recall_of_results(approx_d, approx_i, exact_d, exact_i, q, metric=exact.metric)


def recall_of_results(
    approx_d: np.ndarray,
    approx_i: np.ndarray,
    exact_d: np.ndarray,
    exact_i: np.ndarray,
    queries: np.ndarray,
    *,
    metric: str = "l2",
) -> float:
    """``recall_at`` from precomputed results (all (Q, n)): reuse one exact ground truth."""
    n = exact_i.shape[-1]
    q = np.asarray(queries, dtype=np.float32).reshape(-1, np.shape(queries)[-1])
    approx_d = approx_d.reshape(-1, n).astype(np.float64)
    approx_i = approx_i.reshape(-1, n)
    exact_i = exact_i.reshape(-1, n)
    bound = exact_d.reshape(-1, n)[:, -1:].astype(np.float64)  # (Q, 1) n-th exact distance
    # Float32 distance kernels differ (BLAS ||q||^2 + ||x||^2 - 2 q.x vs direct sums) by a
    # few ulps of the norms, so the tolerance scales with them.
    sq_norms = np.einsum("ij,ij->i", q, q).astype(np.float64)[:, None]  # (Q, 1)
    tol = 1e-5 * (np.abs(bound) + sq_norms) + 1e-6
    within = approx_d <= bound + tol if metric == "l2" else approx_d >= bound - tol
    same_id = (approx_i[:, :, None] == exact_i[:, None, :]).any(axis=2)  # (Q, n)
    hits = (within | same_id) & (approx_i >= 0)
    return float(hits.sum(axis=1).clip(max=n).mean() / n)

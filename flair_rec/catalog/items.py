"""``ItemCatalog``: reading and validating ``items.parquet``, writing catalogs."""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from flair_rec.catalog.constants import NORMALIZATIONS, check_choice
from flair_rec.catalog.index import ItemIndex
from flair_rec.catalog.normalize import Normalizer
from flair_rec.errors import CatalogError, UsageError
from flair_rec.id_map import IdMap
from flair_rec.utils import atomic_path, sha256_arrays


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
        with np.errstate(over="ignore", invalid="ignore"):  # reported below, naming the row
            self.representations = np.ascontiguousarray(normalizer.transform(self.embeddings))
        _check_representations(self.representations, self.embeddings, normalizer.kind,
                               "<table>" if source is None else str(source))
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
        self.id_map = IdMap(self.item_ids)  # item id <-> row position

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

        check_choice("normalization", normalization, NORMALIZATIONS)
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
        check_choice("normalization", normalization, NORMALIZATIONS)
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
        check_choice("normalization", normalization, NORMALIZATIONS)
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
        columns = {"item_id": ids, "embedding": fixed_size_list(self.embeddings)}
        if self.features is not None:
            columns["features"] = fixed_size_list(self.features)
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
        out, known = self.id_map.find(ids)
        unknown = ~missing & ~known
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


def _check_representations(representations: np.ndarray, embeddings: np.ndarray, kind: str,
                           name: str) -> None:
    """Finite embeddings can still overflow float32 once normalised (a min-max span of
    values near +-3e38 is infinite) or in faiss's squared distances: refuse them, naming the
    row, rather than index NaN."""
    _refuse_non_finite(representations, lambda row, pos: (
        f"{name}: embedding row {row} becomes {representations[row, pos].item()} at "
        f"position {pos} under {kind} normalisation (raw value "
        f"{embeddings[row, pos].item():.4g}: values this large overflow float32); "
        "rescale the embeddings"))
    with np.errstate(over="ignore"):
        squared = np.einsum("ij,ij->i", representations, representations)  # (N,) float32
    if not np.isfinite(squared).all():
        row = _first(~np.isfinite(squared))
        raise CatalogError(
            f"{name}: embedding row {row} has values up to "
            f"{np.abs(representations[row]).max().item():.4g} after {kind} normalisation: its "
            "squared norm overflows float32, so faiss distances to it would be infinite; "
            "rescale the embeddings or normalise them (--normalization minmax)")


def write_table(table: pa.Table, path: str | os.PathLike) -> None:
    """Atomic Parquet write (temporary file beside ``path``, then rename)."""
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def check_parquet_target(out: str | os.PathLike, *, overwrite: bool) -> None:
    """Refuse a Parquet ``--out`` that must not be written (as ``export --out`` is checked):
    an existing file without ``overwrite``; with it, anything but a Parquet file (a
    manifest, a bundle part). A folder is left to the writer (``is a directory``)."""
    out = Path(out)
    if not out.exists() or out.is_dir():
        return
    if not overwrite:
        raise CatalogError(f"--out {out}: already exists (pass --overwrite to replace a "
                           f"Parquet file)")
    try:
        with open(out, "rb") as handle:
            magic = handle.read(4)
    except OSError as exc:
        raise CatalogError(f"--out {out}: cannot be read ({exc.strerror})") from None
    if magic != b"PAR1" or not out.is_file():
        raise CatalogError(f"--out {out}: is not a Parquet file; --overwrite replaces only a "
                           f"Parquet file")


def fixed_size_list(x: np.ndarray) -> pa.FixedSizeListArray:
    # From one flat float32 buffer: no per-row Python objects.
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _refuse_non_finite(x: np.ndarray, message: Callable[[int, int], str]) -> None:
    """CatalogError with ``message(row, position)`` of the first NaN or infinity of ``x``
    (N, D), if it holds one."""
    finite = np.isfinite(x)
    if finite.all():
        return
    row = _first(~finite.all(axis=1))
    raise CatalogError(message(row, _first(~finite[row])))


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
    if pa.types.is_dictionary(array.type):  # pandas categories, Spark: the values it encodes
        array = array.dictionary_decode()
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
    _refuse_non_finite(x, lambda row, pos: (
        f"{name}: column {col!r} row {row} has a non-finite value ({x[row, pos].item()}) at "
        f"position {pos}"))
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


# the public names, which flair_rec.catalog re-exports
__all__ = ["ItemCatalog", "check_parquet_target", "expand_embedding_cols", "parse_embedding_cols",
           "write_table"]

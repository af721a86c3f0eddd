"""``ItemIndex``: the one faiss index builder (flat, HNSW, IVF; the one ``auto`` rule),
its search, persistence and recall."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flair_rec.catalog.constants import (
    AUTO_FLAT_MAX_ITEMS,
    HNSW_DEFAULTS,
    INDEX_FORMAT_VERSION,
    INDEX_KINDS,
    IVF_TRAIN_POINTS_PER_LIST,
    METRICS,
    check_choice,
)
from flair_rec.catalog.normalize import Normalizer
from flair_rec.errors import CatalogError, UsageError
from flair_rec.threads import faiss_threads
from flair_rec.utils import atomic_write_json


class CatalogFacts(Protocol):
    """What an index checks of the catalog it serves (an ``ItemCatalog``; the index does not
    import it: items.py builds indexes, so the arrow points one way)."""

    sha256: str
    source: Path | None
    normalizer: Normalizer


def default_ivf_nlist(count: int) -> int:
    """``~4 sqrt(N)`` inverted lists, at most N/8 so every list gets training points."""
    return int(max(1, min(round(4 * math.sqrt(count)), count // 8)))


def default_ivf_nprobe(nlist: int) -> int:
    """Lists probed per query: ~nlist/64 (>= 8) keeps recall@1 >= 0.95 on clustered data."""
    return int(min(nlist, max(8, math.ceil(nlist / 64))))


def trained_ivf_flat(x: np.ndarray, nlist: int, *, metric: str = "l2", seed: int = 0) -> Any:
    """An empty ``IndexIVFFlat`` with ``nlist`` lists, its coarse quantizer trained on ``x``
    (N, D) float32 (k-means on a sample of ~64 points per list: plenty, and fast at 1M)."""
    import faiss  # imported on first use: `import flair_rec` stays cheap (no faiss load)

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

        check_choice("index kind", kind, INDEX_KINDS)
        check_choice("metric", metric, METRICS)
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

    def save(self, directory: str | os.PathLike, *, overwrite: bool = False) -> None:
        """Write the index folder ``directory`` (``index.faiss`` and ``manifest.json``): a
        new or empty folder, or with ``overwrite`` an index folder (:func:`check_index_target`).
        Both files are written into a temporary folder that is swapped in whole
        (:mod:`flair_rec.folder_swap`), so a kill leaves the old index or the new one."""
        import faiss

        from flair_rec.folder_swap import new_version, writer_lock

        directory = Path(directory)
        check_index_target(directory, overwrite=overwrite)
        with writer_lock(directory, what="index folder"):
            check_index_target(directory, overwrite=overwrite)
            with new_version(directory) as tmp:
                faiss.write_index(self.index, str(tmp / INDEX_FILE))
                atomic_write_json(tmp / MANIFEST_FILE, self.manifest())

    @classmethod
    def load(cls, directory: str | os.PathLike, catalog: CatalogFacts | None = None) -> ItemIndex:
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
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            fields = {k: manifest[k] for k in _INDEX_FIELDS}
        except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
            reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)[:200]
            raise CatalogError(f"{manifest_path}: not a valid index manifest ({reason})"
                               ) from None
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

    def check_catalog(self, catalog: CatalogFacts, where: str | os.PathLike = "index") -> None:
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


INDEX_FILE = "index.faiss"
MANIFEST_FILE = "manifest.json"
_INDEX_FIELDS = ("dimension", "count", "metric", "kind", "catalog_sha256")


def check_index_target(out: str | os.PathLike, *, overwrite: bool) -> None:
    """Refuse an index ``--out`` that must not be written (as ``export --out`` is checked):
    an existing folder that is not empty, without ``overwrite``; with it, anything but an
    index folder ``catalog index`` wrote (``manifest.json`` an index manifest, nothing but
    ``index.faiss`` and ``manifest.json`` in it): a model bundle, ``/``, a file."""
    out = Path(out)
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir() or out.is_symlink():
        raise CatalogError(f"--out {out}: is not a folder; an index is written as a folder "
                           f"(index.faiss, manifest.json)")
    try:
        names = sorted(entry.name for entry in out.iterdir())
    except OSError as exc:
        raise CatalogError(f"--out {out}: cannot be listed ({exc.strerror})") from None
    if not names:
        return
    if not overwrite:
        raise CatalogError(f"--out {out}: already exists and is not empty (pass --overwrite "
                           f"to replace an index folder written by flair-rec catalog index)")
    why = _not_an_index_folder(out, names)
    if why:
        raise CatalogError(f"--out {out}: {why}; --overwrite replaces only an index folder "
                           f"written by flair-rec catalog index")


def _not_an_index_folder(out: Path, names: list[str]) -> str:
    """Why ``out`` (holding ``names``) is not an index folder ("" when it is one)."""
    other = [name for name in names if name not in (INDEX_FILE, MANIFEST_FILE)]
    if other:
        return f"holds {other[0]!r}, which an index folder does not"
    try:
        manifest = json.loads((out / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return f"its {MANIFEST_FILE} is not an index manifest"
    if not isinstance(manifest, dict) or any(name not in manifest for name in _INDEX_FIELDS) \
            or "policy_version" in manifest:
        return f"its {MANIFEST_FILE} is not an index manifest (a model bundle's?)"
    return ""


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


# the public names, which flair_rec.catalog re-exports
__all__ = ["ItemIndex", "check_index_target", "default_ivf_nlist", "default_ivf_nprobe",
           "recall_at", "recall_of_results", "resolve_index_kind", "trained_ivf_flat"]

"""``flair-rec bundle update``: add items to and retire items from a model bundle, no retraining.

The actor proposes queries in representation space, so an item is a candidate as soon as
its representation is in the index. An update therefore touches only the item side of a
bundle -- ``index.faiss``, ``item_ids.npy``, ``representations.npy``,
``item_keys.parquet`` and the manifest -- and copies the two ONNX graphs unchanged (same
``policy_version``). New items are normalised with the bundle's own normaliser (the
training catalog's), never re-fitted, so the old items keep their representations.

How the index changes, per kind (``manifest.index.kind``):

* ``flat`` (``IndexIDMap2(IndexFlatL2)``): ``remove_ids`` then ``add_with_ids``; exact.
* ``hnsw`` (``IndexIDMap2(IndexHNSWFlat)``): additions are inserted into the graph
  (``add_with_ids``); faiss's HNSW cannot delete nodes, so an update that retires items
  rebuilds the graph over the remaining and added items with the same M /
  efConstruction / efSearch (the cost of a full build; benchmarks/RESULTS.md).
* ``ivf`` (``IndexIVFFlat``, ids in its lists): ``remove_ids`` then ``add_with_ids`` into
  the lists of the existing coarse centroids (not retrained; ``rebuild=True`` retrains).
* any other index: rebuilt with :func:`flair_rec.export.build_index` of the manifest's kind.

Everything is written to a temporary folder beside the target and swapped in
(:mod:`flair_rec.folder_swap`), so a failed or killed update leaves the old bundle as it
was, and a second update of the same bundle waits for the first (the bundle's writer lock)
and then reads what the first wrote: concurrent updates all land. Updating through a
symbolic link updates the folder the link points to.
numpy, pyarrow and faiss only (no torch).
"""

from __future__ import annotations

import datetime as _dt
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.catalog import ItemCatalog, Normalizer
from flair_rec.errors import BundleError, CatalogError
from flair_rec.export import (
    _check_index,
    build_index,
    check_bundle_target,
    part_hashes,
    write_item_parts,
)
from flair_rec.folder_swap import new_version, writer_lock
from flair_rec.serving.bundle import (
    ACTOR_FILE,
    MANIFEST_FILE,
    SELECTION_FILE,
    Bundle,
    load_bundle,
)
from flair_rec.utils import atomic_write_json, sha256_arrays


@dataclass(frozen=True)
class UpdateSummary:
    """What one update did (what the CLI prints)."""

    bundle: Path
    added: int
    retired: int
    num_items: int
    index_kind: str
    index_method: str
    """``incremental`` (faiss add/remove in place) or ``rebuilt``."""
    previous_index_version: str
    index_version: str
    seconds: float
    index_seconds: float


def update_bundle(bundle_dir: str | Path, *, add: str | Path | None = None,
                  retire: str | Path | None = None, out: str | Path | None = None,
                  overwrite: bool = False, rebuild: bool = False,
                  embedding_cols: list[str] | None = None,
                  id_col: str | None = None) -> UpdateSummary:
    """Add the items of ``add`` (an ``items.parquet``) and retire the ids listed in
    ``retire`` (a text file, one id per line), writing the result to ``out`` (default: the
    bundle itself, replaced atomically).

    An id both retired and added is replaced (its new representation is served). Raises
    :class:`BundleError` / :class:`CatalogError` naming the file, field and value: a wrong
    embedding dimension, an added id already in the bundle, a retired id not in it, an
    update that leaves fewer than k items.
    """
    start = time.perf_counter()
    bundle_dir = Path(bundle_dir)
    if add is None and retire is None:
        raise BundleError("nothing to do: give --add items.parquet and/or --retire ids.txt")
    in_place = out is None or Path(out).resolve() == bundle_dir.resolve()
    # in place through a symlink: the folder it points to is replaced, the link stays
    target = bundle_dir.resolve() if in_place else Path(out)
    with writer_lock(target, what="bundle"):
        if not in_place:
            check_bundle_target(target, overwrite=overwrite)
        # read under the lock: a concurrent update of the same bundle has finished by now
        summary = _update_locked(bundle_dir, target, add=add, retire=retire, rebuild=rebuild,
                                 embedding_cols=embedding_cols, id_col=id_col)
    return replace(summary, bundle=bundle_dir if in_place else target,
                   seconds=time.perf_counter() - start)


def _update_locked(bundle_dir: Path, target: Path, *, add: str | Path | None,
                   retire: str | Path | None, rebuild: bool, embedding_cols: list[str] | None,
                   id_col: str | None) -> UpdateSummary:
    """:func:`update_bundle`'s work, holding the lock of ``target``."""
    bundle = load_bundle(bundle_dir)
    manifest = bundle.manifest
    string_ids = manifest.id_type == "string"
    keys = None if bundle.item_keys is None else bundle.item_keys.keys  # (N,) object

    retired = np.zeros(0, dtype=np.int64)
    if retire is not None:
        retired = _read_retired(Path(retire), bundle)
    keep = ~np.isin(bundle.item_ids, retired)
    new_ids, new_reps, new_keys, added_sha = _read_added(add, bundle, embedding_cols, id_col)
    if len(new_ids):
        clash = np.isin(new_ids, bundle.item_ids[keep]) if not string_ids else np.isin(
            new_keys, keys[keep])
        if clash.any():
            row = int(np.flatnonzero(clash)[0])
            value = new_keys[row] if string_ids else int(new_ids[row])
            raise BundleError(f"{add}: column '{_id_col(manifest, id_col)}' row {row}: item id "
                              f"{value!r} is already in bundle {bundle_dir} (retire it in the "
                              f"same update to replace it)"[:300])
        if string_ids:  # dense ids continue after the largest ever used
            base = int(bundle.item_ids.max()) + 1
            new_ids = np.arange(base, base + len(new_ids), dtype=np.int64)
    item_ids = np.concatenate([bundle.item_ids[keep], new_ids])
    representations = np.concatenate([bundle.representations[keep], new_reps]).astype(
        np.float32)
    if len(item_ids) < manifest.k:
        raise BundleError(f"{retire}: the update leaves {len(item_ids)} items, fewer than the "
                          f"bundle's k={manifest.k} candidates per decision")

    index_start = time.perf_counter()
    index, info, method = update_index(bundle, keep=keep, new_ids=new_ids, new_reps=new_reps,
                                       item_ids=item_ids, representations=representations,
                                       rebuild=rebuild)
    index_seconds = time.perf_counter() - index_start
    _check_index(index, item_ids, representations)
    item_keys = None if keys is None else np.concatenate([keys[keep], new_keys])

    with new_version(target) as tmp:
        for name in (ACTOR_FILE, SELECTION_FILE):  # the policy is unchanged
            shutil.copyfile(bundle_dir / name, tmp / name)
        index_version = write_item_parts(tmp, index, item_ids, representations, item_keys)
        updated_at = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        record = {"at": updated_at, "previous_index_version": manifest.index_version,
                  "index_version": index_version, "added": int(len(new_ids)),
                  "retired": int(len(retired)), "add_file": "" if add is None else str(add),
                  "added_sha256": added_sha, "retire_file": "" if retire is None else str(retire),
                  "retired_sha256": sha256_arrays(retired), "index_method": method}
        new_manifest = replace(
            manifest,
            num_items=int(len(item_ids)),
            index_version=index_version,
            representations_sha256=sha256_arrays(item_ids, representations),
            files=part_hashes(tmp),
            index=info,
            catalog_sha256=sha256_arrays(np.frombuffer(manifest.catalog_sha256.encode(),
                                                       dtype=np.uint8),
                                         np.frombuffer(added_sha.encode(), dtype=np.uint8),
                                         retired),
            training_catalog_sha256=manifest.training_catalog_sha256 or manifest.catalog_sha256,
            updates=[*manifest.updates, record],
        )
        atomic_write_json(tmp / MANIFEST_FILE, new_manifest.to_dict())
        load_bundle(tmp)  # what serving will open: refuse to publish anything it would not
    return UpdateSummary(bundle=target, added=int(len(new_ids)), retired=int(len(retired)),
                         num_items=int(len(item_ids)), index_kind=str(info.get("kind")),
                         index_method=method, previous_index_version=manifest.index_version,
                         index_version=index_version, seconds=0.0,
                         index_seconds=index_seconds)


def update_index(bundle: Bundle, *, keep: np.ndarray, new_ids: np.ndarray,
                 new_reps: np.ndarray, item_ids: np.ndarray, representations: np.ndarray,
                 rebuild: bool = False) -> tuple[Any, dict[str, Any], str]:
    """The bundle's index with the items not in ``keep`` removed and ``new_ids`` added
    (module docstring: how, per kind). ``item_ids`` / ``representations``: the updated item
    table, what a rebuild indexes. Returns ``(index, manifest description, method)``."""
    import faiss

    info = dict(bundle.manifest.index)
    kind = str(info.get("kind", ""))
    index = bundle.index
    retired_ids = bundle.item_ids[~keep]
    inner = faiss.downcast_index(index.index) if hasattr(index, "id_map") else index
    incremental = not rebuild and (
        (kind == "flat" and isinstance(index, faiss.IndexIDMap2)
         and isinstance(inner, faiss.IndexFlat))
        or (kind == "ivf" and isinstance(index, faiss.IndexIVF))
        or (kind == "hnsw" and isinstance(index, faiss.IndexIDMap2)
            and isinstance(inner, faiss.IndexHNSW) and not len(retired_ids)))
    if incremental:
        if len(retired_ids):
            removed = index.remove_ids(faiss.IDSelectorBatch(retired_ids))
            assert removed == len(retired_ids), (removed, len(retired_ids))
        if len(new_ids):
            index.add_with_ids(np.ascontiguousarray(new_reps, dtype=np.float32), new_ids)
        return index, info, "incremental"
    params: dict[str, Any] = {}
    if kind == "hnsw":
        params = {"hnsw_m": int(info.get("M", 32)),
                  "ef_construction": int(info.get("efConstruction", 80)),
                  "ef_search": int(info.get("efSearch", 64))}
    elif kind == "ivf":
        params = {"nprobe": info.get("nprobe")}  # nlist: the default for the new size
    rebuilt, new_info = build_index(representations, item_ids,
                                    kind=kind if kind in ("flat", "hnsw", "ivf") else "auto",
                                    **params)
    return rebuilt, new_info, "rebuilt"


def _id_col(manifest, id_col: str | None) -> str:
    return id_col or manifest.catalog_options.get("id_col") or "item_id"


def _read_added(add: str | Path | None, bundle: Bundle, embedding_cols: list[str] | None,
                id_col: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    """``(ids (A,), representations (A, D), string keys or None, content sha)`` of the
    items to add, read as the training catalog was read and normalised with its normaliser."""
    manifest = bundle.manifest
    string_ids = manifest.id_type == "string"
    if add is None:
        empty = np.zeros(0, dtype=object) if string_ids else None
        return (np.zeros(0, np.int64), np.zeros((0, manifest.dim), np.float32), empty, "")

    options = manifest.catalog_options
    catalog = ItemCatalog.read(add, normalization="none", expected_dim=manifest.dim,
                               embedding_cols=embedding_cols or options.get("embedding_cols")
                               or None, id_col=_id_col(manifest, id_col))
    column = _id_col(manifest, id_col)
    if (catalog.string_ids is not None) != string_ids:
        want = "strings" if string_ids else "integers"
        raise BundleError(f"{add}: column '{column}' holds "
                          f"{'strings' if catalog.string_ids is not None else 'integers'}; "
                          f"this bundle's item ids are {want} (manifest id_type "
                          f"'{manifest.id_type}')")
    if manifest.normalization:
        normalizer = Normalizer.from_dict(manifest.normalization)
    else:  # a run on generated items: its representations were never normalised
        normalizer = Normalizer("none")
    try:
        representations = normalizer.transform(catalog.embeddings)
    except CatalogError as exc:
        raise BundleError(f"{add}: {exc}") from None
    if not np.isfinite(representations).all():
        row = int(np.flatnonzero(~np.isfinite(representations).all(axis=1))[0])
        raise BundleError(f"{add}: row {row} has a non-finite embedding value")
    keys = None if catalog.string_ids is None else np.asarray(catalog.string_ids, dtype=object)
    return catalog.item_ids, representations, keys, catalog.sha256


def _read_retired(path: Path, bundle: Bundle) -> np.ndarray:
    """The ids listed in ``path`` (one per line; blank lines and ``#`` comments skipped) as
    the bundle's int64 ids; BundleError naming the line of an id not in the bundle."""
    if not path.is_file():
        raise BundleError(f"{path}: no such file (--retire takes a text file, one id per line)")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BundleError(f"{path}: cannot be read as text ({exc})") from None
    string_ids = bundle.manifest.id_type == "string"
    positions: dict[str, int] = {}
    if string_ids:
        positions = {key: p for p, key in enumerate(bundle.item_keys.keys.tolist())}
    known = set(bundle.item_ids.tolist()) if not string_ids else None
    ids: list[int] = []
    seen: dict[int, int] = {}
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        if string_ids:
            if text not in positions:
                raise BundleError(f"{path}: line {number}: item id {text!r} is not in the "
                                  f"bundle"[:300])
            item = int(bundle.item_ids[positions[text]])
        else:
            try:
                item = int(text)
            except ValueError:
                raise BundleError(f"{path}: line {number}: {text!r} is not an integer item "
                                  f"id"[:300]) from None
            if item not in known:
                raise BundleError(f"{path}: line {number}: item id {item} is not in the bundle")
        if item in seen:
            raise BundleError(f"{path}: line {number}: item id {text!r} repeats line "
                              f"{seen[item]}"[:300])
        seen[item] = number
        ids.append(item)
    return np.asarray(ids, dtype=np.int64)

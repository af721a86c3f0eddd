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

Split by job: ``items`` (reading and validation), ``normalize`` (normalisers),
``synthetic`` (generated catalogs), ``index`` (the faiss index); this package re-exports
their public names.
"""

from __future__ import annotations

from flair_rec.catalog.constants import (
    AUTO_FLAT_MAX_ITEMS,
    HNSW_DEFAULTS,
    INDEX_FORMAT_VERSION,
    INDEX_KINDS,
    IVF_TRAIN_POINTS_PER_LIST,
    METRICS,
    NORMALIZATIONS,
)
from flair_rec.catalog.index import (
    ItemIndex,
    check_index_target,
    default_ivf_nlist,
    default_ivf_nprobe,
    recall_at,
    recall_of_results,
    resolve_index_kind,
    trained_ivf_flat,
)
from flair_rec.catalog.items import (
    ItemCatalog,
    check_parquet_target,
    expand_embedding_cols,
    parse_embedding_cols,
    write_table,
)
from flair_rec.catalog.normalize import Normalizer
from flair_rec.catalog.synthetic import nonlinear_item_features, sample_queries, synthesize_catalog
from flair_rec.threads import faiss_threads

__all__ = [
    "AUTO_FLAT_MAX_ITEMS", "HNSW_DEFAULTS", "INDEX_FORMAT_VERSION", "INDEX_KINDS",
    "IVF_TRAIN_POINTS_PER_LIST", "METRICS", "NORMALIZATIONS", "ItemCatalog", "ItemIndex",
    "Normalizer", "check_index_target", "check_parquet_target", "default_ivf_nlist",
    "default_ivf_nprobe", "expand_embedding_cols",
    "faiss_threads", "nonlinear_item_features", "parse_embedding_cols", "recall_at",
    "recall_of_results", "resolve_index_kind", "sample_queries", "synthesize_catalog",
    "trained_ivf_flat", "write_table",
]

"""Synthetic catalogs (clustered representations, optional non-linear features) and
perturbed-item queries for benchmarks and tests."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from flair_rec.catalog.items import fixed_size_list
from flair_rec.errors import UsageError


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
            "embedding": fixed_size_list(embeddings),
            "features": fixed_size_list(features),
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


# the public names, which flair_rec.catalog re-exports
__all__ = ["nonlinear_item_features", "sample_queries", "synthesize_catalog"]

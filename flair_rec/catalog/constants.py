"""The catalog's named choices and index defaults."""

from __future__ import annotations

from flair_rec.errors import UsageError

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


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """UsageError unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise UsageError(f"{name} {value!r} is not one of {', '.join(choices)}")


# the public names, which flair_rec.catalog re-exports
__all__ = ["AUTO_FLAT_MAX_ITEMS", "HNSW_DEFAULTS", "INDEX_FORMAT_VERSION", "INDEX_KINDS",
           "IVF_TRAIN_POINTS_PER_LIST", "METRICS", "NORMALIZATIONS"]

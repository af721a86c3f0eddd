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
their public names (each module's ``__all__``).
"""

from __future__ import annotations

from flair_rec.catalog import constants, index, items, normalize, synthetic
from flair_rec.catalog.constants import *  # noqa: F403 - each module's __all__
from flair_rec.catalog.index import *  # noqa: F403
from flair_rec.catalog.items import *  # noqa: F403
from flair_rec.catalog.normalize import *  # noqa: F403
from flair_rec.catalog.synthetic import *  # noqa: F403
from flair_rec.threads import faiss_threads

__all__ = [*constants.__all__, *index.__all__, *items.__all__, *normalize.__all__,
           *synthetic.__all__, "faiss_threads"]

"""Catalog and id-list files as a user writes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from flair_rec.catalog import write_table


def write_items(path: Path, ids, embeddings) -> Path:
    embeddings = np.asarray(embeddings, dtype=np.float32)
    values = pa.array(embeddings.reshape(-1))
    write_table(pa.table({"item_id": pa.array(ids),
                          "embedding": pa.FixedSizeListArray.from_arrays(values,
                                                                         embeddings.shape[1])}),
                path)
    return path


def write_ids(path: Path, ids) -> Path:
    path.write_text("# retired today\n" + "".join(f"{i}\n" for i in ids) + "\n")
    return path

"""Split a catalog for the live-catalog experiment (docs/results/live-catalog.md).

    python scripts/live_catalog_split.py --catalog items.parquet --holdout 0.2 --seed 0 --out DIR

writes ``DIR/train.parquet`` (the items the policy is trained on), ``DIR/added.parquet``
(the held-out items, added to the served bundle after training) and ``DIR/full.parquet``
(train rows first, then the added rows: the row order of the updated bundle, which the
simulator must share).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from flair_rec.catalog import write_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--catalog", type=Path, required=True)
    parser.add_argument("--holdout", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    table = pq.read_table(args.catalog)
    rng = np.random.default_rng(args.seed)
    held = np.zeros(table.num_rows, dtype=bool)
    held[rng.choice(table.num_rows, round(args.holdout * table.num_rows), replace=False)] = True
    train, added = table.filter(~held), table.filter(held)
    args.out.mkdir(parents=True, exist_ok=True)
    write_table(train, args.out / "train.parquet")
    write_table(added, args.out / "added.parquet")
    write_table(pa.concat_tables([train, added]), args.out / "full.parquet")
    print(f"{args.out}: {train.num_rows} training items, {added.num_rows} held out")


if __name__ == "__main__":
    main()

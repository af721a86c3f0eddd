"""RecSim calibration over a synthetic catalog: random vs nearest-representation vs best item.

    python benchmarks/calibrate_recsim_catalog.py [--items 10000] [--dim 30] [--users 64]

Rolls out 20-step episodes for ``--users`` users of ``FlairRec/RecSim-v0`` over
``synthesize_catalog(items, dim)`` and prints the three returns (calibration: docs/envs.md).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from script_options import options_parser

import flair_rec.envs as flair_envs
from flair_rec.catalog import ItemCatalog, synthesize_catalog


def mean_return(catalog: ItemCatalog, policy, users: int, seed: int) -> float:
    env = flair_envs.make_vector("FlairRec/RecSim-v0", users, seed=seed, catalog=catalog)
    obs, _ = env.reset(seed=seed)
    total = 0.0
    for _ in range(20):
        obs, rewards, _, _, _ = env.step(policy(env, obs))
        total += float(rewards.sum())
    env.close()
    return total / users


def main() -> None:
    args = options_parser(__doc__, items=10_000, dim=30, users=64, seed=1).parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "items.parquet"
        pq.write_table(synthesize_catalog(args.items, args.dim, seed=0), path)
        catalog = ItemCatalog.read(path)
    rng = np.random.default_rng(0)
    policies = {
        "random": lambda env, obs: rng.integers(0, args.items, size=len(obs)),
        "nearest representation": lambda env, obs: env.nearest_item_heuristic(obs).reshape(
            len(obs)
        ),
        "best item": lambda env, obs: env.best_item(obs),
    }
    returns = {name: mean_return(catalog, p, args.users, args.seed) for name, p in policies.items()}
    best = returns["best item"]
    for name, value in returns.items():
        print(f"{name:>24}: {value:7.3f}  ({value / best:.1%} of best item)")


if __name__ == "__main__":
    main()

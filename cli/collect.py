"""``flair-rec collect``: OPE-grade decision logs from RecSim rollouts of a policy."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.catalog import MAX_COUNT, EmbeddingCols, IdCol, split_cols
from flair_rec.cli.evaluate import Pool
from flair_rec.cli.options import NewLogDir
from flair_rec.config import MAX_SEED
from flair_rec.errors import UsageError


class Env(StrEnum):
    recsim = "recsim"


def collect(
    policy: Annotated[Path, typer.Argument(help="Model bundle or training run folder.")],
    out: NewLogDir,
    env: Annotated[Env, typer.Option("--env", help="Simulator.")] = Env.recsim,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="items.parquet of the simulator (the policy's catalog; a run "
        "folder's own by default).")] = None,
    embedding_cols: EmbeddingCols = None,
    id_col: IdCol = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, max=MAX_COUNT,
        help="Episodes to roll out.")
                        ] = 100,
    epsilon: Annotated[float, typer.Option(
        "--epsilon", min=0.0, max=1.0, help="epsilon-mixing exploration per slate position.")
    ] = 0.1,
    pool: Annotated[Pool, typer.Option("--pool", help="Where exploration draws items from.")
                    ] = Pool.catalog,
    m: Annotated[int, typer.Option("--m", min=1, max=MAX_COUNT, help="Slate size.")] = 1,
    freeze_interests: Annotated[bool, typer.Option(
        "--freeze-interests", help="Freeze user interests (contextual bandit).")] = False,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED,
        help="Seed of users and exploration.")] = 0,
    num_envs: Annotated[int, typer.Option("--num-envs", min=1, max=MAX_COUNT,
        help="Users stepped together.")
                        ] = 64,
) -> None:
    """Roll a policy out in a simulator with epsilon-mixing and log exact propensities.

    POLICY kinds: a model bundle folder (its simulator catalog with --catalog) or a training
    run folder (rolled out in the RecSim it was trained on unless --catalog is given)."""
    from flair_rec.evaluation.collect import CollectConfig, simulator_of_run
    from flair_rec.evaluation.collect import collect as run_collect
    from flair_rec.evaluation.targets import load_target
    from flair_rec.threads import configure_threads

    configure_threads(torch_threads=1, faiss_threads=1)
    if catalog is not None and not catalog.exists():
        raise UsageError(f"--catalog: {catalog} does not exist")
    target = load_target(policy)
    # the catalog is read as the policy's was (recorded at training) unless told otherwise
    options = dict(target.catalog_options)
    if embedding_cols is not None:
        options["embedding_cols"] = split_cols(embedding_cols)
    if id_col is not None:
        options["id_col"] = id_col
    if catalog is not None:
        _check_catalog_matches(catalog, policy, options)
    # a run folder brings its own RecSim settings; a bundle's catalog comes with --catalog
    sim_catalog, env_kwargs = simulator_of_run(target, None if catalog is None else str(catalog))
    config = CollectConfig(env=env.value, catalog=sim_catalog, episodes=episodes,
                           epsilon=epsilon, pool=pool.value, m=m,
                           freeze_interests=freeze_interests, seed=seed, num_envs=num_envs,
                           env_kwargs=env_kwargs, catalog_options=options)
    from flair_rec.progress import ProgressLines

    summary = run_collect(target, out, config,
                          progress=ProgressLines("collect", episodes, "episodes"))
    typer.echo(f"wrote {summary.decisions} decisions ({summary.episodes} episodes, "
               f"{len(summary.parts)} parts) to {out} in {summary.seconds:.1f}s; "
               f"logging policy mean reward {summary.mean_reward:.4f}, "
               f"mean return {summary.mean_return:.3f}")


def _check_catalog_matches(catalog: Path, policy: Path, options: dict) -> None:
    """Refuse a simulator catalog whose content hash is not the policy's catalog's
    (``manifest.json`` field ``catalog_sha256`` of a bundle, ``catalog.json`` of a run)."""
    recorded, where = "", ""
    for name, field in (("manifest.json", "catalog_sha256"), ("catalog.json", "sha256")):
        if (policy / name).is_file():
            try:
                recorded = str(json.loads((policy / name).read_text()).get(field) or "")
            except (OSError, ValueError, AttributeError, RecursionError):
                recorded = ""
            where = f"{policy / name} field '{field}'"
            break
    if not recorded:
        return
    from flair_rec.evaluation.collect import read_catalog

    simulated = read_catalog(catalog, options)
    if (policy / "manifest.json").is_file() and _updated_bundle_matches(policy, simulated,
                                                                        catalog):
        return
    sha = simulated.sha256
    if sha != recorded:
        raise UsageError(f"--catalog {catalog}: content sha256 {sha[:12]} differs from the "
                         f"policy's catalog ({where}: {recorded[:12]}); collect needs the "
                         f"catalog the policy was trained on")


def _updated_bundle_matches(policy: Path, simulated, catalog: Path) -> bool:
    """A bundle changed by ``flair-rec bundle update`` serves a catalog no file hashes to:
    the simulator's catalog matches it when its ids are the bundle's and its embeddings,
    under the bundle's (training) normaliser, are the bundle's representations. False for
    a bundle never updated; UsageError when an updated bundle does not match."""
    import numpy as np

    from flair_rec.catalog import Normalizer
    from flair_rec.serving.bundle import load_bundle

    bundle = load_bundle(policy, verify_hash=False)
    if not bundle.manifest.updates:
        return False
    normalizer = Normalizer.from_dict(bundle.manifest.normalization or {"kind": "none"})
    if (np.array_equal(simulated.item_ids, bundle.item_ids) and np.allclose(
            normalizer.transform(simulated.embeddings), bundle.representations, atol=1e-6)):
        return True
    raise UsageError(f"--catalog {catalog}: its items (ids, or embeddings under the bundle's "
                     f"normaliser) are not those bundle {policy} serves after its "
                     f"{len(bundle.manifest.updates)} update(s); collect needs the served "
                     f"catalog")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``collect``."""
    app.command("collect")(collect)

"""``flair-rec recommend``: slates from a bundle for states given on the command line or in a
Parquet file (``flair_rec.serving.Recommender``; never imports torch)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from flair_rec.cli.options import BundleDir
from flair_rec.errors import UsageError


def parse_floats(text: str, option: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated numbers") from None


def parse_ints(text: str, option: str, what: str = "integer item ids") -> list[int]:
    try:
        return [int(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated {what}") from None


def recommend_command(
    bundle: BundleDir,
    state: Annotated[str | None, typer.Option(
        "--state", help="One state: comma-separated numbers (state_dim of them).")] = None,
    states: Annotated[Path | None, typer.Option(
        "--states", help="Parquet file with a list<float> column 'state': one slate per row.")
    ] = None,
    m: Annotated[int | None, typer.Option("--m", help="Slate size (default: the bundle's m).")
                 ] = None,
    exclude: Annotated[str | None, typer.Option(
        "--exclude", help="Comma-separated item ids never to recommend.")] = None,
    epsilon: Annotated[float, typer.Option(
        "--epsilon", help="ε-mixing exploration (propensities are printed).")] = 0.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the exploration RNG.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON lines.")] = False,
) -> None:
    """Print the slate for one state (--state) or for each row of a Parquet file (--states)."""
    import numpy as np

    from flair_rec.serving import Recommender

    if (state is None) == (states is None):
        raise UsageError("give exactly one of --state or --states")
    if state is not None:
        array = np.asarray([parse_floats(state, "--state")], dtype=np.float64)
    else:
        array = _read_states(states)
    recommender = Recommender(bundle)
    if array.shape[1] != recommender.state_dim:
        where = "--state" if state is not None else f"{states}: column 'state'"
        raise UsageError(f"{where} has {array.shape[1]} values, the bundle expects state_dim="
                         f"{recommender.state_dim}")
    excluded = None
    if exclude and recommender.item_keys is not None:  # the catalog's ids are strings
        excluded = [v.strip() for v in exclude.split(",") if v.strip()]
    elif exclude:
        excluded = parse_ints(exclude, "--exclude")
    rec = recommender.recommend(array, recommender.manifest.m if m is None else m, excluded,
                                epsilon=epsilon, rng=np.random.default_rng(seed))
    for b in range(len(rec)):
        valid = rec.candidate_positions[b] >= 0
        row = {"row": b, "items": rec.item_ids[b].tolist(),
               "scores": [round(float(v), 6) if np.isfinite(v) else None
                          for v in rec.scores[b]],
               "candidates": rec.candidate_ids[b][valid].tolist(),
               "slate_pscore": float(rec.slate_pscore[b]),
               "excluded_unknown": int(rec.excluded_unknown[b])}
        if as_json:
            typer.echo(json.dumps(row))
        else:
            scores = ", ".join("null" if v is None else f"{v:.4f}" for v in row["scores"])
            typer.echo(f"row {b}: items {_ids(row['items'])} scores [{scores}] candidates "
                       f"{_ids(row['candidates'])} pscore {row['slate_pscore']:.4g}")


def _ids(ids: list) -> str:
    """``[1, 2]`` / ``[sku-1, sku-2]``: the ids as a person reads them."""
    return "[" + ", ".join(str(i) for i in ids) + "]"


def _read_states(path: Path):
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise UsageError(f"{path}: file not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise UsageError(f"{path}: not a readable Parquet file ({exc})".splitlines()[0]) from None
    if "state" not in table.column_names:
        raise UsageError(f"{path}: missing column 'state' (list<float>)")
    column = table.column("state").combine_chunks()
    if not (pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type)
            or pa.types.is_large_list(column.type)):
        raise UsageError(f"{path}: column 'state' is {column.type}, expected list<float>")
    if len(column) == 0:
        raise UsageError(f"{path}: column 'state' has no rows")
    if column.null_count:
        raise UsageError(f"{path}: column 'state' row {column.is_null().index(True).as_py()} "
                         f"is null")
    lengths = np.asarray(column.value_lengths() if hasattr(column, "value_lengths")
                         else [len(v) for v in column.to_pylist()])
    if (lengths != lengths[0]).any():
        row = int(np.argmax(lengths != lengths[0]))
        raise UsageError(f"{path}: column 'state' row {row} has {lengths[row]} values, row 0 "
                         f"has {lengths[0]}")
    try:
        values = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    except (TypeError, ValueError, pa.ArrowInvalid):
        raise UsageError(f"{path}: column 'state' is not numeric") from None
    return values.reshape(len(column), int(lengths[0]))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``recommend``."""
    app.command("recommend")(recommend_command)

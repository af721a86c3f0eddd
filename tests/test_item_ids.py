"""Item ids end to end: a catalog's own ids (strings like ``sku-123``, or int64 ids near
2^62) survive train -> export -> recommend / HTTP -> decision log -> evaluate unchanged,
and a catalog whose embedding is ``emb_*`` columns and whose id column is ``sku`` trains
with ``--embedding-cols`` / ``--id-col`` (docs/logs.md "Item ids")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

pytest.importorskip("torch")

from support.cli import run_cli as cli_here  # noqa: E402
from support.server import free_port, wait_healthy  # noqa: E402

from flair_rec.catalog import synthesize_catalog, write_table  # noqa: E402
from flair_rec.cli.main import main  # noqa: E402
from flair_rec.logs import open_decisions  # noqa: E402

TINY = [
    "num_envs=4", "warmup_steps=64", "eval_every=0", "eval_episodes=4", "eval_envs=4",
    "reference_episodes=4", "checkpoint_every=0", "buffer_size=2000", "agent.batch_size=32",
    "agent.actor_hidden=[16]", "agent.critic_hidden=[16]", "agent.encoder_dim=8",
    "agent.selection_hidden=[16]", "rows_per_part=100", "diagnostics=false",
]
NUM_ITEMS, DIM = 60, 6
BIG = 2**62  # int64 ids near 2^62: beyond float64's exact integers (2^53)


def run_cli(capsys, *args: str) -> str:
    """``flair-rec ARGS`` in this process; its stdout (asserts success)."""
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        captured = capsys.readouterr()
        assert exc.code in (0, None), captured.err
        return captured.out
    return capsys.readouterr().out


def user_catalog(path: Path, kind: str) -> list:
    """A user's catalog: id column ``sku``, embedding as ``emb_0..emb_5`` columns, metadata."""
    table = synthesize_catalog(NUM_ITEMS, DIM, seed=3)
    embedding = np.asarray(table.column("embedding").combine_chunks().flatten()).reshape(-1, DIM)
    rows = np.arange(NUM_ITEMS)
    ids = ([f"sku-{1000 + 7 * i}" for i in rows] if kind == "string"
           else [BIG + 7919 * int(i) for i in rows[::-1]])  # unsorted, near 2^62
    columns = {"title": pa.array([f"item {i}" for i in rows]),
               "sku": pa.array(ids, type=pa.string() if kind == "string" else pa.int64())}
    columns.update({f"emb_{d}": pa.array(embedding[:, d]) for d in range(DIM)})
    columns["features"] = table.column("features")
    write_table(pa.table(columns), path)
    return ids


@pytest.fixture(scope="module", params=["string", "int64"])
def bundle(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"ids-{request.param}")
    catalog = root / "items.parquet"
    ids = user_catalog(catalog, request.param)
    sets = [a for s in TINY for a in ("--set", s)]
    done = cli_here("train", "--catalog", catalog, "--embedding-cols", "emb_*", "--id-col",
                    "sku", "--steps", "192", "--out", root / "run", "--no-progress", *sets,
                    "--set", "env.slate_size=2")
    assert done.returncode == 0, done.stderr
    done = cli_here("export", root / "run", "--out", root / "bundle")
    assert done.returncode == 0, done.stderr
    return {"root": root, "catalog": catalog, "ids": ids, "kind": request.param}


def test_run_records_the_catalog(bundle):
    root = bundle["root"]
    config = (root / "run" / "config.toml").read_text()
    assert f'path = "{bundle["catalog"].resolve()}"' in config
    assert f"num_items = {NUM_ITEMS}" in config and f"dim = {DIM}" in config
    assert 'id_col = "sku"' in config and '"emb_0"' in config
    assert "num_items = 10000" not in config  # the generated catalog's size is not recorded
    info = json.loads((root / "run" / "catalog.json").read_text())
    assert info["id_col"] == "sku" and info["embedding_cols"] == [f"emb_{d}" for d in range(DIM)]
    # the training log speaks the catalog's ids too
    table = open_decisions(root / "run" / "slates").to_table()
    assert_logged_ids(table, bundle)


def assert_logged_ids(table: pa.Table, bundle: dict) -> None:
    """``slate_ids`` (and the keys of a string catalog) are the catalog's ids, consistently."""
    ids = bundle["ids"]
    slate_ids = table.column("slate_ids").to_pylist()
    if bundle["kind"] == "string":
        keys = table.column("slate_keys").to_pylist()
        for row_ids, row_keys in zip(slate_ids, keys, strict=True):
            assert [ids[i] for i in row_ids] == row_keys  # dense id = row of the catalog
        cands = table.column("candidate_keys").to_pylist()
        # collect pads a bundle's candidates with -1 to k: their keys are null
        assert all(set(c) - {None} <= set(ids) for c in cands if c is not None)
    else:
        assert table.column("slate_keys").null_count == table.num_rows
        assert {i for row in slate_ids for i in row} <= set(ids)


def test_bundle_recommend_and_exclude_speak_catalog_ids(bundle, capsys):
    root, ids = bundle["root"], bundle["ids"]
    manifest = json.loads((root / "bundle" / "manifest.json").read_text())
    assert manifest["id_type"] == bundle["kind"]
    assert manifest["catalog_options"]["id_col"] == "sku"
    state = ",".join(["0.1"] * manifest["state_dim"])
    first = json.loads(run_cli(capsys, "recommend", root / "bundle", "--state", state,
                               "--json"))
    assert set(first["items"]) <= set(ids) and set(first["candidates"]) <= set(ids)
    banned = first["items"][0]
    again = json.loads(run_cli(capsys, "recommend", root / "bundle", "--state", state,
                               "--json", "--exclude", str(banned)))
    assert banned not in again["items"] and banned not in again["candidates"]
    assert set(again["items"]) <= set(ids)


def test_http_and_served_log_speak_catalog_ids(bundle):
    root, ids = bundle["root"], bundle["ids"]
    port, log_dir = free_port(), root / "served"
    process = subprocess.Popen(
        [sys.executable, "-m", "flair_rec.cli.main", "serve", str(root / "bundle"), "--port",
         str(port), "--log-dir", str(log_dir), "--epsilon", "0.3", "--seed", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    served = []
    try:
        wait_healthy(base, process)
        state_dim = httpx.get(f"{base}/v1/metadata").json()["state_dim"]
        rng = np.random.default_rng(0)
        for b in range(12):
            body = {"state": rng.random(state_dim).tolist(), "m": 2, "exclude": [ids[b]],
                    "user_id": f"u{b}"}
            out = httpx.post(f"{base}/v1/recommend", json=body, timeout=10).json()
            assert set(out["items"]) <= set(ids) and ids[b] not in out["items"], out
            served.append(out)
        # the other kind of id is refused in one line
        other = 5 if bundle["kind"] == "string" else "sku-5"
        bad = httpx.post(f"{base}/v1/recommend", json={"state": [0.0] * state_dim,
                                                       "exclude": [other]}, timeout=10)
        assert bad.status_code == 422 and "not an item id of this catalog" in bad.json()["detail"]
    finally:
        process.terminate()
        process.wait(timeout=30)
    table = open_decisions(log_dir).to_table()
    assert table.num_rows == len(served)
    by_request = {r: i for i, r in enumerate(table.column("request_id").to_pylist())}
    slate_ids = table.column("slate_ids").to_pylist()
    user_ids = table.column("user_id").to_pylist()
    for b, out in enumerate(served):
        row = by_request[out["request_id"]]
        assert user_ids[row] == f"u{b}"
        if bundle["kind"] == "string":
            assert table.column("slate_keys")[row].as_py() == out["items"]
            assert [ids[i] for i in slate_ids[row]] == out["items"]
        else:
            assert slate_ids[row] == out["items"]  # exact int64s, through JSON and Parquet
    assert_logged_ids(table, bundle)


def test_collect_and_evaluate_keep_ids(bundle, capsys):
    root = bundle["root"]
    log = root / "collected"
    # the bundle knows how its catalog file is read (sku, emb_*): no options needed
    run_cli(capsys, "collect", root / "bundle", "--catalog", bundle["catalog"], "--episodes",
            "8", "--epsilon", "0.3", "--m", "2", "--freeze-interests", "--out", log)
    table = open_decisions(log).to_table()
    assert_logged_ids(table, bundle)
    out = run_cli(capsys, "evaluate", "--logs", log, "--policy", root / "bundle",
                  "--estimators", "ips,snips", "--out", root / "report.json")
    assert "wrote" in out
    report = json.loads((root / "report.json").read_text())
    # IPS by hand: the (greedy) bundle's slate of each logged state, in bundle ids
    from flair_rec.serving import Recommender

    recommender = Recommender(root / "bundle")
    states = np.asarray(table.column("state").to_pylist(), dtype=np.float32)
    greedy = recommender.item_ids[recommender.recommend(states, m=2).item_positions]
    logged = np.asarray(table.column("slate_ids").to_pylist(), dtype=np.int64)
    same = (logged == greedy).all(axis=1)
    reward = np.asarray(table.column("reward").to_pylist(), dtype=np.float64)
    pscore = np.asarray(table.column("slate_pscore").to_pylist(), dtype=np.float64)
    assert same.any() and not same.all()  # epsilon 0.3: some slates explored
    assert report["num_decisions"] == table.num_rows
    assert report["estimates"]["ips"]["value"] == pytest.approx(
        float(np.mean(reward * same / pscore)), rel=1e-9)
    if bundle["kind"] == "string":
        # a log whose keys disagree with the policy's catalog is refused, naming the row
        keys = table.column("slate_keys").to_pylist()
        keys[3] = [keys[3][1], keys[3][0]] if keys[3][0] != keys[3][1] else ["sku-x", "sku-y"]
        broken = table.set_column(table.schema.get_field_index("slate_keys"), "slate_keys",
                                  pa.array(keys, type=pa.list_(pa.string())))
        (root / "broken").mkdir()
        pq.write_table(broken, root / "broken" / "part-00000.parquet")
        with pytest.raises(SystemExit):
            main(["evaluate", "--logs", str(root / "broken"), "--policy",
                  str(root / "bundle")])
        err = capsys.readouterr().err
        assert "column 'slate_keys' row 3" in err and "different catalogs" in err


def test_catalog_options_errors_are_one_line(tmp_path, capsys):
    catalog = tmp_path / "items.parquet"
    user_catalog(catalog, "string")
    from flair_rec.catalog import ItemCatalog
    from flair_rec.errors import CatalogError

    read = ItemCatalog.read(catalog, embedding_cols="emb_*", id_col="sku")
    assert read.dim == DIM and read.item_keys[0] == "sku-1000"
    assert read.read_options == {"id_col": "sku",
                                 "embedding_cols": [f"emb_{d}" for d in range(DIM)]}
    with pytest.raises(CatalogError, match="'vec_\\*' matches no column"):
        ItemCatalog.read(catalog, embedding_cols="vec_*", id_col="sku")
    with pytest.raises(CatalogError, match="missing column 'item_id'.*--id-col"):
        ItemCatalog.read(catalog, embedding_cols="emb_*")
    for args, fragment in (
            (["train", "--embedding-cols", "emb_*", "--steps", "10"], "give --catalog too"),
            (["train", "--catalog", catalog, "--id-col", "nope", "--steps", "10", "--out",
              tmp_path / "r"], "missing column 'nope'")):
        with pytest.raises(SystemExit) as exc:
            main([str(a) for a in args])
        assert exc.value.code != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and fragment in err[0], err


def test_pipeline_config_passes_catalog_options(tmp_path):
    from flair_rec.errors import ConfigError
    from flair_rec.pipelines.offline import (
        CATALOG_OPTIONS,
        _index_args,
        _train_args,
        _validate_args,
        load_pipeline_config,
    )

    config = tmp_path / "p.toml"
    config.write_text('[catalog]\npath = "items.parquet"\nid_col = "sku"\n'
                      'embedding_cols = ["emb_*"]\n')
    loaded = load_pipeline_config(config)
    options = {key: loaded["catalog"][key] for key in ("id_col", "embedding_cols")}
    dirs = {name: tmp_path / name for name in ("catalog", "index", "train")}
    for build in (_validate_args, _index_args, _train_args):
        args = build({CATALOG_OPTIONS: options}, dirs)
        assert args[args.index("--id-col") + 1] == "sku"
        assert args[args.index("--embedding-cols") + 1] == "emb_*"
    config.write_text('[catalog]\nitems = 100\nid_col = "sku"\n')
    with pytest.raises(ConfigError, match="catalog.id_col = 'sku'.*give catalog.path"):
        load_pipeline_config(config)


def test_resume_of_a_run_recorded_with_the_generated_catalog_size(tmp_path, capsys):
    """Runs written before config.toml dropped env.num_items / env.dim for catalog files
    (they stated the generated catalog's 10 000 items) still resume."""
    catalog = tmp_path / "items.parquet"
    user_catalog(catalog, "int64")
    run = tmp_path / "run"
    args = ["train", "--catalog", catalog, "--embedding-cols", "emb_*", "--id-col", "sku",
            "--steps", "96", "--out", run, "--no-progress",
            *[a for s in TINY for a in ("--set", s)], "--set", "checkpoint_every=32"]
    from flair_rec.config import config_from_dict
    from flair_rec.toml_io import read_toml
    from flair_rec.training import Trainer

    config = config_from_dict(read_toml_of(run_cli, capsys, args, run), "config.toml")
    trainer = Trainer(config, run)  # a run killed after its first checkpoint
    trainer.run(stop_after_vector_steps=10)
    trainer.close()
    text = (run / "config.toml").read_text().replace("[env]\n", "[env]\nnum_items = 10000\n")
    (run / "config.toml").write_text(text)
    assert read_toml(run / "config.toml")["env"]["num_items"] == 10000
    out = run_cli(capsys, "train", "--out", run, "--resume", "--no-progress")
    assert "run folder" in out


def read_toml_of(run, capsys, args, folder) -> dict:
    """Train once to get the resolved config, then remove the run (keep its config)."""
    import shutil

    from flair_rec.toml_io import read_toml

    run(capsys, *args)
    config = read_toml(folder / "config.toml")
    shutil.rmtree(folder)
    return config

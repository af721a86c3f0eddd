"""The ``flair-rec`` CLI: catalog commands, --version, --debug and one-line error formatting."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from support.cli import run_main  # noqa: E402
from typer.testing import CliRunner

from flair_rec import __version__
from flair_rec.catalog import ItemCatalog, ItemIndex
from flair_rec.catalog.index import default_ivf_nlist
from flair_rec.cli.main import app, main
from flair_rec.errors import CatalogError

runner = CliRunner()


@pytest.fixture(scope="module")
def items(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "items.parquet"
    result = runner.invoke(app, ["catalog", "synth", "--items", "3000", "--dim", "8",
                                 "--seed", "3", "--categories", "4", "--out", str(path)])
    assert result.exit_code == 0, result.output
    assert "3000 items x 8 dims" in result.output
    return path


def test_synth_is_deterministic(items, tmp_path):
    again = tmp_path / "again.parquet"
    result = runner.invoke(app, ["catalog", "synth", "--items", "3000", "--dim", "8", "--seed",
                                 "3", "--categories", "4", "--out", str(again)])
    assert result.exit_code == 0, result.output
    assert pq.read_table(again).equals(pq.read_table(items))


def test_validate_prints_one_line_summary(items):
    result = runner.invoke(app, ["catalog", "validate", str(items)])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1
    for part in ("items=3000", "dim=8", "ids=int64", "features=8-d",
                 "metadata=[category,subcategory,popularity]", "normalization=minmax"):
        assert part in lines[0]


def test_validate_embedding_cols(tmp_path):
    path = tmp_path / "cols.parquet"
    pq.write_table(pa.table({"item_id": ["a", "b", "c"], "x": [0.0, 1.0, 2.0],
                             "y": [1.0, 1.0, 0.0]}), path)
    result = runner.invoke(app, ["catalog", "validate", str(path), "--embedding-cols", "x,y"])
    assert result.exit_code == 0, result.output
    assert "items=3 dim=2 ids=string" in result.output


@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf"])
def test_index_then_search(items, tmp_path, kind):
    out = tmp_path / f"index-{kind}"
    result = runner.invoke(app, ["catalog", "index", str(items), "--out", str(out),
                                 "--kind", kind, "--recall-queries", "200"])
    assert result.exit_code == 0, result.output
    assert f"kind={kind}" in result.output and "build" in result.output
    assert ("recall@1" in result.output) == (kind != "flat")
    assert (out / "index.faiss").exists() and (out / "manifest.json").exists()
    assert json.loads((out / "manifest.json").read_text())["kind"] == kind

    cat = ItemCatalog.read(items)
    raw = cat.embeddings[42]
    result = runner.invoke(app, ["catalog", "search", str(out), "--catalog", str(items),
                                 "--query", ",".join(f"{v:.9g}" for v in raw), "--n", "3"])
    assert result.exit_code == 0, result.output
    first = result.output.splitlines()[0]
    assert first.startswith("query 0: 42:0.0000"), first  # the item itself, at distance 0
    assert len(first.split("  ")) == 3

    result = runner.invoke(app, ["catalog", "search", str(out), "--catalog", str(items),
                                 "--random-queries", "4", "--n", "5"])
    assert result.exit_code == 0, result.output
    assert sum(line.startswith("query ") for line in result.output.splitlines()) == 4


def test_index_ip_metric_and_normalization(items, tmp_path):
    out = tmp_path / "ip"
    result = runner.invoke(app, ["catalog", "index", str(items), "--out", str(out), "--kind",
                                 "flat", "--metric", "ip", "--normalization", "l2"])
    assert result.exit_code == 0, result.output
    index = ItemIndex.load(out, ItemCatalog.read(items, normalization="l2"))
    assert index.metric == "ip" and index.normalizer.kind == "l2"


def test_index_and_synth_outputs_are_checked_like_export_out(items, tmp_path):
    """No overwriting a bundle's files, no ``--out /``: an existing --out needs --overwrite,
    and --overwrite replaces only what the command itself writes."""
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    parts = {"manifest.json": b'{"format_version": 1, "policy_version": "abc"}',
             "index.faiss": b"the bundle's index", "actor.onnx": b"graph"}
    for name, data in parts.items():
        (bundle / name).write_bytes(data)
    for out, overwrite, fragment in [
            (bundle, False, "already exists and is not empty (pass --overwrite"),
            (bundle, True, "holds 'actor.onnx', which an index folder does not"),
            (Path("/"), False, "already exists and is not empty"),
            (Path("/"), True, "--overwrite replaces only an index folder"),
            (items, True, "is not a folder")]:
        code, _, err = run_main("catalog", "index", str(items), "--out", str(out),
                                 *(["--overwrite"] if overwrite else []))
        assert code == 1 and fragment in err and len(err.strip().splitlines()) == 1, err
    (bundle / "actor.onnx").unlink()  # a manifest of a bundle is no index manifest either
    code, _, err = run_main("catalog", "index", str(items), "--out", str(bundle),
                             "--overwrite")
    assert code == 1 and "not an index manifest (a model bundle's?)" in err
    for out, overwrite, fragment in [
            (bundle / "manifest.json", False, "already exists (pass --overwrite"),
            (bundle / "manifest.json", True, "is not a Parquet file")]:
        code, _, err = run_main("catalog", "synth", "--items", "5", "--dim", "2",
                                 "--out", str(out), *(["--overwrite"] if overwrite else []))
        assert code == 1 and fragment in err, err
    assert {p.name: p.read_bytes() for p in bundle.iterdir()} == {
        name: data for name, data in parts.items() if name != "actor.onnx"}
    # what the commands wrote themselves they replace with --overwrite
    index = tmp_path / "index"
    for overwrite in (False, True):
        result = runner.invoke(app, ["catalog", "index", str(items), "--out", str(index),
                                     *(["--overwrite"] if overwrite else [])])
        assert result.exit_code == 0, result.output
    assert sorted(p.name for p in index.iterdir()) == ["index.faiss", "manifest.json"]
    again = tmp_path / "again.parquet"
    for overwrite in (False, True):
        result = runner.invoke(app, ["catalog", "synth", "--items", "5", "--dim", "2",
                                     "--out", str(again), *(["--overwrite"] if overwrite else [])])
        assert result.exit_code == 0, result.output


def test_an_eof_error_is_an_error_line_not_aborted(monkeypatch, items):
    """click turns an EOFError (a file that ended early) into Abort, which printed only
    "aborted"; --debug shows the EOFError itself."""
    def ended(*args, **kwargs):
        raise EOFError("No data left in file")

    monkeypatch.setattr(ItemCatalog, "read", ended)
    code, _, err = run_main("catalog", "validate", str(items))
    assert code == 1 and err.strip() == (
        "error: EOFError: No data left in file (run with --debug for the traceback)")
    with pytest.raises(EOFError):
        main(["--debug", "catalog", "validate", str(items)])


def test_version():
    code, out, _ = run_main("--version")
    assert code == 0 and out.strip() == f"flair-rec {__version__}"


def _bad_catalog(tmp_path) -> Path:
    path = tmp_path / "items.parquet"
    rows = [[0.5] * 30 for _ in range(20)]
    rows[17] = [0.5] * 29
    pq.write_table(pa.table({"item_id": np.arange(20), "embedding": rows}), path)
    return path


def test_bad_file_is_one_line_error_exit_1(tmp_path):
    path = _bad_catalog(tmp_path)
    code, out, err = run_main("catalog", "validate", str(path))
    assert code == 1
    assert err == f"error: {path}: column 'embedding' row 17 has 29 values, expected 30\n"
    assert "Traceback" not in err + out


def test_not_a_parquet_file(tmp_path):
    path = tmp_path / "items.parquet"
    path.write_text("hello")
    code, _, err = run_main("catalog", "validate", str(path))
    assert code == 1 and err.startswith(f"error: {path}: not a readable Parquet file")
    assert len(err.strip().splitlines()) == 1


def test_debug_shows_the_exception(tmp_path):
    with pytest.raises(CatalogError, match="row 17 has 29 values"):
        main(["--debug", "catalog", "validate", str(_bad_catalog(tmp_path))])


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["catalog", "index", "ITEMS", "--out", "OUT", "--kind", "annoy"], "'--kind'"),
        (["catalog", "index", "ITEMS", "--out", "OUT", "--metric", "cosine"], "'--metric'"),
        (["catalog", "synth", "--items", "0", "--dim", "3", "--out", "OUT"], "'--items'"),
        (["catalog", "validate"], "Missing argument"),
        (["catalog", "nosuch"], "No such command"),
        (["catalog", "search", "OUT", "--catalog", "ITEMS"], "exactly one of --query"),
        (["catalog", "validate", "ITEMS", "--embedding-cols", ","], "--embedding-cols"),
        # numbers numpy cannot take: refused naming the option, not by an OverflowError
        (["catalog", "synth", "--items", "1" * 23, "--dim", "3", "--out", "OUT"], "'--items'"),
        (["catalog", "synth", "--items", "5", "--dim", "3", "--seed", "-1", "--out", "OUT"],
         "'--seed'"),
        (["collect", "OUT", "--out", "OUT", "--seed", "-2"], "'--seed'"),
        (["evaluate", "--logs", "OUT", "--policy", "OUT", "--seed", "-2"], "'--seed'"),
        (["experiment", "run", "CONFIG", "--workers", "0", "--dry-run"], "'--workers'"),
        (["experiment", "run", "CONFIG", "--budget", "nan", "--dry-run"],
         "--budget nan: must be a finite number > 0"),
    ],
)
def test_usage_errors_exit_2(items, tmp_path, argv, fragment):
    from flair_rec.cli.pipeline import shipped_configs

    named = {"ITEMS": str(items), "OUT": str(tmp_path / "o"),
             "CONFIG": str(shipped_configs()["recsim"])}
    argv = [named.get(a, a) for a in argv]
    code, out, err = run_main(*argv)
    assert code == 2, (out, err)
    assert err.startswith("error: ") and fragment in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_search_rejects_wrong_query_dim_and_other_catalog(items, tmp_path):
    out = tmp_path / "idx"
    assert runner.invoke(app, ["catalog", "index", str(items), "--out", str(out),
                               "--kind", "flat"]).exit_code == 0
    code, _, err = run_main("catalog", "search", str(out), "--catalog", str(items),
                             "--query", "1,2,3")
    assert code == 2 and "--query has 3 values, expected 8" in err
    code, _, err = run_main("catalog", "search", str(out), "--catalog", str(items),
                             "--query", "1,x")
    assert code == 2 and "not a comma-separated list of numbers" in err
    other = tmp_path / "other.parquet"
    assert runner.invoke(app, ["catalog", "synth", "--items", "100", "--dim", "8",
                               "--out", str(other)]).exit_code == 0
    code, _, err = run_main("catalog", "search", str(out), "--catalog", str(other),
                             "--random-queries", "1")
    assert code == 1 and "index was built for catalog sha256" in err
    code, _, err = run_main("catalog", "search", str(tmp_path / "none"), "--catalog",
                             str(items), "--random-queries", "1")
    assert code == 1 and "no such index directory" in err


def test_bench_retrieval_small(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "retrieval", "--items", "3000", "--dim", "8",
                                 "--queries", "40", "--out-json", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    kinds = figures["kinds"]
    assert set(kinds) == {"flat", "hnsw", "ivf"}
    assert (figures["items"], figures["dim"], figures["queries"]) == (3000, 8, 40)
    vectors_mib = 3000 * 8 * 4 / 2**20  # what every kind stores at the least
    assert kinds["flat"]["recall_at_1"] == 1.0  # exact search
    assert kinds["flat"]["index_mib"] == pytest.approx(vectors_mib, rel=0.01)
    assert kinds["hnsw"]["params"] == {"M": 32, "efConstruction": 80, "efSearch": 64}
    assert kinds["ivf"]["params"]["nlist"] == default_ivf_nlist(3000)
    for kind, row in kinds.items():
        assert row["recall_at_1"] >= 0.9, kind  # 3 000 items of dimension 8: near exact
        assert row["index_mib"] >= vectors_mib, kind
        assert row["latency"]["requests"] == 40 // figures["queries_per_request"], kind
        assert row["latency"]["p99_ms"] >= row["latency"]["p50_ms"] > 0, kind
        assert row["batched_qps"] > 0, kind
        assert f"| {kind} |" in result.output


def test_console_script_has_no_traceback(tmp_path):
    """The installed entry point, in a fresh process."""
    path = _bad_catalog(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-c", "from flair_rec.cli.main import main; main()", "catalog",
         "validate", str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (
        f"error: {path}: column 'embedding' row 17 has 29 values, expected 30")


def test_unwritable_output_is_one_line_error_naming_it(tmp_path):
    """An OSError on a file the user named: ``error: <that file>: ...``, exit 1."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "items.parquet"  # its folder would have to replace a file
    code, stdout, err = run_main("catalog", "synth", "--items", "10", "--dim", "2",
                                  "--out", str(out))
    assert code == 1, (stdout, err)
    assert err.startswith(f"error: {out}: cannot create its folder {blocker}")
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err + stdout

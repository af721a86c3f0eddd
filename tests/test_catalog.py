"""Catalog reading / validation, normalisers, synthesis and the faiss ItemIndex."""

from __future__ import annotations

import json

import faiss
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from flair_rec.catalog import (
    ItemCatalog,
    ItemIndex,
    Normalizer,
    recall_at,
    sample_queries,
    synthesize_catalog,
)
from flair_rec.errors import CatalogError, UsageError

N, D = 40, 6


def _fsl(x: np.ndarray) -> pa.Array:
    x = np.asarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _good_columns(n: int = N, d: int = D) -> dict:
    rng = np.random.default_rng(0)
    return {
        "item_id": pa.array(np.arange(100, 100 + n, dtype=np.int64)),
        "embedding": _fsl(rng.standard_normal((n, d))),
        "features": _fsl(rng.standard_normal((n, 3))),
        "title": pa.array([f"item {i}" for i in range(n)]),
    }


def _ragged_embedding() -> pa.Array:
    rows = [[0.5] * 30 for _ in range(N)]
    rows[17] = [0.5] * 29
    return pa.array(rows, type=pa.list_(pa.float32()))


def _with(**changes) -> pa.Table:
    columns = _good_columns()
    for name, value in changes.items():
        if value is None:
            columns.pop(name)
        else:
            columns[name] = value
    return pa.table(columns)


def _nan_at(row: int, value: float = np.nan, d: int = D) -> pa.Array:
    x = np.random.default_rng(1).standard_normal((N, d)).astype(np.float32)
    x[row, 2] = value
    return _fsl(x)


def _list_with_null_value(row: int) -> pa.Array:
    rows = [[0.1] * D for _ in range(N)]
    rows[row][1] = None
    return pa.array(rows, type=pa.list_(pa.float32()))


def _ids_with(row: int, value) -> pa.Array:
    ids = list(range(N))
    ids[row] = value
    return pa.array(ids, type=pa.int64())


def _embedding_null_row(row: int) -> pa.Array:
    rows = [[0.1] * D for _ in range(N)]
    rows[row] = None
    return pa.array(rows, type=pa.list_(pa.float32()))


BAD_CATALOGS = [
    # (case id, table, read kwargs, expected message after "<path>: ")
    ("missing-item-id", _with(item_id=None), {}, "missing column 'item_id'"),
    ("missing-embedding", _with(embedding=None), {}, "missing column 'embedding'"),
    ("empty", _with().slice(0, 0), {}, "table is empty (0 rows)"),
    ("ragged", _with(embedding=_ragged_embedding()), {},
     "column 'embedding' row 17 has 29 values, expected 30"),
    ("wrong-dimension", _with(), {"expected_dim": 30},
     "column 'embedding' row 0 has 6 values, expected 30"),
    ("nan", _with(embedding=_nan_at(5)), {},
     "column 'embedding' row 5 has a non-finite value (nan) at position 2"),
    ("inf-features", _with(features=_nan_at(3, np.inf, d=3)), {},
     "column 'features' row 3 has a non-finite value (inf) at position 2"),
    ("null-value-in-list", _with(embedding=_list_with_null_value(6)), {},
     "column 'embedding' row 6 has a null value"),
    ("null-embedding-row", _with(embedding=_embedding_null_row(4)), {},
     "column 'embedding' row 4 is null"),
    ("non-numeric-embedding",
     _with(embedding=pa.array([["a"] * D] * N, type=pa.list_(pa.string()))), {},
     "column 'embedding' row 0 has non-numeric values (string), expected float"),
    ("scalar-embedding", _with(embedding=pa.array(np.ones(N))), {},
     "column 'embedding' has type double, expected fixed_size_list<float32>[D]"),
    ("duplicate-ids", _with(item_id=_ids_with(9, 2)), {},
     "column 'item_id' row 9 duplicates id 2 of row 2"),
    ("duplicate-string-ids", _with(item_id=pa.array([f"s{i % 30}" for i in range(N)])), {},
     "column 'item_id' row 30 duplicates id 's0' of row 0"),
    ("null-id", _with(item_id=_ids_with(1, None)), {}, "column 'item_id' row 1 is null"),
    ("negative-id", _with(item_id=_ids_with(3, -1)), {},
     "column 'item_id' row 3 has negative id -1"),
    ("float-ids", _with(item_id=pa.array(np.arange(N, dtype=np.float64))), {},
     "column 'item_id' has type double, expected int64 or string"),
    ("embedding-cols-missing",
     pa.table({"item_id": pa.array(range(N)), "e0": pa.array(np.ones(N))}),
     {"embedding_cols": ["e0", "e9"]}, "missing column 'e9'"),
    ("embedding-cols-non-numeric",
     pa.table({"item_id": pa.array(range(N)), "e0": pa.array(np.ones(N)),
               "e1": pa.array(["x"] * N)}),
     {"embedding_cols": ["e0", "e1"]}, "column 'e1' row 0 has non-numeric value 'x'"),
    ("embedding-cols-nan",
     pa.table({"item_id": pa.array(range(N)),
               "e0": pa.array([1.0, 2.0, float("nan")] + [0.0] * (N - 3))}),
     {"embedding_cols": ["e0"]}, "column 'e0' row 2 has a non-finite value (nan)"),
]


@pytest.mark.parametrize(
    "table, kwargs, message", [c[1:] for c in BAD_CATALOGS], ids=[c[0] for c in BAD_CATALOGS]
)
def test_bad_catalogs_name_file_column_and_row(tmp_path, table, kwargs, message):
    path = tmp_path / "items.parquet"
    pq.write_table(table, path)
    with pytest.raises(CatalogError) as info:
        ItemCatalog.read(path, **kwargs)
    text = str(info.value)
    assert text.startswith(f"{path}: "), text
    assert message in text, text
    assert "\n" not in text


def test_spec_message_format(tmp_path):
    path = tmp_path / "items.parquet"
    pq.write_table(_with(embedding=_ragged_embedding()), path)
    with pytest.raises(CatalogError, match=r"items\.parquet: column 'embedding' row 17 has 29 "
                                           r"values, expected 30$"):
        ItemCatalog.read(path)


@pytest.mark.parametrize("content", [b"", b"not a parquet file at all\n", b"PAR1garbagePAR1"])
def test_unreadable_file(tmp_path, content):
    path = tmp_path / "items.parquet"
    path.write_bytes(content)
    with pytest.raises(CatalogError, match="not a readable Parquet file"):
        ItemCatalog.read(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(CatalogError, match="no such file"):
        ItemCatalog.read(tmp_path / "nope.parquet")
    with pytest.raises(CatalogError, match="is a directory"):
        ItemCatalog.read(tmp_path)


def test_read_good_catalog_keeps_everything(tmp_path):
    table = _with()
    path = tmp_path / "items.parquet"
    pq.write_table(table, path)
    cat = ItemCatalog.read(path, normalization="none")
    assert cat.num_items == N and cat.dim == D
    np.testing.assert_array_equal(cat.item_ids, np.arange(100, 100 + N))
    np.testing.assert_array_equal(
        cat.embeddings, table.column("embedding").combine_chunks().flatten().to_numpy()
        .reshape(N, D))
    assert cat.features.shape == (N, 3)
    assert cat.metadata.column_names == ["title"]
    assert cat.string_ids is None and cat.source == path
    # list<float> (not fixed size) and float64 values read the same
    as_list = table.set_column(
        1, "embedding", pa.array(cat.embeddings.astype(np.float64).tolist()))
    pq.write_table(as_list, tmp_path / "list.parquet")
    other = ItemCatalog.read(tmp_path / "list.parquet", normalization="none")
    np.testing.assert_array_equal(other.embeddings, cat.embeddings)
    assert other.sha256 == cat.sha256


def test_embedding_cols(tmp_path):
    x = np.random.default_rng(2).standard_normal((N, 3)).astype(np.float32)
    table = pa.table({"item_id": pa.array(range(N)), "a": x[:, 0], "b": x[:, 1],
                      "c": pa.array(x[:, 2].astype(np.float64)), "label": ["z"] * N})
    pq.write_table(table, tmp_path / "cols.parquet")
    cat = ItemCatalog.read(tmp_path / "cols.parquet", embedding_cols=["a", "b", "c"],
                           normalization="none")
    np.testing.assert_array_equal(cat.embeddings, x)
    assert cat.metadata.column_names == ["label"]


def test_string_ids_mapping_and_write_round_trip(tmp_path):
    names = [f"sku-{i:03d}" for i in range(N)][::-1]
    pq.write_table(_with(item_id=pa.array(names)), tmp_path / "s.parquet")
    cat = ItemCatalog.read(tmp_path / "s.parquet")
    np.testing.assert_array_equal(cat.item_ids, np.arange(N))  # dense, in row order
    assert cat.string_ids == names
    assert cat.display_ids(np.array([0, 5, -1])) == [names[0], names[5], None]
    cat.write(tmp_path / "out.parquet")
    again = ItemCatalog.read(tmp_path / "out.parquet")
    assert again.string_ids == names and again.sha256 == cat.sha256
    np.testing.assert_array_equal(again.embeddings, cat.embeddings)
    assert again.metadata.column_names == ["title"]


def test_positions_mapping():
    x = np.random.default_rng(3).standard_normal((5, 2))
    cat = ItemCatalog.from_arrays(x, item_ids=np.array([50, 10, 40, 20, 30]))
    np.testing.assert_array_equal(cat.positions(np.array([[10, 30], [-1, 50]])),
                                  [[1, 4], [-1, 0]])
    with pytest.raises(CatalogError, match="item id 11 is not in the catalog"):
        cat.positions(np.array([11]))
    identity = ItemCatalog.from_arrays(x)
    np.testing.assert_array_equal(identity.positions(np.array([4, 0, -1])), [4, 0, -1])
    with pytest.raises(CatalogError, match="item id 5"):
        identity.positions(np.array([5]))


def test_from_arrays_validates():
    with pytest.raises(CatalogError, match="row 1 has a non-finite"):
        ItemCatalog.from_arrays(np.array([[0.0, 1.0], [np.nan, 0.0]]))
    with pytest.raises(CatalogError, match="duplicates id 1"):
        ItemCatalog.from_arrays(np.zeros((3, 2)), item_ids=np.array([1, 1, 2]))
    with pytest.raises(CatalogError, match="non-empty"):
        ItemCatalog.from_arrays(np.zeros((0, 2)))


# --------------------------------------------------------------------------- normalisers


@pytest.mark.parametrize("kind", ["minmax", "zscore", "l2", "none"])
def test_normalizer_round_trip_and_queries(kind):
    rng = np.random.default_rng(4)
    x = (rng.standard_normal((200, 5)) * [1, 10, 0.1, 3, 1] + [0, 5, -2, 1, 0]).astype(np.float32)
    x[:, 4] = 7.0  # a constant dimension must not produce NaN
    norm = Normalizer.fit(x, kind)
    restored = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert restored == norm
    queries = rng.standard_normal((3, 4, 5)).astype(np.float32)  # (B, k, D)
    out = norm.transform(queries)
    assert out.shape == queries.shape and out.dtype == np.float32
    np.testing.assert_array_equal(restored.transform(queries), out)
    # a query equal to an item lands exactly on that item's representation
    cat = ItemCatalog.from_arrays(x, normalization=kind)
    np.testing.assert_array_equal(norm.transform(x[7:8])[0], cat.representations[7])
    reps = cat.representations
    assert np.isfinite(reps).all()
    if kind == "minmax":
        assert reps.min() >= 0 and reps.max() <= 1
        np.testing.assert_allclose(reps[:, :4].min(axis=0), 0, atol=1e-6)
        np.testing.assert_allclose(reps[:, :4].max(axis=0), 1, atol=1e-6)
    elif kind == "zscore":
        np.testing.assert_allclose(reps[:, :4].mean(axis=0), 0, atol=1e-4)
        np.testing.assert_allclose(reps[:, :4].std(axis=0), 1, atol=1e-4)
    elif kind == "l2":
        np.testing.assert_allclose(np.linalg.norm(reps, axis=1), 1, rtol=1e-5)
    else:
        np.testing.assert_array_equal(reps, x)


def test_normalizer_errors():
    with pytest.raises(UsageError, match="normalization 'bogus'"):
        Normalizer.fit(np.zeros((2, 2)), "bogus")
    norm = Normalizer.fit(np.eye(3, dtype=np.float32), "minmax")
    with pytest.raises(CatalogError, match="dimension 2, expected 3"):
        norm.transform(np.zeros((1, 2)))


# --------------------------------------------------------------------------- synthesis


def test_synthesize_deterministic_and_structured():
    a = synthesize_catalog(3000, 8, seed=7, num_categories=4, num_subcategories=3)
    b = synthesize_catalog(3000, 8, seed=7, num_categories=4, num_subcategories=3)
    c = synthesize_catalog(3000, 8, seed=8, num_categories=4, num_subcategories=3)
    assert a.equals(b) and not a.equals(c)
    assert a.column_names == ["item_id", "embedding", "features", "category", "subcategory",
                              "popularity"]
    assert a.schema.field("embedding").type == pa.list_(pa.float32(), 8)
    cat = ItemCatalog.from_table(a, normalization="none")
    assert cat.features.shape == (3000, 8)
    category = a.column("category").to_numpy()
    sub = a.column("subcategory").to_numpy()
    assert set(np.unique(category)) <= set(range(4)) and (sub // 3 == category).all()
    # a mixture: items are much closer to their sub-category mean than to the global mean
    x = cat.embeddings
    within = np.mean([x[sub == s].var(axis=0).sum() for s in np.unique(sub)])
    assert within < 0.25 * x.var(axis=0).sum()
    popularity = a.column("popularity").to_numpy()
    assert popularity.max() == 1 and popularity.min() > 0
    assert synthesize_catalog(10, 4, feature_dim=2).schema.field("features").type == \
        pa.list_(pa.float32(), 2)


def test_sample_queries_deterministic():
    x = np.random.default_rng(0).standard_normal((100, 4)).astype(np.float32)
    np.testing.assert_array_equal(sample_queries(x, 9, seed=3), sample_queries(x, 9, seed=3))
    assert sample_queries(x, 9, seed=3).shape == (9, 4)


# --------------------------------------------------------------------------- index


def _brute_force(x: np.ndarray, q: np.ndarray, metric: str) -> np.ndarray:
    if metric == "l2":
        return ((q[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1)  # (Q, N)
    return q.astype(np.float64) @ x.T.astype(np.float64)


@pytest.mark.parametrize("metric", ["l2", "ip"])
@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf"])
def test_search_matches_numpy_brute_force(kind, metric):
    rng = np.random.default_rng(5)
    x = rng.standard_normal((600, 8)).astype(np.float32)
    x[1] = x[0]  # an exact tie: either id is right
    ids = rng.permutation(np.arange(10_000, 10_600))
    cat = ItemCatalog.from_arrays(x, item_ids=ids)
    # exhaustive settings so the approximate kinds must agree with brute force too
    params = {"hnsw": {"efSearch": 600}, "ivf": {"nlist": 8, "nprobe": 8}}.get(kind, {})
    index = cat.build_index(kind, metric=metric, **params)
    q = np.concatenate([x[:1], rng.standard_normal((19, 8))]).astype(np.float32)
    n = 5
    distances, found = index.search(q.reshape(4, 5, 8), n)  # (B, k, D) -> (B, k, n)
    assert distances.shape == found.shape == (4, 5, n)
    distances, found = distances.reshape(20, n), found.reshape(20, n)
    truth = _brute_force(x, q, metric)
    expected = np.sort(truth, axis=1)[:, :n] if metric == "l2" else -np.sort(-truth, axis=1)[:, :n]
    np.testing.assert_allclose(distances, expected, rtol=1e-4, atol=1e-4)
    # tie-tolerant: the returned ids' true distances equal the brute-force top-n distances
    positions = cat.positions(found)
    np.testing.assert_allclose(np.take_along_axis(truth, positions, axis=1), expected,
                               rtol=1e-4, atol=1e-4)
    if metric == "l2":
        assert set(found[0, :2].tolist()) == {ids[0], ids[1]}
    d2, pos2 = index.search_positions(q, n)
    np.testing.assert_array_equal(cat.item_ids[pos2], found)
    np.testing.assert_array_equal(d2, distances)


def test_fewer_items_than_n_and_bad_queries():
    cat = ItemCatalog.from_arrays(np.eye(3, dtype=np.float32))
    index = cat.build_index("flat")
    _, found = index.search(np.zeros(3, dtype=np.float32), 5)
    assert found.shape == (5,) and (found[3:] == -1).all() and set(found[:3]) == {0, 1, 2}
    with pytest.raises(UsageError, match=r"expected \(\.\.\., 3\)"):
        index.search(np.zeros((2, 4)), 1)
    with pytest.raises(UsageError, match="NaN"):
        index.search(np.full((1, 3), np.nan), 1)
    with pytest.raises(UsageError, match="index kind 'annoy'"):
        cat.build_index("annoy")
    with pytest.raises(UsageError, match="no parameter"):
        cat.build_index("flat", efSearch=3)
    with pytest.raises(UsageError, match="metric"):
        cat.build_index("flat", metric="cosine")


def test_auto_picks_by_size_with_one_rule_for_catalog_and_bundle():
    from flair_rec.catalog import AUTO_FLAT_MAX_ITEMS, resolve_index_kind
    from flair_rec.export import build_index

    assert AUTO_FLAT_MAX_ITEMS == 50_000
    assert resolve_index_kind("auto", 49_999) == "flat"
    assert resolve_index_kind("auto", 50_000) == "hnsw"
    assert resolve_index_kind("ivf", 10) == "ivf"
    x = np.random.default_rng(6).standard_normal((300, 4)).astype(np.float32)
    assert ItemCatalog.from_arrays(x).build_index("auto").kind == "flat"
    ids = np.arange(1000, 1300, dtype=np.int64)
    index, info = build_index(x, ids, kind="auto")  # a bundle's index: faiss ids = item ids
    assert info == {"kind": "flat", "metric": "l2"}
    assert index.search(x[:3], 1)[1][:, 0].tolist() == [1000, 1001, 1002]


def test_recall_is_tie_tolerant():
    x = np.repeat(np.random.default_rng(7).standard_normal((50, 4)), 2, axis=0)  # all pairs tie
    a = ItemCatalog.from_arrays(x).build_index("flat")
    # the same vectors inserted in reverse order: top-1 ids differ, distances do not
    b = ItemIndex.build(x[::-1], item_ids=np.arange(99, -1, -1), kind="flat")
    q = x[::2] + 0.01
    assert recall_at(b, a, q, 1) == 1.0
    assert recall_at(b, a, q, 2) == 1.0
    far = ItemIndex.build(x[:2] + 100, kind="flat")  # wrong answers are misses
    assert recall_at(far, a, q, 1) < 0.1


@pytest.fixture(scope="module")
def clustered_100k():
    cat = ItemCatalog.from_table(synthesize_catalog(100_000, 16, seed=11))
    queries = sample_queries(cat.representations, 1000, seed=12)
    return cat, queries, cat.build_index("flat")


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_default_recall_on_100k_clustered(clustered_100k, kind):
    cat, queries, exact = clustered_100k
    index = cat.build_index(kind)
    recall = recall_at(index, exact, queries, 1)
    assert recall >= 0.95, (kind, index.params, recall)
    assert index.params == (
        {"M": 32, "efConstruction": 80, "efSearch": 64} if kind == "hnsw"
        else {"nlist": 1265, "nprobe": 20})


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(8)
    cat = ItemCatalog.from_arrays(rng.standard_normal((500, 8)),
                                  item_ids=rng.permutation(5000)[:500], normalization="zscore")
    index = cat.build_index("ivf", nlist=10, nprobe=3)
    index.save(tmp_path / "idx")
    manifest = json.loads((tmp_path / "idx" / "manifest.json").read_text())
    assert manifest["dimension"] == 8 and manifest["count"] == 500
    assert manifest["kind"] == "ivf" and manifest["metric"] == "l2"
    assert manifest["parameters"] == {"nlist": 10, "nprobe": 3}
    assert manifest["normalization"] == cat.normalizer.to_dict()
    assert manifest["catalog_sha256"] == cat.sha256
    assert manifest["faiss_version"] == faiss.__version__ and manifest["created_at"]
    loaded = ItemIndex.load(tmp_path / "idx", cat)
    assert loaded.params == index.params and loaded.normalizer == cat.normalizer
    q = cat.normalizer.transform(rng.standard_normal((7, 8)))
    for method in ("search", "search_positions"):
        np.testing.assert_array_equal(getattr(loaded, method)(q, 4)[1],
                                      getattr(index, method)(q, 4)[1])
    # index.faiss is a plain faiss index whose ids are the item ids
    plain = faiss.read_index(str(tmp_path / "idx" / "index.faiss"))
    _, ids = plain.search(q, 1)
    assert set(ids.ravel()) <= set(cat.item_ids.tolist())
    loaded.set_search_params(nprobe=10)
    assert loaded.params["nprobe"] == 10
    with pytest.raises(UsageError, match="efSearch"):
        loaded.set_search_params(efSearch=5)


def test_load_against_another_catalog_fails(tmp_path):
    x = np.random.default_rng(9).standard_normal((100, 4)).astype(np.float32)
    cat = ItemCatalog.from_arrays(x)
    cat.build_index("flat").save(tmp_path / "idx")
    other = ItemCatalog.from_arrays(x + 1)
    with pytest.raises(CatalogError, match="index was built for catalog sha256"):
        ItemIndex.load(tmp_path / "idx", other)
    renormalised = ItemCatalog.from_arrays(x, normalization="minmax")
    with pytest.raises(CatalogError, match="normalization 'none'"):
        ItemIndex.load(tmp_path / "idx", renormalised)


def test_load_errors(tmp_path):
    with pytest.raises(CatalogError, match="no such index directory"):
        ItemIndex.load(tmp_path / "missing")
    cat = ItemCatalog.from_arrays(np.eye(4, dtype=np.float32))
    cat.build_index("flat").save(tmp_path / "idx")
    (tmp_path / "idx" / "index.faiss").write_bytes(b"garbage")
    with pytest.raises(CatalogError, match="not a readable faiss index"):
        ItemIndex.load(tmp_path / "idx")
    (tmp_path / "idx" / "manifest.json").write_text("{")
    with pytest.raises(CatalogError, match="not a valid index manifest"):
        ItemIndex.load(tmp_path / "idx")
    (tmp_path / "idx" / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CatalogError, match=r"not a valid index manifest \(nested too deeply"):
        ItemIndex.load(tmp_path / "idx")
    (tmp_path / "idx" / "manifest.json").write_text('{"count": ' + "7" * 5000 + "}")
    with pytest.raises(CatalogError, match="not a valid index manifest .*Exceeds the limit"):
        ItemIndex.load(tmp_path / "idx")
    (tmp_path / "idx" / "manifest.json").unlink()
    with pytest.raises(CatalogError, match="missing manifest.json"):
        ItemIndex.load(tmp_path / "idx")


def test_errors_in_later_row_groups_report_the_file_row(tmp_path):
    rows = [[0.1] * 4 for _ in range(100)]
    rows[77] = [0.1] * 3
    path = tmp_path / "items.parquet"
    pq.write_table(pa.table({"item_id": np.arange(100), "embedding": rows}), path,
                   row_group_size=10)
    with pytest.raises(CatalogError, match="row 77 has 3 values, expected 4"):
        ItemCatalog.read(path)


def test_finite_values_that_overflow_float32_are_refused_not_indexed_as_nan(tmp_path):
    """Values near +-3e38 are finite, but a min-max span over them is not: the catalog
    indexed NaN representations and validate said ok."""
    x = np.random.default_rng(0).random((50, 4), dtype=np.float32)
    x[3, 1], x[7, 1] = 3.0e38, -3.0e38
    path = tmp_path / "huge.parquet"
    pq.write_table(pa.table({"item_id": np.arange(50), "embedding": list(x)}), path)
    with pytest.raises(CatalogError, match=r"huge.parquet: embedding row 3 becomes nan at "
                                           r"position 1 under minmax normalisation"):
        ItemCatalog.read(path)
    with pytest.raises(CatalogError, match="squared norm overflows float32"):
        ItemCatalog.read(path, normalization="none")
    for kind in ("zscore", "l2"):  # these normalise such values to finite, small numbers
        assert np.abs(ItemCatalog.read(path, normalization=kind).representations).max() < 10
    from flair_rec.cli.main import main

    for command in (["catalog", "validate", str(path)],
                    ["catalog", "index", str(path), "--out", str(tmp_path / "index")]):
        with pytest.raises(SystemExit) as exit_info:
            main(command)
        assert exit_info.value.code == 1
    assert not (tmp_path / "index").exists()


def test_dictionary_encoded_ids_read_as_their_values(tmp_path):
    """pandas categories and Spark write string ids dictionary-encoded: same catalog, same
    content hash as the plain column (they were refused)."""
    emb = pa.FixedSizeListArray.from_arrays(
        pa.array(np.random.default_rng(0).random(8, dtype=np.float32)), 2)
    for name, ids in (("dict", pa.array(["a", "b", "c", "a2"]).dictionary_encode()),
                      ("plain", pa.array(["a", "b", "c", "a2"])),
                      ("dict-int", pa.array([5, 7, 9, 11]).dictionary_encode())):
        pq.write_table(pa.table({"item_id": ids, "embedding": emb}), tmp_path / f"{name}.parquet")
    encoded, plain = (ItemCatalog.read(tmp_path / f"{n}.parquet") for n in ("dict", "plain"))
    assert encoded.string_ids == ["a", "b", "c", "a2"] and encoded.sha256 == plain.sha256
    assert ItemCatalog.read(tmp_path / "dict-int.parquet").item_ids.tolist() == [5, 7, 9, 11]

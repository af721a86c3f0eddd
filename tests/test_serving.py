"""Recommender over real bundles (real ONNX graphs, onnxruntime and faiss).

The bundles here come from small hand-written torch modules with the agents'
export signatures; ``test_export.py`` covers bundles of the real agents. The
reference for every check is a direct torch + brute-force numpy computation.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch")

from support.bundles import (  # noqa: E402
    DIM,
    STATE_DIM,
    ShortSelection,
    TinyActor,
    make_tiny_bundle,
    random_states,
)
from support.cli import run_cli  # noqa: E402

from flair_rec.errors import BundleError, UsageError  # noqa: E402
from flair_rec.export import write_bundle  # noqa: E402
from flair_rec.propensity import position_marginals, slate_probability  # noqa: E402
from flair_rec.serving import Recommender, load_bundle  # noqa: E402


def reference(actor, selection, ids, reps, states, *, npq: int, m: int, exclude=None):
    """Torch + brute-force numpy: the documented candidate rule (flair_rec.candidates) and
    slate rule, row by row."""
    with torch.no_grad():
        queries = actor(torch.from_numpy(states)).numpy()  # (B, q, D)
    slates, candidate_sets = [], []
    for b in range(len(states)):
        banned = set() if exclude is None else set(exclude[b])
        allowed = np.array([i not in banned for i in ids])
        candidates: list[int] = []
        ranked = []  # per query: allowed item ids, nearest first
        for query in queries[b]:
            dist = ((reps - query) ** 2).sum(axis=1)
            ranked.append([int(ids[p]) for p in np.argsort(dist, kind="stable") if allowed[p]])
        distinct = m > 1 and len(ranked) > 1  # slates: no item taken twice
        for near in ranked:  # query by query, its npq nearest usable items
            usable = [item for item in near if not (distinct and item in candidates)]
            candidates += usable[:npq]
        order_ids = np.argsort(ids)
        pos = order_ids[np.searchsorted(ids[order_ids], candidates)]
        with torch.no_grad():
            scores = selection(torch.from_numpy(states[b: b + 1]),
                               torch.from_numpy(reps[pos][None])).numpy()[0]
        top = np.argsort(-scores, kind="stable")[:m]
        slates.append([candidates[t] for t in top])
        candidate_sets.append(set(candidates))
    return np.asarray(slates), candidate_sets


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_bundle(tmp_path_factory.mktemp("bundle") / "b")


@pytest.mark.parametrize("m", [1, 3])
def test_recommend_matches_torch_reference(tiny, m):
    path, actor, selection, ids, reps = tiny
    rec = Recommender(path)
    states = random_states(64)
    out = rec.recommend(states, m=m)
    want, candidate_sets = reference(actor, selection, ids, reps, states, npq=1, m=m)
    assert out.item_ids.shape == (64, m) and out.item_ids.dtype == np.int64
    # Slates agree up to float ties between onnxruntime and torch (tie-tolerant comparison).
    assert (out.item_ids == want).all(axis=1).mean() >= 0.98
    for b in range(64):
        got = set(out.candidate_ids[b][out.candidate_ids[b] >= 0].tolist())
        assert got == candidate_sets[b]
    assert np.all(out.slate_pscore == 1.0) and np.all(out.pscore_item_position == 1.0)
    # Scores of the slate are its candidates' scores, best first.
    assert np.all(np.diff(out.scores, axis=1) <= 0)
    # Batched == one at a time.
    single = np.concatenate([rec.recommend(s, m=m).item_ids for s in states[:16]])
    np.testing.assert_array_equal(single, out.item_ids[:16])


def test_exclusions_replace_the_nearest_item(tiny):
    path, actor, selection, ids, reps = tiny
    rec = Recommender(path)
    states = random_states(32, seed=2)
    first = rec.recommend(states, m=2)
    # Exclude everything the first call retrieved, plus some random ids.
    rng = np.random.default_rng(0)
    exclude = [sorted(set(first.candidate_ids[b][first.candidate_ids[b] >= 0].tolist())
                      | set(rng.integers(0, 200, 10).tolist())) for b in range(32)]
    out = rec.recommend(states, m=2, exclude=exclude)
    want, candidate_sets = reference(actor, selection, ids, reps, states, npq=1, m=2,
                                     exclude=exclude)
    for b in range(32):
        got = out.candidate_ids[b][out.candidate_ids[b] >= 0]
        assert not set(got.tolist()) & set(exclude[b])
        assert not set(out.item_ids[b].tolist()) & set(exclude[b])
        assert set(got.tolist()) == candidate_sets[b]
    assert (out.item_ids == want).all(axis=1).mean() >= 0.95
    # One flat list applies to every row.
    flat = rec.recommend(states[:4], m=1, exclude=exclude[0])
    assert not set(flat.item_ids.ravel().tolist()) & set(exclude[0])


def test_duplicates_removed_and_slate_filled(tmp_path):
    # A catalog of 3 items with k = 4 queries: queries must collide, the slate still fills.
    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=3, seed=3)
    rec = Recommender(path)
    out = rec.recommend(random_states(20, seed=4), m=3)
    for b in range(20):
        assert sorted(out.item_ids[b].tolist()) == [0, 1, 2]
        valid = out.candidate_ids[b][out.candidate_ids[b] >= 0]
        assert len(set(valid.tolist())) == len(valid)
        assert np.all(np.isneginf(out.candidate_scores[b][out.candidate_ids[b] < 0]))


def test_non_contiguous_item_ids_and_neighbours_per_query(tmp_path):
    ids = np.arange(300, dtype=np.int64)[::-1] * 7 + 1000  # faiss ids = item ids, unsorted
    path, actor, selection, ids, reps = make_tiny_bundle(tmp_path / "b", num_items=300, k=4,
                                                         num_queries=1, item_ids=ids, seed=5)
    manifest = load_bundle(path).manifest
    assert (manifest.num_queries, manifest.neighbours_per_query) == (1, 4)
    rec = Recommender(path)
    states = random_states(40, seed=6)
    out = rec.recommend(states, m=2)
    want, candidate_sets = reference(actor, selection, ids, reps, states, npq=4, m=2)
    assert set(np.unique(out.item_ids)) <= set(ids.tolist())
    assert (out.item_ids == want).all(axis=1).mean() >= 0.95
    assert all(set(out.candidate_ids[b].tolist()) == candidate_sets[b] for b in range(40))


def test_epsilon_exploration_has_exact_propensities(tiny):
    path, *_ = tiny
    rec = Recommender(path)
    states = random_states(8, seed=7)
    greedy = rec.recommend(states, m=2)
    out = rec.recommend(states, m=2, epsilon=0.3, rng=np.random.default_rng(0))
    positions = out.candidate_ids  # identity ids: positions == ids
    want = slate_probability(out.item_ids, positions, out.candidate_scores, epsilon=0.3,
                             pool="catalog", num_items=200)
    np.testing.assert_allclose(out.slate_pscore, want)
    marg = position_marginals(out.item_ids, positions, out.candidate_scores, epsilon=0.3,
                              pool="catalog", num_items=200)
    np.testing.assert_allclose(out.pscore_item_position, marg)
    assert out.epsilon == 0.3 and np.all(out.slate_pscore > 0)
    # Monte Carlo: the greedy slate of row 0 is drawn as often as its propensity says.
    draws = 3000
    many = rec.recommend(np.repeat(states[:1], draws, axis=0), m=2, epsilon=0.3,
                         rng=np.random.default_rng(1))
    hit = (many.item_ids == greedy.item_ids[0]).all(axis=1)
    p = many.slate_pscore[hit][0]
    assert abs(hit.mean() - p) < 4 * np.sqrt(p * (1 - p) / draws)
    # The slate's scores are the selection network's scores of those items.
    sel = out.scores
    assert sel.shape == (8, 2) and np.isfinite(sel).all()
    with pytest.raises(UsageError, match="rng"):
        rec.recommend(states, epsilon=0.1)


def test_bad_inputs_raise_usage_errors(tiny):
    rec = Recommender(tiny[0])
    with pytest.raises(UsageError, match=r"shape \(B, 6\)"):
        rec.recommend(np.zeros((2, 5), dtype=np.float32))
    with pytest.raises(UsageError, match="NaN"):
        rec.recommend(np.full((1, 6), np.nan))
    with pytest.raises(UsageError, match="row 1 has NaN or infinite"):
        rec.recommend(np.array([[0.0] * 6, [0.0] * 5 + [-np.inf]]))
    # finite values whose squares overflow float32 (the one-pass check's sum) are states
    large = rec.recommend(np.full((1, 6), 3e38, dtype=np.float32))  # (warnings are errors)
    assert len(large) == 1 and large.item_ids[0, 0] in set(rec.item_ids.tolist())
    with pytest.raises(UsageError, match="m must be"):
        rec.recommend(np.zeros(6), m=5)
    with pytest.raises(UsageError, match="m must be"):
        rec.recommend(np.zeros(6), m=0)
    with pytest.raises(UsageError, match="exclude has 3 rows"):
        rec.recommend(np.zeros((2, 6)), exclude=[[1], [2], [3]])
    with pytest.raises(UsageError, match="integer"):
        rec.recommend(np.zeros((1, 6)), exclude=[[1.5]])


def test_bundle_validation(tmp_path):
    path, *_ = make_tiny_bundle(tmp_path / "b")
    with pytest.raises(BundleError, match="already exists"):
        make_tiny_bundle(tmp_path / "b")
    with pytest.raises(BundleError, match="not a bundle directory"):
        Recommender(tmp_path / "nowhere")
    manifest = json.loads((path / "manifest.json").read_text())
    bad = dict(manifest, format_version=99)
    (path / "manifest.json").write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="format_version"):
        Recommender(path)
    bad = {key: v for key, v in manifest.items() if key != "state_dim"}
    (path / "manifest.json").write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="missing field 'state_dim'"):
        Recommender(path)
    (path / "manifest.json").write_text(json.dumps(manifest))
    reps = np.load(path / "representations.npy")
    np.save(path / "representations.npy", reps + 1)
    with pytest.raises(BundleError, match=r"representations.npy: sha256 .* does not match"):
        Recommender(path)
    np.save(path / "representations.npy", reps)
    (path / "index.faiss").unlink()
    with pytest.raises(BundleError, match="missing index.faiss"):
        Recommender(path)
    # no temp dirs left (the writer lock of the bundle stays beside it)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".") and p.suffix != ".lock"]


def test_serving_never_imports_torch(tiny, tmp_path):
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np
        import flair_rec, flair_rec.serving
        from flair_rec.serving import Recommender, create_app
        rec = Recommender({str(tiny[0])!r})
        out = rec.recommend(np.zeros((3, {STATE_DIM}), dtype=np.float32), m=2, exclude=[1, 2],
                            epsilon=0.2, rng=np.random.default_rng(0))
        create_app({str(tiny[0])!r})
        import flair_rec.cli.recommend, flair_rec.cli.serve
        assert out.item_ids.shape == (3, 2)
        print("ok", sorted(m for m in sys.modules if m.startswith("torch")))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok ['torch']"  # only our None placeholder


def test_cli_recommend(tiny, tmp_path):
    from typer.testing import CliRunner

    from flair_rec.cli.main import app

    path = str(tiny[0])
    rec = Recommender(path)
    state = random_states(1, seed=9)[0]
    want = rec.recommend(state, m=2, exclude=[3, 4]).item_ids[0].tolist()
    runner = CliRunner()
    text = ",".join(f"{v:.9g}" for v in state)
    result = runner.invoke(app, ["recommend", path, "--state", text, "--m", "2",
                                 "--exclude", "3,4", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.strip())["items"] == want
    states = random_states(5, seed=10)
    pq.write_table(pa.table({"state": pa.array(states.tolist(), pa.list_(pa.float32()))}),
                   tmp_path / "states.parquet")
    result = runner.invoke(app, ["recommend", path, "--states", str(tmp_path / "states.parquet")])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 5 and lines[0].startswith("row 0: items")
    assert str(rec.recommend(states).item_ids[4].tolist()) in lines[4]


def test_cli_recommend_errors_are_one_line(tiny, tmp_path):
    from flair_rec.cli.main import main

    cases = [
        (["recommend", str(tiny[0]), "--state", "1,2"], "state_dim=6"),
        (["recommend", str(tiny[0]), "--state", "a,b"], "comma-separated numbers"),
        (["recommend", str(tmp_path / "missing"), "--state", "1"], "not a bundle directory"),
        (["recommend", str(tiny[0]), "--state", "0,0,0,0,0,0", "--m", "9"], "m must be"),
    ]
    for argv, message in cases:
        done = run_cli(*argv)  # in this process
        assert done.returncode in (1, 2), done.stderr
        assert done.stderr.startswith("error: ") and message in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
    assert callable(main)


def test_cli_serve_start_up_errors_are_one_line(tiny, tmp_path):
    """A bad --log-dir or a busy port: one ``error:`` line and exit 1, before uvicorn starts."""
    import socket

    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cases = [
            (["--log-dir", str(not_a_dir / "log")], "cannot create the decision log"),
            (["--port", str(port)], f"--port {port}: cannot listen there"),
        ]
        for extra, message in cases:
            # a child: serve sets PROMETHEUS_MULTIPROC_DIR for prometheus_client, which reads
            # it when first imported; in this process that mode would stay for later servers
            done = subprocess.run([sys.executable, "-c",
                                   "from flair_rec.cli.main import main; main()",
                                   "serve", str(tiny[0]), *extra],
                                  capture_output=True, text=True, timeout=120)
            assert done.returncode == 1, done.stderr
            assert done.stderr.startswith("error: ") and message in done.stderr, done.stderr
            assert len(done.stderr.strip().splitlines()) == 1, done.stderr


# ----------------------------------------------------------- ids, exclusions, batching


def test_string_catalog_answers_in_its_own_ids(tmp_path):
    keys = np.asarray([f"sku-{i:03d}" for i in range(60)], dtype=object)
    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=60, item_keys=keys, seed=2)
    rec = Recommender(path)
    states = random_states(12, seed=3)
    out = rec.recommend(states, m=2, exclude=["sku-007", "sku-999"])
    assert out.item_ids.dtype == object and out.item_positions.dtype == np.int64
    np.testing.assert_array_equal(out.item_ids, keys[out.item_positions])
    valid = out.candidate_positions >= 0
    np.testing.assert_array_equal(out.candidate_ids[valid], keys[out.candidate_positions[valid]])
    assert (out.candidate_ids[~valid] == None).all()  # noqa: E711 - padding of strings
    assert "sku-007" not in out.item_ids and out.excluded_unknown.tolist() == [1] * 12
    # the same answer as without the unknown id
    plain = rec.recommend(states, m=2, exclude=["sku-007"])
    np.testing.assert_array_equal(plain.item_ids, out.item_ids)
    assert plain.excluded_unknown.tolist() == [0] * 12
    with pytest.raises(UsageError, match="exclude row 0: item 'sku-999' is not an item id"):
        Recommender(path, strict_exclude=True).recommend(states, exclude=["sku-999"])
    with pytest.raises(UsageError, match="exclude row 0: 7 is not an item id of this catalog"):
        rec.recommend(states, exclude=[7])


def test_unknown_exclude_ids_are_ignored_and_counted(tiny):
    rec = Recommender(tiny[0])
    states = random_states(6, seed=4)
    out = rec.recommend(states, m=2, exclude=[[5, 99_999, -3, 99_999]] * 6)
    want = rec.recommend(states, m=2, exclude=[5])
    for name in ("item_ids", "candidate_ids", "candidate_scores", "slate_pscore"):
        np.testing.assert_array_equal(getattr(out, name), getattr(want, name))
    assert out.excluded_unknown.tolist() == [2] * 6  # distinct ids: 99 999 and -3
    strict = Recommender(tiny[0], strict_exclude=True)
    with pytest.raises(UsageError, match="exclude row 0: -3 is not an item id"):
        strict.recommend(states, exclude=[5, 99_999, -3])
    assert strict.metadata()["strict_exclude"] is True


@pytest.mark.parametrize("index_kind", ["flat", "hnsw"])
def test_recommend_many_answers_each_request_as_alone(tmp_path, index_kind):
    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=300, index_kind=index_kind, seed=6)
    rec = Recommender(path)
    states = random_states(40, seed=8)
    asks = [  # (rows, m, exclude, epsilon)
        (slice(0, 1), 1, None, 0.0), (slice(1, 4), 3, [[1, 2], [3], [4, 5, 6]], 0.0),
        (slice(4, 5), 2, [7, 8, 999], 0.3), (slice(5, 15), 1, [0], 0.0),
        (slice(15, 16), 4, None, 0.5), (slice(16, 40), 2, None, 0.0)]

    def requests(seed):
        rng = np.random.default_rng(seed)
        return [(states[rows], m, exclude, epsilon, rng) for rows, m, exclude, epsilon in asks]

    alone = [rec.recommend(s, m, e, epsilon=eps, rng=rng) for s, m, e, eps, rng in requests(3)]
    together = rec.recommend_many([rec.request(s, m, e, epsilon=eps, rng=rng)
                                   for s, m, e, eps, rng in requests(3)])
    assert rec.last_timings.keys() == {"actor", "search", "candidates", "selection", "slate"}
    for one, many in zip(alone, together, strict=True):
        for name in ("item_ids", "scores", "candidate_ids", "candidate_scores", "slate_pscore",
                     "pscore_item_position", "pscore_cascade", "item_positions",
                     "candidate_positions", "excluded_unknown"):
            np.testing.assert_array_equal(getattr(one, name), getattr(many, name), name)
        assert one.epsilon == many.epsilon
    assert together[2].excluded_unknown.tolist() == [1]


def test_faiss_threads_hold_in_the_calling_thread(tiny):
    import threading

    import faiss

    rec = Recommender(tiny[0], faiss_threads=1, intra_op_threads=1)
    assert (rec.metadata()["faiss_threads"], rec.metadata()["ort_threads"]) == (1, 1)
    seen = []

    def call():  # OpenMP settings are per thread: a new one starts with every core
        rec.recommend(random_states(2))
        seen.append(faiss.omp_get_max_threads())

    thread = threading.Thread(target=call)
    thread.start()
    thread.join()
    assert seen == [1]
    with pytest.raises(UsageError, match="faiss_threads must be an integer in 1..256"):
        Recommender(tiny[0], faiss_threads=0)


def test_loading_runs_the_graphs_on_a_probe_batch(tmp_path):

    torch.manual_seed(0)
    reps = np.random.default_rng(0).random((50, DIM), dtype=np.float32)
    path = write_bundle(tmp_path / "short", retrieval=TinyActor(STATE_DIM, 4, DIM).eval(),
                        selection=ShortSelection(STATE_DIM, DIM).eval(), state_dim=STATE_DIM,
                        item_ids=np.arange(50), representations=reps, agent="tiny", k=4)
    with pytest.raises(BundleError, match=r"selection.onnx: returns float32 \(2, 1\) for a "
                                          r"probe batch of 2 states, expected float32 \(2, 4\)"):
        Recommender(path)


def test_index_ids_must_be_the_bundles_item_ids(tmp_path):
    from flair_rec.export import part_hashes
    from flair_rec.utils import sha256_arrays

    path, *_ = make_tiny_bundle(tmp_path / "b", num_items=40)
    ids = np.load(path / "item_ids.npy")
    ids[0] = -1  # the index still answers id 0
    np.save(path / "item_ids.npy", ids)
    manifest = json.loads((path / "manifest.json").read_text())  # re-hashed, as an attacker
    manifest.update(files=part_hashes(path), representations_sha256=sha256_arrays(
        ids, np.load(path / "representations.npy")))
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="index.faiss: the index returns id 0, which "
                                          "item_ids.npy does not hold"):
        load_bundle(path)
    np.save(path / "item_ids.npy", np.zeros(0, dtype=np.int64))
    (path / "item_ids.npy").write_bytes(b"")  # an empty file
    with pytest.raises(BundleError, match="item_ids.npy: cannot be read as a .npy array"):
        load_bundle(path, verify_hash=False)


def test_the_small_array_checks_agree_with_numpy():
    """The one-user path's finiteness and minimum checks (a Python pass for small arrays,
    numpy above) give numpy's answers, at the float32 extremes too."""
    from flair_rec.serving.recommender import _all_finite, _smallest

    rng = np.random.default_rng(0)
    big = np.finfo(np.float32).max
    for size in (1, 4, 16, 17, 40):
        for fill in (0.5, big, -big):
            array = np.full(size, fill, dtype=np.float32)
            assert _all_finite(array)  # finite float32 extremes never overflow the check
            for bad in (np.nan, np.inf, -np.inf):
                broken = array.copy()
                broken[rng.integers(size)] = bad
                assert not _all_finite(broken)
        ids = rng.integers(-1, 1000, size)
        assert _smallest(ids) == ids.min()
        assert _smallest(ids.reshape(1, -1)) == ids.min()

"""``flair-rec bundle update``: add / retire round trips on real flat, HNSW and IVF bundles."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import faiss
import numpy as np
import pyarrow as pa
import pytest

pytest.importorskip("torch")

from support.bundles import DIM, STATE_DIM, make_tiny_bundle, random_states  # noqa: E402
from support.catalogs import write_ids, write_items  # noqa: E402
from support.cli import Ran, run_cli  # noqa: E402

from flair_rec.bundle_update import update_bundle  # noqa: E402
from flair_rec.catalog import Normalizer  # noqa: E402
from flair_rec.errors import BundleError, CatalogError  # noqa: E402
from flair_rec.export import build_index, write_bundle  # noqa: E402
from flair_rec.serving import Recommender, load_bundle  # noqa: E402

faiss.omp_set_num_threads(1)
NUM_ITEMS = 300


def served_ids(bundle: Path, states: np.ndarray, *, epsilon: float = 0.0) -> set[int]:
    """Every item id the bundle puts among the candidates or in a slate for ``states``."""
    rec = Recommender(bundle)
    out = rec.recommend(states, m=2, epsilon=epsilon, rng=np.random.default_rng(0))
    return set(out.candidate_ids[out.candidate_ids >= 0].tolist()) | set(
        out.item_ids.reshape(-1).tolist())


@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf"])
def test_add_and_retire_round_trip(tmp_path, kind):
    bundle, actor, selection, ids, reps = make_tiny_bundle(tmp_path / "v1", num_items=NUM_ITEMS,
                                                           index_kind=kind)
    before = load_bundle(bundle).manifest
    rng = np.random.default_rng(5)
    new_ids = np.arange(1000, 1030, dtype=np.int64)
    new_reps = rng.random((30, DIM), dtype=np.float32)
    retired = ids[::10]  # 30 items
    summary = update_bundle(bundle, add=write_items(tmp_path / "new.parquet", new_ids, new_reps),
                            retire=write_ids(tmp_path / "retire.txt", retired),
                            out=tmp_path / "v2")
    assert (summary.added, summary.retired, summary.num_items) == (30, 30, NUM_ITEMS)
    assert summary.index_method == ("rebuilt" if kind == "hnsw" else "incremental")
    updated = load_bundle(tmp_path / "v2")  # verifies every file's sha256
    after = updated.manifest
    assert after.index["kind"] == kind and after.num_items == NUM_ITEMS
    assert after.policy_version == before.policy_version
    assert after.index_version == summary.index_version != before.index_version
    assert after.training_catalog_sha256 == before.catalog_sha256
    assert after.catalog_sha256 != before.catalog_sha256
    assert [u["added"] for u in after.updates] == [30] and after.updates[0][
        "previous_index_version"] == before.index_version
    keep = ~np.isin(ids, retired)
    np.testing.assert_array_equal(updated.item_ids, np.concatenate([ids[keep], new_ids]))
    np.testing.assert_array_equal(updated.representations, np.concatenate([reps[keep], new_reps]))
    assert updated.index.ntotal == NUM_ITEMS
    # every served item finds itself; retired ones are gone from the index
    _, found = updated.index.search(new_reps, 1)
    np.testing.assert_array_equal(found[:, 0], new_ids)
    _, found = updated.index.search(reps[~keep], 5)
    assert not np.isin(found, retired).any()
    # retired items are never served, greedy or exploring over the whole catalog
    states = random_states(400, seed=3)
    for epsilon in (0.0, 0.5):
        shown = served_ids(tmp_path / "v2", states, epsilon=epsilon)
        assert not shown & set(retired.tolist())
        assert shown <= set(updated.item_ids.tolist())
    assert shown & set(new_ids.tolist())  # the added items are served
    # the old bundle is untouched
    assert load_bundle(bundle).manifest.index_version == before.index_version

    # the index answers like one built from scratch on the final items (flat: exactly)
    exact = faiss.IndexFlatL2(DIM)
    exact.add(updated.representations)
    queries = np.random.default_rng(9).random((200, DIM), dtype=np.float32)
    _, truth = exact.search(queries, 1)
    _, got = updated.index.search(queries, 1)
    recall = float((got[:, 0] == updated.item_ids[truth[:, 0]]).mean())
    assert recall >= (1.0 if kind == "flat" else 0.9), recall
    fresh = write_bundle(tmp_path / "fresh", retrieval=actor, selection=selection,
                         state_dim=STATE_DIM, item_ids=updated.item_ids,
                         representations=updated.representations, agent="tiny", k=4,
                         index_kind=kind, run_id="test-run")
    if kind == "flat":
        np.testing.assert_array_equal(Recommender(tmp_path / "v2").recommend(states, m=2).item_ids,
                                      Recommender(fresh).recommend(states, m=2).item_ids)

    # retiring the added items again in place gives back the original catalog
    update_bundle(tmp_path / "v2", retire=write_ids(tmp_path / "back.txt", new_ids),
                  add=write_items(tmp_path / "old.parquet", retired, reps[~keep]))
    back = load_bundle(tmp_path / "v2")
    order = np.argsort(back.item_ids)
    np.testing.assert_array_equal(back.item_ids[order], ids)
    np.testing.assert_array_equal(back.representations[order], reps)
    assert len(back.manifest.updates) == 2
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["fresh", "v1", "v2"]
    if kind == "flat":  # exact index: the round trip serves exactly what the original did
        original = Recommender(bundle).recommend(states, m=2)
        again = Recommender(tmp_path / "v2").recommend(states, m=2)
        np.testing.assert_array_equal(again.item_ids, original.item_ids)


def test_hnsw_additions_are_incremental(tmp_path):
    bundle, *_ = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS, index_kind="hnsw")
    new_reps = np.random.default_rng(1).random((20, DIM), dtype=np.float32)
    summary = update_bundle(bundle, add=write_items(tmp_path / "n.parquet",
                                                    np.arange(500, 520), new_reps))
    assert summary.index_method == "incremental"
    manifest = load_bundle(bundle).manifest
    assert manifest.index["efSearch"] == 64 and manifest.num_items == NUM_ITEMS + 20
    # --rebuild rebuilds any kind (IVF: retrains its centroids)
    ivf, *_ = make_tiny_bundle(tmp_path / "ivf", num_items=NUM_ITEMS, index_kind="ivf")
    summary = update_bundle(ivf, add=tmp_path / "n.parquet", rebuild=True)
    assert summary.index_method == "rebuilt" and load_bundle(ivf).manifest.index["kind"] == "ivf"


def test_new_items_use_the_training_normaliser(tmp_path):
    raw = np.random.default_rng(0).normal(5.0, 2.0, (NUM_ITEMS, DIM)).astype(np.float32)
    normalizer = Normalizer.fit(raw, "minmax")
    bundle, *_ = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS,
                                  normalization=normalizer.to_dict())
    new_raw = np.random.default_rng(1).normal(5.0, 4.0, (10, DIM)).astype(np.float32)
    update_bundle(bundle, add=write_items(tmp_path / "n.parquet", np.arange(900, 910), new_raw))
    updated = load_bundle(bundle)
    np.testing.assert_allclose(updated.representations[-10:], normalizer.transform(new_raw))
    assert updated.manifest.normalization == normalizer.to_dict()


def test_string_id_bundle(tmp_path):
    keys = np.asarray([f"sku-{i}" for i in range(NUM_ITEMS)], dtype=object)
    bundle, *_ = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS, item_keys=keys)
    new_reps = np.random.default_rng(1).random((3, DIM), dtype=np.float32)
    update_bundle(bundle, add=write_items(tmp_path / "n.parquet", ["new-a", "new-b", "sku-7"],
                                          new_reps),
                  retire=write_ids(tmp_path / "r.txt", ["sku-7", "sku-8"]))
    updated = load_bundle(bundle)
    assert updated.item_keys.keys[-3:].tolist() == ["new-a", "new-b", "sku-7"]
    assert "sku-8" not in updated.item_keys.keys.tolist()
    assert updated.item_ids[-3:].tolist() == [NUM_ITEMS, NUM_ITEMS + 1, NUM_ITEMS + 2]
    rec = Recommender(bundle)
    shown = set(rec.recommend(random_states(400), m=2).item_ids.ravel().tolist())
    assert "sku-8" not in shown and shown <= set(updated.item_keys.keys.tolist())


def _cli(*argv: str) -> Ran:
    """``flair-rec ARGV`` in this process (two concurrent updates below need children)."""
    return run_cli(*argv)


def test_refusals_are_one_line_and_leave_the_bundle(tmp_path):
    bundle, _, _, ids, _ = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS)
    files = {p.name: p.read_bytes() for p in bundle.iterdir()}
    write_ids(tmp_path / "ok.txt", [1, 2])
    rng = np.random.default_rng(0)
    cases = {
        "wrong dimension": (["--add", str(write_items(tmp_path / "d.parquet", [900],
                                                      rng.random((1, DIM + 1))))],
                            f"expected {DIM}"),
        "already served": (["--add", str(write_items(tmp_path / "dup.parquet", [900, 5],
                                                     rng.random((2, DIM))))],
                           "row 1: item id 5 is already in bundle"),
        "repeated in file": (["--add", str(write_items(tmp_path / "rep.parquet", [900, 900],
                                                       rng.random((2, DIM))))],
                             "row 1 duplicates id 900"),
        "unknown retire": (["--retire", str(write_ids(tmp_path / "u.txt", [3, 77777]))],
                           "line 3: item id 77777 is not in the bundle"),
        "not an id": (["--retire", str(write_ids(tmp_path / "x.txt", ["abc"]))],
                      "line 2: 'abc' is not an integer item id"),
        "too few left": (["--retire", str(write_ids(tmp_path / "all.txt", ids[:-2]))],
                         "fewer than the bundle's k=4"),
        "nothing": ([], "nothing to do"),
    }
    for name, (options, message) in cases.items():
        done = _cli("bundle", "update", str(bundle), *options)
        assert done.returncode == 1, (name, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (
            name, done.stderr)
    assert {p.name: p.read_bytes() for p in bundle.iterdir()} == files
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["b"]
    (tmp_path / "exists").mkdir()
    with pytest.raises(BundleError, match="already exists"):
        update_bundle(bundle, retire=tmp_path / "ok.txt", out=tmp_path / "exists")
    (tmp_path / "exists").rmdir()
    with pytest.raises(CatalogError, match="no such file"):
        update_bundle(bundle, add=tmp_path / "missing.parquet")
    # the CLI prints what it did
    done = _cli("bundle", "update", str(bundle), "--retire", str(tmp_path / "ok.txt"),
                "--out", str(tmp_path / "b2"))
    assert done.returncode == 0, done.stderr
    assert "+0 / -2 items -> 298; flat index incremental" in done.stdout
    assert json.loads((tmp_path / "b2" / "manifest.json").read_text())["num_items"] == 298


def test_build_index_ivf_keeps_item_ids():
    reps = np.random.default_rng(0).random((500, DIM), dtype=np.float32)
    ids = np.arange(500, dtype=np.int64) * 7 + 3
    index, info = build_index(reps, ids, kind="ivf")
    assert info == {"kind": "ivf", "metric": "l2", "nlist": 62, "nprobe": 8}
    _, found = index.search(reps, 1)
    np.testing.assert_array_equal(found[:, 0], ids)


def test_collect_accepts_the_served_catalog_of_an_updated_bundle(tmp_path):
    from flair_rec.cli.collect import _check_catalog_matches
    from flair_rec.errors import UsageError

    bundle, _, _, ids, reps = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS)
    new_reps = np.random.default_rng(2).random((5, DIM), dtype=np.float32)
    update_bundle(bundle, add=write_items(tmp_path / "n.parquet", np.arange(700, 705), new_reps),
                  retire=write_ids(tmp_path / "r.txt", ids[:3]))
    served = write_items(tmp_path / "served.parquet",
                         np.concatenate([ids[3:], np.arange(700, 705)]),
                         np.concatenate([reps[3:], new_reps]))
    _check_catalog_matches(served, bundle, {})  # the ids and representations it serves
    stale = write_items(tmp_path / "old.parquet", ids, reps)
    with pytest.raises(UsageError, match="not those bundle .* serves after its 1 update"):
        _check_catalog_matches(stale, bundle, {})


def _log_both_versions(tmp_path: Path, v1: Path, decide, *, n: int, seed: int) -> list:
    """Log ``n`` decisions of ``v1`` and then ``n`` of its update ``tmp_path / "v2"`` into
    ``tmp_path / "log"`` (states seeded ``seed`` and ``seed + 1``). ``decide(rec, states)``
    gives one version's log columns and its hand-computed IPS terms; returns the terms of each."""
    from flair_rec.logs import DecisionLogWriter

    expected = []
    with DecisionLogWriter(tmp_path / "log") as writer:
        for step, bundle in enumerate((v1, tmp_path / "v2")):
            rec = Recommender(bundle)
            columns, terms = decide(rec, random_states(n, seed=seed + step))
            writer.write(columns)
            expected.append(terms)
    return expected


def test_ope_evaluates_each_decision_against_its_index_version(tmp_path):
    """A log spanning an update: IPS with each row's own catalog version equals the hand
    computation; the new version alone cannot even score the old rows (retired items)."""
    import pyarrow.compute as pc

    from flair_rec.errors import FlairError
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.evaluation.targets import load_target
    from flair_rec.logs import DecisionLogWriter, open_decisions

    v1, _, _, ids, reps = make_tiny_bundle(tmp_path / "v1", num_items=NUM_ITEMS)
    update_bundle(v1, add=write_items(tmp_path / "n.parquet", np.arange(900, 940),
                                      reps[40:80] + np.float32(1e-3)),
                  retire=write_ids(tmp_path / "r.txt", ids[:40]), out=tmp_path / "v2")
    rng = np.random.default_rng(0)

    def decide(rec, states):
        logged = rec.recommend(states, m=1, epsilon=0.5, rng=rng)  # the logging policy
        greedy = rec.recommend(states, m=1)  # the target: this version, greedy
        reward = (logged.item_ids[:, 0] % 3 == 0).astype(np.float64)
        match = logged.item_ids[:, 0] == greedy.item_ids[:, 0]
        return ({"state": states, "slate_ids": logged.item_ids,
                 "candidate_ids": logged.candidate_ids, "slate_pscore": logged.slate_pscore,
                 "pscore_item_position": logged.pscore_item_position,
                 "pscore_cascade": logged.pscore_cascade, "reward": reward,
                 "index_version": [rec.manifest.index_version] * len(states),
                 "policy_version": [rec.manifest.policy_version] * len(states)},
                reward * match / logged.slate_pscore)

    expected = _log_both_versions(tmp_path, v1, decide, n=300, seed=10)
    target = load_target(tmp_path / "v2", versions=[v1])
    report = evaluate_log(tmp_path / "log", target, EvaluationConfig(estimators=("ips",)))
    assert report.num_decisions == 600
    np.testing.assert_allclose(report.estimates["ips"].value, np.concatenate(expected).mean(),
                               rtol=1e-9)
    with pytest.raises(FlairError, match="not in the policy's catalog"):
        evaluate_log(tmp_path / "log", load_target(tmp_path / "v2"),
                     EvaluationConfig(estimators=("ips",)))
    # a row whose version is not among the bundles given is refused, naming the version
    table = open_decisions(tmp_path / "log").to_table()
    old_rows = table.filter(pc.field("index_version") == load_bundle(v1).manifest.index_version)
    shown = np.asarray([row[0] for row in old_rows.column("slate_ids").to_pylist()])
    with DecisionLogWriter(tmp_path / "old-log") as writer:
        writer.write(old_rows.filter(pa.array(~np.isin(shown, ids[:40]))))
    with pytest.raises(FlairError, match="is none of the given bundles"):
        evaluate_log(tmp_path / "old-log",
                     load_target(tmp_path / "v2", versions=[tmp_path / "v2"]),
                     EvaluationConfig(estimators=("ips",)))


def test_ope_across_versions_of_a_string_id_bundle(tmp_path):
    """--policy-versions with string ids: each row's slate_keys are checked against the union
    of the versions' keys, and IPS with each row's own version equals the hand computation."""
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.evaluation.targets import load_target

    keys = np.asarray([f"sku-{i}" for i in range(NUM_ITEMS)], dtype=object)
    v1, _, _, _, reps = make_tiny_bundle(tmp_path / "v1", num_items=NUM_ITEMS, item_keys=keys)
    update_bundle(v1, add=write_items(tmp_path / "n.parquet", [f"new-{i}" for i in range(30)],
                                      reps[30:60] + np.float32(1e-3)),
                  retire=write_ids(tmp_path / "r.txt", keys[:30].tolist()), out=tmp_path / "v2")
    rng = np.random.default_rng(1)

    def decide(rec, states):
        logged = rec.recommend(states, m=1, epsilon=0.5, rng=rng)
        greedy = rec.recommend(states, m=1)
        ids = rec.item_ids[logged.item_positions]  # (B, 1) the bundle's int64 ids
        reward = (ids[:, 0] % 2 == 0).astype(np.float64)
        assert logged.item_ids[:, 0].tolist() == [row[0] for row in rec.public_ids(ids)]
        return ({"state": states, "slate_ids": ids, "slate_keys": rec.public_ids(ids),
                 "slate_pscore": logged.slate_pscore, "reward": reward,
                 "index_version": [rec.manifest.index_version] * len(states)},
                reward * (logged.item_positions[:, 0] == greedy.item_positions[:, 0])
                / logged.slate_pscore)

    expected = _log_both_versions(tmp_path, v1, decide, n=200, seed=20)
    target = load_target(tmp_path / "v2", versions=[v1])
    assert target.item_keys is not None and len(target.item_keys) == NUM_ITEMS + 30
    report = evaluate_log(tmp_path / "log", target, EvaluationConfig(estimators=("ips",)))
    assert report.num_decisions == 400
    np.testing.assert_allclose(report.estimates["ips"].value, np.concatenate(expected).mean(),
                               rtol=1e-9)


def test_concurrent_in_place_updates_both_land(tmp_path):
    """Two updates of one bundle at once: the second waits for the first (the bundle's writer
    lock) and then adds to what the first wrote; before, one of the additions was lost."""
    from flair_rec.folder_swap import writer_lock

    bundle, *_ = make_tiny_bundle(tmp_path / "b", num_items=NUM_ITEMS)
    rng = np.random.default_rng(7)
    adds = [write_items(tmp_path / f"add{i}.parquet", np.arange(1000 * i, 1000 * i + 5),
                        rng.random((5, DIM), dtype=np.float32)) for i in (1, 2)]
    with writer_lock(bundle):  # both start while another writer holds the bundle
        updates = [subprocess.Popen([sys.executable, "-m", "flair_rec.cli.main", "bundle",
                                     "update", str(bundle), "--add", str(add)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                   for add in adds]
        for update in updates:
            assert "waiting for process" in update.stderr.readline()
    for update in updates:
        _, err = update.communicate(timeout=120)
        assert update.returncode == 0, err
    updated = load_bundle(bundle)
    assert updated.manifest.num_items == NUM_ITEMS + 10
    assert {1004, 2004} <= set(updated.item_ids.tolist())
    assert len(updated.manifest.updates) == 2


def test_update_through_a_symlink_keeps_the_link(tmp_path):
    bundle, *_ = make_tiny_bundle(tmp_path / "real", num_items=NUM_ITEMS)
    link = tmp_path / "current"
    link.symlink_to(bundle, target_is_directory=True)
    add = write_items(tmp_path / "new.parquet", [5000], np.full((1, DIM), 0.5, np.float32))
    summary = update_bundle(link, add=add)
    assert summary.bundle == link and link.is_symlink()
    assert 5000 in load_bundle(bundle).item_ids  # the folder the link points to is updated

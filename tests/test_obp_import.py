"""``flair-rec logs import --format obp``: OBP's bandit_feedback (single-item and slate form)
into a decision log and catalog, and back with ``logs export`` without loss; bad files are
one-line errors that write nothing. obp itself is not needed: the dicts are made here."""

from __future__ import annotations

import pickle

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from flair_rec.logs import open_decisions


def _exact(x: np.ndarray) -> np.ndarray:
    """Values a float32 state holds exactly (the log's state type)."""
    return x.astype(np.float32).astype(np.float64)


def single_feedback(n: int = 300, actions: int = 7, positions: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=actions)
    pscore_table = np.exp(logits) / np.exp(logits).sum()
    action = rng.choice(actions, size=n, p=pscore_table)
    return {"n_rounds": n, "n_actions": actions, "action": action,
            "position": rng.integers(0, positions, n), "reward": rng.integers(0, 2, n),
            "pscore": pscore_table[action], "context": _exact(rng.normal(size=(n, 5))),
            "action_context": _exact(rng.normal(size=(actions, 3)))}


def slate_feedback(slates: int = 60, actions: int = 8, sizes=(3,), seed: int = 1):
    """SyntheticSlateBanditDataset's keys (one row per slate and position)."""
    rng = np.random.default_rng(seed)
    rows = {key: [] for key in ("slate_id", "position", "action", "reward", "pscore",
                                "pscore_item_position", "pscore_cascade")}
    for slate in range(slates):
        m = sizes[slate % len(sizes)]
        items = rng.choice(actions, size=m, replace=False)
        marginal = rng.uniform(0.05, 0.6, size=m)
        cascade = np.cumprod(rng.uniform(0.2, 0.9, size=m))
        for j in range(m):
            rows["slate_id"].append(slate)
            rows["position"].append(j)
            rows["action"].append(items[j])
            rows["reward"].append(int(rng.random() < 0.3))
            rows["pscore"].append(cascade[-1])
            rows["pscore_item_position"].append(marginal[j])
            rows["pscore_cascade"].append(cascade[j])
    out = {key: np.asarray(value) for key, value in rows.items()}
    out.update(n_rounds=slates, n_unique_action=actions, len_list=max(sizes),
               context=_exact(rng.normal(size=(slates, 4))),
               action_context=_exact(rng.normal(size=(actions, 2))))
    return out


def _load(path) -> dict:
    return {key: value.item() if value.ndim == 0 else value
            for key, value in np.load(path, allow_pickle=False).items()}


def test_single_item_round_trip_is_lossless(tmp_path, cli):
    bf = single_feedback()
    np.savez(tmp_path / "bf.npz", **bf)
    done = cli("logs", "import", tmp_path / "bf.npz", "--out", tmp_path / "log")
    assert done.exit_code == 0, done.output
    assert "imported 300 rounds" in done.output and "(single form)" in done.output
    table = open_decisions(tmp_path / "log").to_table()
    assert table.column("position").to_pylist() == bf["position"].tolist()
    assert table.column("slate_ids").to_pylist() == [[a] for a in bf["action"].tolist()]
    done = cli("logs", "export", "--logs", tmp_path / "log", "--catalog",
               tmp_path / "log" / "_items.parquet", "--normalization", "none", "--out",
               tmp_path / "back.npz")
    assert done.exit_code == 0, done.output
    back = _load(tmp_path / "back.npz")
    for key in ("n_rounds", "n_actions", "action", "position", "reward", "pscore", "context",
                "action_context"):
        np.testing.assert_array_equal(back[key], bf[key], err_msg=key)


def test_slate_round_trip_is_lossless(tmp_path, cli):
    bf = slate_feedback()
    np.savez(tmp_path / "slate.npz", **bf)
    done = cli("logs", "import", tmp_path / "slate.npz", "--out", tmp_path / "log")
    assert done.exit_code == 0, done.output
    assert "60 decisions (m = 3" in done.output
    table = open_decisions(tmp_path / "log").to_table()
    reward = np.asarray(table.column("reward"))
    np.testing.assert_array_equal(reward, bf["reward"].reshape(60, 3).sum(axis=1))
    done = cli("logs", "export", "--logs", tmp_path / "log", "--format", "obp-slate",
               "--catalog", tmp_path / "log" / "_items.parquet", "--normalization", "none",
               "--out", tmp_path / "back.npz")
    assert done.exit_code == 0, done.output
    back = _load(tmp_path / "back.npz")
    for key in ("n_rounds", "n_unique_action", "len_list", "slate_id", "position", "action",
                "reward", "pscore", "pscore_item_position", "pscore_cascade", "context",
                "action_context"):
        np.testing.assert_array_equal(back[key], bf[key], err_msg=key)


def test_mixed_slate_sizes_import_and_export(tmp_path, cli):
    bf = slate_feedback(slates=40, sizes=(2, 3, 1))
    np.savez(tmp_path / "mixed.npz", **bf)
    done = cli("logs", "import", tmp_path / "mixed.npz", "--out", tmp_path / "log")
    assert done.exit_code == 0, done.output
    assert "m = 1/2/3" in done.output
    done = cli("logs", "export", "--logs", tmp_path / "log", "--format", "obp-slate",
               "--catalog", tmp_path / "log" / "_items.parquet", "--normalization", "none",
               "--out", tmp_path / "back.npz")
    assert done.exit_code == 0, done.output
    back = _load(tmp_path / "back.npz")
    for key in ("slate_id", "position", "action", "reward", "pscore_cascade"):
        np.testing.assert_array_equal(back[key], bf[key], err_msg=key)


def test_export_writes_a_targets_action_dist(tmp_path, cli):
    bf = single_feedback(n=50)
    np.savez(tmp_path / "bf.npz", **bf)
    assert cli("logs", "import", tmp_path / "bf.npz", "--out", tmp_path / "log").exit_code == 0
    rng = np.random.default_rng(3)
    dist = rng.dirichlet(np.ones(7), size=(50, 3)).transpose(0, 2, 1)  # (n, N, P)
    pq.write_table(pa.table({"decision": np.arange(50)[::-1],  # any order
                             "probs": dist[::-1].tolist()}), tmp_path / "probs.parquet")
    done = cli("logs", "export", "--logs", tmp_path / "log", "--catalog",
               tmp_path / "log" / "_items.parquet", "--target-probs", tmp_path / "probs.parquet",
               "--out", tmp_path / "back.npz")
    assert done.exit_code == 0, done.output
    back = _load(tmp_path / "back.npz")
    assert back["action_dist"].shape == (50, 7, 3)
    rounds = np.arange(50)
    # the round's own slot is the target's distribution there; every column sums to 1
    np.testing.assert_allclose(back["action_dist"][rounds, :, bf["position"]],
                               dist[rounds, :, bf["position"]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(back["action_dist"].sum(axis=1), 1.0, atol=1e-12)


def test_bad_files_are_one_line_errors_that_write_nothing(tmp_path, cli):
    bf = single_feedback(n=20)
    with open(tmp_path / "bf.pkl", "wb") as handle:
        pickle.dump(bf, handle)
    cases = {"bf.pkl": "a pickle; pickles are not read"}
    broken = dict(bf, pscore=np.where(np.arange(20) == 4, 1.5, bf["pscore"]))
    np.savez(tmp_path / "pscore.npz", **broken)
    cases["pscore.npz"] = "field 'pscore' row 4 is 1.5; a logging propensity is in (0, 1]"
    np.savez(tmp_path / "short.npz", **dict(bf, reward=bf["reward"][:-1]))
    cases["short.npz"] = "field 'reward' has 19 rows, expected 20"
    np.savez(tmp_path / "action.npz", **dict(bf, action=np.full(20, 9)))
    cases["action.npz"] = "field 'action' row 0 is 9, expected 0..6"
    missing = {key: value for key, value in bf.items() if key != "context"}
    np.savez(tmp_path / "missing.npz", **missing)
    cases["missing.npz"] = "field 'context' is missing"
    for name, message in cases.items():
        done = cli("logs", "import", tmp_path / name, "--out", tmp_path / f"log-{name}")
        assert done.exit_code != 0, name
        lines = done.output.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and name in lines[0], (name, lines)
        assert not (tmp_path / f"log-{name}").exists(), name
    # an existing log is never written into
    np.savez(tmp_path / "bf.npz", **bf)
    assert cli("logs", "import", tmp_path / "bf.npz", "--out", tmp_path / "log").exit_code == 0
    before = sorted(p.name for p in (tmp_path / "log").iterdir())
    done = cli("logs", "import", tmp_path / "bf.npz", "--out", tmp_path / "log")
    assert done.exit_code != 0 and "refusing to write into it" in done.output
    assert sorted(p.name for p in (tmp_path / "log").iterdir()) == before


@pytest.mark.parametrize("form", ["single", "slate"])
def test_imported_logs_evaluate(tmp_path, form):
    """The imported log and catalog are what evaluate and export expect."""
    from flair_rec.catalog import ItemCatalog
    from flair_rec.evaluation.stochastic import catalog_target
    from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
    from flair_rec.obp_import import import_bandit_feedback

    bf = single_feedback(n=200) if form == "single" else slate_feedback(sizes=(1,))
    np.savez(tmp_path / "bf.npz", **bf)
    summary = import_bandit_feedback(tmp_path / "bf.npz", tmp_path / "log")
    catalog = ItemCatalog.read(summary.items)
    n, actions = summary.decisions, summary.num_items
    uniform = np.full((n, actions), 1.0 / actions)
    report = evaluate_log(tmp_path / "log", catalog_target(uniform, catalog),
                          EvaluationConfig(estimators=("ips",)))
    action = bf["action"]
    expected = np.mean(bf["reward"] / actions / bf["pscore"])
    assert report.num_decisions == n == len(action)
    assert report.estimates["ips"].value == pytest.approx(expected, rel=1e-12)

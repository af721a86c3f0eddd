"""``flair-rec logs export``: Open Bandit Pipeline's bandit_feedback (per position and slate)
and the long table, checked against flair-rec's own IPS; log folders hold only parts."""

from __future__ import annotations

import numpy as np
import pyarrow.dataset as ds
import pytest

pytest.importorskip("torch")

from support.cli import cli  # noqa: E402
from support.settings import SIM  # noqa: E402

from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log  # noqa: E402
from flair_rec.evaluation.targets import BundleTarget  # noqa: E402
from flair_rec.logs import open_decisions  # noqa: E402
from flair_rec.serving import Recommender  # noqa: E402


def test_log_folder_is_a_plain_parquet_dataset(logged):
    log = logged["root"] / "log"
    assert (log / "_collect.json").is_file()
    assert sorted(p.name for p in log.iterdir() if not p.name.startswith("_")) == [
        p.name for p in sorted(log.glob("part-*.parquet"))]
    rows = open_decisions(log).count_rows()
    # what pandas.read_parquet(folder) does (pandas is not a dependency here)
    assert ds.dataset(log, format="parquet").count_rows() == rows
    import pyarrow.parquet as pq

    assert pq.read_table(log).num_rows == rows


def test_obp_bandit_feedback_matches_flair_rec_ips(logged):
    root, bundle, m = logged["root"], logged["bundle"], logged["m"]
    done = cli("logs", "export", "--logs", root / "log", "--format", "obp", "--policy", bundle,
               "--out", root / "bf.npz")
    assert done.returncode == 0, done.stderr
    bf = {key: value.item() if value.ndim == 0 else value
          for key, value in np.load(root / "bf.npz").items()}
    table = open_decisions(root / "log").to_table()
    n = table.num_rows
    assert bf["n_rounds"] == n * m and bf["n_actions"] == 150
    assert bf["context"].shape == (n * m, SIM["dim"]) and bf["action_context"].shape == (150, 6)
    for key in ("action", "position", "reward", "pscore"):
        assert bf[key].shape == (n * m,)
    assert np.array_equal(bf["item_ids"][bf["action"]].reshape(n, m),
                          np.asarray(table.column("slate_ids").to_pylist()))
    assert (bf["pscore"] > 0).all() and (bf["pscore"] <= 1).all()

    # an independent IPS over OBP's arrays equals flair-rec's
    states = bf["context"].reshape(n, m, -1)[:, 0]
    greedy = Recommender(bundle).recommend(states, m).item_ids  # ids == positions here
    if m == 1:
        ips = np.mean(bf["reward"] * (bf["action"] == greedy[:, 0]) / bf["pscore"])
        name = "ips"
    else:  # independent IPS: sum over positions of click * 1[a_j = greedy_j] / p_j
        match = bf["action"].reshape(n, m) == greedy
        ips = np.mean((bf["reward"].reshape(n, m) * match / bf["pscore"].reshape(n, m)
                       ).sum(axis=1))
        name = "iips"
    ours = evaluate_log(root / "log", BundleTarget(bundle),
                        EvaluationConfig(estimators=(name,))).estimates[name].value
    assert ips == pytest.approx(ours, rel=1e-9)

    # with the bundle as target: its action_dist is 1 on its own item at each round's slot
    done = cli("logs", "export", "--logs", root / "log", "--format", "obp", "--policy", bundle,
               "--target", bundle, "--out", root / "bf-target.npz")
    assert done.returncode == 0, done.stderr
    dist = np.load(root / "bf-target.npz")["action_dist"]
    assert dist.shape == (n * m, 150, m)
    np.testing.assert_array_equal(dist[np.arange(n * m), greedy.reshape(-1), bf["position"]], 1.0)
    np.testing.assert_allclose(dist.sum(axis=1), 1.0)


def test_obp_slate_and_long_formats(logged):
    root, bundle, m = logged["root"], logged["bundle"], logged["m"]
    done = cli("logs", "export", "--logs", root / "log", "--format", "obp-slate", "--policy",
               bundle, "--out", root / "slate.npz")
    assert done.returncode == 0, done.stderr
    bf = dict(np.load(root / "slate.npz"))
    n = int(bf["n_rounds"])
    assert int(bf["len_list"]) == m and bf["context"].shape == (n, SIM["dim"])
    for key in ("slate_id", "position", "action", "reward", "pscore", "pscore_item_position",
                "pscore_cascade"):
        assert bf[key].shape == (n * m,), key
    cascade = bf["pscore_cascade"].reshape(n, m)
    assert np.array_equal(cascade[:, -1], bf["pscore"].reshape(n, m)[:, 0])
    done = cli("logs", "export", "--logs", root / "log", "--format", "long", "--out",
               root / "long.parquet")
    assert done.returncode == 0, done.stderr
    import pyarrow.parquet as pq

    assert pq.read_table(root / "long.parquet").num_rows == n * m
    # without the catalog there is no action_context: one line
    done = cli("logs", "export", "--logs", root / "log", "--out", root / "x.npz")
    assert done.returncode == 2 and "needs the catalog's items" in done.stderr


def test_non_finite_rewards_and_propensities_are_refused_not_exported(tmp_path):
    """obp / obp-slate wrote NaN slate_pscore and reward that evaluate refuses; long wrote
    null-reward rows and could overwrite its own input."""
    from flair_rec.catalog import synthesize_catalog, write_table
    from flair_rec.logs import DecisionLogWriter

    write_table(synthesize_catalog(20, 3, seed=0), tmp_path / "items.parquet")

    def log(name: str, **change) -> object:
        columns = {"slate_ids": np.array([[1], [2], [3]]), "slate_pscore": [0.5, 0.5, 0.5],
                   "pscore_item_position": np.full((3, 1), 0.5), "reward": [1.0, 0.0, 1.0],
                   "state": np.zeros((3, 2), np.float32), **change}
        with DecisionLogWriter(tmp_path / name) as writer:
            writer.write(columns)
        return tmp_path / name

    cases = [(log("nan-pscore", slate_pscore=[0.5, np.nan, 0.5]), "obp",
              "column 'slate_pscore' row 1 is nan"),
             (log("nan-reward", reward=[1.0, 0.0, np.nan]), "obp-slate",
              "column 'reward' row 2 is nan"),
             (log("inf-marginal", pscore_item_position=np.array([[0.5], [np.inf], [0.5]])),
              "long", "column 'pscore_item_position' row 1 is inf"),
             (log("null-reward", reward=[1.0, None, 1.0]), "long",
              "column 'reward' has 1 null rows")]
    for folder, fmt, fragment in cases:
        out = tmp_path / f"{folder.name}.{fmt}"
        done = cli("logs", "export", "--logs", folder, "--format", fmt, "--out", out,
                   "--catalog", tmp_path / "items.parquet", "--normalization", "none")
        assert done.returncode == 1 and done.stderr.count("\n") == 1, done.stderr
        assert fragment in done.stderr and str(folder) in done.stderr, done.stderr
        assert not out.exists()
    good = log("good")
    part = good / "part-00000.parquet"
    before = part.read_bytes()
    done = cli("logs", "export", "--logs", good, "--format", "long", "--out", part)
    assert done.returncode == 2 and "is inside the log folder" in done.stderr, done.stderr
    assert part.read_bytes() == before
    done = cli("logs", "export", "--logs", good, "--format", "long", "--out",
               tmp_path / "long.parquet")
    assert done.returncode == 0, done.stderr

"""flair-rec's estimates of the Bernoulli-TS policy from the Open Bandit Dataset's random log
equal Open Bandit Pipeline 0.5.7's (tests/fixtures/open_bandit, made by
scripts/obp_reference.py: OBP's own bandit_feedback of the sample that ships with obp, its
BTS action_dist, and OBP's estimates fed flair-rec's reward-model predictions). obp is not
imported here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flair_rec.catalog import ItemCatalog
from flair_rec.evaluation.stochastic import catalog_target
from flair_rec.evaluation.streaming import EvaluationConfig, evaluate_log
from flair_rec.logs import open_decisions
from flair_rec.obp_import import import_bandit_feedback

FIXTURES = Path(__file__).parent / "fixtures" / "open_bandit"
REFERENCE = json.loads((FIXTURES / "obp_reference.json").read_text())


@pytest.fixture(scope="module")
def obd(tmp_path_factory):
    """The random log imported, and BTS's action_dist (80 items x 3 positions) as the
    Parquet of ``evaluate --target-probs``."""
    import sys

    sys.path.insert(0, str(FIXTURES.parents[2] / "scripts"))
    from open_bandit import target_probs  # the worked example's own writer

    root = tmp_path_factory.mktemp("obd")
    summary = import_bandit_feedback(FIXTURES / "random_all.npz", root / "log")
    target_probs(FIXTURES, summary.decisions, root / "bts.parquet")
    return root, summary


@pytest.mark.parametrize("batch_size", [65_536, 999])  # one batch; 11 merged batches
def test_estimates_equal_obp(obd, batch_size):
    root, summary = obd
    assert summary.decisions == 10_000 and summary.positions == 3
    target = catalog_target(root / "bts.parquet", ItemCatalog.read(summary.items))
    names = tuple(REFERENCE["estimates"])
    report = evaluate_log(root / "log", target, EvaluationConfig(
        estimators=names, estimator_params=REFERENCE["estimator_params"],
        batch_size=batch_size))
    for name in names:
        assert report.estimates[name].value == pytest.approx(
            REFERENCE["estimates"][name], abs=1e-6, rel=1e-6), name
    # the reward model is the one whose predictions OBP was fed
    model = report.models["reward"]
    table = model.item_table(target.representations)
    states = np.asarray(open_decisions(root / "log").to_table(columns=["state"]).column(
        "state").to_pylist(), dtype=np.float32)
    total = sum(np.clip(model.predict_items(states, table, np.full(len(states), p)), 0, 1).sum()
                for p in range(3))
    assert total == pytest.approx(REFERENCE["predictions_sum"], rel=1e-9)
    assert report.reward_model["clip"] == [0.0, 1.0]
    assert all(report.estimates[name].reliable for name in names)
